"""Kinematic heads in MTR-style forks: a check command and the compiled-op stand-ins it runs a fork with.

- :mod:`.check`: ``python -m mtr_kinematic.forks check --decoder PKG.MODULE:CLASS --cfg FORK_YAML`` (see there);
- :mod:`.stand_ins`: :func:`~.stand_ins.compiled_op_stand_ins`, MTR's ``knn_cuda`` / ``attention_cuda`` stood in
  for under any package name.

Registering the heads into a fork's own registry is :func:`mtr_kinematic.heads.register_kinematic_decoders`.
"""

"""Training and evaluation engine behind ``tools/train.py`` and ``tools/test.py``.

- :mod:`~mtr_kinematic.engine.commands`: the launchers' commands (upstream MTR's flags): ``commands.train``,
  ``commands.test``, their shared set-up (``commands.common``) and exit codes (``commands.runner``);
- :mod:`~mtr_kinematic.engine.train_loop`: the training loop, checkpoint cadence, best-model record;
- :mod:`~mtr_kinematic.engine.eval_loop`: exact (distributed) prediction of a split, ``result.pkl``, metrics;
- :mod:`~mtr_kinematic.engine.checkpoint`: upstream's checkpoint format, atomic writes, resume;
- :mod:`~mtr_kinematic.engine.optimization`: optimizers and the LR schedule as a function of the iteration;
- :mod:`~mtr_kinematic.engine.data`: seeded, resumable training order and unpadded eval shards;
- :mod:`~mtr_kinematic.engine.distributed`, :mod:`~mtr_kinematic.engine.sync_bn`: process groups, CPU-capable SyncBN;
- :mod:`~mtr_kinematic.engine.preflight`, :mod:`~mtr_kinematic.engine.backend`: input checks, portable/upstream model.

Importing this package imports nothing heavy; TensorFlow is only imported by the evaluation it calls.
"""

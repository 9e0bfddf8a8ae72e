"""The launchers' commands: upstream MTR's flags and output layout on this package's engine.

- :mod:`~mtr_kinematic.engine.commands.train`: ``tools/train.py`` (``build_train_parser``, ``train_main``);
- :mod:`~mtr_kinematic.engine.commands.test`: ``tools/test.py`` (``build_test_parser``, ``test_main``);
- :mod:`~mtr_kinematic.engine.commands.common`: their shared flags, config loading, output folder, seeding
  and ``UserError``;
- :mod:`~mtr_kinematic.engine.commands.runner`: flags parsed, errors turned into exit codes (0 done, 2 an error
  the user can fix, 3 non-finite steps, 75 preempted, 130 interrupted, 1 anything else).

Both run from any working directory; output goes to ``<output_root>/<EXP_GROUP_PATH>/<TAG>/<extra_tag>/``
(``output_root`` defaults to ``<repo>/output``; ``EXP_GROUP_PATH`` is the folder below ``cfgs/``, ``TAG`` the
config's file stem). This package imports nothing itself: ``tools/test.py`` loads no training code.
"""

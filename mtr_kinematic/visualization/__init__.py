"""Figures of the kinematic core.

- :mod:`.rollout_demo`: :func:`~.rollout_demo.run_rollout_demo` writes one PNG of the F1-F4 mean
  trajectories with 1-sigma / 2-sigma ellipses every second (agent frame, metres); ``tools/demo.py`` is
  its command line. matplotlib is imported only when a figure is drawn.
"""

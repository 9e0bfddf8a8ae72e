"""Figures (matplotlib is imported only when a figure is drawn).

- :mod:`.rollout_demo`: :func:`~.rollout_demo.run_rollout_demo` writes one PNG of the F1-F4 mean
  trajectories with 1-sigma / 2-sigma ellipses every second (agent frame, metres);
  ``tools/plot_rollouts.py`` is its command line.
- :mod:`.scenario`: per scenario the map, the agents' history, the ground-truth future and the top
  predicted modes with 1-sigma ellipses every second, from a ``result.pkl`` (``tools/plot_predictions.py``).
- :mod:`.curves`: minADE / mAP / loss against iteration for several runs from their tensorboard logs
  (``tools/plot_curves.py``).
"""

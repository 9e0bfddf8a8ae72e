"""The paper's experiment matrix as suites of runs: (method x data fraction x seed), each evaluated clean and
under three readings of input noise, through the engine's launchers, resumable run by run
(``tools/reproduce.py``). The research harness: the library below it never imports this package.

Modules (each imports only the ones above it in this list):

- :mod:`.suites`: the suites (:data:`~.suites.SUITES`) and their runs: :class:`~.suites.RunSpec`,
  :class:`~.suites.SuiteSpec`, :func:`~.suites.build_suite`, the methods, variants, readings of the noise and the
  miniatures' settings (``CPU_MINIATURE``, ``CONVERGED``), ``REPO_ROOT``;
- :mod:`.records`: the per-run JSON records (schema, writing, loading and checking them:
  :class:`~.records.RecordError`), constant velocity's record, the default records folder
  (``docs/results/converged/`` for ``converged``);
- :mod:`.tables`: seed means and spreads, paired changes and noise-degradation tables, and the verdicts;
- :mod:`.figures`: validation scenes side by side (:func:`~.figures.scene_figures`) and the training curves;
- :mod:`.reports`: ``tables.md``, ``curves.png`` and ``results.json`` from the records
  (:func:`~.reports.write_reports`);
- :mod:`.runner`: launching the train/test subprocesses, skipping what is finished or recorded, resuming
  (:func:`~.runner.run_suite`, :func:`~.runner.best_epoch`).

This package re-exports what ``tools/reproduce.py`` and the tests use; everything else is imported from its module.
"""

from __future__ import annotations

from .figures import scene_figures
from .records import CONSTANT_VELOCITY, RecordError, records_folder
from .runner import best_epoch, recorded_only, run_suite
from .suites import (
    ALL_METHODS,
    CONDITIONS,
    METHODS,
    READINGS,
    SUITES,
    VARIANTS,
    WINDOWED_READING,
    RunSpec,
    SuiteSpec,
    build_suite,
)
from .tables import mean_entry, verdicts

__all__ = [
    "ALL_METHODS",
    "CONDITIONS",
    "CONSTANT_VELOCITY",
    "METHODS",
    "READINGS",
    "SUITES",
    "VARIANTS",
    "WINDOWED_READING",
    "RecordError",
    "RunSpec",
    "SuiteSpec",
    "best_epoch",
    "build_suite",
    "mean_entry",
    "records_folder",
    "recorded_only",
    "run_suite",
    "scene_figures",
    "verdicts",
]

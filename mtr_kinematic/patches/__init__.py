"""The patch series that lets an existing upstream MTR checkout run on today's stack and on the CPU.

Command line (``python -m mtr_kinematic.patches --help``)::

    python -m mtr_kinematic.patches status  PATH   # which patches are applied / pending / in conflict
    python -m mtr_kinematic.patches apply   PATH   # apply all (or --only 0001,0003), or nothing
    python -m mtr_kinematic.patches reverse PATH   # undo them, byte for byte
    python -m mtr_kinematic.patches list           # the series and where its files are

- :mod:`.series`: the ``.patch`` files (package data under ``series/``; ``patches/`` at the repository
  root links there), their parsing, and the hunk-level mismatch report.
- :mod:`.backends`: ``git apply`` (preferred, also on plain folders) or GNU ``patch`` (when git is missing).
- :mod:`.tool`: checkout validation, classification, all-or-nothing apply / reverse, exit codes.

The patch modules use only the standard library and never import upstream code (``import
mtr_kinematic`` itself, which runs first, needs torch, as everywhere in the plugin path).
"""

from .series import BASE_COMMIT, PatchFile, load_series, series_dir
from .tool import (
    EXIT_BAD_CHECKOUT,
    EXIT_CONFLICT,
    EXIT_NOT_APPLIED,
    EXIT_OK,
    EXIT_ROLLBACK_FAILED,
    EXIT_ROLLED_BACK,
    Outcome,
    apply_series,
    reverse_series,
    status,
)

__all__ = [
    "BASE_COMMIT",
    "EXIT_BAD_CHECKOUT",
    "EXIT_CONFLICT",
    "EXIT_NOT_APPLIED",
    "EXIT_OK",
    "EXIT_ROLLBACK_FAILED",
    "EXIT_ROLLED_BACK",
    "Outcome",
    "PatchFile",
    "apply_series",
    "load_series",
    "reverse_series",
    "series_dir",
    "status",
]

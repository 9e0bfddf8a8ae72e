"""Run one launcher command: parse its flags, call it, and turn what it raises into the exit code.

Exit codes: 0 done; 2 an error the user can fix (a missing or malformed file, a bad flag or config
value, a checkpoint of another model, a pickle refused as unsafe), with one line on stderr; 3 (train)
``OPTIMIZATION.MAX_NONFINITE_STEPS`` non-finite steps in a row; 75 (train) stopped by ``SIGTERM`` /
``SIGUSR1`` after writing a checkpoint (restart to resume; the command returns it); 130 interrupted;
1 anything else (traceback).
"""

from __future__ import annotations

import argparse
import sys
import traceback
from typing import Callable, Optional, Sequence, Tuple

from mtr_kinematic.config import ConfigError
from mtr_kinematic.data.file_check import DataFileError
from mtr_kinematic.engine.backend import BackendError
from mtr_kinematic.engine.checkpoint import CheckpointMismatch
from mtr_kinematic.engine.commands.common import UserError
from mtr_kinematic.engine.distributed import LaunchError
from mtr_kinematic.engine.preflight import PreflightError
from mtr_kinematic.engine.step_guard import NONFINITE_EXIT_CODE, NonFiniteStepsError
from mtr_kinematic.heads.config import KinematicsConfigError
from mtr_kinematic.utils.safe_pickle import PickleLoadError, set_trust

__all__ = ["run_command"]

#: What a command raises for a problem the user can fix: exit code 2 and one line on stderr.
_USER_ERRORS = (
    UserError,
    ConfigError,
    PreflightError,
    LaunchError,
    BackendError,
    CheckpointMismatch,
    KinematicsConfigError,
    PickleLoadError,
    DataFileError,
    FileNotFoundError,
)

#: The class names of :data:`_USER_ERRORS` that a data-loader worker's re-raised error may carry in its message.
_USER_ERROR_NAMES = ("DataFileError", "UnsafePickleError", "CorruptPickleError", "FileNotFoundError")


def _worker_error(err: BaseException) -> Optional[Tuple[str, str]]:
    """``(class name, message)`` of the original error when ``err`` was re-raised from a data-loader worker
    (its message then carries the worker's traceback, the original error on the last line), else None."""
    text = str(err).strip()
    if "Original Traceback" not in text:
        return None
    cls, _, message = text.splitlines()[-1].partition(": ")
    return cls.rsplit(".", 1)[-1], message


def _one_line(err: BaseException) -> str:
    """The message of ``err`` on one line (for a data-loader worker's error, the original one's)."""
    original = _worker_error(err)
    return " ".join((original[1] if original else str(err)).split())


def run_command(
    main: Callable[[argparse.Namespace], int], parser: argparse.ArgumentParser, argv: Optional[Sequence[str]]
) -> int:
    """Parse ``argv`` with ``parser``, apply ``--trust_pickles``, return ``main(args)`` or the exit code of what
    it raised (see the module's docstring); errors are reported on stderr, prefixed with ``parser.prog``."""
    args = parser.parse_args(argv)
    if getattr(args, "trust_pickles", False):
        set_trust(True)  # the environment, so that data-loader workers and torchrun's other ranks see it too
    try:
        return main(args)
    except _USER_ERRORS as err:
        print(f"{parser.prog}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except NonFiniteStepsError as err:
        print(f"{parser.prog}: error: {_one_line(err)}", file=sys.stderr)
        return NONFINITE_EXIT_CODE
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001 - the last resort: a traceback
        original = _worker_error(err)  # a worker's error whose class could not be rebuilt from its message
        if original is not None and original[0] in _USER_ERROR_NAMES:
            print(f"{parser.prog}: error: {_one_line(err)}", file=sys.stderr)
            return 2
        traceback.print_exc()
        return 1

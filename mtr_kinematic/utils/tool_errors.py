"""One-line errors for the file-reading tools (``tools/evaluate.py``, ``tools/make_submission.py``).

A tool handed a malformed file ends with exit code :data:`USER_ERROR_EXIT_CODE` and one line on stderr,
``<prog>: error: <file>: <what is wrong>``, never a traceback; an unexpected failure (a bug) still
prints its traceback (exit code 1). ``with about(path): ...`` names the file an input error came from.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import sys
from typing import Callable, Iterator, Optional, Tuple, Type

__all__ = ["USER_ERROR_EXIT_CODE", "INPUT_ERRORS", "InputFileError", "one_line_error", "about", "run_reporting_errors"]

#: Exit code of an error the user can fix.
USER_ERROR_EXIT_CODE = 2


class InputFileError(ValueError):
    """An input file is missing or malformed; the message names it."""


#: What malformed input raises (a refused or torn pickle is an ``UnpicklingError`` and a ``ValueError``).
INPUT_ERRORS: Tuple[Type[BaseException], ...] = (
    ValueError,
    KeyError,
    TypeError,
    IndexError,
    OverflowError,
    OSError,
    pickle.UnpicklingError,
)


def one_line_error(err: BaseException, source: Optional["os.PathLike[str]"] = None) -> str:
    """``err``'s message on one line, prefixed with ``source`` unless it already names it (an ``OSError``
    names its own file)."""
    text = err.args[0] if isinstance(err, KeyError) and err.args else str(err)
    text = " ".join(str(text).split()) or type(err).__name__
    if isinstance(err, KeyError) and " " not in text:  # a bare key of a lookup
        text = f"missing key {text!r}"
    if source is not None and os.fspath(source) not in text and not isinstance(err, OSError):
        text = f"{os.fspath(source)}: {text}"
    return text


@contextlib.contextmanager
def about(source: "os.PathLike[str]") -> Iterator[None]:
    """Re-raise an input error inside the block as :class:`InputFileError` naming ``source``."""
    try:
        yield
    except InputFileError:
        raise
    except INPUT_ERRORS as err:
        raise InputFileError(one_line_error(err, source)) from err


def run_reporting_errors(prog: str, main: Callable[[], int], trust_pickles: bool = False) -> int:
    """``main()``, with :data:`INPUT_ERRORS` reported as one line on stderr (exit code 2); ``trust_pickles``:
    the tool's ``--trust_pickles`` (:func:`mtr_kinematic.utils.safe_pickle.set_trust`)."""
    from mtr_kinematic.utils.safe_pickle import set_trust

    if trust_pickles:
        set_trust(True)
    try:
        return main()
    except INPUT_ERRORS as err:
        print(f"{prog}: error: {one_line_error(err)}", file=sys.stderr)
        return USER_ERROR_EXIT_CODE

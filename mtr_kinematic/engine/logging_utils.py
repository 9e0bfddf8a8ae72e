"""Run logger: rank 0 logs INFO to the console and the run's log file, other ranks only errors."""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Optional

__all__ = ["create_logger"]


def create_logger(log_file: Optional[Path] = None, rank: int = 0, name: str = "mtr_kinematic.run") -> logging.Logger:
    """A logger writing ``%(asctime)s %(levelname)5s %(message)s`` to stderr and ``log_file`` (rank 0 only).

    Calling it again replaces the handlers (one logger per run in a process that runs several).
    """
    logger = logging.getLogger(name)
    logger.setLevel(logging.INFO if rank == 0 else logging.ERROR)
    logger.propagate = False
    for handler in list(logger.handlers):
        logger.removeHandler(handler)
        handler.close()
    fmt = logging.Formatter("%(asctime)s  %(levelname)5s  %(message)s")
    console = logging.StreamHandler(sys.stderr)
    console.setFormatter(fmt)
    logger.addHandler(console)
    if log_file is not None and rank == 0:
        Path(log_file).parent.mkdir(parents=True, exist_ok=True)
        file_handler = logging.FileHandler(log_file)
        file_handler.setFormatter(fmt)
        logger.addHandler(file_handler)
    return logger

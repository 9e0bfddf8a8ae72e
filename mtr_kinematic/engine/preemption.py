"""Preemption: ``SIGTERM`` / ``SIGUSR1`` end training with a checkpoint instead of killing it.

:class:`PreemptionWatch` replaces the handlers of :data:`PREEMPTION_SIGNALS` in the main process by one
that only records the signal; the training loop reads :attr:`PreemptionWatch.requested` at the ranks'
agreement point of every iteration (:func:`mtr_kinematic.engine.distributed.any_rank`), so every rank
stops after the same iteration, rank 0 writes ``latest_model.pth`` (atomically, with everything exact
resume needs) and the process exits with :data:`PREEMPTED_EXIT_CODE`.

Schedulers signal every process of a job (Slurm's ``--signal``, ``scancel``, torchrun's agent on its
own ``SIGTERM``), data-loader workers included: :func:`ignore_in_worker` (the loaders'
``worker_init_fn``) makes workers ignore these signals, so a signal to the whole process group does
not kill them under the main process's feet.

A restarted or requeued process is told apart by :func:`restart_count` (torchrun's
``TORCHELASTIC_RESTART_COUNT``, Slurm's ``SLURM_RESTART_COUNT``).
"""

from __future__ import annotations

import logging
import os
import signal
import threading
from types import FrameType
from typing import Any, Dict, Optional, Tuple

__all__ = ["PREEMPTED_EXIT_CODE", "PREEMPTION_SIGNALS", "PreemptionWatch", "ignore_in_worker", "restart_count"]

#: Exit code of a run that stopped on a preemption signal after saving (``EX_TEMPFAIL``: retry later).
PREEMPTED_EXIT_CODE = 75

#: Signals that stop training with a checkpoint.
PREEMPTION_SIGNALS: Tuple[signal.Signals, ...] = (signal.SIGTERM, signal.SIGUSR1)

_LOG = logging.getLogger(__name__)


class PreemptionWatch:
    """Context manager: while active, :data:`PREEMPTION_SIGNALS` set :attr:`requested` instead of ending
    the process; the previous handlers come back on exit.

    Outside the main thread (where Python cannot install handlers) it does nothing and says so.
    """

    def __init__(
        self, signals: Tuple[signal.Signals, ...] = PREEMPTION_SIGNALS, logger: Optional[logging.Logger] = None
    ) -> None:
        self.signals = tuple(signals)
        self.logger = logger or _LOG
        self.received: Optional[signal.Signals] = None
        self._previous: Dict[signal.Signals, Any] = {}

    @property
    def requested(self) -> bool:
        """Whether a preemption signal arrived since :meth:`__enter__`."""
        return self.received is not None

    def _handle(self, signum: int, frame: Optional[FrameType]) -> None:  # noqa: ARG002 - signal API
        if self.received is None:
            self.received = signal.Signals(signum)
            # no logging here: a handler may run inside the logging module's own lock

    def __enter__(self) -> "PreemptionWatch":
        if threading.current_thread() is not threading.main_thread():
            self.logger.warning("not in the main thread: SIGTERM / SIGUSR1 will not save a checkpoint")
            return self
        for sig in self.signals:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler if handler is not None else signal.SIG_DFL)
        self._previous.clear()


def ignore_in_worker(worker_id: int = 0) -> None:  # noqa: ARG001 - worker_init_fn signature
    """``worker_init_fn`` part: a data-loader worker ignores :data:`PREEMPTION_SIGNALS` (the main process
    handles them and shuts the workers down itself)."""
    for sig in PREEMPTION_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)


def restart_count() -> int:
    """How often this job was restarted: torchrun's ``TORCHELASTIC_RESTART_COUNT`` or Slurm's
    ``SLURM_RESTART_COUNT`` (0 on the first start)."""
    for name in ("TORCHELASTIC_RESTART_COUNT", "SLURM_RESTART_COUNT"):
        try:
            value = int(os.environ.get(name, "0"))
        except ValueError:
            continue
        if value > 0:
            return value
    return 0

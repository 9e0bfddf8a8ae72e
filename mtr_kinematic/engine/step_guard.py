"""Non-finite training steps: skipped on every rank, counted, and the run stopped after too many in a row.

A step whose loss or clipped gradient norm is NaN / inf on any rank (the ranks agree through one
all-reduce, :func:`mtr_kinematic.engine.distributed.any_rank`) makes no optimizer update, no LR
schedule step (the schedule follows the applied updates) and leaves the model's buffers (BatchNorm
statistics, which the forward already moved) as they were before the batch: :class:`BufferSnapshot`.
``OPTIMIZATION.MAX_NONFINITE_STEPS`` (default :data:`DEFAULT_MAX_NONFINITE_STEPS`) skipped steps in a
row end the run with :class:`NonFiniteStepsError` (exit code :data:`NONFINITE_EXIT_CODE`).

With ``--amp fp16`` the GradScaler owns non-finite *gradients* (it skips the step and lowers its
scale, as torch's AMP does); a non-finite *loss* is skipped and counted here.
"""

from __future__ import annotations

from typing import Any, List, Mapping

import torch
from torch import nn

__all__ = [
    "NONFINITE_EXIT_CODE",
    "DEFAULT_MAX_NONFINITE_STEPS",
    "NonFiniteStepsError",
    "BufferSnapshot",
    "max_nonfinite_steps",
]

#: Exit code of a run stopped by ``MAX_NONFINITE_STEPS`` non-finite steps in a row.
NONFINITE_EXIT_CODE = 3

#: ``OPTIMIZATION.MAX_NONFINITE_STEPS`` when the config does not set it.
DEFAULT_MAX_NONFINITE_STEPS = 10


class NonFiniteStepsError(RuntimeError):
    """``MAX_NONFINITE_STEPS`` training steps in a row had a non-finite loss or gradient norm."""


def max_nonfinite_steps(opt_cfg: Mapping[str, Any]) -> int:
    """``OPTIMIZATION.MAX_NONFINITE_STEPS`` (an int >= 1; absent: :data:`DEFAULT_MAX_NONFINITE_STEPS`).

    Raises:
        ValueError: another value (the message names the key).
    """
    value = opt_cfg.get("MAX_NONFINITE_STEPS", DEFAULT_MAX_NONFINITE_STEPS)
    if value is None:
        return DEFAULT_MAX_NONFINITE_STEPS
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(
            f"OPTIMIZATION.MAX_NONFINITE_STEPS must be an int >= 1 (skipped non-finite steps in a row "
            f"before the run stops); got {value!r}"
        )
    return value


class BufferSnapshot:
    """The model's buffers (BatchNorm running statistics, ...) copied before a forward; :meth:`restore`
    puts them back when the step is skipped. One fused copy per dtype and call, on the buffers' device."""

    def __init__(self, model: nn.Module) -> None:
        from mtr_kinematic.engine.checkpoint import unwrap

        groups: dict = {}
        for buf in unwrap(model).buffers():
            groups.setdefault((buf.dtype, buf.device), []).append(buf)
        self._live: List[List[torch.Tensor]] = list(groups.values())
        self._saved: List[List[torch.Tensor]] = [[torch.empty_like(b) for b in group] for group in self._live]

    @staticmethod
    def _copy(dst: List[torch.Tensor], src: List[torch.Tensor]) -> None:
        with torch.no_grad():
            torch._foreach_copy_(dst, src)

    def save(self) -> None:
        """Copy the current buffers."""
        for saved, live in zip(self._saved, self._live):
            self._copy(saved, live)

    def restore(self) -> None:
        """Put the copies of the last :meth:`save` back."""
        for saved, live in zip(self._saved, self._live):
            self._copy(live, saved)

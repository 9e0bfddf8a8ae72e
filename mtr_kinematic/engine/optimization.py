"""Optimizers and learning-rate schedules of upstream MTR, the schedule as a pure function of the iteration.

Upstream steps its schedulers with ``scheduler.step(accumulated_iter)`` (the deprecated epoch argument),
which makes the LR a function of the iteration count; that is what keeps a resumed run on the same
schedule. :class:`IterationSchedule` states it directly: ``lr_at(it)`` is a closed form per rule, and
``step(it)`` writes it into the optimizer, so resuming needs nothing but the iteration count.

Rules (``OPTIMIZATION.SCHEDULER``; ``E`` = iterations per epoch):

* ``lambdaLR``: ``LR * LR_DECAY ** #{d in DECAY_STEP_LIST : it >= d * E}``, floored at ``LR_CLIP``;
  ``DECAY_STEP_LIST`` defaults to ``[5, 10, 15, 20]`` as upstream.
* ``linearLR``: linear from ``LR`` to ``LR_CLIP`` over ``epochs * E`` iterations, then flat.
* ``cosine``: warm restarts every ``2 * E`` iterations from ``LR`` down to ``max(0.01 LR, 1e-6)``.
* anything else (or absent): upstream's fallback, ``LR * 0.3 ** floor(epoch / 5)``, applied per epoch.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import torch
from torch import nn

__all__ = ["OPTIMIZERS", "SCHEDULERS", "build_optimizer", "IterationSchedule", "build_scheduler"]

OPTIMIZERS = ("Adam", "AdamW")
SCHEDULERS = ("lambdaLR", "linearLR", "cosine")


def _get(cfg: Mapping[str, Any], key: str, default: Any) -> Any:
    return cfg[key] if key in cfg and cfg[key] is not None else default


def build_optimizer(model: nn.Module, opt_cfg: Mapping[str, Any]) -> torch.optim.Optimizer:
    """``OPTIMIZATION.OPTIMIZER`` (``Adam`` or ``AdamW``) over all parameters, ``LR``, ``WEIGHT_DECAY`` (default 0).

    Raises:
        ValueError: another optimizer name, or a missing / non-positive ``LR``.
    """
    name = opt_cfg.get("OPTIMIZER")
    if name not in OPTIMIZERS:
        raise ValueError(f"OPTIMIZATION.OPTIMIZER must be one of {', '.join(OPTIMIZERS)}; got {name!r}")
    lr = opt_cfg.get("LR")
    if not isinstance(lr, (int, float)) or lr <= 0:
        raise ValueError(f"OPTIMIZATION.LR must be a positive number; got {lr!r}")
    wd = float(_get(opt_cfg, "WEIGHT_DECAY", 0.0))
    cls = torch.optim.Adam if name == "Adam" else torch.optim.AdamW
    return cls(model.parameters(), lr=float(lr), weight_decay=wd)


class IterationSchedule:
    """The learning rate as a function of the accumulated iteration (see the module docstring).

    Args:
        optimizer: whose param groups get the LR; ``initial_lr`` is recorded in each group as torch's
            schedulers do (upstream's checkpoints carry it).
        rule: ``'lambdaLR'``, ``'linearLR'``, ``'cosine'`` or ``None`` (per-epoch 0.3 decay).
        base_lr: ``OPTIMIZATION.LR``.
        iters_per_epoch: ``E``.
        total_epochs: the run's epochs (``linearLR``).
        decay_epochs: ``DECAY_STEP_LIST``.
        lr_decay: ``LR_DECAY``.
        lr_clip: ``LR_CLIP``.
    """

    def __init__(
        self,
        optimizer: torch.optim.Optimizer,
        rule: str | None,
        base_lr: float,
        iters_per_epoch: int,
        total_epochs: int,
        decay_epochs: Sequence[float] = (5, 10, 15, 20),
        lr_decay: float = 0.1,
        lr_clip: float = 1e-7,
    ) -> None:
        if iters_per_epoch < 1:
            raise ValueError(
                f"the training loader yields no batch (iterations per epoch = {iters_per_epoch}); "
                "use a smaller --batch_size or more training scenes"
            )
        self.optimizer = optimizer
        self.rule = rule
        self.base_lr = float(base_lr)
        self.iters_per_epoch = int(iters_per_epoch)
        self.total_epochs = int(total_epochs)
        self.decay_iters = [float(e) * self.iters_per_epoch for e in decay_epochs]
        self.lr_decay = float(lr_decay)
        self.lr_clip = float(lr_clip)
        for group in optimizer.param_groups:
            group.setdefault("initial_lr", self.base_lr)

    def lr_at(self, it: int) -> float:
        """The learning rate of iteration ``it`` (0-based, counted over the whole run)."""
        base, e = self.base_lr, self.iters_per_epoch
        if self.rule == "lambdaLR":
            factor = 1.0
            for step in self.decay_iters:
                if it >= step:
                    factor *= self.lr_decay
            return base * max(factor, self.lr_clip / base)
        if self.rule == "linearLR":
            total = max(self.total_epochs * e, 1)
            end = self.lr_clip / base
            return base * (1.0 + (end - 1.0) * min(it, total) / total)
        if self.rule == "cosine":
            period = 2 * e
            eta_min = max(1e-2 * base, 1e-6)
            return eta_min + (base - eta_min) * (1.0 + math.cos(math.pi * (it % period) / period)) / 2.0
        return base * 0.3 ** (it // e // 5)

    def step(self, it: int) -> float:
        """Set every param group's LR to :meth:`lr_at` ``(it)``; return it."""
        lr = self.lr_at(it)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        return lr


def build_scheduler(
    optimizer: torch.optim.Optimizer, opt_cfg: Mapping[str, Any], iters_per_epoch: int, total_epochs: int
) -> IterationSchedule:
    """The :class:`IterationSchedule` of ``OPTIMIZATION`` (``SCHEDULER``, ``LR``, ``DECAY_STEP_LIST``, ...).

    Raises:
        ValueError: a ``SCHEDULER`` that is neither absent nor one of :data:`SCHEDULERS`.
    """
    rule = opt_cfg.get("SCHEDULER")
    if rule is not None and rule not in SCHEDULERS:
        raise ValueError(f"OPTIMIZATION.SCHEDULER must be one of {', '.join(SCHEDULERS)} (or absent); got {rule!r}")
    base = float(opt_cfg["LR"])
    return IterationSchedule(
        optimizer,
        rule,
        base,
        iters_per_epoch,
        total_epochs,
        decay_epochs=_get(opt_cfg, "DECAY_STEP_LIST", [5, 10, 15, 20]),
        lr_decay=float(_get(opt_cfg, "LR_DECAY", 0.1)),
        lr_clip=float(_get(opt_cfg, "LR_CLIP", 1e-7 * base)),
    )

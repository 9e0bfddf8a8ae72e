"""From raw network outputs to per-step Gaussians of the kinematic quantities, and on to positions.

Raw channel layout per step (``P = num_raw_channels(formulation, variance)``):

=================================  ===  ==============================================================
variance                           P    channels
=================================  ===  ==============================================================
``paper``, ``independent``, ``ekf``  4    mean_1, mean_2, raw std_1, raw std_2
``uniform``                        2    mean_1, mean_2
``learnable``                      5    mean_1, mean_2, log sigma_x, log sigma_y, rho
=================================  ===  ==============================================================

Mapping (every bound is a constant in :mod:`.params`; outputs and gradients are finite for every finite
raw input, in float32 and float64):

- velocity / speed means (F1, F3 speed): ``clamp(raw, +-MAX_SPEED)``;
- acceleration means (F2, F4): ``clamp(raw, +-MAX_ACCEL)``;
- F3 heading (relative to ``heading0``): ``clamp(raw, +-HEADING_BOUND)``;
- F4 steering: ``steer_bound * tanh(raw)`` (``DEFAULT_STEER_BOUND`` = pi/4);
- std: ``min(softplus(raw) + std_floor, STD_MAX)`` for linear quantities, ``ANGLE_STD_MAX`` for angles;
- learnable: log sigma clamped to ``LEARNED_LOG_STD_RANGE``, rho to ``+-LEARNED_RHO_LIMIT`` (MTR's loss
  clips to the same ranges);
- initial velocity components clamped to ``+-MAX_SPEED``; length floored at ``min_length``.

The bounds follow each quantity's kind (:attr:`~.formulation.Formulation.kinds`); a formulation may
override :meth:`~.formulation.Formulation.decode_mean` / ``decode_std``.

Residual parameterisation (``decode_raw(..., residual=True)``, the heads' ``KINEMATICS.RESIDUAL``): the
means are predicted relative to the current state (each formulation's
:meth:`~.formulation.Formulation.residual_reference`), so a zero raw output is the constant-velocity
extrapolation of the initial velocity. F1: ``v_k = clamp(v0 + raw)``; F3: ``s_k = clamp(s0 + raw)`` and the
heading relative to the current *motion* heading ``psi0`` (:func:`~.state.motion_heading`: the direction of
``v0``, or of ``-v0`` for a reversing agent); F4 integrates its heading from ``psi0`` instead of ``heading0``;
F2 is unchanged (it already starts from ``v0``). The bounds apply to the sum; the standard deviations are
decoded as without it.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from .formulation import Formulation, check_variance_for, get_formulation
from .params import (
    DEFAULT_DT,
    DEFAULT_STEER_BOUND,
    LEARNED_LOG_STD_RANGE,
    LEARNED_RHO_LIMIT,
    MAX_SPEED,
    MAX_STEER_BOUND,
    MIN_LENGTH,
    PROPAGATING_MODES,
    STD_FLOOR,
    check_variance,
)
from .rollout import check_dt, rollout_resolved
from .state import InitialState, InitLike, RolloutResult, resolve_init

_RAW_CHANNELS = {"paper": 4, "independent": 4, "ekf": 4, "uniform": 2, "learnable": 5}


def num_raw_channels(formulation: "str | Formulation", variance: str) -> int:
    """Raw channels per step the reg head must output: 4 (paper/independent/ekf), 2 (uniform), 5 (learnable)."""
    check_variance_for(get_formulation(formulation), check_variance(variance))
    return _RAW_CHANNELS[variance]


def _check_raw(form: Formulation, variance: str, raw: object) -> None:
    P = num_raw_channels(form, variance)
    if not isinstance(raw, Tensor) or raw.dim() < 2 or raw.shape[-1] != P:
        shape = tuple(raw.shape) if isinstance(raw, Tensor) else type(raw).__name__
        raise ValueError(
            f"raw must have shape (..., T, {P}) for formulation={form.name!r}, variance={variance!r}; got {shape}"
        )


def decode_actions(
    formulation: "str | Formulation",
    variance: str,
    raw: Tensor,
    steer_bound: float = DEFAULT_STEER_BOUND,
    std_floor: float = STD_FLOOR,
    base: Optional[Tensor] = None,
) -> tuple[Tensor, Optional[Tensor], Optional[tuple[Tensor, Tensor]]]:
    """Map raw outputs ``(..., T, P)`` to ``(mean (..., T, 2), std (..., T, 2) or None, learned or None)``.

    ``learned`` is ``(log_std (..., T, 2), rho (..., T))`` for ``learnable``, else ``None``; ``std`` is
    ``None`` for ``uniform`` and ``learnable``. ``base`` (``(..., 2)``, optional) is added to the raw means
    of every step before the bounds (the residual reference, see the module docstring); the std does not
    depend on it. See the module docstring for the bounds.
    """
    form = get_formulation(formulation)
    _check_raw(form, variance, raw)
    if not (0.0 < steer_bound <= MAX_STEER_BOUND):
        raise ValueError(f"steer_bound must be in (0, {MAX_STEER_BOUND}] rad, got {steer_bound!r}")
    if not (std_floor > 0.0):
        raise ValueError(f"std_floor must be > 0, got {std_floor!r}")
    b = None if base is None else base.to(raw).unsqueeze(-2)  # (..., 1, 2): the same for every step
    mean = form.decode_mean(raw[..., 0:2], steer_bound, b)
    std = learned = None
    if variance in PROPAGATING_MODES:
        std = form.decode_std(raw[..., 2:4], std_floor)
    elif variance == "learnable":
        lo, hi = LEARNED_LOG_STD_RANGE
        learned = (
            torch.clamp(raw[..., 2:4], lo, hi),
            torch.clamp(raw[..., 4], -LEARNED_RHO_LIMIT, LEARNED_RHO_LIMIT),
        )
    return mean, std, learned


def decode_raw(
    formulation: "str | Formulation",
    variance: str,
    raw: Tensor,
    init: InitLike,
    dt: float = DEFAULT_DT,
    steer_bound: float = DEFAULT_STEER_BOUND,
    std_floor: float = STD_FLOOR,
    min_length: float = MIN_LENGTH,
    residual: bool = False,
) -> RolloutResult:
    """Decode raw reg-head outputs ``(..., T, P)`` and roll them out (see :func:`rollout`).

    ``init`` as in :func:`rollout`; its velocity is clamped to ``+-MAX_SPEED`` and its length floored at
    ``min_length``. ``residual``: predict relative to the current state (module docstring). Returns a
    :class:`RolloutResult`; ``.to_mtr()`` gives ``(..., T, 7)``.
    """
    form = get_formulation(formulation)
    _check_raw(form, variance, raw)
    dt = check_dt(dt)
    state = InitialState.from_any(init)

    def clamped(v: object) -> Tensor:
        return torch.clamp(torch.as_tensor(v, dtype=raw.dtype, device=raw.device), -MAX_SPEED, MAX_SPEED)

    safe = InitialState(vx0=clamped(state.vx0), vy0=clamped(state.vy0), heading0=state.heading0, length=state.length)
    tinit = resolve_init(safe, raw.shape[:-2], raw, min_length=min_length)
    base = None
    if residual:
        base, tinit = form.residual_reference(tinit)
    mean, std, learned = decode_actions(form, variance, raw, steer_bound=steer_bound, std_floor=std_floor, base=base)
    return rollout_resolved(form, mean, std, tinit, dt, variance, learned)

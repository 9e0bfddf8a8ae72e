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

Residual parameterisation (``decode_raw(..., residual=True)``, the heads' ``KINEMATICS.RESIDUAL``): the
means are predicted relative to the current state, so a zero raw output is the constant-velocity
extrapolation of the initial velocity in every formulation. F1: ``v_k = clamp(v0 + raw)``; F3:
``s_k = clamp(s0 + raw)`` and the heading relative to the current *motion* heading ``psi0``
(:func:`~.state.motion_heading`: the direction of ``v0``, or of ``-v0`` for a reversing agent); F4 integrates
its heading from ``psi0`` instead of ``heading0``; F2 is unchanged (it already starts from ``v0``). The
bounds apply to the sum; the standard deviations are decoded as without it.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor

from .params import (
    ANGLE_STD_MAX,
    DEFAULT_DT,
    DEFAULT_STEER_BOUND,
    HEADING_BOUND,
    LEARNED_LOG_STD_RANGE,
    LEARNED_RHO_LIMIT,
    MAX_ACCEL,
    MAX_SPEED,
    MAX_STEER_BOUND,
    MIN_LENGTH,
    PROPAGATING_MODES,
    STD_FLOOR,
    STD_MAX,
    check_formulation,
    check_variance,
)
from .rollout import InitLike, rollout
from .state import InitialState, RolloutResult, motion_heading, signed_speed

_RAW_CHANNELS = {"paper": 4, "independent": 4, "ekf": 4, "uniform": 2, "learnable": 5}

# per formulation: (bound kind of quantity 1, bound kind of quantity 2); "angle" quantities get ANGLE_STD_MAX
_KINDS = {"F1": ("speed", "speed"), "F2": ("accel", "accel"), "F3": ("speed", "heading"), "F4": ("accel", "steer")}


def num_raw_channels(formulation: str, variance: str) -> int:
    """Raw channels per step the reg head must output: 4 (paper/independent/ekf), 2 (uniform), 5 (learnable)."""
    check_formulation(formulation)
    return _RAW_CHANNELS[check_variance(variance)]


def _mean_of(kind: str, raw: Tensor, steer_bound: float, base: Optional[Tensor] = None) -> Tensor:
    if base is not None:  # residual: the bounds apply to the sum
        raw = raw + base
    if kind == "speed":
        return torch.clamp(raw, -MAX_SPEED, MAX_SPEED)
    if kind == "accel":
        return torch.clamp(raw, -MAX_ACCEL, MAX_ACCEL)
    if kind == "heading":
        return torch.clamp(raw, -HEADING_BOUND, HEADING_BOUND)
    return steer_bound * torch.tanh(raw)


def _std_of(kind: str, raw: Tensor, std_floor: float) -> Tensor:
    ceiling = ANGLE_STD_MAX if kind in ("heading", "steer") else STD_MAX
    return torch.clamp(F.softplus(raw) + std_floor, max=ceiling)


def decode_actions(
    formulation: str,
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
    P = num_raw_channels(formulation, variance)
    if not isinstance(raw, Tensor) or raw.dim() < 2 or raw.shape[-1] != P:
        shape = tuple(raw.shape) if isinstance(raw, Tensor) else type(raw).__name__
        raise ValueError(
            f"raw must have shape (..., T, {P}) for formulation={formulation!r}, variance={variance!r}; got {shape}"
        )
    if not (0.0 < steer_bound <= MAX_STEER_BOUND):
        raise ValueError(f"steer_bound must be in (0, {MAX_STEER_BOUND}] rad, got {steer_bound!r}")
    if not (std_floor > 0.0):
        raise ValueError(f"std_floor must be > 0, got {std_floor!r}")
    k1, k2 = _KINDS[formulation]
    same = k1 == k2  # F1, F2: one op on both channels
    b = None if base is None else base.to(raw).unsqueeze(-2)  # (..., 1, 2): the same for every step
    if same:
        mean = _mean_of(k1, raw[..., 0:2], steer_bound, b)
    else:
        mean = torch.stack([_mean_of(k1, raw[..., 0], steer_bound, None if b is None else b[..., 0]),
                            _mean_of(k2, raw[..., 1], steer_bound, None if b is None else b[..., 1])], dim=-1)
    std = learned = None
    if variance in PROPAGATING_MODES:
        if same:
            std = _std_of(k1, raw[..., 2:4], std_floor)
        else:
            std = torch.stack([_std_of(k1, raw[..., 2], std_floor), _std_of(k2, raw[..., 3], std_floor)], dim=-1)
    elif variance == "learnable":
        lo, hi = LEARNED_LOG_STD_RANGE
        learned = (
            torch.clamp(raw[..., 2:4], lo, hi),
            torch.clamp(raw[..., 4], -LEARNED_RHO_LIMIT, LEARNED_RHO_LIMIT),
        )
    return mean, std, learned


def decode_raw(
    formulation: str,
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
    state = InitialState.from_any(init)

    def as_tensor(v):
        return torch.as_tensor(v, dtype=raw.dtype, device=raw.device)

    vx0 = torch.clamp(as_tensor(state.vx0), -MAX_SPEED, MAX_SPEED)
    vy0 = torch.clamp(as_tensor(state.vy0), -MAX_SPEED, MAX_SPEED)
    heading0, base = state.heading0, None
    if residual:
        vx0, vy0 = torch.broadcast_tensors(vx0, vy0)
        h = torch.broadcast_to(as_tensor(heading0), vx0.shape)
        if formulation == "F1":
            base = torch.stack([vx0, vy0], dim=-1)
        elif formulation in ("F3", "F4"):
            heading0 = motion_heading(vx0, vy0, h)
            if formulation == "F3":
                base = torch.stack([signed_speed(vx0, vy0, heading0), torch.zeros_like(h)], dim=-1)
    mean, std, learned = decode_actions(formulation, variance, raw, steer_bound=steer_bound, std_floor=std_floor,
                                        base=base)
    safe = InitialState(vx0=vx0, vy0=vy0, heading0=heading0, length=state.length)
    return rollout(formulation, mean, std, safe, dt=dt, variance=variance, learned=learned, min_length=min_length)

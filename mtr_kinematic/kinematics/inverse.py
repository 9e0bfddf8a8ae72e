"""Inverse kinematics: the per-step quantities whose rollout from ``init`` reproduces a trajectory.

:func:`inverse` is the left inverse of the deterministic (mean) rollout of :mod:`.means`: given positions
``(..., T, 2)`` in the rollout's frame (agent frame, metres; step ``k`` at ``(k + 1) * dt``, the rollout
starting at the origin) and the initial state, it returns the per-step quantities of a formulation
(the ``mean`` argument of :func:`~mtr_kinematic.kinematics.rollout`) with the bounds the heads' decoder
applies (:mod:`.params`: ``MAX_SPEED``, ``MAX_ACCEL``, ``HEADING_BOUND``, the steering bound), and their
rollout.

Method, per formulation:

- F1: ``v_k = (p_k - p_{k-1}) / dt`` (closed form, vectorised). Exact up to ``MAX_SPEED``.
- F3: the same velocities in polar form. Each step takes the direction of ``v_k`` or its opposite,
  whichever is closer to a reference heading, and a signed speed ``s_k = v_k . h_k``; the reference
  follows the motion continuously modulo pi along the steps faster than ``min_heading_speed`` (from
  ``heading0``), so a reversing agent keeps its heading and gets a negative speed
  (:attr:`InverseResult.reverse`) while a stop's jitter does not flip it. A step with ``v_k = 0`` keeps
  the reference. Closed form (forward fill + cumulative sum). Exact up to ``MAX_SPEED`` (a heading
  beyond ``HEADING_BOUND`` is brought back by whole turns).
- F2 and F4: a per-step recursion over ``T`` (vectorised over every other axis) that tracks the target
  greedily: at each step, the bounded quantities that bring the rollout closest to the next target
  position from the rollout's *own* current state (so an error left by a binding bound is corrected
  by the following steps). F2: ``a_k = clamp((v_des - v_{k-1}) / dt, +-MAX_ACCEL)`` with
  ``v_des = (p_k - p^fit_{k-1}) / dt`` (per component: the box bound separates). F4: the heading change
  towards ``v_des`` (forward or reversing, the better of the two; the one closer to the current heading
  on a tie), the steering it needs ``tan(delta) = d_theta L / (s_{k-1} dt)`` clamped to the steering
  bound, then the speed that best projects ``v_des`` onto the new heading, its acceleration clamped.
  Exact whenever no bound binds (and, for F4, wherever the heading is identifiable: at ``s_{k-1} = 0``
  the heading cannot change and the steering is set to 0).

Invalid steps (``valid`` False: gaps, late starts, early ends) are filled before fitting: linearly in
time between the neighbouring valid steps (before the first valid step, from the origin at time 0),
and at constant velocity after the last valid step (from the initial velocity when no step is valid).
Only valid steps are meant to be scored; :attr:`InverseResult.target` holds the filled trajectory.

Device- and dtype-agnostic, differentiable where the bounds do not bind; no Python loop over agents.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from . import means as M
from .params import (
    DEFAULT_DT,
    DEFAULT_STEER_BOUND,
    HEADING_BOUND,
    MAX_ACCEL,
    MAX_SPEED,
    MAX_STEER_BOUND,
    MIN_LENGTH,
    check_formulation,
)
from .rollout import InitLike, mean_path
from .state import TensorInit, resolve_init

#: F3: steps slower than this (m/s) keep the reference heading of the forward / reverse decision.
DEFAULT_MIN_HEADING_SPEED: float = 0.5


@dataclass
class InverseResult:
    """What :func:`inverse` found for a trajectory ``(..., T, 2)``.

    Attributes:
        actions: ``(..., T, 2)`` the per-step quantities of the formulation (F1 vx, vy m/s; F2 ax, ay m/s^2;
            F3 speed m/s and heading rad relative to ``heading0``; F4 acceleration m/s^2 and steering rad),
            within the decoder's bounds; ``rollout(formulation, actions, None, init, dt, "uniform").mu``
            equals :attr:`mu` up to rounding.
        mu: ``(..., T, 2)`` the rollout of ``actions`` from ``init``, m.
        target: ``(..., T, 2)`` the trajectory that was fitted: the input at valid steps, filled elsewhere, m.
        error: ``(..., T)`` ``|mu - target|``, m (score it at valid steps only).
        bound: ``(..., T, 2)`` bool, True where the bound of quantity 1 / 2 bound at that step (F4: channel
            1 is the steering bound, channel 0 the acceleration bound).
        reverse: ``(..., T)`` bool, True where the fitted speed is negative (F3, F4; False for F1, F2).
    """

    actions: Tensor
    mu: Tensor
    target: Tensor
    error: Tensor
    bound: Tensor
    reverse: Tensor


def _steps(like: Tensor) -> Tensor:
    return torch.arange(like.shape[-1], device=like.device)


def _forward_fill_index(mask: Tensor) -> Tensor:
    """``(..., T)`` bool -> ``(..., T)`` index of the last True at or before each step (-1 where none)."""
    steps = _steps(mask)
    return torch.cummax(torch.where(mask, steps, torch.full_like(steps, -1)), dim=-1).values


def _backward_fill_index(mask: Tensor) -> Tensor:
    """``(..., T)`` bool -> ``(..., T)`` index of the first True at or after each step (T where none)."""
    T = mask.shape[-1]
    steps = _steps(mask)
    idx = torch.where(mask, steps, torch.full_like(steps, T)).flip(-1)
    return torch.cummin(idx, dim=-1).values.flip(-1)


def _gather_steps(x: Tensor, index: Tensor) -> Tensor:
    """``x (..., T, 2)``, ``index (..., T)`` in ``[0, T)`` -> ``x[..., index, :]``."""
    return torch.gather(x, -2, index.unsqueeze(-1).expand(*index.shape, x.shape[-1]))


def fill_invalid(positions: Tensor, valid: Optional[Tensor], v0: Tensor, dt: float) -> Tensor:
    """Fill the invalid steps of ``positions`` ``(..., T, 2)`` (see the module docstring).

    ``valid`` ``(..., T)`` bool (None: all valid); ``v0`` ``(..., 2)`` the initial velocity (used when no
    step is valid). The origin at time 0 counts as a valid point. Returns ``(..., T, 2)``.
    """
    if valid is None:
        return positions
    valid = valid.to(torch.bool).expand(positions.shape[:-1])
    T = positions.shape[-2]
    x = torch.where(valid.unsqueeze(-1), positions, torch.zeros_like(positions))
    prev = _forward_fill_index(valid)  # -1: the origin
    nxt = _backward_fill_index(valid)  # T: none
    steps = _steps(valid).to(positions.dtype)
    p_prev = torch.where((prev >= 0).unsqueeze(-1), _gather_steps(x, prev.clamp(min=0)), torch.zeros_like(x))
    p_next = _gather_steps(x, nxt.clamp(max=T - 1))
    t_prev, t_next = prev.to(positions.dtype), nxt.to(positions.dtype)
    w = ((steps - t_prev) / (t_next - t_prev).clamp(min=1.0)).unsqueeze(-1)
    inside = p_prev + w * (p_next - p_prev)
    # after the last valid step: constant velocity of the interval that ends there
    last = prev[..., -1]  # (...), -1 when no step is valid
    before = _forward_fill_index(valid & (_steps(valid) < last.unsqueeze(-1)))[..., -1]  # the valid step before it
    p_last = torch.where((last >= 0).unsqueeze(-1), _gather_steps(x, last.clamp(min=0).unsqueeze(-1)).squeeze(-2),
                         torch.zeros_like(x[..., 0, :]))
    p_before = torch.where((before >= 0).unsqueeze(-1),
                           _gather_steps(x, before.clamp(min=0).unsqueeze(-1)).squeeze(-2), torch.zeros_like(p_last))
    gap = (last - before).to(positions.dtype).clamp(min=1.0).unsqueeze(-1)
    v_last = torch.where((last >= 0).unsqueeze(-1), (p_last - p_before) / (gap * dt), v0.to(positions))
    ahead = (steps - last.to(positions.dtype).unsqueeze(-1)).unsqueeze(-1)  # steps after the last valid one
    after = p_last.unsqueeze(-2) + ahead * dt * v_last.unsqueeze(-2)
    filled = torch.where((nxt < T).unsqueeze(-1), inside, after)
    return torch.where(valid.unsqueeze(-1), positions, filled)


def _velocities(target: Tensor, dt: float) -> Tensor:
    """``(..., T, 2)`` per-step velocities of a trajectory that starts at the origin."""
    return torch.diff(target, dim=-2, prepend=torch.zeros_like(target[..., :1, :])) / dt


def _wrap(x: Tensor, period: float) -> Tensor:
    """``x`` wrapped into ``[-period / 2, period / 2)``."""
    return torch.remainder(x + 0.5 * period, period) - 0.5 * period


def _safe_atan2(y: Tensor, x: Tensor) -> Tensor:
    """``atan2(y, x)``, 0 (with a zero gradient) at the origin."""
    moving = (x * x + y * y) > 0
    return torch.atan2(torch.where(moving, y, torch.zeros_like(y)), torch.where(moving, x, torch.ones_like(x)))


def _inverse_f1(target: Tensor, dt: float):
    vel = _velocities(target, dt)
    actions = torch.clamp(vel, -MAX_SPEED, MAX_SPEED)
    return actions, actions.abs() < vel.abs(), torch.zeros_like(vel[..., 0], dtype=torch.bool)


def _inverse_f3(target: Tensor, init: TensorInit, dt: float, min_heading_speed: float):
    vel = _velocities(target, dt)
    vx, vy = vel.unbind(-1)
    n2 = vx * vx + vy * vy
    moving, fast = n2 > 0, n2 > min_heading_speed * min_heading_speed
    phi = _safe_atan2(vy, vx)
    # the reference heading: continuous (mod pi) along the fast steps, from heading0; the heading of the
    # last fast step before k is congruent (mod pi) to that step's motion direction
    last = _forward_fill_index(fast)
    ref = torch.where(last >= 0, torch.gather(phi, -1, last.clamp(min=0)), init.heading0.unsqueeze(-1))
    ref_before = M.shift_right(ref, init.heading0)
    fast_turn = torch.where(fast, _wrap(phi - ref_before, math.pi), torch.zeros_like(phi))
    ref_heading = M.shift_right(torch.cumsum(fast_turn, dim=-1))  # before step k, relative to heading0
    # every step: its own motion direction (or the opposite), the one closer to the reference
    rel = ref_heading + torch.where(moving, _wrap(phi - init.heading0.unsqueeze(-1) - ref_heading, math.pi),
                                    torch.zeros_like(phi))
    outside = rel.abs() > HEADING_BOUND
    rel = torch.where(outside, _wrap(rel, 2.0 * math.pi), rel)  # whole turns: the same velocity
    heading = init.heading0.unsqueeze(-1) + rel
    speed = vx * torch.cos(heading) + vy * torch.sin(heading)
    clamped = torch.clamp(speed, -MAX_SPEED, MAX_SPEED)
    bound = torch.stack([clamped != speed, torch.zeros_like(outside)], dim=-1)
    return torch.stack([clamped, rel], dim=-1), bound, clamped < 0


def _inverse_f2(target: Tensor, init: TensorInit, dt: float):
    T = target.shape[-2]
    pos = torch.zeros_like(target[..., 0, :])
    vel = torch.stack([init.vx0, init.vy0], dim=-1)
    actions, hits = [], []
    for k in range(T):
        want = ((target[..., k, :] - pos) / dt - vel) / dt
        accel = torch.clamp(want, -MAX_ACCEL, MAX_ACCEL)
        vel = vel + accel * dt
        pos = pos + vel * dt
        actions.append(accel)
        hits.append(accel != want)
    return torch.stack(actions, dim=-2), torch.stack(hits, dim=-2), torch.zeros_like(target[..., 0], dtype=torch.bool)


def _f4_candidate(turn: Tensor, v_des: Tensor, pos: Tensor, s: Tensor, th: Tensor, gain: Tensor, tan_max: float,
                  dt: float):
    """One F4 step towards ``v_des`` with the heading change ``turn`` wanted: the bounded steering and
    acceleration, the new state, the position and its squared distance to the target."""
    can_turn = gain != 0
    tan_want = torch.where(can_turn, turn / torch.where(can_turn, gain, torch.ones_like(gain)), torch.zeros_like(turn))
    tan_d = torch.clamp(tan_want, -tan_max, tan_max)
    steer_hit = torch.where(can_turn, tan_d != tan_want, turn != 0)
    th_new = th + gain * tan_d
    c, sn = torch.cos(th_new), torch.sin(th_new)
    s_want = v_des[..., 0] * c + v_des[..., 1] * sn
    a_want = (s_want - s) / dt
    accel = torch.clamp(a_want, -MAX_ACCEL, MAX_ACCEL)
    s_new = s + accel * dt
    new_pos = pos + torch.stack([s_new * c, s_new * sn], dim=-1) * dt
    miss = ((new_pos - (pos + v_des * dt)) ** 2).sum(-1)
    return accel, torch.atan(tan_d), s_new, th_new, new_pos, miss, accel != a_want, steer_hit


def _inverse_f4(target: Tensor, init: TensorInit, dt: float, steer_bound: float):
    T = target.shape[-2]
    tan_max = math.tan(steer_bound)
    tol = 1e3 * torch.finfo(target.dtype).eps  # m^2 relative slack of the forward / reverse tie-break
    pos = torch.zeros_like(target[..., 0, :])
    s, th = init.speed0, init.heading0
    k_len = dt / init.length  # dt / L
    actions, hits = [], []
    for k in range(T):
        v_des = (target[..., k, :] - pos) / dt
        phi = _safe_atan2(v_des[..., 1], v_des[..., 0])
        moving = (v_des * v_des).sum(-1) > 0
        near = torch.where(moving, _wrap(phi - th, math.pi), torch.zeros_like(th))  # |turn| <= pi/2
        far = torch.where(moving, near - torch.sign(near) * math.pi + (near == 0) * math.pi, torch.zeros_like(th))
        gain = s * k_len  # d(theta) per unit tan(delta)
        a = _f4_candidate(near, v_des, pos, s, th, gain, tan_max, dt)
        b = _f4_candidate(far, v_des, pos, s, th, gain, tan_max, dt)
        scale = 1.0 + (v_des * v_des).sum(-1) * dt * dt
        use_b = b[5] < a[5] - tol * scale  # the other branch only when it is clearly better

        def pick(x: Tensor, y: Tensor) -> Tensor:
            return torch.where(use_b.unsqueeze(-1) if x.dim() > use_b.dim() else use_b, y, x)

        accel, steer, s, th, pos, _, a_hit, d_hit = (pick(x, y) for x, y in zip(a, b))
        actions.append(torch.stack([accel, steer], dim=-1))
        hits.append(torch.stack([a_hit, d_hit], dim=-1))
    acts = torch.stack(actions, dim=-2)
    speed = init.speed0.unsqueeze(-1) + torch.cumsum(acts[..., 0], dim=-1) * dt
    return acts, torch.stack(hits, dim=-2), speed < 0


def inverse(
    formulation: str,
    positions: Tensor,
    init: InitLike,
    dt: float = DEFAULT_DT,
    valid: Optional[Tensor] = None,
    *,
    steer_bound: float = DEFAULT_STEER_BOUND,
    min_length: float = MIN_LENGTH,
    min_heading_speed: float = DEFAULT_MIN_HEADING_SPEED,
) -> InverseResult:
    """The per-step quantities of ``formulation`` whose rollout from ``init`` best reproduces ``positions``.

    Args:
        formulation: ``"F1"``, ``"F2"``, ``"F3"`` or ``"F4"``.
        positions: ``(..., T, 2)`` float32/float64 trajectory in the rollout's frame (agent frame: the agent
            at the origin at time 0), m; step ``k`` at ``(k + 1) * dt``. Any device.
        init: :class:`~mtr_kinematic.kinematics.InitialState` or a dict (as in ``rollout``), fields ``(...)``;
            ``length`` is the bicycle length L (the heads apply their wheelbase rule before), floored at
            ``min_length``.
        dt: step, s.
        valid: optional ``(..., T)`` bool, False at steps whose position is unknown (their values are ignored).
        steer_bound: the F4 steering bound, rad (the heads' ``STEER_BOUND``; default pi/4).
        min_length: floor of L, m.
        min_heading_speed: F3 only, m/s: steps slower than this do not move the reference heading that
            decides forward against reverse (so a stop's jitter does not flip it); no effect on the fit.

    Returns:
        :class:`InverseResult`. Exact (``mu == positions`` at valid steps up to rounding) wherever the
        formulation can represent the (filled) trajectory within its bounds; see the module docstring.

    Raises:
        ValueError: an unknown formulation, a bad shape or a steering bound outside ``(0, MAX_STEER_BOUND]``.
    """
    check_formulation(formulation)
    if not isinstance(positions, Tensor) or positions.dim() < 2 or positions.shape[-1] != 2:
        shape = tuple(positions.shape) if isinstance(positions, Tensor) else type(positions).__name__
        raise ValueError(f"positions must have shape (..., T, 2) (x, y in metres), got {shape}")
    if not positions.is_floating_point():
        raise TypeError(f"positions must be a float32 or float64 tensor, got {positions.dtype}")
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number of seconds (WOMD: 0.1), got {dt!r}")
    if not (0.0 < steer_bound <= MAX_STEER_BOUND):
        raise ValueError(f"steer_bound must be in (0, {MAX_STEER_BOUND}] rad, got {steer_bound!r}")
    if valid is not None and tuple(valid.shape) != tuple(positions.shape[:-1]):
        raise ValueError(f"valid must have shape {tuple(positions.shape[:-1])} (positions without the last axis), "
                         f"got {tuple(valid.shape)}")
    tinit = resolve_init(init, positions.shape[:-2], positions, min_length=min_length)
    target = fill_invalid(positions, valid, torch.stack([tinit.vx0, tinit.vy0], dim=-1), dt)
    if formulation == "F1":
        actions, bound, reverse = _inverse_f1(target, dt)
    elif formulation == "F2":
        actions, bound, reverse = _inverse_f2(target, tinit, dt)
    elif formulation == "F3":
        actions, bound, reverse = _inverse_f3(target, tinit, dt, min_heading_speed)
    else:
        actions, bound, reverse = _inverse_f4(target, tinit, dt, steer_bound)
    mu = mean_path(formulation, actions, tinit, dt).pos
    error = torch.linalg.vector_norm(mu - target, dim=-1)
    return InverseResult(actions=actions, mu=mu, target=target, error=error, bound=bound, reverse=reverse)

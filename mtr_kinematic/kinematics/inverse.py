"""Inverse kinematics: the per-step quantities whose rollout from ``init`` reproduces a trajectory.

:func:`inverse` is the left inverse of the deterministic (mean) rollout of :mod:`.means`: given positions
``(..., T, 2)`` in the rollout's frame (agent frame, metres; step ``k`` at ``(k + 1) * dt``, the rollout
starting at the origin) and the initial state, it returns the per-step quantities of a formulation
(the ``mean`` argument of :func:`~mtr_kinematic.kinematics.rollout`) with the bounds the heads' decoder
applies (:mod:`.params`: ``MAX_SPEED``, ``MAX_ACCEL``, ``HEADING_BOUND``, the steering bound), and their
rollout.

Each formulation fits itself (:meth:`~.formulation.Formulation.fit`); the paper's four:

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

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor

from .formulation import Formulation, get_formulation
from .params import DEFAULT_DT, DEFAULT_STEER_BOUND, MAX_STEER_BOUND, MIN_LENGTH
from .rollout import check_dt
from .state import InitLike, resolve_init
from .steps import backward_fill_index, forward_fill_index, gather_steps, step_indices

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
    prev = forward_fill_index(valid)  # -1: the origin
    nxt = backward_fill_index(valid)  # T: none
    steps = step_indices(valid).to(positions.dtype)
    p_prev = torch.where((prev >= 0).unsqueeze(-1), gather_steps(x, prev.clamp(min=0)), torch.zeros_like(x))
    p_next = gather_steps(x, nxt.clamp(max=T - 1))
    t_prev, t_next = prev.to(positions.dtype), nxt.to(positions.dtype)
    w = ((steps - t_prev) / (t_next - t_prev).clamp(min=1.0)).unsqueeze(-1)
    inside = p_prev + w * (p_next - p_prev)
    # after the last valid step: constant velocity of the interval that ends there
    last = prev[..., -1]  # (...), -1 when no step is valid
    before = forward_fill_index(valid & (step_indices(valid) < last.unsqueeze(-1)))[..., -1]  # the valid step before it
    p_last = torch.where(
        (last >= 0).unsqueeze(-1),
        gather_steps(x, last.clamp(min=0).unsqueeze(-1)).squeeze(-2),
        torch.zeros_like(x[..., 0, :]),
    )
    p_before = torch.where(
        (before >= 0).unsqueeze(-1),
        gather_steps(x, before.clamp(min=0).unsqueeze(-1)).squeeze(-2),
        torch.zeros_like(p_last),
    )
    gap = (last - before).to(positions.dtype).clamp(min=1.0).unsqueeze(-1)
    v_last = torch.where((last >= 0).unsqueeze(-1), (p_last - p_before) / (gap * dt), v0.to(positions))
    ahead = (steps - last.to(positions.dtype).unsqueeze(-1)).unsqueeze(-1)  # steps after the last valid one
    after = p_last.unsqueeze(-2) + ahead * dt * v_last.unsqueeze(-2)
    filled = torch.where((nxt < T).unsqueeze(-1), inside, after)
    return torch.where(valid.unsqueeze(-1), positions, filled)


def inverse(
    formulation: "str | Formulation",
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
        formulation: a registered name (``"F1"``, ``"F2"``, ``"F3"``, ``"F4"`` or one added with
            :func:`~.formulation.register_formulation`) or a :class:`~.formulation.Formulation`.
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
    form = get_formulation(formulation)
    if not isinstance(positions, Tensor) or positions.dim() < 2 or positions.shape[-1] != 2:
        shape = tuple(positions.shape) if isinstance(positions, Tensor) else type(positions).__name__
        raise ValueError(f"positions must have shape (..., T, 2) (x, y in metres), got {shape}")
    if not positions.is_floating_point():
        raise TypeError(f"positions must be a float32 or float64 tensor, got {positions.dtype}")
    dt = check_dt(dt)
    if not (0.0 < steer_bound <= MAX_STEER_BOUND):
        raise ValueError(f"steer_bound must be in (0, {MAX_STEER_BOUND}] rad, got {steer_bound!r}")
    if valid is not None and tuple(valid.shape) != tuple(positions.shape[:-1]):
        raise ValueError(
            f"valid must have shape {tuple(positions.shape[:-1])} (positions without the last axis), "
            f"got {tuple(valid.shape)}"
        )
    tinit = resolve_init(init, positions.shape[:-2], positions, min_length=min_length)
    target = fill_invalid(positions, valid, torch.stack([tinit.vx0, tinit.vy0], dim=-1), dt)
    fit = form.fit(target, tinit, dt, steer_bound=steer_bound, min_heading_speed=min_heading_speed)
    mu = form.mean_path(fit.actions, tinit, dt).pos
    error = torch.linalg.vector_norm(mu - target, dim=-1)
    return InverseResult(actions=fit.actions, mu=mu, target=target, error=error, bound=fit.bound, reverse=fit.reverse)

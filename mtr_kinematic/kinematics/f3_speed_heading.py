"""F3: the head predicts the signed speed (m/s) and the heading (rad, relative to ``heading0``) of every step.

Mean: ``p_k = p_{k-1} + s_k (cos th_k, sin th_k) dt`` with ``th_k = heading0 + predicted heading_k``.
Variance: per step, along the heading ``sigma_s^2``, across it ``(s^2 + sigma_s^2) sigma_th^2`` (the paper's
A-F terms, first order in the heading, the product of the two deviations counted exactly), summed over the
steps (the quantities of different steps are independent); ``paper`` and ``independent`` keep rho = 0,
``ekf`` also sums the per-step x-y covariance. Inverse: the step velocities in polar form, the direction of
each or its opposite, whichever is closer to a reference heading that follows the motion modulo pi along
the steps faster than ``min_heading_speed`` (from ``heading0``), so a reversing agent keeps its heading and
gets a negative speed; closed form (forward fill + cumulative sum), exact up to ``MAX_SPEED``. A zero
output stands still facing ``heading0``; with ``RESIDUAL`` the speed is relative to the current signed
speed and the heading to the current motion heading, so a zero output is constant velocity.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .formulation import Fit, Formulation, register_formulation
from .params import HEADING_BOUND, MAX_SPEED
from .state import TensorInit, motion_heading
from .steps import (
    MeanPath,
    Moments,
    accumulate_increments,
    forward_fill_index,
    path_from_speed_heading,
    safe_atan2,
    shift_right,
    speed_heading_increments,
    step_velocities,
    wrap,
)


class SpeedHeadingFormulation(Formulation):
    """F3 (speed m/s, heading rad relative to ``heading0``)."""

    name = "F3"
    quantities = ("speed [m/s]", "heading [rad]")
    kinds = ("speed", "heading")
    needs = ("heading",)
    signed_speed = True
    zero_output = ("standing still at the origin", "constant velocity v0")

    def residual_reference(self, init: TensorInit) -> tuple[Tensor, TensorInit]:
        """``base = (s0, 0)`` ``(..., 2)`` about the motion heading ``psi0`` (the direction of ``v0``, or of
        ``-v0`` for a reversing agent), which becomes the state's heading."""
        moved = init.with_heading(motion_heading(init.vx0, init.vy0, init.heading0))
        return torch.stack([moved.speed0, torch.zeros_like(moved.speed0)], dim=-1), moved

    def mean_path(self, mean: Tensor, init: TensorInit, dt: float) -> MeanPath:
        """Positions of the predicted speeds and relative headings ``(..., T, 2)``."""
        return path_from_speed_heading(mean[..., 0], init.heading0.unsqueeze(-1) + mean[..., 1], dt)

    def position_moments(self, variance: str, std: Tensor, path: MeanPath, init: TensorInit, dt: float) -> Moments:
        """``std`` ``(..., T, 2)`` (m/s, rad); see the module docstring for the modes."""
        s_speed, s_heading = std[..., 0], std[..., 1]
        xx, yy, xy = speed_heading_increments(
            path["speed"], s_speed * s_speed, s_heading * s_heading, path["cos"], path["sin"], dt
        )
        return accumulate_increments(xx, yy, xy if variance == "ekf" else None)

    def fit(self, target: Tensor, init: TensorInit, dt: float, *, steer_bound: float, min_heading_speed: float) -> Fit:
        """Closed-form polar fit with a continuous forward / reverse reference (module docstring)."""
        vel = step_velocities(target, dt)
        vx, vy = vel.unbind(-1)
        n2 = vx * vx + vy * vy
        moving, fast = n2 > 0, n2 > min_heading_speed * min_heading_speed
        phi = safe_atan2(vy, vx)
        # the reference heading: continuous (mod pi) along the fast steps, from heading0; the heading of the
        # last fast step before k is congruent (mod pi) to that step's motion direction
        last = forward_fill_index(fast)
        ref = torch.where(last >= 0, torch.gather(phi, -1, last.clamp(min=0)), init.heading0.unsqueeze(-1))
        ref_before = shift_right(ref, init.heading0)
        fast_turn = torch.where(fast, wrap(phi - ref_before, math.pi), torch.zeros_like(phi))
        ref_heading = shift_right(torch.cumsum(fast_turn, dim=-1))  # before step k, relative to heading0
        # every step: its own motion direction (or the opposite), the one closer to the reference
        rel = ref_heading + torch.where(
            moving, wrap(phi - init.heading0.unsqueeze(-1) - ref_heading, math.pi), torch.zeros_like(phi)
        )
        outside = rel.abs() > HEADING_BOUND
        rel = torch.where(outside, wrap(rel, 2.0 * math.pi), rel)  # whole turns: the same velocity
        heading = init.heading0.unsqueeze(-1) + rel
        speed = vx * torch.cos(heading) + vy * torch.sin(heading)
        clamped = torch.clamp(speed, -MAX_SPEED, MAX_SPEED)
        bound = torch.stack([clamped != speed, torch.zeros_like(outside)], dim=-1)
        return Fit(torch.stack([clamped, rel], dim=-1), bound, clamped < 0)


F3 = register_formulation(SpeedHeadingFormulation())

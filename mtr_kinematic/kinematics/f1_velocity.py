"""F1: the head predicts the velocity ``(vx, vy)`` (m/s, agent frame) of every step.

Mean: ``p_k = p_{k-1} + v_k dt`` from ``p_{-1} = 0``. Variance (every propagating mode, exact):
``sigma_x^2(k) = dt^2 sum_{j<=k} sigma_vx(j)^2`` (likewise y), rho = 0. Inverse: ``v_k = (p_k - p_{k-1}) / dt``
in closed form, exact up to ``MAX_SPEED``. It reads nothing of the initial state, so a zero output stands
still; with ``RESIDUAL`` the velocities are predicted relative to ``v0`` and a zero output is constant velocity.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .formulation import Fit, Formulation, register_formulation
from .params import MAX_SPEED
from .state import TensorInit
from .steps import MeanPath, Moments, path_from_velocity, step_velocities


class VelocityFormulation(Formulation):
    """F1 (vx, vy) m/s."""

    name = "F1"
    quantities = ("vx [m/s]", "vy [m/s]")
    kinds = ("speed", "speed")
    needs = ()
    zero_output = ("standing still at the origin", "constant velocity v0")

    def residual_reference(self, init: TensorInit) -> tuple[Tensor, TensorInit]:
        """The raw velocities are offsets from ``v0``: ``base = (vx0, vy0)`` ``(..., 2)``."""
        return torch.stack([init.vx0, init.vy0], dim=-1), init

    def mean_path(self, mean: Tensor, init: TensorInit, dt: float) -> MeanPath:
        """Positions of the predicted velocities ``(..., T, 2)``."""
        return path_from_velocity(mean, dt)

    def position_moments(self, variance: str, std: Tensor, path: MeanPath, init: TensorInit, dt: float) -> Moments:
        """Exact for every mode: the quadrature sum of ``std * dt`` ``(..., T, 2)``; rho = 0."""
        return torch.cumsum(std * std, dim=-2) * (dt * dt), None

    def fit(self, target: Tensor, init: TensorInit, dt: float, *, steer_bound: float, min_heading_speed: float) -> Fit:
        """Finite differences, clamped to ``+-MAX_SPEED`` (``bound`` where the clamp changed them)."""
        vel = step_velocities(target, dt)
        actions = torch.clamp(vel, -MAX_SPEED, MAX_SPEED)
        return Fit(actions, actions.abs() < vel.abs(), torch.zeros_like(vel[..., 0], dtype=torch.bool))


F1 = register_formulation(VelocityFormulation())

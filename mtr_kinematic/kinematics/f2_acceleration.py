"""F2: the head predicts the acceleration ``(ax, ay)`` (m/s^2, agent frame) of every step.

Mean: ``v_k = v_{k-1} + a_k dt`` from ``v_{-1} = v0``, then ``p_k = p_{k-1} + v_k dt``. Variance:
``Var(v_k)`` is exact in every mode (``dt^2`` times the cumulative sum of ``sigma_a^2``); ``paper`` and
``independent`` add the velocity variances of the steps in quadrature (as if independent), ``ekf`` carries
the position-velocity covariance (exact: the model is linear). rho = 0. Inverse: a greedy recursion over the
steps (vectorised over everything else), each step's acceleration the one that reaches the next target
from the fit's own state, clamped to ``+-MAX_ACCEL`` per component. A zero output is constant velocity
``v0`` with and without ``RESIDUAL`` (its reference is ``v0`` already).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .formulation import Fit, Formulation, register_formulation
from .params import MAX_ACCEL
from .state import TensorInit
from .steps import MeanPath, Moments, integrate, path_from_velocity, shift_right


class AccelerationFormulation(Formulation):
    """F2 (ax, ay) m/s^2 from the initial velocity."""

    name = "F2"
    quantities = ("ax [m/s^2]", "ay [m/s^2]")
    kinds = ("accel", "accel")
    needs = ("velocity",)
    zero_output = ("constant velocity v0", "constant velocity v0")

    def mean_path(self, mean: Tensor, init: TensorInit, dt: float) -> MeanPath:
        """Velocities ``v0 + integral of a`` ``(..., T, 2)``, then positions."""
        v0 = torch.stack([init.vx0, init.vy0], dim=-1)
        return path_from_velocity(v0.unsqueeze(-2) + integrate(mean, dt), dt)

    def position_moments(self, variance: str, std: Tensor, path: MeanPath, init: TensorInit, dt: float) -> Moments:
        """``std`` ``(..., T, 2)`` m/s^2; see the module docstring for the modes."""
        dt2 = dt * dt
        var_v = torch.cumsum(std * std, dim=-2) * dt2  # Var(v_k), exact in every mode
        if variance != "ekf":
            return torch.cumsum(var_v, dim=-2) * dt2, None
        cov_pv = torch.cumsum(var_v, dim=-2) * dt  # Cov(p_k, v_k) = Cov(p_{k-1}, v_{k-1}) + dt Var(v_k)
        return torch.cumsum(2.0 * dt * shift_right(cov_pv, dim=-2) + dt2 * var_v, dim=-2), None

    def fit(self, target: Tensor, init: TensorInit, dt: float, *, steer_bound: float, min_heading_speed: float) -> Fit:
        """Greedy per-step fit (a loop over ``T``, vectorised over every other axis)."""
        pos = torch.zeros_like(target[..., 0, :])
        vel = torch.stack([init.vx0, init.vy0], dim=-1)
        actions, hits = [], []
        for k in range(target.shape[-2]):
            want = ((target[..., k, :] - pos) / dt - vel) / dt
            accel = torch.clamp(want, -MAX_ACCEL, MAX_ACCEL)
            vel = vel + accel * dt
            pos = pos + vel * dt
            actions.append(accel)
            hits.append(accel != want)
        return Fit(
            torch.stack(actions, dim=-2), torch.stack(hits, dim=-2), torch.zeros_like(target[..., 0], dtype=torch.bool)
        )


F2 = register_formulation(AccelerationFormulation())

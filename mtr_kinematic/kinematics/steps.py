"""Time-axis building blocks that the formulations share (pure tensor functions, no formulation logic).

Conventions: the time axis of a per-step quantity ``(..., T)`` is the last one, of a per-step pair
``(..., T, 2)`` the second last; step ``k`` (0-based) drives output step ``k``, i.e. time ``(k + 1) * dt``
after now. Agent frame, m, m/s, rad. Every function is vectorised over time with cumulative sums or
scans (``cumsum``, ``cummax``, ``cummin``): no Python loop over steps, agents or modes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import torch
from torch import Tensor

#: ``(var (..., T, 2), cov_xy (..., T) or None)``: position variances (sigma_x^2, sigma_y^2) and the x-y
#: covariance, m^2; ``None`` where a mode sets rho = 0.
Moments = Tuple[Tensor, Optional[Tensor]]


@dataclass
class MeanPath:
    """Mean trajectory of one rollout.

    ``pos`` and ``vel`` are ``(..., T, 2)`` (m, m/s). A formulation may attach the per-step quantities its
    variance propagation reuses in ``extras`` (name -> ``(..., T)`` tensor), e.g. the speed and heading.
    """

    pos: Tensor
    vel: Tensor
    extras: dict[str, Tensor]

    def __getitem__(self, name: str) -> Tensor:
        return self.extras[name]


def shift_right(x: Tensor, first: Optional[Tensor] = None, dim: int = -1) -> Tensor:
    """Delay by one step along ``dim`` (the time axis): ``out[0] = first`` (default 0), ``out[k] = x[k - 1]``.

    ``first`` has ``x``'s shape without ``dim``.
    """
    head = torch.zeros_like(x.narrow(dim, 0, 1)) if first is None else first.unsqueeze(dim).to(x)
    return torch.cat([head, x.narrow(dim, 0, x.shape[dim] - 1)], dim=dim)


def integrate(rate: Tensor, dt: float) -> Tensor:
    """``(..., T, 2)`` per-step rate -> its Euler integral from 0 over the time axis (-2): ``dt * cumsum``."""
    return torch.cumsum(rate, dim=-2) * dt


def path_from_velocity(vel: Tensor, dt: float, **extras: Tensor) -> MeanPath:
    """Positions ``p_k = p_{k-1} + v_k dt`` from ``p_{-1} = 0`` for velocities ``(..., T, 2)`` m/s."""
    return MeanPath(integrate(vel, dt), vel, dict(extras))


def path_from_speed_heading(speed: Tensor, heading: Tensor, dt: float, **extras: Tensor) -> MeanPath:
    """Positions from a signed speed (m/s) and an absolute heading (rad), both ``(..., T)``.

    ``extras`` gains ``speed``, ``heading``, ``cos`` and ``sin`` (``(..., T)``), which
    :func:`speed_heading_increments` takes.
    """
    c, s = torch.cos(heading), torch.sin(heading)
    vel = speed.unsqueeze(-1) * torch.stack([c, s], dim=-1)
    return path_from_velocity(vel, dt, speed=speed, heading=heading, cos=c, sin=s, **extras)


def speed_heading_increments(
    mean_speed: Tensor, var_speed: Tensor, var_heading: Tensor, cos: Tensor, sin: Tensor, dt: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Per-step covariance of ``s (cos th, sin th) dt`` for independent Gaussian s, th (linearised trig).

    Along the heading the variance is ``var_s``, across it ``(mu_s^2 + var_s) var_th`` (the paper's A/C and
    D/F terms: the product of two independent deviations is counted exactly). Inputs ``(..., T)``; returns
    the per-step (xx, yy, xy) increments ``(..., T)``, m^2.
    """
    dt2 = dt * dt
    along = var_speed
    across = (mean_speed * mean_speed + var_speed) * var_heading
    c2, s2, cs = cos * cos, sin * sin, cos * sin
    return (along * c2 + across * s2) * dt2, (along * s2 + across * c2) * dt2, (along - across) * cs * dt2


def accumulate_increments(xx: Tensor, yy: Tensor, xy: Optional[Tensor]) -> Moments:
    """Sum per-step position (co)variance increments ``(..., T)`` over time into :data:`Moments`."""
    var = torch.cumsum(torch.stack([xx, yy], dim=-1), dim=-2)
    return var, (None if xy is None else torch.cumsum(xy, dim=-1))


# --- helpers of the inverse fits ---------------------------------------------------------------------


def step_indices(like: Tensor) -> Tensor:
    """``arange(T)`` on ``like``'s device for a ``(..., T)`` tensor."""
    return torch.arange(like.shape[-1], device=like.device)


def forward_fill_index(mask: Tensor) -> Tensor:
    """``(..., T)`` bool -> ``(..., T)`` index of the last True at or before each step (-1 where none)."""
    steps = step_indices(mask)
    return torch.cummax(torch.where(mask, steps, torch.full_like(steps, -1)), dim=-1).values


def backward_fill_index(mask: Tensor) -> Tensor:
    """``(..., T)`` bool -> ``(..., T)`` index of the first True at or after each step (T where none)."""
    T = mask.shape[-1]
    steps = step_indices(mask)
    idx = torch.where(mask, steps, torch.full_like(steps, T)).flip(-1)
    return torch.cummin(idx, dim=-1).values.flip(-1)


def gather_steps(x: Tensor, index: Tensor) -> Tensor:
    """``x (..., T, 2)``, ``index (..., T')`` in ``[0, T)`` -> ``x[..., index, :]`` ``(..., T', 2)``."""
    return torch.gather(x, -2, index.unsqueeze(-1).expand(*index.shape, x.shape[-1]))


def step_velocities(target: Tensor, dt: float) -> Tensor:
    """``(..., T, 2)`` per-step velocities (m/s) of a trajectory that starts at the origin."""
    return torch.diff(target, dim=-2, prepend=torch.zeros_like(target[..., :1, :])) / dt


def wrap(x: Tensor, period: float) -> Tensor:
    """``x`` wrapped into ``[-period / 2, period / 2)``."""
    return torch.remainder(x + 0.5 * period, period) - 0.5 * period


def safe_atan2(y: Tensor, x: Tensor) -> Tensor:
    """``atan2(y, x)``, 0 (with a zero gradient) at the origin."""
    moving = (x * x + y * y) > 0
    return torch.atan2(torch.where(moving, y, torch.zeros_like(y)), torch.where(moving, x, torch.ones_like(x)))

"""Deterministic Euler rollouts of the per-step means (vectorised over time with ``torch.cumsum``).

All inputs are ``(..., T)`` tensors of one quantity per step (step ``k`` drives output step ``k``, i.e.
time ``(k + 1) * dt``); initial-state tensors are ``(...)``. Agent frame, m, m/s, rad.

Euler scheme (the paper's, "update the kinematic state, then the position from the updated state"):

- F1: ``p_k = p_{k-1} + v_k dt``, ``p_{-1} = 0``.
- F2: ``v_k = v_{k-1} + a_k dt`` from ``v_{-1} = v0``; then F1 on ``v_k``.
- F3: ``p_k = p_{k-1} + s_k (cos th_k, sin th_k) dt`` with ``th_k = heading0 + predicted heading_k``.
- F4: ``s_k = s_{k-1} + a_k dt`` from ``s_{-1} = s0``;
  ``th_k = th_{k-1} + s_{k-1} tan(delta_k) / L dt`` from ``th_{-1} = heading0`` (the printed bicycle model
  with its typo read as meant: theta_dot = v tan(delta) / L, using the speed before the update);
  then F3 on ``(s_k, th_k)``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch
from torch import Tensor


def shift_right(x: Tensor, first: Optional[Tensor] = None, dim: int = -1) -> Tensor:
    """Delay by one step along ``dim`` (the time axis): ``out[0] = first`` (default 0), ``out[k] = x[k - 1]``.

    ``first`` has ``x``'s shape without ``dim``.
    """
    head = torch.zeros_like(x.narrow(dim, 0, 1)) if first is None else first.unsqueeze(dim).to(x)
    return torch.cat([head, x.narrow(dim, 0, x.shape[dim] - 1)], dim=dim)


@dataclass
class MeanPath:
    """Mean trajectory of one rollout.

    ``pos`` and ``vel`` are ``(..., T, 2)`` (m, m/s); the others ``(..., T)``: ``speed``, ``heading``,
    ``cos``, ``sin`` are set for F3/F4; ``speed_prev``, ``tan_delta``, ``sec2_delta`` only for F4 (they are
    reused by the variance propagation).
    """

    pos: Tensor
    vel: Tensor
    speed: Optional[Tensor] = None
    heading: Optional[Tensor] = None
    cos: Optional[Tensor] = None
    sin: Optional[Tensor] = None
    speed_prev: Optional[Tensor] = None
    tan_delta: Optional[Tensor] = None
    sec2_delta: Optional[Tensor] = None


def _integrate(rate: Tensor, dt: float) -> Tensor:
    """``(..., T, 2)`` per-step rate -> cumulative integral over the time axis (-2)."""
    return torch.cumsum(rate, dim=-2) * dt


def mean_f1(vel: Tensor, dt: float) -> MeanPath:
    """F1: predicted velocity ``(..., T, 2)`` m/s -> positions."""
    return MeanPath(_integrate(vel, dt), vel)


def mean_f2(accel: Tensor, v0: Tensor, dt: float) -> MeanPath:
    """F2: predicted acceleration ``(..., T, 2)`` m/s^2 from the initial velocity ``v0`` ``(..., 2)`` -> positions."""
    vel = v0.unsqueeze(-2) + _integrate(accel, dt)
    return MeanPath(_integrate(vel, dt), vel)


def _from_speed_heading(speed: Tensor, heading: Tensor, dt: float) -> MeanPath:
    c, s = torch.cos(heading), torch.sin(heading)
    vel = speed.unsqueeze(-1) * torch.stack([c, s], dim=-1)
    return MeanPath(_integrate(vel, dt), vel, speed=speed, heading=heading, cos=c, sin=s)


def mean_f3(speed: Tensor, heading: Tensor, heading0: Tensor, dt: float) -> MeanPath:
    """F3: predicted speed (m/s) and heading relative to ``heading0`` (rad), ``(..., T)`` -> positions."""
    return _from_speed_heading(speed, heading0.unsqueeze(-1) + heading, dt)


def mean_f4(
    accel: Tensor, steer: Tensor, speed0: Tensor, heading0: Tensor, length: Tensor, dt: float
) -> MeanPath:
    """F4: predicted acceleration (m/s^2) and steering (rad), ``(..., T)``, bicycle model of length ``length``.

    ``speed0``, ``heading0``, ``length``: ``(...)``; ``length`` must already be floored (> 0).
    """
    speed = speed0.unsqueeze(-1) + torch.cumsum(accel, dim=-1) * dt
    speed_prev = shift_right(speed, speed0)
    tan_d = torch.tan(steer)
    yaw_rate = speed_prev * tan_d / length.unsqueeze(-1)
    heading = heading0.unsqueeze(-1) + torch.cumsum(yaw_rate, dim=-1) * dt
    path = _from_speed_heading(speed, heading, dt)
    path.speed_prev = speed_prev
    path.tan_delta = tan_d
    path.sec2_delta = 1.0 + tan_d * tan_d
    return path

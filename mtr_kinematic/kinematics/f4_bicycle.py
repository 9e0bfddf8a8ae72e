"""F4: the head predicts the acceleration (m/s^2) and the steering angle (rad) of a bicycle model.

Mean: ``s_k = s_{k-1} + a_k dt`` from the signed initial speed ``s_{-1} = s0``;
``th_k = th_{k-1} + s_{k-1} tan(delta_k) / L dt`` from ``th_{-1} = heading0`` (the printed bicycle model
with its typo read as meant: theta_dot = v tan(delta) / L, with the speed before the update); then F3's
position step on ``(s_k, th_k)``. ``L`` is the initial state's length (the heads' wheelbase rule, floored).

Variance modes: ``paper`` accumulates sigma_s *linearly* (``sigma_s += sigma_a dt``, as printed) and
sigma_theta^2 by the X, Y, Z terms with the speed before the update, then F3 per step on (s, theta);
``independent`` the same with every variance in quadrature (``sigma_s^2 += sigma_a^2 dt^2``); both rho = 0.
``ekf`` carries the full (x, y, theta, s) covariance through the Jacobians of the Euler step; the system is
triangular (s -> theta -> position), so the recursion unrolls into a chain of cumulative sums, with the
bilinear ``d_s_prev * d_delta`` term added exactly as process noise.

Inverse: a greedy recursion over the steps (vectorised over everything else): the heading change towards
the next target (forward or reversing, the better of the two), the steering it needs clamped to the
steering bound, then the speed that best projects the wanted velocity onto the new heading, its
acceleration clamped. A zero output drives straight on at ``|v0|`` along ``heading0`` (constant velocity only
where ``v0`` points along the heading); with ``RESIDUAL`` it integrates from the motion heading and a zero
output is constant velocity.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .formulation import Fit, Formulation, register_formulation
from .params import MAX_ACCEL
from .state import TensorInit, motion_heading
from .steps import (
    MeanPath,
    Moments,
    accumulate_increments,
    path_from_speed_heading,
    safe_atan2,
    shift_right,
    speed_heading_increments,
    wrap,
)


def _csum(x: Tensor) -> Tensor:
    return torch.cumsum(x, dim=-1)


class BicycleFormulation(Formulation):
    """F4 (acceleration m/s^2, steering rad) of a kinematic bicycle of length ``init.length``."""

    name = "F4"
    quantities = ("acceleration [m/s^2]", "steering [rad]")
    kinds = ("accel", "steer")
    needs = ("speed", "heading", "length")
    signed_speed = True
    zero_output = ("straight on along heading0 at the speed of v0", "constant velocity v0")

    def residual_reference(self, init: TensorInit) -> tuple[None, TensorInit]:
        """No offset; the heading is integrated from the motion heading (so the signed speed moves along ``v0``)."""
        return None, init.with_heading(motion_heading(init.vx0, init.vy0, init.heading0))

    def mean_path(self, mean: Tensor, init: TensorInit, dt: float) -> MeanPath:
        """Speeds, headings and positions of the bicycle; ``extras`` also hold ``speed_prev``, ``tan_delta``
        and ``sec2_delta`` ``(..., T)`` for the variance propagation."""
        accel, steer = mean[..., 0], mean[..., 1]
        speed = init.speed0.unsqueeze(-1) + _csum(accel) * dt
        speed_prev = shift_right(speed, init.speed0)
        tan_d = torch.tan(steer)
        heading = init.heading0.unsqueeze(-1) + _csum(speed_prev * tan_d / init.length.unsqueeze(-1)) * dt
        return path_from_speed_heading(
            speed, heading, dt, speed_prev=speed_prev, tan_delta=tan_d, sec2_delta=1.0 + tan_d * tan_d
        )

    def position_moments(self, variance: str, std: Tensor, path: MeanPath, init: TensorInit, dt: float) -> Moments:
        """``std`` ``(..., T, 2)`` (m/s^2, rad); see the module docstring for the modes."""
        std_accel, std_steer = std[..., 0], std[..., 1]
        if variance == "ekf":
            return _ekf(std_accel, std_steer, path, init.length, dt)
        k = dt / init.length.unsqueeze(-1)  # dt / L
        if variance == "paper":
            std_speed = _csum(std_accel) * dt  # printed: sigma_s^{t+1} = sigma_s^t + sigma_a^t dt
            var_speed = std_speed * std_speed
        else:
            var_speed = _csum(std_accel * std_accel) * (dt * dt)
        var_speed_prev = shift_right(var_speed)
        steer_gain = path["sec2_delta"] * std_steer * k  # d(theta)/d(delta) per unit speed, times sigma_delta
        x2 = (path["speed_prev"] * steer_gain) ** 2
        y2 = var_speed_prev * (path["tan_delta"] * k) ** 2
        z2 = var_speed_prev * steer_gain * steer_gain
        var_heading = _csum(x2 + y2 + z2)
        xx, yy, _ = speed_heading_increments(path["speed"], var_speed, var_heading, path["cos"], path["sin"], dt)
        return accumulate_increments(xx, yy, None)

    def fit(self, target: Tensor, init: TensorInit, dt: float, *, steer_bound: float, min_heading_speed: float) -> Fit:
        """Greedy per-step fit (a loop over ``T``, vectorised over every other axis; module docstring)."""
        tan_max = math.tan(steer_bound)
        tol = 1e3 * torch.finfo(target.dtype).eps  # m^2 relative slack of the forward / reverse tie-break
        pos = torch.zeros_like(target[..., 0, :])
        s, th = init.speed0, init.heading0
        k_len = dt / init.length  # dt / L
        actions, hits = [], []
        for k in range(target.shape[-2]):
            v_des = (target[..., k, :] - pos) / dt
            phi = safe_atan2(v_des[..., 1], v_des[..., 0])
            moving = (v_des * v_des).sum(-1) > 0
            near = torch.where(moving, wrap(phi - th, math.pi), torch.zeros_like(th))  # |turn| <= pi/2
            far = torch.where(moving, near - torch.sign(near) * math.pi + (near == 0) * math.pi, torch.zeros_like(th))
            gain = s * k_len  # d(theta) per unit tan(delta)
            a = _candidate(near, v_des, pos, s, th, gain, tan_max, dt)
            b = _candidate(far, v_des, pos, s, th, gain, tan_max, dt)
            scale = 1.0 + (v_des * v_des).sum(-1) * dt * dt
            use_b = b[5] < a[5] - tol * scale  # the other branch only when it is clearly better
            accel, steer, s, th, pos, _, a_hit, d_hit = (_pick(use_b, x, y) for x, y in zip(a, b))
            actions.append(torch.stack([accel, steer], dim=-1))
            hits.append(torch.stack([a_hit, d_hit], dim=-1))
        acts = torch.stack(actions, dim=-2)
        speed = init.speed0.unsqueeze(-1) + _csum(acts[..., 0]) * dt
        return Fit(acts, torch.stack(hits, dim=-2), speed < 0)


def _pick(use_b: Tensor, x: Tensor, y: Tensor) -> Tensor:
    """``y`` where ``use_b`` ``(...)`` is True, else ``x`` (``x``, ``y`` of shape ``(...)`` or ``(..., 2)``)."""
    return torch.where(use_b.unsqueeze(-1) if x.dim() > use_b.dim() else use_b, y, x)


def _candidate(
    turn: Tensor, v_des: Tensor, pos: Tensor, s: Tensor, th: Tensor, gain: Tensor, tan_max: float, dt: float
) -> tuple[Tensor, ...]:
    """One F4 step towards ``v_des`` with the heading change ``turn`` wanted: the bounded acceleration and
    steering, the new speed, heading and position, its squared distance to the target, and the two
    bound flags."""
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


def _ekf(std_accel: Tensor, std_steer: Tensor, path: MeanPath, length: Tensor, dt: float) -> Moments:
    """Full (x, y, theta, s) covariance of F4 as a chain of cumulative sums (``P_{-1} = 0``)."""
    k = dt / length.unsqueeze(-1)
    p_ss = _csum((std_accel * dt) ** 2)
    p_ss_prev = shift_right(p_ss)
    c = path["tan_delta"] * k  # d theta_k / d s_{k-1}
    steer_gain = path["sec2_delta"] * std_steer * k
    speed_prev = path["speed_prev"]
    d2 = steer_gain * steer_gain * (speed_prev * speed_prev + p_ss_prev)  # linear + bilinear term
    p_ts = _csum(c * p_ss_prev)
    p_ts_prev = shift_right(p_ts)
    p_tt = _csum(2.0 * c * p_ts_prev + c * c * p_ss_prev + d2)
    # position step x_k = x_{k-1} + a th_k + b s_k, y_k = y_{k-1} + g th_k + h s_k (Jacobian at the mean)
    speed, cos, sin = path["speed"], path["cos"], path["sin"]
    a = -dt * speed * sin
    b = dt * cos
    g = dt * speed * cos
    h = dt * sin
    p_xs = _csum(a * p_ts + b * p_ss)
    p_ys = _csum(g * p_ts + h * p_ss)
    p_xs_prev, p_ys_prev = shift_right(p_xs), shift_right(p_ys)
    p_xt = _csum(c * p_xs_prev + a * p_tt + b * p_ts)
    p_yt = _csum(c * p_ys_prev + g * p_tt + h * p_ts)
    q_xt = shift_right(p_xt) + c * p_xs_prev  # Cov(x_{k-1}, th_k)
    q_yt = shift_right(p_yt) + c * p_ys_prev
    p_xx = _csum(2.0 * (a * q_xt + b * p_xs_prev) + a * a * p_tt + 2.0 * a * b * p_ts + b * b * p_ss)
    p_yy = _csum(2.0 * (g * q_yt + h * p_ys_prev) + g * g * p_tt + 2.0 * g * h * p_ts + h * h * p_ss)
    p_xy = _csum(
        g * q_xt + h * p_xs_prev + a * q_yt + b * p_ys_prev + a * g * p_tt + (a * h + b * g) * p_ts + b * h * p_ss
    )
    return torch.stack([p_xx, p_yy], dim=-1), p_xy


F4 = register_formulation(BicycleFormulation())

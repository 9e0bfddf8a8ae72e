"""Propagation of the per-step variances to position (co)variances, vectorised over time.

Every function takes the standard deviations of the two per-step quantities (independent Gaussians,
independent across steps) and the :class:`~.means.MeanPath` of the same rollout, and returns
``(var, cov_xy)``: ``var`` ``(..., T, 2)`` = (sigma_x^2, sigma_y^2) and ``cov_xy`` ``(..., T)``, in m^2
(``cov_xy`` is ``None`` where the mode sets rho = 0).

Modes (see ``docs/kinematics.md`` for the derivations):

``paper``
    The printed equations. F1/F2: quadrature sums (F2 treats the integrated velocities of different steps
    as independent). F3: sigma_x^2 += A^2 + B^2 + C^2, sigma_y^2 += D^2 + E^2 + F^2 (first-order sin/cos at
    the mean heading; the heading noise is its own epsilon_theta). F4: sigma_s accumulated *linearly*
    (sigma_s += sigma_a dt, as printed), sigma_theta^2 += X^2 + Y^2 + Z^2 with the speed before the update,
    then F3 per step on (s, theta). rho = 0.
``independent``
    As ``paper`` but every variance adds in quadrature (F4: sigma_s^2 += sigma_a^2 dt^2). Same as
    ``paper`` for F1, F2, F3.
``ekf``
    Full covariance of the state through the Jacobians of the Euler step,
    ``P_k = F_k P_{k-1} F_k^T + G_k Sigma_u G_k^T``. F1: exact. F2: state (x, y, vx, vy), exact (linear
    model). F3: per-step 2x2 covariance of ``s (cos th, sin th) dt`` (gives rho). F4: state
    (x, y, theta, s) with the speed-heading and heading-position correlations carried across steps. In F3
    and F4 the variance of the bilinear product of a fresh input noise with another independent deviation
    (F3: ``d_s * d_theta``; F4: ``d_s_prev * d_delta``, the paper's C/F/Z terms) is added exactly as process
    noise; it is uncorrelated with every other term, so the recursion stays consistent. Because the F4
    system is triangular (s -> theta -> position), the recursion unrolls into a chain of cumulative sums:
    no loop over time.
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
from torch import Tensor

from .means import MeanPath, shift_right

Moments = Tuple[Tensor, Optional[Tensor]]  # typing.Tuple: a runtime alias must work on Python 3.8


def _csum(x: Tensor) -> Tensor:
    return torch.cumsum(x, dim=-1)


def var_f1(std: Tensor, dt: float) -> Moments:
    """F1 (every propagating mode, exact): ``sigma_x^2(k) = dt^2 sum_{j<=k} sigma_vx(j)^2``; rho = 0.

    ``std``: ``(..., T, 2)`` m/s.
    """
    return torch.cumsum(std * std, dim=-2) * (dt * dt), None


def var_f2(std: Tensor, dt: float, mode: str) -> Moments:
    """F2. ``paper``/``independent``: quadrature of the velocity stds; ``ekf``: exact (p, v) covariance.

    ``std``: ``(..., T, 2)`` m/s^2.
    """
    dt2 = dt * dt
    var_v = torch.cumsum(std * std, dim=-2) * dt2  # Var(v_k), exact in every mode
    if mode != "ekf":
        return torch.cumsum(var_v, dim=-2) * dt2, None
    cov_pv = torch.cumsum(var_v, dim=-2) * dt  # Cov(p_k, v_k) = Cov(p_{k-1}, v_{k-1}) + dt Var(v_k)
    return torch.cumsum(2.0 * dt * shift_right(cov_pv, dim=-2) + dt2 * var_v, dim=-2), None


def _speed_heading_steps(
    mean_speed: Tensor, var_speed: Tensor, var_heading: Tensor, cos: Tensor, sin: Tensor, dt: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Per-step covariance of ``s (cos th, sin th) dt`` for independent Gaussian s, th (linearised trig).

    Along the heading the variance is ``var_s``, across it ``(mu_s^2 + var_s) var_th`` (the A/C, D/F terms).
    Returns the per-step (xx, yy, xy) increments ``(..., T)``.
    """
    dt2 = dt * dt
    along = var_speed
    across = (mean_speed * mean_speed + var_speed) * var_heading
    c2, s2, cs = cos * cos, sin * sin, cos * sin
    return (along * c2 + across * s2) * dt2, (along * s2 + across * c2) * dt2, (along - across) * cs * dt2


def var_f3(std_speed: Tensor, std_heading: Tensor, path: MeanPath, dt: float, mode: str) -> Moments:
    """F3. ``paper``/``independent``: the A-F terms, rho = 0; ``ekf``: plus the x-y covariance."""
    xx, yy, xy = _speed_heading_steps(
        path.speed, std_speed * std_speed, std_heading * std_heading, path.cos, path.sin, dt
    )
    var = torch.cumsum(torch.stack([xx, yy], dim=-1), dim=-2)
    return var, (_csum(xy) if mode == "ekf" else None)


def var_f4(
    std_accel: Tensor, std_steer: Tensor, path: MeanPath, length: Tensor, dt: float, mode: str
) -> Moments:
    """F4 (bicycle model). ``length``: ``(...)``, floored. See the module docstring for the modes."""
    if mode == "ekf":
        return _ekf_f4(std_accel, std_steer, path, length, dt)
    k = dt / length.unsqueeze(-1)  # dt / L
    if mode == "paper":
        std_speed = _csum(std_accel) * dt  # printed: sigma_s^{t+1} = sigma_s^t + sigma_a^t dt
        var_speed = std_speed * std_speed
    else:
        var_speed = _csum(std_accel * std_accel) * (dt * dt)
    var_speed_prev = shift_right(var_speed)
    steer_gain = path.sec2_delta * std_steer * k  # d(theta)/d(delta) per unit speed, times sigma_delta
    x2 = (path.speed_prev * steer_gain) ** 2
    y2 = var_speed_prev * (path.tan_delta * k) ** 2
    z2 = var_speed_prev * steer_gain * steer_gain
    var_heading = _csum(x2 + y2 + z2)
    xx, yy, _ = _speed_heading_steps(path.speed, var_speed, var_heading, path.cos, path.sin, dt)
    return torch.cumsum(torch.stack([xx, yy], dim=-1), dim=-2), None


def _ekf_f4(std_accel: Tensor, std_steer: Tensor, path: MeanPath, length: Tensor, dt: float) -> Moments:
    """Full (x, y, theta, s) covariance of F4 as a chain of cumulative sums (``P_{-1} = 0``)."""
    k = dt / length.unsqueeze(-1)
    p_ss = _csum((std_accel * dt) ** 2)
    p_ss_prev = shift_right(p_ss)
    c = path.tan_delta * k  # d theta_k / d s_{k-1}
    steer_gain = path.sec2_delta * std_steer * k
    d2 = steer_gain * steer_gain * (path.speed_prev * path.speed_prev + p_ss_prev)  # linear + bilinear term
    p_ts = _csum(c * p_ss_prev)
    p_ts_prev = shift_right(p_ts)
    p_tt = _csum(2.0 * c * p_ts_prev + c * c * p_ss_prev + d2)
    # position step x_k = x_{k-1} + a th_k + b s_k, y_k = y_{k-1} + g th_k + h s_k (Jacobian at the mean)
    a = -dt * path.speed * path.sin
    b = dt * path.cos
    g = dt * path.speed * path.cos
    h = dt * path.sin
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

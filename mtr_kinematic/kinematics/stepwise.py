"""A straightforward per-step (Python loop over T) implementation of the same rollouts.

Slow by design: it is the baseline of ``benchmarks/bench_kinematics.py`` and an independent cross-check
of the cumulative-sum algebra in :mod:`.variance` (the ``ekf`` mode here multiplies explicit Jacobian
matrices, ``P <- F P F^T + G Sigma_u G^T``). Same signature, conventions and result as
:func:`mtr_kinematic.kinematics.rollout`; use that one in models.
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from .params import DEFAULT_DT, MIN_LENGTH, UNIFORM_LOG_STD, check_formulation, check_variance
from .rollout import InitLike, gaussian_from_moments
from .state import RolloutResult, resolve_init


def rollout_stepwise(
    formulation: str,
    mean: Tensor,
    std: Optional[Tensor],
    init: InitLike,
    dt: float = DEFAULT_DT,
    variance: str = "paper",
    *,
    learned: Optional[tuple[Tensor, Tensor]] = None,
    min_length: float = MIN_LENGTH,
) -> RolloutResult:
    """Per-step loop version of :func:`~mtr_kinematic.kinematics.rollout` (shapes as there)."""
    check_formulation(formulation)
    check_variance(variance)
    ini = resolve_init(init, mean.shape[:-2], mean, min_length=min_length)
    T = mean.shape[-2]
    zero = torch.zeros_like(ini.vx0)
    x, y = zero, zero
    vx, vy = ini.vx0, ini.vy0
    s, th = ini.speed0, ini.heading0
    L = ini.length
    propagate = variance in ("paper", "independent", "ekf")
    if propagate:
        sd = std
        eye = torch.eye(4, dtype=mean.dtype, device=mean.device).expand(*zero.shape, 4, 4)
        P = torch.zeros_like(eye)  # ekf state covariance: F2 (x, y, vx, vy); F3/F4 (x, y, theta, s)
        pxx, pyy = zero, zero  # paper / independent position variances
        var_vx, var_vy = zero, zero  # F2 velocity variances
        sig_s, var_s, var_th = zero, zero, zero  # F4 speed std (paper), speed and heading variances
    xs, ys, vxs, vys, pxxs, pyys, pxys = [], [], [], [], [], [], []
    for k in range(T):
        m1, m2 = mean[..., k, 0], mean[..., k, 1]
        if propagate:
            s1, s2 = sd[..., k, 0], sd[..., k, 1]
        if formulation == "F1":
            vx, vy = m1, m2
        elif formulation == "F2":
            vx, vy = vx + m1 * dt, vy + m2 * dt
        elif formulation == "F3":
            s, th = m1, ini.heading0 + m2
            vx, vy = s * torch.cos(th), s * torch.sin(th)
        else:
            s_prev = s
            tan_d = torch.tan(m2)
            sec2 = 1.0 + tan_d * tan_d
            s = s + m1 * dt
            th = th + s_prev * tan_d / L * dt
            vx, vy = s * torch.cos(th), s * torch.sin(th)
        x, y = x + vx * dt, y + vy * dt
        xs.append(x), ys.append(y), vxs.append(vx), vys.append(vy)
        if not propagate:
            continue
        c, sn = (torch.cos(th), torch.sin(th)) if formulation in ("F3", "F4") else (None, None)
        if formulation == "F1":
            pxx, pyy = pxx + (s1 * dt) ** 2, pyy + (s2 * dt) ** 2
            pxxs.append(pxx), pyys.append(pyy), pxys.append(zero)
            continue
        if formulation == "F2":
            if variance == "ekf":
                F = eye.clone()
                F[..., 0, 2] = dt
                F[..., 1, 3] = dt
                G = torch.zeros(*zero.shape, 4, 2, dtype=mean.dtype, device=mean.device)
                G[..., 0, 0] = G[..., 1, 1] = dt * dt
                G[..., 2, 0] = G[..., 3, 1] = dt
                Su = torch.diag_embed(torch.stack([s1 * s1, s2 * s2], -1))
                P = F @ P @ F.transpose(-1, -2) + G @ Su @ G.transpose(-1, -2)
                pxxs.append(P[..., 0, 0]), pyys.append(P[..., 1, 1]), pxys.append(P[..., 0, 1])
            else:
                var_vx, var_vy = var_vx + (s1 * dt) ** 2, var_vy + (s2 * dt) ** 2
                pxx, pyy = pxx + var_vx * dt * dt, pyy + var_vy * dt * dt
                pxxs.append(pxx), pyys.append(pyy), pxys.append(zero)
            continue
        if formulation == "F3":
            A = s * s2 * sn * dt
            B = s1 * c * dt
            C = s1 * s2 * sn * dt
            D = s * s2 * c * dt
            E = s1 * sn * dt
            Fq = s1 * s2 * c * dt
            pxx, pyy = pxx + A * A + B * B + C * C, pyy + D * D + E * E + Fq * Fq
            pxxs.append(pxx), pyys.append(pyy)
            # ekf: the same terms give the per-step covariance; cross term of the increment
            cov_inc = (B * E) - (A * D) - (C * Fq)
            prev = pxys[-1] if pxys else zero
            pxys.append(prev + cov_inc if variance == "ekf" else zero)
            continue
        # F4
        if variance == "ekf":
            F1m = eye.clone()
            F1m[..., 2, 3] = tan_d / L * dt
            q_theta = (sec2 * s2 / L * dt) ** 2 * (s_prev * s_prev + P[..., 3, 3])
            Q = torch.diag_embed(torch.stack([zero, zero, q_theta, (s1 * dt) ** 2], -1))
            P = F1m @ P @ F1m.transpose(-1, -2) + Q
            F2m = eye.clone()
            F2m[..., 0, 2] = -s * sn * dt
            F2m[..., 0, 3] = c * dt
            F2m[..., 1, 2] = s * c * dt
            F2m[..., 1, 3] = sn * dt
            P = F2m @ P @ F2m.transpose(-1, -2)
            pxxs.append(P[..., 0, 0]), pyys.append(P[..., 1, 1]), pxys.append(P[..., 0, 1])
            continue
        sig_s_prev, var_s_prev = sig_s, var_s
        if variance == "paper":
            sig_s = sig_s + s1 * dt
            var_s = sig_s * sig_s
            var_s_prev = sig_s_prev * sig_s_prev
        else:
            var_s = var_s + (s1 * dt) ** 2
        X = s_prev * s2 * sec2 / L * dt
        Y2 = var_s_prev * (tan_d / L * dt) ** 2
        Z2 = var_s_prev * (s2 * sec2 / L * dt) ** 2
        var_th = var_th + X * X + Y2 + Z2
        A2 = s * s * var_th * sn * sn * dt * dt
        B2 = var_s * c * c * dt * dt
        C2 = var_s * var_th * sn * sn * dt * dt
        D2 = s * s * var_th * c * c * dt * dt
        E2 = var_s * sn * sn * dt * dt
        F2 = var_s * var_th * c * c * dt * dt
        pxx, pyy = pxx + A2 + B2 + C2, pyy + D2 + E2 + F2
        pxxs.append(pxx), pyys.append(pyy), pxys.append(zero)

    mu = torch.stack([torch.stack(xs, -1), torch.stack(ys, -1)], -1)
    vel = torch.stack([torch.stack(vxs, -1), torch.stack(vys, -1)], -1)
    if propagate:
        cov = torch.stack(pxys, -1) if variance == "ekf" else None
        var = torch.stack([torch.stack(pxxs, -1), torch.stack(pyys, -1)], -1)
        log_std, rho = gaussian_from_moments(var, cov)
    elif variance == "uniform":
        log_std, rho = torch.full_like(mu, UNIFORM_LOG_STD), torch.zeros_like(mu[..., 0])
    else:
        log_std, rho = learned
    return RolloutResult(mu=mu, log_std=log_std, rho=rho, vel=vel)

"""An independent per-step (Python loop over T) implementation of the four formulations' rollouts.

The test oracle of :func:`mtr_kinematic.kinematics.rollout` and the baseline of
``benchmarks/bench_kinematics.py``: it shares no algebra with the formulation modules (the ``ekf`` mode here
multiplies explicit Jacobian matrices, ``P <- F P F^T + G Sigma_u G^T``; the others add the paper's printed
terms one step at a time). Slow by design; same signature, conventions and result as ``rollout`` for F1-F4.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional

import torch
from torch import Tensor

from mtr_kinematic.kinematics import DEFAULT_DT, MIN_LENGTH, UNIFORM_LOG_STD, RolloutResult, check_variance
from mtr_kinematic.kinematics.rollout import gaussian_from_moments
from mtr_kinematic.kinematics.state import InitLike, resolve_init


@dataclass
class _Rows:
    """The state of every row ``(...)`` after the last step, and the outputs so far."""

    x: Tensor
    y: Tensor
    vx: Tensor
    vy: Tensor
    s: Tensor
    th: Tensor
    length: Tensor
    heading0: Tensor
    variance: str
    dt: float
    P: Tensor  # ekf state covariance (..., 4, 4): F2 (x, y, vx, vy); F4 (x, y, theta, s)
    pxx: Tensor
    pyy: Tensor
    pxy: Tensor
    var_vx: Tensor  # F2 velocity variances
    var_vy: Tensor
    sig_s: Tensor  # F4 speed std (paper) and speed / heading variances
    var_s: Tensor
    var_th: Tensor
    out: dict[str, list[Tensor]] = field(
        default_factory=lambda: {k: [] for k in ("x", "y", "vx", "vy", "pxx", "pyy", "pxy")}
    )

    def eye(self) -> Tensor:
        return torch.eye(4, dtype=self.x.dtype, device=self.x.device).expand(*self.x.shape, 4, 4).clone()

    def move(self) -> None:
        self.x, self.y = self.x + self.vx * self.dt, self.y + self.vy * self.dt


def _f1(r: _Rows, m: tuple[Tensor, Tensor], sd: Optional[tuple[Tensor, Tensor]]) -> None:
    r.vx, r.vy = m
    r.move()
    if sd is not None:
        r.pxx, r.pyy = r.pxx + (sd[0] * r.dt) ** 2, r.pyy + (sd[1] * r.dt) ** 2


def _f2(r: _Rows, m: tuple[Tensor, Tensor], sd: Optional[tuple[Tensor, Tensor]]) -> None:
    dt = r.dt
    r.vx, r.vy = r.vx + m[0] * dt, r.vy + m[1] * dt
    r.move()
    if sd is None:
        return
    if r.variance == "ekf":
        F = r.eye()
        F[..., 0, 2] = F[..., 1, 3] = dt
        G = torch.zeros(*r.x.shape, 4, 2, dtype=r.x.dtype, device=r.x.device)
        G[..., 0, 0] = G[..., 1, 1] = dt * dt
        G[..., 2, 0] = G[..., 3, 1] = dt
        Su = torch.diag_embed(torch.stack([sd[0] * sd[0], sd[1] * sd[1]], -1))
        r.P = F @ r.P @ F.transpose(-1, -2) + G @ Su @ G.transpose(-1, -2)
        r.pxx, r.pyy, r.pxy = r.P[..., 0, 0], r.P[..., 1, 1], r.P[..., 0, 1]
        return
    r.var_vx, r.var_vy = r.var_vx + (sd[0] * dt) ** 2, r.var_vy + (sd[1] * dt) ** 2
    r.pxx, r.pyy = r.pxx + r.var_vx * dt * dt, r.pyy + r.var_vy * dt * dt


def _f3(r: _Rows, m: tuple[Tensor, Tensor], sd: Optional[tuple[Tensor, Tensor]]) -> None:
    dt = r.dt
    r.s, r.th = m[0], r.heading0 + m[1]
    c, sn = torch.cos(r.th), torch.sin(r.th)
    r.vx, r.vy = r.s * c, r.s * sn
    r.move()
    if sd is None:
        return
    s1, s2 = sd
    A, B, C = r.s * s2 * sn * dt, s1 * c * dt, s1 * s2 * sn * dt
    D, E, Fq = r.s * s2 * c * dt, s1 * sn * dt, s1 * s2 * c * dt
    r.pxx, r.pyy = r.pxx + A * A + B * B + C * C, r.pyy + D * D + E * E + Fq * Fq
    if r.variance == "ekf":  # the same terms give the per-step covariance
        r.pxy = r.pxy + B * E - A * D - C * Fq


def _f4(r: _Rows, m: tuple[Tensor, Tensor], sd: Optional[tuple[Tensor, Tensor]]) -> None:
    dt, L = r.dt, r.length
    s_prev = r.s
    tan_d = torch.tan(m[1])
    sec2 = 1.0 + tan_d * tan_d
    r.s = r.s + m[0] * dt
    r.th = r.th + s_prev * tan_d / L * dt
    c, sn = torch.cos(r.th), torch.sin(r.th)
    r.vx, r.vy = r.s * c, r.s * sn
    r.move()
    if sd is None:
        return
    s1, s2 = sd
    if r.variance == "ekf":
        zero = torch.zeros_like(r.x)
        F1m = r.eye()
        F1m[..., 2, 3] = tan_d / L * dt
        q_theta = (sec2 * s2 / L * dt) ** 2 * (s_prev * s_prev + r.P[..., 3, 3])
        Q = torch.diag_embed(torch.stack([zero, zero, q_theta, (s1 * dt) ** 2], -1))
        r.P = F1m @ r.P @ F1m.transpose(-1, -2) + Q
        F2m = r.eye()
        F2m[..., 0, 2], F2m[..., 0, 3] = -r.s * sn * dt, c * dt
        F2m[..., 1, 2], F2m[..., 1, 3] = r.s * c * dt, sn * dt
        r.P = F2m @ r.P @ F2m.transpose(-1, -2)
        r.pxx, r.pyy, r.pxy = r.P[..., 0, 0], r.P[..., 1, 1], r.P[..., 0, 1]
        return
    sig_s_prev, var_s_prev = r.sig_s, r.var_s
    if r.variance == "paper":
        r.sig_s = r.sig_s + s1 * dt
        r.var_s = r.sig_s * r.sig_s
        var_s_prev = sig_s_prev * sig_s_prev
    else:
        r.var_s = r.var_s + (s1 * dt) ** 2
    X = s_prev * s2 * sec2 / L * dt
    Y2 = var_s_prev * (tan_d / L * dt) ** 2
    Z2 = var_s_prev * (s2 * sec2 / L * dt) ** 2
    r.var_th = r.var_th + X * X + Y2 + Z2
    dt2 = dt * dt
    A2, B2, C2 = r.s * r.s * r.var_th * sn * sn * dt2, r.var_s * c * c * dt2, r.var_s * r.var_th * sn * sn * dt2
    D2, E2, F2 = r.s * r.s * r.var_th * c * c * dt2, r.var_s * sn * sn * dt2, r.var_s * r.var_th * c * c * dt2
    r.pxx, r.pyy = r.pxx + A2 + B2 + C2, r.pyy + D2 + E2 + F2


#: One Euler step (mean and, with stds, variance) of each of the paper's formulations.
STEPS: dict[str, Callable[[_Rows, tuple[Tensor, Tensor], Optional[tuple[Tensor, Tensor]]], None]] = {
    "F1": _f1,
    "F2": _f2,
    "F3": _f3,
    "F4": _f4,
}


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
    """Per-step loop version of :func:`~mtr_kinematic.kinematics.rollout` for F1-F4 (shapes as there)."""
    if formulation not in STEPS:
        raise ValueError(f"the per-step oracle implements {list(STEPS)}, not {formulation!r}")
    check_variance(variance)
    ini = resolve_init(init, mean.shape[:-2], mean, min_length=min_length)
    zero = torch.zeros_like(ini.vx0)
    propagate = variance in ("paper", "independent", "ekf")
    rows = _Rows(
        x=zero,
        y=zero,
        vx=ini.vx0,
        vy=ini.vy0,
        s=ini.speed0,
        th=ini.heading0,
        length=ini.length,
        heading0=ini.heading0,
        variance=variance,
        dt=dt,
        P=torch.zeros(*zero.shape, 4, 4, dtype=mean.dtype, device=mean.device),
        pxx=zero,
        pyy=zero,
        pxy=zero,
        var_vx=zero,
        var_vy=zero,
        sig_s=zero,
        var_s=zero,
        var_th=zero,
    )
    step = STEPS[formulation]
    for k in range(mean.shape[-2]):
        sd = (std[..., k, 0], std[..., k, 1]) if propagate and std is not None else None
        step(rows, (mean[..., k, 0], mean[..., k, 1]), sd)
        for name in rows.out:
            rows.out[name].append(getattr(rows, name))
    o = {name: torch.stack(values, -1) for name, values in rows.out.items()}
    mu = torch.stack([o["x"], o["y"]], -1)
    vel = torch.stack([o["vx"], o["vy"]], -1)
    if propagate:
        cov = o["pxy"] if variance == "ekf" else None
        log_std, rho = gaussian_from_moments(torch.stack([o["pxx"], o["pyy"]], -1), cov)
    elif variance == "uniform":
        log_std, rho = torch.full_like(mu, UNIFORM_LOG_STD), torch.zeros_like(mu[..., 0])
    else:
        assert learned is not None, "variance='learnable' needs learned=(log_std, rho)"
        log_std, rho = learned
    return RolloutResult(mu=mu, log_std=log_std, rho=rho, vel=vel)

"""Deterministic limits, closed forms, dt -> 0, and the cumulative-sum algebra against explicit Jacobians."""

from __future__ import annotations

import math

import pytest
import torch
from test_kinematics_montecarlo import euler_reference

from mtr_kinematic.kinematics import (
    FORMULATIONS,
    POSITION_STD_FLOOR,
    PROPAGATING_MODES,
    VARIANCE_MODES,
    InitialState,
    rollout,
)
from mtr_kinematic.testing.stepwise import rollout_stepwise

DT = 0.1
F64 = torch.float64


def random_inputs(formulation: str, B: int = 4, T: int = 12, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    mean = torch.randn(B, T, 2, generator=g, dtype=F64)
    if formulation in ("F3", "F4"):
        mean[..., 0] = mean[..., 0] + 6.0
        mean[..., 1] = 0.3 * mean[..., 1]
    std = 0.05 + 0.5 * torch.rand(B, T, 2, generator=g, dtype=F64)
    init = dict(
        vx0=3.0 * torch.randn(B, generator=g, dtype=F64),
        vy0=torch.randn(B, generator=g, dtype=F64),
        heading0=0.3 * torch.randn(B, generator=g, dtype=F64),
        length=0.5 + 5.0 * torch.rand(B, generator=g, dtype=F64),
    )
    return mean, std, init


@pytest.mark.parametrize("formulation", FORMULATIONS)
@pytest.mark.parametrize("variance", VARIANCE_MODES)
def test_zero_variance_is_the_deterministic_euler_rollout(formulation, variance):
    mean, _, _ = random_inputs(formulation, B=1, T=15)
    init = dict(vx0=4.0, vy0=-1.0, heading0=0.2, length=3.0)
    zeros = torch.zeros_like(mean)
    learned = (torch.zeros_like(mean), torch.zeros_like(mean[..., 0]))
    out = rollout(formulation, mean, zeros, InitialState(**init), dt=DT, variance=variance, learned=learned)
    ref = euler_reference(formulation, mean, init, DT)
    torch.testing.assert_close(out.mu, ref, rtol=1e-12, atol=1e-12)
    if variance in PROPAGATING_MODES:
        torch.testing.assert_close(out.log_std, torch.full_like(out.log_std, math.log(POSITION_STD_FLOOR)))
        assert torch.all(out.rho == 0)


def test_constant_velocity_f1():
    T = 30
    mean = torch.tensor([3.0, -2.0], dtype=F64).expand(1, T, 2)
    out = rollout("F1", mean, None, {"vx0": 0.0, "vy0": 0.0}, variance="uniform")
    k = torch.arange(1, T + 1, dtype=F64)
    torch.testing.assert_close(out.mu[0], torch.stack([3.0 * k * DT, -2.0 * k * DT], -1))
    torch.testing.assert_close(out.vel[0], mean[0])
    assert torch.all(out.log_std == 0) and torch.all(out.rho == 0)


def test_constant_acceleration_f2():
    """Semi-implicit Euler: v_k = v0 + a (k+1) dt, p_k = v0 (k+1) dt + a dt^2 (k+1)(k+2) / 2."""
    T, v0, a = 40, (5.0, 1.0), (0.8, -0.3)
    mean = torch.tensor(a, dtype=F64).expand(1, T, 2)
    out = rollout("F2", mean, torch.zeros_like(mean), {"vx0": v0[0], "vy0": v0[1]}, variance="ekf")
    n = torch.arange(1, T + 1, dtype=F64)
    for i in range(2):
        torch.testing.assert_close(out.vel[0, :, i], v0[i] + a[i] * n * DT)
        torch.testing.assert_close(out.mu[0, :, i], v0[i] * n * DT + a[i] * DT**2 * n * (n + 1) / 2)


def test_constant_speed_and_heading_f3():
    T, s, h, h0 = 25, 7.0, 0.4, -0.1
    mean = torch.tensor([s, h], dtype=F64).expand(1, T, 2)
    out = rollout("F3", mean, torch.zeros_like(mean), {"vx0": 0.0, "vy0": 0.0, "heading0": h0}, variance="paper")
    n = torch.arange(1, T + 1, dtype=F64)
    torch.testing.assert_close(out.mu[0, :, 0], s * math.cos(h + h0) * n * DT)
    torch.testing.assert_close(out.mu[0, :, 1], s * math.sin(h + h0) * n * DT)


def circumcenter(p0, p1, p2):
    ax, ay = p0
    bx, by = p1
    cx, cy = p2
    d = 2 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    ux = ((ax**2 + ay**2) * (by - cy) + (bx**2 + by**2) * (cy - ay) + (cx**2 + cy**2) * (ay - by)) / d
    uy = ((ax**2 + ay**2) * (cx - bx) + (bx**2 + by**2) * (ax - cx) + (cx**2 + cy**2) * (bx - ax)) / d
    return ux, uy


@pytest.mark.parametrize("steer", [0.1, -0.3])
def test_constant_steering_circle_f4(steer):
    """Constant speed and steering: the Euler polygon is regular (chord s dt, turn phi = s tan(delta)/L dt),
    so its vertices lie on a circle of radius s dt / (2 sin(phi/2)), which tends to L / tan(delta) as dt -> 0."""
    s, L = 8.0, 4.0
    for dt in (0.1, 0.01, 0.001):
        T = int(round(6.0 / dt))
        mean = torch.tensor([0.0, steer], dtype=F64).expand(1, T, 2)
        out = rollout("F4", mean, None, {"vx0": s, "vy0": 0.0, "length": L}, dt=dt, variance="uniform")
        pts = torch.cat([torch.zeros(1, 2, dtype=F64), out.mu[0]], 0)
        cx, cy = circumcenter(*[pts[i].tolist() for i in (0, T // 3, 2 * T // 3)])
        r = torch.hypot(pts[:, 0] - cx, pts[:, 1] - cy)
        phi = s * math.tan(steer) / L * dt
        r_euler = s * dt / (2 * math.sin(abs(phi) / 2))
        torch.testing.assert_close(r, torch.full_like(r, r_euler), rtol=1e-9, atol=1e-9)
        r_cont = L / math.tan(abs(steer))
        assert abs(r_euler - r_cont) / r_cont < 0.5 * abs(phi) ** 2  # O(phi^2) -> 0 with dt
        # headings advance by phi per step, velocity is s (cos, sin) of the heading
        heading = torch.atan2(out.vel[0, :, 1], out.vel[0, :, 0])
        expect = torch.remainder(phi * torch.arange(1, T + 1, dtype=F64) + math.pi, 2 * math.pi) - math.pi
        torch.testing.assert_close(heading, expect, rtol=0, atol=1e-9)


def test_dt_to_zero_limits():
    """At a fixed horizon, F2's mean converges to v0 t + a t^2 / 2 at O(dt), and F1's variance is sigma^2 dt t."""
    horizon, v0, a = 4.0, 3.0, 1.5
    errors = []
    for dt in (0.1, 0.05, 0.025):
        T = int(round(horizon / dt))
        mean = torch.tensor([a, 0.0], dtype=F64).expand(1, T, 2)
        out = rollout("F2", mean, None, {"vx0": v0, "vy0": 0.0}, dt=dt, variance="uniform")
        errors.append(abs(out.mu[0, -1, 0].item() - (v0 * horizon + 0.5 * a * horizon**2)))
        std = torch.full((1, T, 2), 0.7, dtype=F64)
        f1 = rollout("F1", mean, std, {"vx0": 0.0, "vy0": 0.0}, dt=dt, variance="paper")
        var = f1.std[0, -1, 0].item() ** 2 - POSITION_STD_FLOOR**2
        assert var == pytest.approx(0.7**2 * dt * horizon, rel=1e-9)
    assert errors[0] / errors[1] == pytest.approx(2.0, rel=0.05)
    assert errors[1] / errors[2] == pytest.approx(2.0, rel=0.05)


@pytest.mark.parametrize("formulation", FORMULATIONS)
@pytest.mark.parametrize("variance", VARIANCE_MODES)
def test_vectorised_equals_per_step_loop(formulation, variance):
    mean, std, init = random_inputs(formulation, seed=7)
    learned = (0.1 * torch.randn_like(mean), 0.2 * torch.tanh(torch.randn_like(mean[..., 0])))
    a = rollout(formulation, mean, std, init, dt=DT, variance=variance, learned=learned)
    b = rollout_stepwise(formulation, mean, std, init, dt=DT, variance=variance, learned=learned)
    torch.testing.assert_close(a.to_mtr(), b.to_mtr(), rtol=1e-10, atol=1e-10)


def _jac(fn, *args):
    return torch.autograd.functional.jacobian(fn, args)


@pytest.mark.parametrize("formulation", ["F3", "F4"])
def test_ekf_equals_jacobian_propagation_by_autograd(formulation):
    """EKF covariance from derivatives taken by autograd of the Euler step written here.

    F3: per-step increment dt s (cos th, sin th) with Jacobian J_u and mixed second derivative H_{s th}
    (its bilinear term has variance |H|^2 sigma_s^2 sigma_th^2). F4: heading/speed sub-step (Jacobians in
    state and input, bilinear d_s_prev * d_delta term), then the position sub-step (state Jacobian).
    """
    mean, std, init = random_inputs(formulation, B=1, T=10, seed=3)
    out = rollout(formulation, mean, std, init, dt=DT, variance="ekf")
    L = max(init["length"].item(), 1.0)
    h0 = init["heading0"].item()
    vx0, vy0 = init["vx0"].item(), init["vy0"].item()
    s0 = math.copysign(math.hypot(vx0, vy0), vx0 * math.cos(h0) + vy0 * math.sin(h0) or 1.0)
    P = torch.zeros(4, 4, dtype=F64)  # F3: only the (x, y) block is used
    z = torch.tensor([0.0, 0.0, h0, s0], dtype=F64)
    for k in range(mean.shape[1]):
        u = mean[0, k].clone()
        su = std[0, k]
        if formulation == "F3":
            inc = lambda uu: DT * uu[0] * torch.stack([torch.cos(h0 + uu[1]), torch.sin(h0 + uu[1])])
            Ju = torch.autograd.functional.jacobian(inc, u)
            Hv = torch.stack([torch.autograd.functional.hessian(lambda uu, i=i: inc(uu)[i], u)[0, 1] for i in range(2)])
            Q = Ju @ torch.diag(su**2) @ Ju.T + torch.outer(Hv, Hv) * su[0] ** 2 * su[1] ** 2
            P[:2, :2] = P[:2, :2] + Q
        else:

            def g1(th_s, uu):
                th, s = th_s[0], th_s[1]
                return torch.stack([th + s * torch.tan(uu[1]) / L * DT, s + uu[0] * DT])

            th_s = z[2:].clone()
            Jz, Ju = _jac(g1, th_s, u)
            hess = torch.autograd.functional.hessian(lambda v: g1(v[:2], v[2:])[0], torch.cat([th_s, u]))
            h_sd = hess[1, 3]  # d^2 theta' / d s d delta
            A = torch.eye(4, dtype=F64)
            A[2:, 2:] = Jz
            G = torch.zeros(4, 2, dtype=F64)
            G[2:, :] = Ju
            pss_before = P[3, 3].clone()
            P = A @ P @ A.T + G @ torch.diag(su**2) @ G.T
            P[2, 2] = P[2, 2] + h_sd**2 * pss_before * su[1] ** 2
            z = torch.cat([z[:2], g1(th_s, u)])

            def g2(state):
                return torch.stack(
                    [
                        state[0] + state[3] * torch.cos(state[2]) * DT,
                        state[1] + state[3] * torch.sin(state[2]) * DT,
                        state[2],
                        state[3],
                    ]
                )

            Jp = torch.autograd.functional.jacobian(g2, z)
            P = Jp @ P @ Jp.T
            z = g2(z)
        var = torch.stack([P[0, 0], P[1, 1]]) + POSITION_STD_FLOOR**2
        torch.testing.assert_close(out.std[0, k], torch.sqrt(var), rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(out.rho[0, k], P[0, 1] / torch.sqrt(var[0] * var[1]), rtol=1e-9, atol=1e-12)


def test_result_layout_and_covariance():
    mean, std, init = random_inputs("F4", B=2, T=5)
    out = rollout("F4", mean, std, init, variance="ekf")
    m = out.to_mtr()
    assert m.shape == (2, 5, 7)
    torch.testing.assert_close(m[..., 0:2], out.mu)
    torch.testing.assert_close(m[..., 2:4], out.log_std)
    torch.testing.assert_close(m[..., 4], out.rho)
    torch.testing.assert_close(m[..., 5:7], out.vel)
    cov = out.covariance()
    torch.testing.assert_close(cov[..., 0, 1], out.rho * out.std[..., 0] * out.std[..., 1])
    assert torch.all(torch.linalg.eigvalsh(cov) > 0)

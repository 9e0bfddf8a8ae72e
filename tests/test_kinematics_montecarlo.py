"""Monte Carlo validation of the analytic position Gaussians against the nonlinear Euler model.

Per-step quantities are sampled independently from the given Gaussians (fixed seed), rolled forward with
an Euler implementation written here (independent of the package), and the sample mean, standard
deviation and x-y correlation of the positions are compared with the analytic ones.

Tolerances are stated in Monte Carlo standard errors (SE) with S samples: the sample std has relative SE
1/sqrt(2(S-1)), the sample mean SE sigma/sqrt(S), the sample correlation SE (1 - rho^2)/sqrt(S - 3)
(Gaussian approximations). ``Z`` SEs are allowed; the probability that a correct model fails one of the
~T*2 comparisons is well below 1e-3 at Z = 5.
"""

from __future__ import annotations

import math

import pytest
import torch

from mtr_kinematic.kinematics import POSITION_STD_FLOOR, InitialState, rollout

DT = 0.1
Z = 5.0
S = 40_000
T = 40


def euler_reference(formulation: str, q: torch.Tensor, init: dict, dt: float = DT) -> torch.Tensor:
    """Nonlinear Euler rollout of sampled per-step quantities q (S, T, 2) -> positions (S, T, 2).

    F1 x += vx dt; F2 v += a dt then x += v dt; F3 x += s (cos, sin)(heading0 + th) dt;
    F4 th += s tan(delta)/L dt (speed before its update), s += a dt, x += s (cos th, sin th) dt.
    """
    n = q.shape[0]
    x = torch.zeros(n, dtype=q.dtype)
    y = torch.zeros(n, dtype=q.dtype)
    vx = torch.full_like(x, init["vx0"])
    vy = torch.full_like(x, init["vy0"])
    speed0 = math.hypot(init["vx0"], init["vy0"])
    along = init["vx0"] * math.cos(init["heading0"]) + init["vy0"] * math.sin(init["heading0"])
    s = torch.full_like(x, speed0 if along >= 0 else -speed0)
    th = torch.full_like(x, init["heading0"])
    L = max(init["length"], 1.0)
    out = []
    for k in range(q.shape[1]):
        a, b = q[:, k, 0], q[:, k, 1]
        if formulation == "F1":
            ux, uy = a, b
        elif formulation == "F2":
            vx, vy = vx + a * dt, vy + b * dt
            ux, uy = vx, vy
        elif formulation == "F3":
            h = init["heading0"] + b
            ux, uy = a * torch.cos(h), a * torch.sin(h)
        else:
            th = th + s * torch.tan(b) / L * dt
            s = s + a * dt
            ux, uy = s * torch.cos(th), s * torch.sin(th)
        x, y = x + ux * dt, y + uy * dt
        out.append(torch.stack([x, y], -1))
    return torch.stack(out, 1)


def sample_moments(pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(S, T, 2) samples -> mean (T, 2), std (T, 2) incl. the package's position floor, rho (T)."""
    mean = pos.mean(0)
    d = pos - mean
    var = (d * d).mean(0)
    cov = (d[..., 0] * d[..., 1]).mean(0)
    rho = cov / torch.sqrt(var[:, 0] * var[:, 1])
    floor2 = POSITION_STD_FLOOR**2
    return mean, torch.sqrt(var + floor2), rho


_MC_CACHE: dict = {}


def run_case(formulation, mean, std, init, variance, seed):
    """Analytic rollout and MC moments; the samples of one (case, seed) are shared by every mode."""
    key = (formulation, seed, mean.numpy().tobytes(), std.contiguous().numpy().tobytes(), tuple(init.items()))
    if key not in _MC_CACHE:
        g = torch.Generator().manual_seed(seed)
        q = mean + std * torch.randn(S, *mean.shape, generator=g, dtype=torch.float64)
        _MC_CACHE[key] = sample_moments(euler_reference(formulation, q, init))
    mc_mean, mc_std, mc_rho = _MC_CACHE[key]
    out = rollout(formulation, mean[None], std[None], InitialState(**init), dt=DT, variance=variance)
    return out, mc_mean, mc_std, mc_rho


t = torch.arange(T, dtype=torch.float64)
INIT = dict(vx0=8.0, vy0=1.5, heading0=0.1, length=4.5)
EXACT_CASES = {
    # F1: time-varying velocity, different stds per axis and step
    "F1": (
        torch.stack([8 + 2 * torch.sin(t / 6), 1.0 - 0.05 * t], -1),
        torch.stack([0.3 + 0.2 * torch.cos(t / 5) ** 2, 0.5 + 0.01 * t], -1),
    ),
    "F2": (torch.stack([0.5 * torch.sin(t / 7), -0.2 + 0.0 * t], -1), torch.stack([0.4 + 0.0 * t, 0.8 - 0.01 * t], -1)),
}


@pytest.mark.parametrize(
    "formulation,variance",
    [("F1", "paper"), ("F1", "independent"), ("F1", "ekf"), ("F2", "ekf")],
)
def test_exact_modes_agree_with_monte_carlo(formulation, variance):
    mean, std = EXACT_CASES[formulation]
    out, mc_mean, mc_std, mc_rho = run_case(formulation, mean, std, INIT, variance, seed=1)
    mu, sd, rho = out.mu[0], out.std[0], out.rho[0]
    se_mean = sd / math.sqrt(S)
    assert torch.all((mu - mc_mean).abs() <= Z * se_mean), (mu - mc_mean).abs().max()
    rel_se_std = 1.0 / math.sqrt(2 * (S - 1))
    assert torch.all((sd / mc_std - 1).abs() <= Z * rel_se_std), (sd / mc_std - 1).abs().max()
    se_rho = (1 - rho**2) / math.sqrt(S - 3)
    assert torch.all((rho - mc_rho).abs() <= Z * se_rho)


@pytest.mark.parametrize("variance", ["paper", "independent"])
def test_f2_printed_quadrature_underestimates(variance):
    """F2's printed quadrature drops the correlation of integrated velocities: it must be far below MC."""
    mean, std = EXACT_CASES["F2"]
    out, _, mc_std, _ = run_case("F2", mean, std, INIT, variance, seed=1)
    ratio = out.std[0, -1] / mc_std[-1]
    # the exact ratio for constant sigma_a is sqrt(sum j^2 / sum_i (k-i+1)^2 ...) ~ sqrt(3/k) at large k
    assert torch.all(ratio < 0.5), ratio


F34_CASES = {
    # F3: speed with a ripple, heading sweeping through a 0.8 rad turn
    "F3": (torch.stack([8 + 2 * torch.sin(t / 10), 0.8 * t / T], -1), (0.5, 0.05)),
    # F4: oscillating acceleration, steady left steer
    "F4": (torch.stack([0.5 * torch.sin(t / 8), 0.05 + 0.0 * t], -1), (0.5, 0.05)),
}


@pytest.mark.parametrize("formulation", ["F3", "F4"])
@pytest.mark.parametrize("sigma_angle", [0.02, 0.05])
def test_ekf_within_three_percent(formulation, sigma_angle):
    mean, (sigma_lin, _) = F34_CASES[formulation]
    std = torch.tensor([sigma_lin, sigma_angle], dtype=torch.float64).expand(T, 2)
    out, mc_mean, mc_std, mc_rho = run_case(formulation, mean, std, INIT, "ekf", seed=3)
    rel = (out.std[0] / mc_std - 1).abs()
    # 3 % model tolerance on top of the MC error
    assert rel.max() <= 0.03 + Z / math.sqrt(2 * (S - 1)), rel.max()
    rho = out.rho[0]
    assert (rho - mc_rho).abs().max() <= 0.03 + Z / math.sqrt(S), (rho - mc_rho).abs().max()
    # mean: the first-order mean ignores E[cos] = cos(mu) exp(-sigma^2 / 2); bound that bias loosely
    err = (out.mu[0] - mc_mean).norm(dim=-1)
    assert err.max() <= 0.01 * out.mu[0].norm(dim=-1).max() + Z * out.std[0].max() / math.sqrt(S)


@pytest.mark.parametrize("formulation", ["F3", "F4"])
def test_paper_mode_gap_is_measured_and_bounded(formulation, capsys):
    """The printed equations on F3/F4: measure the std / rho gap to MC, bound it, and print it.

    F3: the printed sigma_x, sigma_y equal the ekf ones (small gap), only rho is dropped.
    F4: sigma_s accumulated linearly and heading errors treated as independent across steps; it
    underestimates the cross-track sigma substantially (see docs/kinematics.md for the 8 s numbers).
    """
    mean, sig = F34_CASES[formulation]
    std = torch.tensor(sig, dtype=torch.float64).expand(T, 2)
    out, _, mc_std, mc_rho = run_case(formulation, mean, std, INIT, "paper", seed=3)
    ekf = rollout(formulation, mean[None], std[None], InitialState(**INIT), dt=DT, variance="ekf")
    gap = out.std[0] / mc_std - 1
    ekf_gap = ekf.std[0] / mc_std - 1
    with capsys.disabled():
        print(
            f"\n[{formulation} paper vs MC, T={T}] std gap at {T * DT:.1f}s: x {gap[-1, 0]:+.3f} y {gap[-1, 1]:+.3f}; "
            f"max |gap| {gap.abs().max():.3f}; ekf max |gap| {ekf_gap.abs().max():.3f}; "
            f"MC rho at end {mc_rho[-1]:+.3f} (paper: 0)"
        )
    assert torch.all(out.rho == 0)
    if formulation == "F3":
        assert gap.abs().max() <= 0.03 + Z / math.sqrt(2 * (S - 1))
    else:
        assert gap.abs().max() <= 0.75  # measured ~0.6 here (T = 40)
        assert gap[-1].min() < -0.2  # the paper's F4 is over-confident across track
        assert ekf_gap.abs().max() < gap.abs().max() / 5


@pytest.mark.slow
@pytest.mark.parametrize("formulation", ["F3", "F4"])
def test_ekf_full_horizon_monte_carlo(formulation):
    """Full 8 s horizon (T = 80) with 100k samples."""
    global_t = torch.arange(80, dtype=torch.float64)
    mean = (
        torch.stack([8 + 2 * torch.sin(global_t / 10), 0.8 * global_t / 80], -1)
        if formulation == "F3"
        else torch.stack([0.5 * torch.sin(global_t / 8), 0.05 + 0.0 * global_t], -1)
    )
    std = torch.tensor([0.5, 0.05], dtype=torch.float64).expand(80, 2)
    g = torch.Generator().manual_seed(5)
    n = 100_000
    q = mean + std * torch.randn(n, 80, 2, generator=g, dtype=torch.float64)
    _, mc_std, mc_rho = sample_moments(euler_reference(formulation, q, INIT))
    out = rollout(formulation, mean[None], std[None], InitialState(**INIT), dt=DT, variance="ekf")
    assert (out.std[0] / mc_std - 1).abs().max() <= 0.03 + Z / math.sqrt(2 * n)
    assert (out.rho[0] - mc_rho).abs().max() <= 0.03 + Z / math.sqrt(n)

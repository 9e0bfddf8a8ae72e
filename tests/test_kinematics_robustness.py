"""Gradients (gradcheck), causality, extreme inputs (hypothesis), raw-output mapping, validation, dtypes."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mtr_kinematic.kinematics import (
    ANGLE_STD_MAX,
    DEFAULT_STEER_BOUND,
    FORMULATIONS,
    HEADING_BOUND,
    LEARNED_LOG_STD_RANGE,
    LEARNED_RHO_LIMIT,
    MAX_ACCEL,
    MAX_SPEED,
    MIN_LENGTH,
    PROPAGATING_MODES,
    STD_FLOOR,
    STD_MAX,
    VARIANCE_MODES,
    decode_actions,
    decode_raw,
    num_raw_channels,
    rollout,
)

F64 = torch.float64


def _inputs(formulation, B=2, T=4, seed=0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    mean = torch.randn(B, T, 2, generator=g, dtype=dtype)
    if formulation in ("F3", "F4"):
        mean[..., 0] += 5.0
        mean[..., 1] *= 0.3
    std = 0.1 + torch.rand(B, T, 2, generator=g, dtype=dtype)
    log_std = 0.3 * torch.randn(B, T, 2, generator=g, dtype=dtype)
    rho = 0.3 * torch.tanh(torch.randn(B, T, generator=g, dtype=dtype))
    init = dict(
        vx0=4.0 + torch.rand(B, generator=g, dtype=dtype),
        vy0=torch.randn(B, generator=g, dtype=dtype),
        heading0=0.2 * torch.randn(B, generator=g, dtype=dtype),
        length=2.0 + torch.rand(B, generator=g, dtype=dtype),
    )
    return mean, std, (log_std, rho), init


@pytest.mark.parametrize("formulation", FORMULATIONS)
@pytest.mark.parametrize("variance", VARIANCE_MODES)
def test_gradcheck_rollout(formulation, variance):
    mean, std, (log_std, rho), init = _inputs(formulation)
    leaves = [
        mean.requires_grad_(),
        init["vx0"].requires_grad_(),
        init["vy0"].requires_grad_(),
        init["heading0"].requires_grad_(),
        init["length"].requires_grad_(),
    ]
    if variance in PROPAGATING_MODES:
        leaves.append(std.requires_grad_())
    if variance == "learnable":
        leaves += [log_std.requires_grad_(), rho.requires_grad_()]

    def fn(m, vx0, vy0, h0, L, *extra):
        s = extra[0] if variance in PROPAGATING_MODES else None
        learned = (extra[0], extra[1]) if variance == "learnable" else None
        ini = dict(vx0=vx0, vy0=vy0, heading0=h0, length=L)
        return rollout(formulation, m, s, ini, variance=variance, learned=learned).to_mtr()

    assert torch.autograd.gradcheck(fn, tuple(leaves), eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("formulation", FORMULATIONS)
@pytest.mark.parametrize("variance", VARIANCE_MODES)
def test_gradcheck_decode_raw(formulation, variance):
    P = num_raw_channels(formulation, variance)
    g = torch.Generator().manual_seed(1)
    raw = (0.5 * torch.randn(2, 4, P, generator=g, dtype=F64)).requires_grad_()
    init = dict(vx0=torch.tensor([5.0, 3.0], dtype=F64), vy0=torch.tensor([0.5, -0.2], dtype=F64))
    fn = lambda r: decode_raw(formulation, variance, r, init).to_mtr()
    assert torch.autograd.gradcheck(fn, (raw,), eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("formulation", FORMULATIONS)
@pytest.mark.parametrize("variance", VARIANCE_MODES)
def test_causality(formulation, variance):
    """d output[t] / d raw[t'] == 0 exactly for t' > t (and non-zero somewhere for t' <= t)."""
    T = 6
    P = num_raw_channels(formulation, variance)
    raw = 0.5 * torch.randn(1, T, P, generator=torch.Generator().manual_seed(2), dtype=F64)
    init = dict(vx0=5.0, vy0=0.5, length=3.0)
    jac = torch.autograd.functional.jacobian(lambda r: decode_raw(formulation, variance, r, init).to_mtr(), raw)
    jac = jac[0, :, :, 0]  # (T_out, 7, T_in, P)
    for t in range(T):
        assert torch.all(jac[t, :, t + 1 :] == 0), (t, jac[t, :, t + 1 :].abs().max())
        assert jac[t, :, : t + 1].abs().max() > 0


finite32 = st.floats(allow_nan=False, allow_infinity=False, width=32)  # every finite float32
extreme32 = st.one_of(finite32, st.sampled_from([0.0, -0.0, 1e-30, -1e-30, 1e30, -1e30, 3e38, -3e38, 50.0, -50.0]))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    formulation=st.sampled_from(FORMULATIONS),
    variance=st.sampled_from(VARIANCE_MODES),
    values=st.lists(extreme32, min_size=5, max_size=5),
    speed=st.sampled_from([0.0, 1e-6, 60.0, -60.0, 1e6]),
    length=st.sampled_from([0.0, 1e-9, 0.3, 4.5, 1e6]),
    dtype=st.sampled_from([torch.float32, torch.float64]),
)
def test_fuzz_decode_raw_finite_outputs_and_gradients(formulation, variance, values, speed, length, dtype):
    """Any finite raw output (incl. +-3e38), speed 0 / 60 m/s / huge, tiny and huge lengths."""
    P = num_raw_channels(formulation, variance)
    T = 8
    base = torch.tensor(values, dtype=dtype)[:P]
    raw = base.expand(2, T, P).clone()
    raw[1] = raw[1].flip(-1) if P > 1 else raw[1]
    raw.requires_grad_()
    init = dict(
        vx0=torch.tensor([speed, 0.0], dtype=dtype),
        vy0=torch.tensor([0.0, speed], dtype=dtype),
        heading0=torch.tensor([0.0, 1.0], dtype=dtype),
        length=torch.tensor([length, length], dtype=dtype),
    )
    out = decode_raw(formulation, variance, raw, init).to_mtr()
    assert out.dtype == dtype
    assert torch.isfinite(out).all()
    assert (out[..., 4].abs() < 1).all()
    out.sum().backward()
    assert torch.isfinite(raw.grad).all()


@settings(max_examples=40, deadline=None)
@given(
    formulation=st.sampled_from(FORMULATIONS),
    variance=st.sampled_from(PROPAGATING_MODES),
    speed=st.sampled_from([0.0, 60.0]),
    steer_sign=st.sampled_from([-1.0, 1.0]),
    std_level=st.sampled_from(["floor", "huge"]),
    length=st.sampled_from([1e-6, MIN_LENGTH, 4.5]),
)
def test_fuzz_rollout_at_the_bounds(formulation, variance, speed, steer_sign, std_level, length):
    """Direct rollout at the decoded bounds: steering at +-DEFAULT_STEER_BOUND, std at STD_FLOOR or the ceilings."""
    T = 80
    mean = torch.zeros(1, T, 2)
    if formulation == "F4":
        mean[..., 0] = MAX_ACCEL
        mean[..., 1] = steer_sign * DEFAULT_STEER_BOUND
    elif formulation == "F3":
        mean[..., 0] = speed
        mean[..., 1] = steer_sign * HEADING_BOUND
    else:
        mean[..., 0] = speed
    if std_level == "floor":
        std = torch.full_like(mean, STD_FLOOR)
    else:
        std = torch.tensor([STD_MAX, ANGLE_STD_MAX if formulation in ("F3", "F4") else STD_MAX]).expand_as(mean).clone()
    mean.requires_grad_()
    std.requires_grad_()
    out = rollout(formulation, mean, std, dict(vx0=speed, vy0=0.0, length=length), variance=variance).to_mtr()
    assert torch.isfinite(out).all()
    out.sum().backward()
    assert torch.isfinite(mean.grad).all() and torch.isfinite(std.grad).all()


def test_decoded_quantities_respect_their_bounds():
    raw = torch.tensor([-1e30, -5.0, 0.0, 5.0, 1e30]).view(5, 1, 1).expand(5, 1, 4)
    for formulation in FORMULATIONS:
        mean, std, learned = decode_actions(formulation, "paper", raw)
        assert learned is None
        lin_bound = MAX_ACCEL if formulation in ("F2", "F4") else MAX_SPEED
        assert mean[..., 0].abs().max() <= lin_bound
        assert (std >= STD_FLOOR).all() and (std[..., 0] <= STD_MAX).all()
        if formulation in ("F3", "F4"):
            assert (std[..., 1] <= ANGLE_STD_MAX).all()
    mean, _, _ = decode_actions("F4", "paper", raw)
    steer = mean[..., 1]
    assert steer.abs().max() <= DEFAULT_STEER_BOUND and steer.max() > 0.99 * DEFAULT_STEER_BOUND
    assert mean[2, 0, 1] == 0  # tanh(0)
    # softplus + floor
    _, std, _ = decode_actions("F1", "ekf", torch.zeros(1, 1, 4))
    torch.testing.assert_close(std, torch.full_like(std, math.log(2.0) + STD_FLOOR))
    raw5 = torch.tensor([0.0, 0.0, -9.0, 9.0, 3.0]).view(1, 1, 5)
    mean, std, (log_std, rho) = decode_actions("F4", "learnable", raw5)
    assert std is None
    torch.testing.assert_close(log_std, torch.tensor(LEARNED_LOG_STD_RANGE).view(1, 1, 2))
    assert rho.item() == LEARNED_RHO_LIMIT


def test_num_raw_channels():
    for f in FORMULATIONS:
        assert [num_raw_channels(f, v) for v in VARIANCE_MODES] == [4, 4, 4, 2, 5]


def test_validation_errors_name_the_allowed_values():
    mean = torch.zeros(1, 3, 2)
    with pytest.raises(ValueError, match="F1, F2, F3, F4"):
        rollout("F5", mean, mean, dict(vx0=0.0, vy0=0.0))
    with pytest.raises(ValueError, match="paper, independent, ekf, uniform, learnable"):
        rollout("F1", mean, mean, dict(vx0=0.0, vy0=0.0), variance="exact")
    with pytest.raises(ValueError, match=r"\(\.\.\., T, 2\)"):
        rollout("F1", torch.zeros(1, 3, 3), None, dict(vx0=0.0, vy0=0.0), variance="uniform")
    with pytest.raises(ValueError, match="pass std"):
        rollout("F1", mean, None, dict(vx0=0.0, vy0=0.0), variance="ekf")
    with pytest.raises(ValueError, match="learned="):
        rollout("F1", mean, None, dict(vx0=0.0, vy0=0.0), variance="learnable")
    with pytest.raises(ValueError, match="allowed keys"):
        rollout("F1", mean, mean, dict(vx0=0.0, vy=0.0))
    with pytest.raises(ValueError, match="init.vx0"):
        rollout("F1", mean, mean, dict(vx0=torch.zeros(4), vy0=0.0))
    with pytest.raises(ValueError, match="dt must be"):
        rollout("F1", mean, mean, dict(vx0=0.0, vy0=0.0), dt=0.0)
    with pytest.raises(ValueError, match=r"\(\.\.\., T, 4\)"):
        decode_raw("F4", "paper", torch.zeros(1, 3, 5), dict(vx0=0.0, vy0=0.0))
    with pytest.raises(ValueError, match="steer_bound"):
        decode_raw("F4", "paper", torch.zeros(1, 3, 4), dict(vx0=0.0, vy0=0.0), steer_bound=2.0)
    with pytest.raises(ValueError, match="F1, F2, F3, F4"):
        num_raw_channels("f1", "paper")


@pytest.mark.parametrize("variance", VARIANCE_MODES)
def test_float32_matches_float64_and_dtype_follows(variance):
    for formulation in FORMULATIONS:
        mean, std, learned, init = _inputs(formulation, B=3, T=80, seed=5)
        a = rollout(formulation, mean, std, init, variance=variance, learned=learned).to_mtr()
        f32 = lambda x: x.float()
        b = rollout(
            formulation,
            f32(mean),
            f32(std),
            {k: f32(v) for k, v in init.items()},
            variance=variance,
            learned=tuple(map(f32, learned)),
        ).to_mtr()
        assert b.dtype == torch.float32
        torch.testing.assert_close(b.double(), a, rtol=2e-4, atol=2e-4)


def test_batch_shapes_are_free_and_init_broadcasts():
    mean = torch.randn(2, 3, 7, 2)
    std = torch.rand(2, 3, 7, 2)
    out = rollout("F4", mean, std, dict(vx0=torch.ones(2, 1), vy0=0.0, length=torch.full((2, 3), 4.0)), variance="ekf")
    assert out.mu.shape == (2, 3, 7, 2) and out.rho.shape == (2, 3, 7) and out.to_mtr().shape == (2, 3, 7, 7)
    flat = rollout(
        "F4", mean.view(6, 7, 2), std.view(6, 7, 2), dict(vx0=torch.ones(6), vy0=0.0, length=4.0), variance="ekf"
    )
    torch.testing.assert_close(flat.to_mtr(), out.to_mtr().view(6, 7, 7))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    for formulation in FORMULATIONS:
        for variance in VARIANCE_MODES:
            P = num_raw_channels(formulation, variance)
            raw = torch.randn(4, 80, P)
            init = dict(vx0=torch.full((4,), 6.0), vy0=torch.zeros(4), length=torch.full((4,), 4.0))
            a = decode_raw(formulation, variance, raw, init).to_mtr()
            b = decode_raw(formulation, variance, raw.cuda(), {k: v.cuda() for k, v in init.items()}).to_mtr()
            assert b.device.type == "cuda"
            torch.testing.assert_close(b.cpu(), a, rtol=1e-4, atol=1e-4)


def test_lagrange_bound_of_the_trig_linearisation_holds_empirically():
    """|f(mu + sigma eps) - T_f| <= sigma^2 eps^2 / 2 for f = sin, cos (the paper's error bound), and the
    resulting F3 position error of the linearised rollout is at most dt sum_j |s_j| sigma_j^2 eps_j^2 / 2."""
    g = torch.Generator().manual_seed(11)
    n = 200_000
    mu = (torch.rand(n, generator=g, dtype=F64) - 0.5) * 4 * math.pi
    sigma = torch.rand(n, generator=g, dtype=F64) * 0.5
    eps = torch.randn(n, generator=g, dtype=F64)
    theta = mu + sigma * eps
    t_cos = torch.cos(mu) - torch.sin(mu) * (theta - mu)
    t_sin = torch.sin(mu) + torch.cos(mu) * (theta - mu)
    bound = sigma**2 * eps**2 / 2
    assert torch.all((torch.cos(theta) - t_cos).abs() <= bound + 1e-15)
    assert torch.all((torch.sin(theta) - t_sin).abs() <= bound + 1e-15)
    # the bound is tight to within the cos/sin factor: the worst case reaches > 90 % of it
    ratio = (torch.cos(theta) - t_cos).abs() / bound.clamp_min(1e-300)
    assert ratio[(sigma * eps.abs() < 0.05) & (torch.cos(mu).abs() > 0.999)].max() > 0.9
    # F3 positions: nonlinear vs linearised Euler rollouts of the same samples
    T, dt, S = 40, 0.1, 5000
    s = 8.0 + torch.randn(S, T, generator=g, dtype=F64)
    mth = torch.linspace(0, 1.2, T, dtype=F64)
    sth = torch.full((T,), 0.2, dtype=F64)
    e = torch.randn(S, T, generator=g, dtype=F64)
    th = mth + sth * e
    x_nl = torch.cumsum(s * torch.cos(th), -1) * dt
    x_lin = torch.cumsum(s * (torch.cos(mth) - torch.sin(mth) * (th - mth)), -1) * dt
    accumulated = torch.cumsum(s.abs() * sth**2 * e**2 / 2, -1) * dt
    assert torch.all((x_nl - x_lin).abs() <= accumulated + 1e-12)

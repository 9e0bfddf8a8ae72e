"""Inverse kinematics: rollout(inverse(x)) == x where a formulation can represent x; gaps; bounds."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mtr_kinematic.kinematics import DEFAULT_STEER_BOUND, FORMULATIONS, MAX_ACCEL, InitialState, inverse, rollout
from mtr_kinematic.kinematics.inverse import fill_invalid

F64 = torch.float64
DT = 0.1


def _roll(formulation, actions, init):
    return rollout(formulation, actions, None, init, dt=DT, variance="uniform").mu


def _representable(formulation: str, B: int, T: int, seed: int):
    """Random per-step quantities inside the decoder's bounds and a random initial state (float64)."""
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(B, T, 2, generator=g, dtype=F64)
    init = InitialState(
        vx0=2.0 + 10.0 * torch.rand(B, generator=g, dtype=F64),
        vy0=0.5 * torch.randn(B, generator=g, dtype=F64),
        heading0=0.5 * torch.randn(B, generator=g, dtype=F64),
        length=1.0 + 4.0 * torch.rand(B, generator=g, dtype=F64),
    )
    if formulation == "F1":
        actions = 8.0 * u
    elif formulation == "F2":
        actions = torch.clamp(3.0 * u, -0.9 * MAX_ACCEL, 0.9 * MAX_ACCEL)
    elif formulation == "F3":
        actions = torch.stack([6.0 + 3.0 * u[..., 0], 0.4 * u[..., 1]], -1)
    else:  # F4: bounded steering; the speed stays away from 0 where it steers
        actions = torch.stack([0.8 * u[..., 0], 0.9 * DEFAULT_STEER_BOUND * torch.tanh(u[..., 1])], -1)
    return actions, init


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_round_trip_is_exact_for_representable_trajectories(formulation):
    actions, init = _representable(formulation, B=32, T=80, seed=1)
    x = _roll(formulation, actions, init)
    fit = inverse(formulation, x, init, dt=DT)
    torch.testing.assert_close(_roll(formulation, fit.actions, init), x, rtol=0, atol=1e-9)
    torch.testing.assert_close(fit.mu, x, rtol=0, atol=1e-9)
    assert fit.error.max() < 1e-9 and not fit.bound.any()
    if formulation != "F3":  # F1, F2, F4 quantities are identifiable (F3's heading is only defined mod pi)
        torch.testing.assert_close(fit.actions, actions, rtol=0, atol=1e-8)
    else:  # the same velocities: speed * (cos, sin) of the absolute heading
        h0 = init.heading0[:, None]
        v_fit = fit.actions[..., 0:1] * torch.stack(
            [torch.cos(h0 + fit.actions[..., 1]), torch.sin(h0 + fit.actions[..., 1])], -1
        )
        v_true = actions[..., 0:1] * torch.stack([torch.cos(h0 + actions[..., 1]), torch.sin(h0 + actions[..., 1])], -1)
        torch.testing.assert_close(v_fit, v_true, rtol=0, atol=1e-9)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    formulation=st.sampled_from(FORMULATIONS),
    T=st.integers(1, 40),
    B=st.integers(1, 4),
    seed=st.integers(0, 2**31 - 1),
    scale=st.floats(0.05, 2.0),
)
def test_round_trip_property(formulation, T, B, seed, scale):
    actions, init = _representable(formulation, B=B, T=T, seed=seed)
    if formulation in ("F1", "F2"):
        actions = actions * scale
    x = _roll(formulation, actions, init)
    fit = inverse(formulation, x, init, dt=DT)
    assert fit.actions.shape == x.shape and fit.error.shape == x.shape[:-1]
    assert (_roll(formulation, fit.actions, init) - x).abs().max() < 1e-9


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(formulation=st.sampled_from(FORMULATIONS), seed=st.integers(0, 2**31 - 1))
def test_any_trajectory_f1_f3_exact_f2_f4_first_step_never_worse_than_coasting(formulation, seed):
    """Arbitrary (not necessarily representable) random walks: F1 and F3 are exact; every fit's first
    step is no farther from the target than coasting (the zero action, inside the bounds) would put it: the step is
    the best bounded one. (Not "than the origin": a bounded F2 / F4 step cannot always cancel the initial velocity;
    2 and 59 of 3,000 seeds' batches are farther than the origin.)"""
    g = torch.Generator().manual_seed(seed)
    x = torch.cumsum(torch.randn(3, 30, 2, generator=g, dtype=F64), dim=-2)
    init = InitialState(
        vx0=torch.randn(3, generator=g, dtype=F64),
        vy0=torch.randn(3, generator=g, dtype=F64),
        heading0=torch.zeros(3, dtype=F64),
        length=torch.full((3,), 4.0, dtype=F64),
    )
    fit = inverse(formulation, x, init, dt=DT)
    assert torch.isfinite(fit.actions).all() and torch.isfinite(fit.mu).all()
    if formulation in ("F1", "F3"):
        assert fit.error.max() < 1e-9
    coast = _roll(formulation, torch.zeros_like(x), init)[:, 0]
    assert (fit.error[:, 0] <= (coast - x[:, 0]).norm(dim=-1) + 1e-9).all()


def test_batch_axes_and_float32():
    actions, init = _representable("F4", B=6, T=20, seed=3)
    x = _roll("F4", actions, init).reshape(2, 3, 20, 2)
    init2 = InitialState(**{k: getattr(init, k).reshape(2, 3) for k in ("vx0", "vy0", "heading0", "length")})
    fit = inverse("F4", x, init2, dt=DT)
    assert fit.actions.shape == (2, 3, 20, 2) and fit.bound.shape == (2, 3, 20, 2) and fit.reverse.shape == (2, 3, 20)
    fit32 = inverse(
        "F4", x.float(), InitialState(**{k: getattr(init2, k).float() for k in ("vx0", "vy0", "heading0", "length")})
    )
    assert fit32.actions.dtype == torch.float32 and fit32.error.max() < 1e-3


# ------------------------------------------------------------------------------------- invalid steps


def test_fill_invalid_interpolates_gaps_late_starts_and_extends_the_end():
    x = torch.tensor([[[9, 9], [2, 0], [9, 9], [4, 2], [9, 9], [9, 9]]], dtype=F64)  # junk at invalid steps
    valid = torch.tensor([[False, True, False, True, False, False]])
    filled = fill_invalid(x, valid, torch.zeros(1, 2, dtype=F64), DT)
    # step 0 between the origin (time 0) and step 1; step 2 midway; steps 4, 5 at the last interval's velocity
    expect = torch.tensor([[[1, 0], [2, 0], [3, 1], [4, 2], [5, 3], [6, 4]]], dtype=F64)
    torch.testing.assert_close(filled, expect)
    none = fill_invalid(x, torch.zeros(1, 6, dtype=torch.bool), torch.tensor([[2.0, -1.0]], dtype=F64), DT)
    torch.testing.assert_close(none[0, :, 0], 2.0 * DT * torch.arange(1, 7, dtype=F64))


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_gaps_and_late_starts_are_fitted_at_the_valid_steps(formulation):
    g = torch.Generator().manual_seed(7)
    actions, init = _representable(formulation, B=8, T=60, seed=5)
    x = _roll(formulation, actions, init)
    valid = torch.rand(8, 60, generator=g) > 0.3
    valid[:, :5] = False  # a late start
    valid[0] = False  # no valid step at all
    junk = torch.where(valid[..., None], x, torch.full_like(x, 1e6))
    fit = inverse(formulation, junk, init, dt=DT, valid=valid)
    assert torch.isfinite(fit.mu).all()
    torch.testing.assert_close(fit.target[valid], x[valid], rtol=0, atol=0)
    err = fit.error[valid]
    if formulation in ("F1", "F3", "F2"):  # chords between valid points: F1/F3 exact, F2 within its bound here
        assert err.max() < 1e-9
    else:  # the bicycle cannot always take the chords' corners: a residual only after a bound bound
        assert (err < 1e-9).float().mean() > 0.9
        bound_so_far = torch.cummax(fit.bound.any(-1).int(), dim=-1).values.bool()
        assert bound_so_far[valid][err > 1e-9].all()
    # a row with no valid step is the constant-velocity extrapolation of the initial velocity
    k = torch.arange(1, 61, dtype=F64)[:, None]
    torch.testing.assert_close(fit.target[0], k * DT * torch.stack([init.vx0[0], init.vy0[0]]))


# ---------------------------------------------------------------------------------------------- bounds


def _too_tight_turn(T: int = 80, start: int = 20, steer: float = 1.2, speed: float = 8.0, length: float = 4.0):
    acts = torch.zeros(1, T, 2, dtype=F64)
    acts[:, start:, 1] = steer
    init = InitialState(
        vx0=torch.tensor([speed], dtype=F64),
        vy0=torch.zeros(1, dtype=F64),
        heading0=torch.zeros(1, dtype=F64),
        length=torch.tensor([length], dtype=F64),
    )
    return acts, init


def test_f4_steering_bound_binds_and_the_residual_stays_bounded():
    acts, init = _too_tight_turn()
    x = _roll("F4", acts, init)  # a circle of radius L / tan(1.2) = 1.56 m: tighter than the bound allows (4 m)
    fit = inverse("F4", x, init, dt=DT)
    assert fit.error[0, :20].max() < 1e-9  # exact until the turn
    hit = fit.bound[0, :, 1]
    assert hit[20] and not hit[:20].any() and hit.float().mean() > 0.5
    assert fit.actions[..., 1].abs().max() <= DEFAULT_STEER_BOUND + 1e-12
    # each greedy step lands no farther from its target than the previous fitted position was
    prev = torch.cat([torch.zeros(1, 1, 2, dtype=F64), fit.mu[:, :-1]], dim=1)
    no_accel_hit = ~fit.bound[0, :, 0]
    assert (fit.error[0][no_accel_hit] <= (x - prev).norm(dim=-1)[0][no_accel_hit] + 1e-9).all()
    # and the residual never exceeds the two circles' diameters (the fit keeps turning at the bound)
    r_true, r_min = 4.0 / math.tan(1.2), 4.0 / math.tan(DEFAULT_STEER_BOUND)
    assert fit.error.max() < 2.0 * (r_true + r_min)
    # a larger steering bound represents the same turn exactly
    assert inverse("F4", x, init, dt=DT, steer_bound=1.3).error.max() < 1e-9


def test_f4_cannot_turn_on_the_spot():
    """A pedestrian standing, then walking off sideways: the bicycle (heading 0, speed 0) cannot turn."""
    T = 30
    x = torch.zeros(1, T, 2, dtype=F64)
    x[0, 10:, 1] = 1.4 * DT * torch.arange(1, T - 9, dtype=F64)
    init = InitialState(vx0=torch.zeros(1, dtype=F64), vy0=torch.zeros(1, dtype=F64), length=torch.ones(1, dtype=F64))
    f4 = inverse("F4", x, init, dt=DT)
    assert f4.bound[0, 10, 1] and f4.error[0, -1] > 0.5
    assert inverse("F3", x, init, dt=DT).error.max() < 1e-12 and inverse("F2", x, init, dt=DT).error.max() < 1e-12


def test_reversing_is_a_negative_speed():
    T = 20
    x = torch.zeros(1, T, 2, dtype=F64)
    x[0, :, 0] = -3.0 * DT * torch.arange(1, T + 1, dtype=F64)  # backing up along heading 0
    init = InitialState(vx0=torch.tensor([-3.0], dtype=F64), vy0=torch.zeros(1, dtype=F64))
    for formulation in ("F3", "F4"):
        fit = inverse(formulation, x, init, dt=DT)
        assert fit.error.max() < 1e-12 and fit.reverse.all()
        torch.testing.assert_close(fit.actions[0, :, 1], torch.zeros(T, dtype=F64))  # no heading change
    assert not inverse("F3", -x, init, dt=DT).reverse.any()  # driving forward


def test_f2_acceleration_bound_binds_then_recovers():
    T = 40
    x = torch.zeros(1, T, 2, dtype=F64)
    x[0, :, 0] = 10.0 * DT * torch.arange(1, T + 1, dtype=F64)
    x[0, 10:, 1] = 1.0  # a 1 m lateral jump: 100 m/s^2 in one step
    init = InitialState(vx0=torch.tensor([10.0], dtype=F64), vy0=torch.zeros(1, dtype=F64))
    fit = inverse("F2", x, init, dt=DT)
    assert fit.bound[0, 10, 1] and fit.actions.abs().max() <= MAX_ACCEL
    assert fit.error[0, :10].max() < 1e-12 and fit.error[0, -1] < 1e-9


def test_errors_name_the_argument():
    x = torch.zeros(2, 5, 2)
    with pytest.raises(ValueError, match="unknown kinematic formulation 'F5'"):
        inverse("F5", x, {"vx0": 0.0, "vy0": 0.0})
    with pytest.raises(ValueError, match=r"positions must have shape \(\.\.\., T, 2\)"):
        inverse("F1", torch.zeros(2, 5, 3), {"vx0": 0.0, "vy0": 0.0})
    with pytest.raises(ValueError, match=r"valid must have shape \(2, 5\)"):
        inverse("F1", x, {"vx0": 0.0, "vy0": 0.0}, valid=torch.ones(2, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="steer_bound must be in"):
        inverse("F4", x, {"vx0": 0.0, "vy0": 0.0}, steer_bound=2.0)

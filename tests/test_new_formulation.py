"""A new formulation is one class: defined here alone, registered, then taken through the whole package.

``BodyAcceleration`` ("BA"): the head predicts the acceleration of every step in the frame of the initial
heading (along, across; m/s^2), integrated from the initial velocity. It is linear, so its ``ekf``
position covariance is exact and has a non-zero x-y correlation whenever the heading is not axis-aligned:
a Monte Carlo check can fail in every entry of the covariance.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from torch import Tensor

from mtr_kinematic import backbone, kinematics
from mtr_kinematic.config import load_config
from mtr_kinematic.heads.config import KinematicsConfigError, parse_kinematics_config
from mtr_kinematic.kinematics import MAX_ACCEL, Fit, Formulation, InitialState
from mtr_kinematic.kinematics.state import TensorInit
from mtr_kinematic.kinematics.steps import MeanPath, Moments, integrate, path_from_velocity, shift_right
from mtr_kinematic.testing import make_random_batch, write_random_intention_points

REPO = Path(__file__).resolve().parents[1]
DT = 0.1


def _rotate(a: Tensor, heading: Tensor) -> Tensor:
    """``a`` (..., T, 2) in the frame of ``heading`` (...) -> agent frame."""
    c, s = torch.cos(heading)[..., None], torch.sin(heading)[..., None]
    return torch.stack([c * a[..., 0] - s * a[..., 1], s * a[..., 0] + c * a[..., 1]], dim=-1)


class BodyAcceleration(Formulation):
    name = "BA"
    quantities = ("along [m/s^2]", "across [m/s^2]")
    kinds = ("accel", "accel")
    needs = ("velocity", "heading")
    variances = ("ekf",)

    def mean_path(self, mean: Tensor, init: TensorInit, dt: float) -> MeanPath:
        v0 = torch.stack([init.vx0, init.vy0], dim=-1)
        return path_from_velocity(v0.unsqueeze(-2) + integrate(_rotate(mean, init.heading0), dt), dt)

    def position_moments(self, variance: str, std: Tensor, path: MeanPath, init: TensorInit, dt: float) -> Moments:
        c, s = torch.cos(init.heading0)[..., None], torch.sin(init.heading0)[..., None]
        va, vc = (std[..., 0] * dt) ** 2, (std[..., 1] * dt) ** 2  # per-step velocity noise, body frame
        w = {"xx": c * c * va + s * s * vc, "yy": s * s * va + c * c * vc, "xy": c * s * (va - vc)}
        out = {}
        for key, inc in w.items():  # Var(v_k) = sum w; Cov(p_k, v_k) = dt sum Var(v); Var(p_k) as F2's ekf
            var_v = torch.cumsum(inc, dim=-1)
            cov_pv = torch.cumsum(var_v, dim=-1) * dt
            out[key] = torch.cumsum(2.0 * dt * shift_right(cov_pv) + dt * dt * var_v, dim=-1)
        return torch.stack([out["xx"], out["yy"]], dim=-1), out["xy"]

    def fit(self, target: Tensor, init: TensorInit, dt: float, *, steer_bound: float, min_heading_speed: float) -> Fit:
        pos = torch.zeros_like(target[..., 0, :])
        vel = torch.stack([init.vx0, init.vy0], dim=-1)
        c, s = torch.cos(init.heading0), torch.sin(init.heading0)
        actions, hits = [], []
        for k in range(target.shape[-2]):
            want = ((target[..., k, :] - pos) / dt - vel) / dt  # agent frame
            body = torch.stack([c * want[..., 0] + s * want[..., 1], -s * want[..., 0] + c * want[..., 1]], -1)
            accel = torch.clamp(body, -MAX_ACCEL, MAX_ACCEL)
            vel = vel + _rotate(accel.unsqueeze(-2), init.heading0).squeeze(-2) * dt
            pos = pos + vel * dt
            actions.append(accel)
            hits.append(accel != body)
        return Fit(torch.stack(actions, -2), torch.stack(hits, -2), torch.zeros_like(target[..., 0], dtype=torch.bool))


@pytest.fixture()
def registered():
    form = kinematics.register_formulation(BodyAcceleration())
    yield form
    kinematics.unregister_formulation("BA")


def _init(n: int, dtype=torch.float64) -> InitialState:
    g = torch.Generator().manual_seed(3)
    return InitialState(
        vx0=5 + torch.rand(n, generator=g, dtype=dtype),
        vy0=torch.randn(n, generator=g, dtype=dtype),
        heading0=0.3 + torch.rand(n, generator=g, dtype=dtype),
        length=torch.full((n,), 4.5, dtype=dtype),
    )


def test_registry_names_it_and_refuses_duplicates_and_incomplete_ones(registered):
    assert kinematics.formulation_names()[-1] == "BA" and kinematics.get_formulation("BA") is registered
    kinematics.register_formulation(registered)  # the same object again: a no-op
    with pytest.raises(KeyError, match="'BA' is already registered"):
        kinematics.register_formulation(BodyAcceleration())

    class NoFit(Formulation):
        name, quantities, kinds, needs = "NF", ("a", "b"), ("accel", "accel"), ()

        def mean_path(self, mean, init, dt):
            return path_from_velocity(mean, dt)

        def position_moments(self, variance, std, path, init, dt):
            return torch.zeros_like(path.pos), None

    with pytest.raises(ValueError, match="must implement Formulation.fit"):
        kinematics.register_formulation(NoFit())
    with pytest.raises(ValueError, match="does not implement variance='paper'"):
        kinematics.rollout("BA", torch.zeros(1, 3, 2), torch.ones(1, 3, 2), {"vx0": 1.0, "vy0": 0.0})


def test_rollout_variance_matches_monte_carlo(registered):
    n, T, samples = 3, 30, 40_000
    g = torch.Generator().manual_seed(0)
    init = _init(n)
    mean = torch.randn(n, T, 2, generator=g, dtype=torch.float64)
    std = 0.2 + torch.rand(n, T, 2, generator=g, dtype=torch.float64) * torch.tensor([1.0, 0.2], dtype=torch.float64)
    out = kinematics.rollout("BA", mean, std, init, dt=DT, variance="ekf")
    draws = mean + std * torch.randn(samples, n, T, 2, generator=g, dtype=torch.float64)
    big = InitialState(**{k: getattr(init, k).expand(samples, n) for k in ("vx0", "vy0", "heading0", "length")})
    paths = kinematics.rollout("BA", draws, None, big, dt=DT, variance="uniform").mu  # (S, n, T, 2)
    torch.testing.assert_close(paths.mean(0), out.mu, atol=0.02, rtol=0)
    dev = paths - paths.mean(0)
    mc_std = dev.pow(2).mean(0).sqrt()
    mc_rho = (dev[..., 0] * dev[..., 1]).mean(0) / (mc_std[..., 0] * mc_std[..., 1])
    late = slice(5, None)  # after the first steps, where sigma is well above the position floor
    torch.testing.assert_close(out.std[:, late], mc_std[:, late], rtol=0.03, atol=0)
    torch.testing.assert_close(out.rho[:, late], mc_rho[:, late], atol=0.03, rtol=0)
    assert out.rho[:, -1].abs().min() > 0.1  # the check has something to find


def test_inverse_recovers_actions_and_binds_its_bounds(registered):
    n, T = 4, 25
    g = torch.Generator().manual_seed(1)
    init = _init(n)
    actions = torch.randn(n, T, 2, generator=g, dtype=torch.float64)
    path = kinematics.rollout("BA", actions, None, init, dt=DT, variance="uniform").mu
    res = kinematics.inverse("BA", path, init, dt=DT)
    torch.testing.assert_close(res.actions, actions, atol=1e-9, rtol=0)
    assert res.error.max() < 1e-9 and not res.bound.any()
    hard = path.clone()
    hard[:, 10:] += torch.tensor([5.0, 0.0], dtype=torch.float64)  # a jump no bounded acceleration makes
    fit = kinematics.inverse("BA", hard, init, dt=DT)
    assert fit.bound[:, 10, 0].all() and fit.actions.abs().max() <= MAX_ACCEL


def test_decode_raw_bounds_by_kind_and_zero_output_is_constant_velocity(registered):
    init = _init(2, torch.float32)
    raw = torch.zeros(2, 80, 4)
    out = kinematics.decode_raw("BA", "ekf", raw, init, dt=DT, residual=True)
    t = DT * torch.arange(1, 81)
    expected = torch.stack([init.vx0[:, None] * t, init.vy0[:, None] * t], dim=-1)
    torch.testing.assert_close(out.mu, expected, atol=1e-4, rtol=1e-5)
    raw[..., 0] = 1e4
    decoded, _, _ = kinematics.decode_actions("BA", "ekf", raw)
    assert torch.all(decoded[..., 0] == MAX_ACCEL)


def test_heads_build_train_and_roll_out_through_it(registered, tmp_path):
    cfg = load_config(REPO / "cfgs" / "waymo" / "mtr_f3_100pct.yaml")
    dec = cfg.MODEL.MOTION_DECODER
    dec.INTENTION_POINTS_FILE = str(write_random_intention_points(tmp_path / "ip.pkl"))
    dec.KINEMATICS.FORMULATION, dec.KINEMATICS.VARIANCE = "BA", "ekf"
    for key, value in (("D_MODEL", 64), ("NUM_DECODER_LAYERS", 1), ("MAP_D_MODEL", 32)):
        dec[key] = value
    cfg.MODEL.CONTEXT_ENCODER.D_MODEL, cfg.MODEL.CONTEXT_ENCODER.NUM_ATTN_LAYERS = 64, 1
    with pytest.raises(KinematicsConfigError, match="VARIANCE='paper'.*does not implement"):
        parse_kinematics_config({"FORMULATION": "ba", "VARIANCE": "paper"})
    torch.manual_seed(0)
    model = backbone.MotionTransformer(cfg.MODEL)
    batch = make_random_batch(num_scenes=2, centers_per_scene=(2, 1), num_objects=10, num_polylines=30, seed=0)
    heads = model.motion_decoder.motion_reg_heads
    raw_out = []
    heads[-1][-1].register_forward_hook(lambda m, args, out: raw_out.append(args[0].detach().clone()))
    opt = torch.optim.SGD(model.parameters(), lr=1e-3)
    model.train()
    loss, _, _ = model(batch)
    loss.backward()
    assert torch.isfinite(loss)
    grads = [p.grad for p in heads[-1].parameters()]
    assert all(gr is not None and torch.isfinite(gr).all() for gr in grads) and any(gr.abs().sum() > 0 for gr in grads)
    before = [p.detach().clone() for p in heads[-1].parameters()]
    opt.step()
    assert any(not torch.equal(b, p) for b, p in zip(before, heads[-1].parameters()))
    model.eval()
    raw_out.clear()
    with torch.no_grad():
        model(batch)
    trajs = model.motion_decoder.forward_ret_dict["pred_list"][-1][1]  # (N, Q, 80, 7)
    inp = batch["input_dict"]
    n, q = trajs.shape[:2]
    cur = inp["obj_trajs"][torch.arange(n), inp["track_index_to_predict"], -1]
    init = InitialState(
        vx0=cur[:, 25, None].expand(n, q),
        vy0=cur[:, 26, None].expand(n, q),
        heading0=torch.zeros(n, q),
        length=cur[:, 3, None].expand(n, q),
    )
    expected = kinematics.decode_raw("BA", "ekf", raw_out[-1].view(n, q, 80, 4), init, dt=DT).to_mtr()
    torch.testing.assert_close(trajs, expected, rtol=1e-5, atol=1e-5)
    assert math.isfinite(float(trajs[..., 4].abs().max()))


def test_docs_table_matches_the_four_objects():
    text = (REPO / "docs" / "kinematics.md").read_text()
    for name in kinematics.FORMULATIONS:
        form = kinematics.get_formulation(name)
        module = type(form).__module__.rsplit(".", 1)[-1]
        row = (
            f"| {name} | `{module}.py` | {', '.join(form.quantities)} | {', '.join(form.kinds)} | "
            f"{', '.join(form.needs) or '-'} | {form.zero_output[0]} | {form.zero_output[1]} |"
        )
        assert row in text, f"docs/kinematics.md lacks the row {row!r}"

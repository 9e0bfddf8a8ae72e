"""Kinematic decoder heads: config validation, the 14 paper configs and the per-type ones, adapter == core, data flow."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mtr_kinematic.heads.config import KinematicsConfigError, parse_kinematics_config

REPO = Path(__file__).resolve().parents[1]
CFG_DIR = REPO / "cfgs" / "waymo"
METHODS = ("base", "dkm_uniform", "dkm_learnable", "f1", "f2", "f3", "f4", "mixed")
CONFIGS = [f"mtr_{m}_{frac}.yaml" for m in METHODS for frac in ("100pct", "1pct")]
BASE_PARAMS = 2_211_922  # the MTRDecoder baseline, measured on upstream's own model (the ~2M configuration)


# ----------------------------------------------------------------------------------------- config


def test_config_defaults_and_case():
    cfg = parse_kinematics_config({"FORMULATION": "f4"})
    assert (cfg.formulation, cfg.variance, cfg.dt, cfg.wheelbase_rule, cfg.dense_head) == (
        "F4",
        "paper",
        0.1,
        "length",
        False,
    )


@pytest.mark.parametrize(
    "block, match",
    [
        (None, r"KINEMATICS is missing"),
        ({}, r"FORMULATION is required; allowed values: \['F1', 'F2', 'F3', 'F4'\]"),
        ({"FORMULATION": "F5"}, r"FORMULATION='F5' is not allowed; allowed values: \['F1'"),
        (
            {"FORMULATION": "F1", "VARIANCE": "exact"},
            r"VARIANCE='exact' is not allowed; allowed values: \['paper', 'independent', 'ekf', 'uniform', 'learnable'\]",
        ),
        ({"FORMULATION": "F1", "WHEELBASE_RULE": "axle"}, r"WHEELBASE_RULE='axle'.*\['length', 'scaled', 'fixed'\]"),
        ({"FORMULATION": "F1", "DT": 0}, r"KINEMATICS.DT must be a positive number"),
        ({"FORMULATION": "F1", "STEER_BOUND": 2.0}, r"STEER_BOUND=2.0 exceeds the kinematic core.s MAX_STEER_BOUND"),
        ({"FORMULATION": "F1", "DENSE_HEAD": "yes"}, r"DENSE_HEAD must be true or false"),
        ({"FORMULATION": "F1", "VARIENCE": "paper"}, r"unknown key\(s\) \['VARIENCE'\]; allowed keys"),
    ],
)
def test_config_errors_name_key_and_allowed_values(block, match):
    with pytest.raises(KinematicsConfigError, match=match):
        parse_kinematics_config(block)


# ------------------------------------------------------------------------------------ model builds

backbone = pytest.importorskip("mtr_kinematic.backbone")
from mtr_kinematic import kinematics  # noqa: E402
from mtr_kinematic.config import load_config  # noqa: E402
from mtr_kinematic.testing import make_random_batch, write_random_intention_points  # noqa: E402


@pytest.fixture(scope="module")
def intention_points_file(tmp_path_factory) -> Path:
    """A well-formed intention-points pickle (64 goal points per type, agent frame, metres)."""
    return write_random_intention_points(tmp_path_factory.mktemp("ip") / "cluster_64_center_dict.pkl")


def _load(name: str, intention_points_file: Path):
    cfg = load_config(CFG_DIR / name)
    cfg.MODEL.MOTION_DECODER.INTENTION_POINTS_FILE = str(intention_points_file)
    return cfg


def _expected_params(cfg) -> int:
    dec = cfg.MODEL.MOTION_DECODER
    if dec.NAME == "MTRDecoder":
        return BASE_PARAMS
    kin = parse_kinematics_config(dec.KINEMATICS)
    p = kin.num_raw  # the widest of the types' rollouts (one rollout without PER_TYPE)
    assert p == max(kinematics.num_raw_channels(r.formulation, r.variance) for r in kin.rollouts)
    # only the last Linear of each reg head changes width: F*7 -> F*P outputs, each with D weights + 1 bias
    return BASE_PARAMS - dec.NUM_DECODER_LAYERS * (7 - p) * dec.NUM_FUTURE_FRAMES * (dec.D_MODEL + 1)


def _small_batch(seed: int = 0):
    return make_random_batch(num_scenes=2, centers_per_scene=(2, 1), num_objects=10, num_polylines=30, seed=seed)


def test_all_sixteen_configs_exist():
    assert sorted(p.name for p in CFG_DIR.glob("mtr_*.yaml")) == sorted(CONFIGS)


@pytest.mark.parametrize("name", CONFIGS)
def test_config_builds_with_exact_params_and_runs(name, intention_points_file, monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)  # configs load from any working directory
    cfg = _load(name, intention_points_file)
    assert cfg.DATA_CONFIG.SAMPLE_INTERVAL.train == (100 if name.endswith("_1pct.yaml") else 1)
    assert cfg.OPTIMIZATION.NUM_EPOCHS == (50 if name.endswith("_1pct.yaml") else 30)
    torch.manual_seed(0)
    model = backbone.MotionTransformer(cfg.MODEL)
    assert sum(p.numel() for p in model.parameters()) == _expected_params(cfg)
    model.train()
    loss, tb_dict, _ = model(_small_batch())
    assert torch.isfinite(loss)
    loss.backward()
    head = model.motion_decoder.motion_reg_heads[-1]
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in head.parameters())
    assert any(p.grad.abs().sum() > 0 for p in head.parameters())
    model.eval()
    with torch.no_grad():
        out = model(_small_batch(seed=1))
    assert out["pred_trajs"].shape == (3, 6, 80, 7)
    assert torch.isfinite(out["pred_trajs"]).all() and torch.isfinite(out["pred_scores"]).all()


# ------------------------------------------------------------------------------ adapter and flow


def _kinematic_model(intention_points_file, formulation="F3", variance="paper", dense=False):
    cfg = _load(f"mtr_{formulation.lower()}_100pct.yaml", intention_points_file)
    cfg.MODEL.MOTION_DECODER.KINEMATICS.VARIANCE = variance
    cfg.MODEL.MOTION_DECODER.KINEMATICS.DENSE_HEAD = dense
    torch.manual_seed(0)
    return backbone.MotionTransformer(cfg.MODEL)


@pytest.mark.parametrize(
    "formulation, variance",
    [("F1", "paper"), ("F2", "ekf"), ("F3", "paper"), ("F4", "independent"), ("F4", "uniform"), ("F4", "learnable")],
)
def test_adapter_equals_core_and_feeds_next_layer(formulation, variance, intention_points_file, monkeypatch):
    model = _kinematic_model(intention_points_file, formulation, variance).eval()
    dec = model.motion_decoder
    batch = _small_batch()
    raw_out, calls = [], []
    for head in dec.motion_reg_heads:  # capture the MLP's raw output (the adapter's input)
        head[-1].register_forward_hook(lambda m, args, out: raw_out.append(args[0].detach().clone()))
    original = dec.apply_dynamic_map_collection

    def recording(*args, **kwargs):
        calls.append(kwargs["pred_waypoints"].detach().clone())
        return original(*args, **kwargs)

    monkeypatch.setattr(dec, "apply_dynamic_map_collection", recording)
    with torch.no_grad():
        model(batch)
    pred_list = dec.forward_ret_dict["pred_list"]
    inp = batch["input_dict"]
    n = inp["obj_trajs"].shape[0]
    cur = inp["obj_trajs"][torch.arange(n), inp["track_index_to_predict"], -1]
    init = kinematics.InitialState(vx0=cur[:, 25], vy0=cur[:, 26], heading0=torch.zeros(n), length=cur[:, 3])
    p = kinematics.num_raw_channels(formulation, variance)
    for layer, (_, trajs) in enumerate(pred_list):
        q = trajs.shape[1]
        raw = raw_out[layer].view(n, q, 80, p)
        init_q = kinematics.InitialState(
            **{k: getattr(init, k)[:, None].expand(n, q) for k in ("vx0", "vy0", "heading0", "length")}
        )
        expected = kinematics.decode_raw(formulation, variance, raw, init_q, dt=0.1).to_mtr()
        torch.testing.assert_close(trajs, expected, rtol=1e-5, atol=1e-5)
    # layer 1 collects map polylines around layer 0's kinematic waypoints
    assert len(calls) == 2
    torch.testing.assert_close(calls[1], pred_list[0][1][..., 0:2])


def test_kinematic_dense_head_rolls_out_from_each_object(intention_points_file):
    model = _kinematic_model(intention_points_file, "F1", "paper", dense=True).eval()
    batch = _small_batch()
    with torch.no_grad():
        model(batch)
    dense = model.motion_decoder.forward_ret_dict["pred_dense_trajs"]  # (N, N_obj, 80, 7)
    inp = batch["input_dict"]
    mask = inp["obj_trajs_mask"].any(-1)
    last_pos = inp["obj_trajs_last_pos"][..., 0:2]
    # F1: the first step is the object's own last position plus one step of its first predicted velocity
    step0 = dense[..., 0, 0:2][mask]
    vel0 = dense[..., 0, 5:7][mask]
    torch.testing.assert_close(step0, last_pos[mask] + 0.1 * vel0, rtol=1e-4, atol=1e-4)
    assert torch.all(dense[~mask] == 0)


def test_registration_is_idempotent():
    import mtr_kinematic
    from mtr_kinematic.plugin import KinematicMTRDecoder

    mtr_kinematic.register()
    mtr_kinematic.register()
    assert backbone.DECODERS["KinematicMTRDecoder"] is KinematicMTRDecoder
    assert issubclass(KinematicMTRDecoder, backbone.MTRDecoder)

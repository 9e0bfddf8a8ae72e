"""KINEMATICS.RESIDUAL (every formulation starts at constant velocity) and KINEMATICS.PER_TYPE (a rollout per
centre-object type): the core, the config validation, the adapter against the core, and the model."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mtr_kinematic.heads.config import OBJECT_TYPES, KinematicsConfigError, parse_kinematics_config
from mtr_kinematic.kinematics import (
    FORMULATIONS,
    VARIANCE_MODES,
    InitialState,
    decode_actions,
    decode_raw,
    motion_heading,
    num_raw_channels,
    signed_speed,
)

F64 = torch.float64
DT = 0.1
REPO = Path(__file__).resolve().parents[1]


def _init(B: int = 6) -> InitialState:
    """Forward, reversing, sideways-slipping and standing agents, headings not 0."""
    vx = torch.tensor([8.0, -3.0, 0.0, 0.0, 5.0, 1e-3], dtype=F64)[:B]
    vy = torch.tensor([1.5, 0.4, 2.0, 0.0, -4.0, 0.0], dtype=F64)[:B]
    heading = torch.tensor([0.0, 0.3, -0.2, 1.0, 0.0, 2.5], dtype=F64)[:B]
    return InitialState(vx0=vx, vy0=vy, heading0=heading, length=torch.full((B,), 4.0, dtype=F64))


# ------------------------------------------------------------------------------------------- residual


def test_motion_heading_moves_the_signed_speed_along_v():
    init = _init()
    psi = motion_heading(init.vx0, init.vy0, init.heading0)
    s = signed_speed(init.vx0, init.vy0, psi)
    torch.testing.assert_close(s * torch.cos(psi), init.vx0, rtol=0, atol=1e-12)
    torch.testing.assert_close(s * torch.sin(psi), init.vy0, rtol=0, atol=1e-12)
    assert ((psi - init.heading0).abs() <= torch.pi / 2 + 1e-12).all()
    assert psi[3] == init.heading0[3]  # standing: the heading itself


@pytest.mark.parametrize("formulation", FORMULATIONS)
@pytest.mark.parametrize("variance", VARIANCE_MODES)
def test_zero_raw_output_is_constant_velocity_with_residual(formulation, variance):
    init = _init()
    T = 80
    raw = torch.zeros(6, T, num_raw_channels(formulation, variance), dtype=F64)
    out = decode_raw(formulation, variance, raw, init, dt=DT, residual=True)
    v0 = torch.stack([init.vx0, init.vy0], -1)[:, None]
    t = DT * torch.arange(1, T + 1, dtype=F64)[None, :, None]
    torch.testing.assert_close(out.mu, v0 * t, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.vel, v0.expand_as(out.vel), rtol=0, atol=1e-12)


def test_without_residual_f1_f3_stand_still_and_f4_drives_along_the_box():
    init = _init()
    for formulation in ("F1", "F3"):
        out = decode_raw(formulation, "paper", torch.zeros(6, 20, 4, dtype=F64), init, dt=DT)
        assert out.mu.abs().max() == 0
    f4 = decode_raw("F4", "paper", torch.zeros(6, 20, 4, dtype=F64), init, dt=DT)
    v0 = torch.stack([init.vx0, init.vy0], -1)
    assert (f4.vel[0, -1] - v0[0]).norm() > 1.0  # slip: the bicycle keeps its box heading, not v0's direction


@pytest.mark.parametrize("formulation", FORMULATIONS)
def test_residual_leaves_the_decoded_std_unchanged_and_gradients_finite(formulation):
    g = torch.Generator().manual_seed(0)
    raw = torch.randn(6, 12, 4, generator=g, dtype=F64)
    base = torch.randn(6, 2, generator=g, dtype=F64)
    m0, s0, _ = decode_actions(formulation, "ekf", raw)
    m1, s1, _ = decode_actions(formulation, "ekf", raw, base=base)
    torch.testing.assert_close(s0, s1, rtol=0, atol=0)
    assert not torch.equal(m0, m1)
    raw.requires_grad_(True)
    init = _init()
    leaves = [raw, init.vx0.requires_grad_(), init.vy0.requires_grad_()]
    out = decode_raw(formulation, "ekf", raw, init, dt=DT, residual=True).to_mtr()
    grads = torch.autograd.grad(out.sum(), leaves)
    assert all(torch.isfinite(gr).all() for gr in grads)  # v0 = 0 included


def test_residual_gradcheck_f3():
    g = torch.Generator().manual_seed(1)
    raw = torch.randn(3, 5, 4, generator=g, dtype=F64, requires_grad=True)
    init = {
        "vx0": torch.tensor([6.0, -2.0, 0.5], dtype=F64),
        "vy0": torch.tensor([1.0, 0.5, -0.3], dtype=F64),
        "heading0": torch.zeros(3, dtype=F64),
        "length": torch.full((3,), 4.0, dtype=F64),
    }
    assert torch.autograd.gradcheck(lambda r: decode_raw("F3", "ekf", r, init, residual=True).to_mtr(), (raw,))


# --------------------------------------------------------------------------------------------- config


def test_residual_and_per_type_parse():
    cfg = parse_kinematics_config(
        {
            "FORMULATION": "F4",
            "RESIDUAL": True,
            "PER_TYPE": {
                "PEDESTRIAN": {"FORMULATION": "F3", "VARIANCE": "uniform"},
                "TYPE_CYCLIST": {"STEER_BOUND": 0.5, "WHEELBASE_RULE": "fixed", "WHEELBASE_VALUE": 1.2},
            },
        }
    )
    veh, ped, cyc = cfg.per_type
    assert (veh.formulation, veh.variance, veh.residual) == ("F4", "paper", True)
    assert (ped.formulation, ped.variance, ped.residual) == ("F3", "uniform", True)
    assert (cyc.formulation, cyc.steer_bound, cyc.wheelbase_rule, cyc.wheelbase_value) == ("F4", 0.5, "fixed", 1.2)
    assert cfg.num_raw == 4 and len(cfg.rollouts) == 3
    only = parse_kinematics_config(
        {"VARIANCE": "learnable", "PER_TYPE": {t: {"FORMULATION": f} for t, f in zip(OBJECT_TYPES, ("F4", "F2", "F2"))}}
    )
    assert only.formulation == "F4" and only.num_raw == 5 and len(only.rollouts) == 2
    assert parse_kinematics_config({"FORMULATION": "F1"}).per_type is None


@pytest.mark.parametrize(
    "block, match",
    [
        ({"FORMULATION": "F1", "RESIDUAL": "yes"}, r"KINEMATICS.RESIDUAL must be true or false"),
        (
            {"PER_TYPE": {"PEDESTRIAN": {"FORMULATION": "F3"}}},
            r"KINEMATICS.FORMULATION is required: .*PER_TYPE leaves out \['VEHICLE', 'CYCLIST'\]",
        ),
        ({"FORMULATION": "F1", "PER_TYPE": {"BUS": {}}}, r"PER_TYPE: unknown object type 'BUS'; allowed: \['VEHICLE'"),
        ({"FORMULATION": "F1", "PER_TYPE": {"VEHICLE": {}, "TYPE_VEHICLE": {}}}, r"object type VEHICLE is given twice"),
        (
            {"FORMULATION": "F1", "PER_TYPE": {"PEDESTRIAN": {"FORMULATION": "F5"}}},
            r"PER_TYPE.PEDESTRIAN.FORMULATION='F5' is not allowed",
        ),
        (
            {"FORMULATION": "F1", "PER_TYPE": {"PEDESTRIAN": {"DT": 0.2}}},
            r"PER_TYPE.PEDESTRIAN: unknown key\(s\) \['DT'\]; allowed keys: \['FORMULATION'",
        ),
        (
            {"FORMULATION": "F1", "PER_TYPE": {"CYCLIST": {"STEER_BOUND": 3.0}}},
            r"PER_TYPE.CYCLIST.STEER_BOUND=3.0 exceeds",
        ),
        ({"FORMULATION": "F1", "PER_TYPE": {"CYCLIST": "F2"}}, r"PER_TYPE.CYCLIST must be a mapping"),
        ({"FORMULATION": "F1", "PER_TYPE": {}}, r"PER_TYPE must be a mapping from object types"),
        (
            {"FORMULATION": "F1", "DENSE_HEAD": True, "PER_TYPE": {"CYCLIST": {}}},
            r"DENSE_HEAD: true cannot be combined",
        ),
    ],
)
def test_config_errors_name_the_key(block, match):
    with pytest.raises(KinematicsConfigError, match=match):
        parse_kinematics_config(block)


def test_kinematics_keys_are_settable_with_set():
    from mtr_kinematic.config import ConfigError, load_config

    cfg = load_config(
        REPO / "cfgs" / "waymo" / "mtr_f1_100pct.yaml",
        [
            "MODEL.MOTION_DECODER.KINEMATICS.RESIDUAL",
            "True",
            "MODEL.MOTION_DECODER.KINEMATICS.DT",
            "0.2",
            "MODEL.MOTION_DECODER.KINEMATICS.STEER_BOUND",
            "0.5",
        ],
    )
    kin = parse_kinematics_config(cfg.MODEL.MOTION_DECODER.KINEMATICS)
    assert (kin.residual, kin.dt, kin.steer_bound) == (True, 0.2, 0.5)
    mixed = load_config(
        REPO / "cfgs" / "waymo" / "mtr_mixed_100pct.yaml",
        ["MODEL.MOTION_DECODER.KINEMATICS.PER_TYPE.PEDESTRIAN.FORMULATION", "F3"],
    )
    assert parse_kinematics_config(mixed.MODEL.MOTION_DECODER.KINEMATICS).per_type[1].formulation == "F3"
    with pytest.raises(
        ConfigError,
        match=r"no key 'RESIDUL' under MODEL.MOTION_DECODER.KINEMATICS; allowed keys "
        r"there: \['DENSE_HEAD', 'DT', 'FORMULATION', 'RESIDUAL'",
    ):
        load_config(REPO / "cfgs" / "waymo" / "mtr_f1_100pct.yaml", ["MODEL.MOTION_DECODER.KINEMATICS.RESIDUL", "1"])


# ----------------------------------------------------------------------------------- adapter and model

backbone = pytest.importorskip("mtr_kinematic.backbone")
from mtr_kinematic.config import load_config  # noqa: E402
from mtr_kinematic.testing import make_random_batch, write_random_intention_points  # noqa: E402

MIXED = {
    "FORMULATION": "F4",
    "VARIANCE": "paper",
    "PER_TYPE": {
        "PEDESTRIAN": {"FORMULATION": "F3", "RESIDUAL": True, "VARIANCE": "uniform"},
        "CYCLIST": {"FORMULATION": "F2", "VARIANCE": "ekf", "WHEELBASE_RULE": "fixed"},
    },
}


@pytest.fixture(scope="module")
def intention_points_file(tmp_path_factory) -> Path:
    return write_random_intention_points(tmp_path_factory.mktemp("ip") / "cluster_64_center_dict.pkl")


def _model(intention_points_file, kinematics):
    cfg = load_config(REPO / "cfgs" / "waymo" / "mtr_f4_100pct.yaml")
    cfg.MODEL.MOTION_DECODER.INTENTION_POINTS_FILE = str(intention_points_file)
    cfg.MODEL.MOTION_DECODER.KINEMATICS = kinematics
    torch.manual_seed(0)
    return backbone.MotionTransformer(cfg.MODEL)


def _batch(seed=0):  # centre types V, P | P | C: every type
    return make_random_batch(num_scenes=3, centers_per_scene=(2, 1, 1), num_objects=10, num_polylines=30, seed=seed)


def _raw_and_preds(model, batch):
    dec = model.motion_decoder
    raw = []
    hooks = [
        head[-1].register_forward_hook(lambda m, args, out: raw.append(args[0].detach().clone()))
        for head in dec.motion_reg_heads
    ]
    try:
        with torch.no_grad():
            model(batch)
    finally:
        for h in hooks:
            h.remove()
    return raw, dec.forward_ret_dict["pred_list"]


def test_per_type_rows_use_their_types_rollout(intention_points_file):
    model = _model(intention_points_file, MIXED).eval()
    kin = model.motion_decoder.kinematics
    batch = _batch()
    inp = batch["input_dict"]
    types = [t.replace("TYPE_", "") for t in inp["center_objects_type"]]
    assert set(types) == set(OBJECT_TYPES)
    raw, pred_list = _raw_and_preds(model, batch)
    n = inp["obj_trajs"].shape[0]
    cur = inp["obj_trajs"][torch.arange(n), inp["track_index_to_predict"], -1]
    for layer, (_, trajs) in enumerate(pred_list):
        q = trajs.shape[1]
        r = raw[layer].view(n, q, 80, kin.num_raw)
        for i, name in enumerate(types):
            spec = kin.per_type[OBJECT_TYPES.index(name)]
            length = torch.tensor(1.0) if spec.wheelbase_rule == "fixed" else cur[i, 3]
            init = InitialState(
                vx0=cur[i, 25].expand(q), vy0=cur[i, 26].expand(q), heading0=torch.zeros(q), length=length.expand(q)
            )
            expected = decode_raw(
                spec.formulation, spec.variance, r[i, :, :, : spec.num_raw], init, dt=0.1, residual=spec.residual
            ).to_mtr()
            torch.testing.assert_close(trajs[i], expected, rtol=1e-5, atol=1e-5)


def test_per_type_trains_and_param_count_follows_the_widest_type(intention_points_file):
    plain = _model(intention_points_file, {"FORMULATION": "F4", "VARIANCE": "uniform"})
    mixed = _model(intention_points_file, {**MIXED, "VARIANCE": "uniform"})  # P = max(2, 2, 4) = 4
    dec = mixed.motion_decoder
    extra = dec.num_future_frames * (4 - 2) * (dec.motion_reg_heads[0][-2].in_features + 1) * len(dec.motion_reg_heads)
    assert sum(p.numel() for p in mixed.parameters()) - sum(p.numel() for p in plain.parameters()) == extra
    mixed.train()
    loss, _, _ = mixed(_batch(seed=2))
    assert torch.isfinite(loss)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in dec.motion_reg_heads[-1].parameters() if p.grad is not None)


def test_residual_head_with_zero_output_predicts_constant_velocity(intention_points_file):
    model = _model(intention_points_file, {"FORMULATION": "F3", "RESIDUAL": True}).eval()
    for head in model.motion_decoder.motion_reg_heads:
        torch.nn.init.zeros_(head[-2].weight)
        torch.nn.init.zeros_(head[-2].bias)
    batch = _batch(seed=4)
    _, pred_list = _raw_and_preds(model, batch)
    inp = batch["input_dict"]
    n = inp["obj_trajs"].shape[0]
    v0 = inp["obj_trajs"][torch.arange(n), inp["track_index_to_predict"], -1][:, 25:27]
    t = 0.1 * torch.arange(1, 81, dtype=torch.float32)[:, None]
    for _, trajs in pred_list:  # every mode of every layer: the current velocity extrapolated
        torch.testing.assert_close(
            trajs[..., 0:2], (v0[:, None, None, :] * t).expand_as(trajs[..., 0:2]), rtol=1e-5, atol=1e-4
        )


def test_per_type_needs_the_centre_types(intention_points_file):
    model = _model(intention_points_file, MIXED).eval()
    batch = _batch()
    del batch["input_dict"]["center_objects_type"]
    with pytest.raises(KeyError, match=r"PER_TYPE needs input_dict\['center_objects_type'\]"):
        model.motion_decoder(dict(batch, obj_feature=torch.zeros(1)))
    from mtr_kinematic.heads.initial_state import center_type_rows

    with pytest.raises(ValueError, match=r"centre object type 'TYPE_OTHER' is not one of"):
        center_type_rows({"center_objects_type": ["TYPE_VEHICLE", "TYPE_OTHER"]}, torch.device("cpu"))


@pytest.mark.slow
def test_mixed_residual_trains_evaluates_and_reloads_through_the_tools(tmp_path):
    """tools/train.py and tools/test.py with cfgs/waymo/mtr_mixed_100pct.yaml and RESIDUAL (in-process; ~30 s)."""
    import json

    from mtr_kinematic.engine import checkpoint as ck
    from mtr_kinematic.engine.commands.test import test_main as eval_main
    from mtr_kinematic.engine.commands.train import train_main
    from mtr_kinematic.testing.launchers import eval_args, make_workspace, train_args

    ws = make_workspace(tmp_path / "ws", num_train=4, num_val=2)
    out = tmp_path / "out"
    sets = ["MODEL.MOTION_DECODER.KINEMATICS.RESIDUAL", "True"]

    def mixed(args):
        args[args.index("--cfg_file") + 1] = "cfgs/waymo/mtr_mixed_100pct.yaml"
        return args

    assert (
        train_main(
            mixed(
                train_args(
                    ws,
                    out,
                    "mixed",
                    "--batch_size",
                    "2",
                    "--epochs",
                    "1",
                    "--seed",
                    "1",
                    "--not_eval_with_train",
                    sets=sets,
                )
            )
        )
        == 0
    )
    run = out / "waymo" / "mtr_mixed_100pct" / "mixed"
    ckpt = run / "ckpt" / "checkpoint_epoch_1.pth"
    assert eval_main(mixed(eval_args(ws, out, "mixed", "--ckpt", str(ckpt), "--batch_size", "2", sets=sets))) == 0
    record = json.loads((run / "eval" / "epoch_1" / "default" / "eval_metrics.json").read_text())
    assert record["metrics"]["minADE"] == pytest.approx(record["metrics"]["minADE"])  # a number, not NaN
    # the checkpoint loads strictly into the model the merged config builds
    merged = load_config(run / "config_merged.yaml")
    kin = parse_kinematics_config(merged.MODEL.MOTION_DECODER.KINEMATICS)
    assert kin.residual and kin.per_type[1].formulation == "F2"
    model = backbone.MotionTransformer(merged.MODEL)
    ck.load_model_state(model, ck.read_checkpoint(str(ckpt))["model_state"], str(ckpt))

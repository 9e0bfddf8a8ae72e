"""Tests of the portable ``MotionTransformer`` (encoder + decoder) built from the MODEL config section."""

from __future__ import annotations

import copy
import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch
from easydict import EasyDict
from torch import nn

from mtr_kinematic.backbone import ENCODERS, MotionTransformer, MTREncoder, build_context_encoder
from mtr_kinematic.config import ROOT_DIR, load_config
from mtr_kinematic.testing import make_random_batch, write_random_intention_points

TYPES = ["TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST"]
FIXTURES = Path(__file__).parent / "fixtures"
BASE_2M = ROOT_DIR / "cfgs" / "waymo" / "_base_" / "mtr_2m.yaml"


@pytest.fixture
def intention_file(tmp_path: Path) -> Path:
    return write_random_intention_points(tmp_path / "intention.pkl", seed=11, object_types=TYPES, x_range=(-10, 60))


@pytest.fixture
def one_thread():
    """Run on one intra-op thread: on a shared 2-core box, oversubscribed threads are ~20x slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def model_cfg(intention_file: Path, size: str) -> EasyDict:
    """MODEL section: the repo's 2M base config, or upstream's full sizes (its 100% yaml) on top of it."""
    cfg = copy.deepcopy(load_config(BASE_2M).MODEL)
    cfg.MOTION_DECODER.INTENTION_POINTS_FILE = str(intention_file)
    if size == "full":
        cfg.CONTEXT_ENCODER.update(D_MODEL=256, NUM_ATTN_LAYERS=6, NUM_ATTN_HEAD=8, NUM_CHANNEL_IN_MLP_AGENT=256)
        cfg.MOTION_DECODER.update(D_MODEL=512, NUM_DECODER_LAYERS=6, NUM_ATTN_HEAD=8, MAP_D_MODEL=256)
    elif size == "tiny":
        cfg.CONTEXT_ENCODER.update(
            D_MODEL=32, NUM_ATTN_LAYERS=1, NUM_CHANNEL_IN_MLP_AGENT=32, NUM_CHANNEL_IN_MLP_MAP=16, DROPOUT_OF_ATTN=0.0
        )
        cfg.MOTION_DECODER.update(
            D_MODEL=32, MAP_D_MODEL=16, DROPOUT_OF_ATTN=0.0, NUM_BASE_MAP_POLYLINES=16, NUM_WAYPOINT_MAP_POLYLINES=8
        )
    return cfg


def small_batch(seed: int = 0, **kw):
    args = dict(num_scenes=2, centers_per_scene=(2, 1), num_objects=8, num_polylines=24, seed=seed)
    args.update(kw)
    return make_random_batch(**args)


def count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_parameter_counts_match_upstream(intention_file):
    full = MotionTransformer(model_cfg(intention_file, "full"))
    assert count(full) == 65_781_334
    assert count(full.context_encoder) == 5_118_464
    small = MotionTransformer(model_cfg(intention_file, "2m"))
    assert count(small) == 2_211_922
    assert count(small.context_encoder) == 517_504 and count(small.motion_decoder) == 1_694_418


@pytest.mark.parametrize("size", ["full", "2m"])
def test_state_dict_matches_upstream_manifest(intention_file, size):
    path = FIXTURES / f"upstream_manifest_{size}.json"
    if not path.is_file():
        pytest.skip(f"{path.name} not written yet (tests/fixtures is H3's)")
    manifest = json.loads(path.read_text())
    cfg = EasyDict(copy.deepcopy(manifest["model_config"]))  # upstream's own MODEL section
    cfg.MOTION_DECODER.INTENTION_POINTS_FILE = str(intention_file)
    model = MotionTransformer(cfg)
    assert count(model) == manifest["num_parameters"]["total"]
    got = {k: list(v.shape) for k, v in model.state_dict().items()}
    assert got == {k: list(v) for k, v in manifest["state_dict"].items()}


@pytest.mark.parametrize("size", ["full", "2m"])
def test_train_forward_backward(intention_file, size, one_thread):
    torch.manual_seed(0)
    model = MotionTransformer(model_cfg(intention_file, size)).train()
    loss, tb, disp = model(small_batch())
    assert loss.dim() == 0 and torch.isfinite(loss)
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert len(grads) > 0.9 * len(list(model.parameters()))
    assert all(torch.isfinite(g).all() for g in grads)
    layers = model.motion_decoder.num_decoder_layers
    expected = {"loss", "loss_dense_prediction"} | {f"ade_{t}_layer_{layers - 1}" for t in TYPES}
    for layer in range(layers):
        expected |= {f"loss_layer{layer}{s}" for s in ("", "_reg_gmm", "_reg_vel", "_cls")}
    assert set(tb) == expected
    assert set(disp) == {"loss"} | {f"ade_{t}_layer_{layers - 1}" for t in TYPES}
    assert tb["loss"] == disp["loss"] == loss.item()


def test_eval_output_contract_2m(intention_file, one_thread):
    model = MotionTransformer(model_cfg(intention_file, "2m")).eval()
    batch = small_batch(seed=2)
    n = len(batch["input_dict"]["center_objects_type"])
    with torch.no_grad():
        out = model(batch)
    assert out["pred_trajs"].shape == (n, 6, 80, 7) and out["pred_scores"].shape == (n, 6)
    assert torch.isfinite(out["pred_trajs"]).all() and torch.isfinite(out["pred_scores"]).all()
    assert ((out["pred_scores"] > 0) & (out["pred_scores"] < 1)).all()
    for key in ("obj_feature", "obj_mask", "obj_pos", "map_feature", "map_mask", "map_pos", "center_objects_feature"):
        assert key in out  # encoder keys stay in the batch_dict


def test_tiny_batch_overfits(intention_file, one_thread):
    """60 Adam steps (lr 3e-3) on one scene with 2 centre objects: the loss falls by more than 30x.

    Measured with this setup: about 1.2e5 -> 1.5e3 (~80x); the last decoder layer's loss falls ~250x.
    """
    torch.manual_seed(0)
    model = MotionTransformer(model_cfg(intention_file, "tiny")).train()
    batch = make_random_batch(num_scenes=1, centers_per_scene=2, num_objects=6, num_polylines=20, seed=1)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []
    for _ in range(60):
        opt.zero_grad()
        loss, tb, _ = model(copy.copy(batch))
        loss.backward()
        opt.step()
        history.append((loss.item(), tb["loss_layer1"], tb["loss_dense_prediction"]))
    first, last = history[0], history[-1]
    assert last[0] < first[0] / 30, history[::10]
    assert last[1] < first[1] / 30 and last[2] < first[2] / 10


def test_float64_model_moves_intention_points(intention_file, one_thread):
    model = MotionTransformer(model_cfg(intention_file, "tiny")).to(torch.float64).eval()
    assert model.motion_decoder.intention_points_table.dtype == torch.float64
    with torch.no_grad():
        out = model(small_batch())
    assert out["pred_trajs"].dtype == torch.float64


def test_checkpoint_round_trip_and_partial_load(intention_file, tmp_path, caplog, one_thread):
    cfg = model_cfg(intention_file, "tiny")
    torch.manual_seed(0)
    src = MotionTransformer(cfg)
    opt = torch.optim.AdamW(src.parameters(), lr=1e-4)
    src.train()
    loss, _, _ = src(small_batch())
    loss.backward()
    opt.step()
    ckpt = tmp_path / "checkpoint_epoch_3.pth"
    torch.save(
        {
            "epoch": 3,
            "it": 120,
            "model_state": src.state_dict(),
            "optimizer_state": opt.state_dict(),
            "version": "mtr_kinematic+test",
        },
        ckpt,
    )

    torch.manual_seed(1)
    dst = MotionTransformer(cfg)
    dst_opt = torch.optim.AdamW(dst.parameters(), lr=1e-4)
    it, epoch = dst.load_params_with_optimizer(ckpt, to_cpu=True, optimizer=dst_opt)
    assert (it, epoch) == (120, 3)
    for k, v in src.state_dict().items():
        assert torch.equal(v, dst.state_dict()[k]), k
    assert dst_opt.state_dict()["state"][0]["exp_avg"].equal(opt.state_dict()["state"][0]["exp_avg"])

    # partial load: a renamed key and a reshaped tensor are skipped and reported, the rest loads
    state = src.state_dict()
    state["motion_decoder.extra.weight"] = torch.zeros(2)
    state["motion_decoder.motion_cls_heads.0.6.bias"] = torch.zeros(3)
    torch.save({"model_state": state}, ckpt)
    torch.manual_seed(2)
    part = MotionTransformer(cfg)
    before = part.state_dict()["motion_decoder.motion_cls_heads.0.6.bias"].clone()
    with caplog.at_level(logging.INFO):
        it, epoch = part.load_params_from_file(ckpt, to_cpu=True)
    assert (it, epoch) == (0.0, -1)
    assert torch.equal(part.state_dict()["motion_decoder.motion_cls_heads.0.6.bias"], before)
    assert torch.equal(
        part.state_dict()["context_encoder.agent_polyline_encoder.pre_mlps.0.weight"],
        src.state_dict()["context_encoder.agent_polyline_encoder.pre_mlps.0.weight"],
    )
    assert "not found in model): motion_decoder.extra.weight" in caplog.text
    assert "shape does not match): motion_decoder.motion_cls_heads.0.6.bias" in caplog.text


def test_checkpoint_weights_only(intention_file, tmp_path):
    model = MotionTransformer(model_cfg(intention_file, "tiny"))
    ckpt = tmp_path / "odd.pth"
    torch.save({"model_state": model.state_dict(), "cfg": EasyDict(a=1), "epoch": np.int64(4)}, ckpt)
    with pytest.raises(RuntimeError, match="weights_only=False"):
        model.load_params_with_optimizer(ckpt, to_cpu=True)
    _, epoch = model.load_params_with_optimizer(ckpt, to_cpu=True, weights_only=False)
    assert epoch == 4
    with pytest.raises(FileNotFoundError):
        model.load_params_from_file(tmp_path / "missing.pth")


def test_encoder_registry_and_config_errors(intention_file):
    class Other(MTREncoder):
        pass

    with pytest.raises(KeyError, match="already registered"):
        ENCODERS.register(Other, "MTREncoder")
    cfg = model_cfg(intention_file, "tiny")
    bad = copy.deepcopy(cfg.CONTEXT_ENCODER)
    bad.NAME = "NoEncoder"
    with pytest.raises(KeyError, match="MODEL.CONTEXT_ENCODER.NAME.*MTREncoder"):
        build_context_encoder(bad)
    with pytest.raises(KeyError, match="MODEL.MOTION_DECODER"):
        MotionTransformer(EasyDict(CONTEXT_ENCODER=cfg.CONTEXT_ENCODER))


def test_custom_decoder_via_registry(intention_file):
    """A plugin decoder registered under a new name is built by MotionTransformer from NAME."""
    from mtr_kinematic.backbone import DECODERS, MTRDecoder

    class EchoDecoder(MTRDecoder):
        pass

    name = "EchoDecoderForTest"
    DECODERS.register(EchoDecoder, name)
    try:
        cfg = model_cfg(intention_file, "tiny")
        cfg.MOTION_DECODER.NAME = name
        assert type(MotionTransformer(cfg).motion_decoder) is EchoDecoder
    finally:
        dict.pop(DECODERS, name)

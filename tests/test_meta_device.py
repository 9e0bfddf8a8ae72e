"""Device placement of the ``device`` kernel path, proven on the CPU with the ``meta`` device.

A ``meta`` tensor has a shape and no data, and an op that mixes it with a CPU tensor raises ("Tensor on device cpu is
not on the expected device meta!"), so running a part of the model with every input on ``meta`` fails where the
code makes a tensor on the CPU (an ``arange`` without ``device=``, a Python constant turned into a tensor, a NumPy
round trip) or reads a value back (``.item()``, ``bool(t)``, ``.tolist()`` raise on ``meta``): what would cost a
host-device copy or synchronisation, or break outright, on a GPU.

- Parts with static shapes run forward and backward entirely on ``meta``: the kinematic rollouts (F1-F4 x every
  variance mode) and the adapter, the encoder and decoder layers (local attention included), the polyline
  encoders' point stages after the compaction, the losses, NMS.
- Parts whose output shape depends on the data (the valid-row compaction ``nonzero``; kNN and the map collection
  run on ``meta`` too, but they are checked here with the whole model) run on CPU inputs while the *default*
  device is ``meta``: a tensor made without ``device=`` lands on ``meta`` and the next op that meets a CPU tensor
  raises; and ``Tensor.numpy`` is made to fail. The whole model, a training step and an eval forward, runs so.
"""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch

from mtr_kinematic.backbone import MotionTransformer
from mtr_kinematic.backbone.kernels import set_kernels
from mtr_kinematic.config import ROOT_DIR, load_config
from mtr_kinematic.kinematics import VARIANCE_MODES, InitialState, decode_raw, num_raw_channels
from mtr_kinematic.testing import make_random_batch, write_random_intention_points

META = torch.device("meta")


def _meta_randn(*shape, requires_grad: bool = False) -> torch.Tensor:
    return torch.empty(*shape, device=META).requires_grad_(requires_grad)


def _backward(out: torch.Tensor, *leaves: torch.Tensor) -> None:
    out.sum().backward()
    for leaf in leaves:
        assert leaf.grad is not None and leaf.grad.device == META and leaf.grad.shape == leaf.shape


@pytest.fixture
def on_meta():
    """Every factory call without ``device=`` makes a meta tensor for the block."""
    with torch.device(META):
        yield


# --------------------------------------------------------------------------------------- static shapes
@pytest.mark.parametrize("variance", VARIANCE_MODES)
@pytest.mark.parametrize("formulation", ["F1", "F2", "F3", "F4"])
def test_kinematic_rollouts_on_meta(formulation, variance, on_meta):
    raw = _meta_randn(6, 80, num_raw_channels(formulation, variance), requires_grad=True)
    init = InitialState(vx0=_meta_randn(6), vy0=_meta_randn(6), heading0=_meta_randn(6), length=_meta_randn(6))
    out = decode_raw(formulation, variance, raw, init).to_mtr()
    assert out.device == META and out.shape == (6, 80, 7)
    _backward(out, raw)


def test_kinematic_adapter_on_meta(on_meta):
    from mtr_kinematic.heads.adapter import KinematicAdapter
    from mtr_kinematic.heads.config import parse_kinematics_config

    adapter = KinematicAdapter(parse_kinematics_config({"FORMULATION": "F4", "VARIANCE": "ekf"}), 80)
    adapter.set_initial_state(
        InitialState(vx0=_meta_randn(3), vy0=_meta_randn(3), heading0=_meta_randn(3), length=_meta_randn(3))
    )
    raw = _meta_randn(3 * 64, adapter.out_channels, requires_grad=True)
    out = adapter(raw)
    assert out.device == META and out.shape == (3 * 64, 80 * 7)
    _backward(out, raw)


def test_encoder_layer_with_local_attention_on_meta(on_meta):
    from mtr_kinematic.backbone.layers import TransformerEncoderLayer

    layer = TransformerEncoderLayer(d_model=64, nhead=2, dim_feedforward=256, dropout=0.1, use_local_attn=True).to(META)
    tokens, pos = _meta_randn(50, 64, requires_grad=True), _meta_randn(50, 64)
    index_pair = torch.empty(50, 16, dtype=torch.long, device=META)
    counts = torch.empty(2, dtype=torch.int32, device=META)
    batch = torch.empty(50, dtype=torch.int32, device=META)
    layer.train()
    out = layer(
        tokens, pos=pos, index_pair=index_pair, query_batch_cnt=counts, key_batch_cnt=counts, index_pair_batch=batch
    )
    assert out.device == META and out.shape == (50, 64)
    _backward(out, tokens)


@pytest.mark.parametrize("local", [False, True])
def test_decoder_layers_on_meta(local, on_meta):
    from mtr_kinematic.backbone.layers import TransformerDecoderLayer

    n, q, k, c = 3, 64, 40, 64
    layer = TransformerDecoderLayer(d_model=c, nhead=2, dim_feedforward=4 * c, dropout=0.1, use_local_attn=local).to(
        META
    )
    layer.train()
    tgt, qpos, qsine = (_meta_randn(q, n, c, requires_grad=True) for _ in range(3))
    if local:
        memory, pos = _meta_randn(n * k, c, requires_grad=True), _meta_randn(n * k, c)
        out = layer(
            tgt=tgt,
            memory=memory,
            pos=pos,
            query_pos=qpos,
            query_sine_embed=qsine,
            is_first=True,
            key_batch_cnt=torch.empty(n, dtype=torch.int32, device=META),
            index_pair=torch.empty(n * q, 24, dtype=torch.int32, device=META),
            index_pair_batch=torch.empty(n * q, dtype=torch.int32, device=META),
            memory_valid_mask=torch.empty(n * k, dtype=torch.bool, device=META),
        )
        assert out.shape == (n * q, c)
    else:
        memory, pos = _meta_randn(k, n, c, requires_grad=True), _meta_randn(k, n, c)
        out = layer(
            tgt=tgt,
            memory=memory,
            pos=pos,
            query_pos=qpos,
            query_sine_embed=qsine,
            is_first=True,
            memory_key_padding_mask=torch.empty(n, k, dtype=torch.bool, device=META),
        )
        assert out.shape == (q, n, c)
    assert out.device == META
    _backward(out, tgt, memory)


@pytest.mark.parametrize("split", [False, True])
def test_polyline_point_stages_after_compaction_on_meta(split, on_meta):
    from mtr_kinematic.backbone.layers import PointNetPolylineEncoder
    from mtr_kinematic.backbone.layers.polyline_encoder import split_point_stages

    enc = PointNetPolylineEncoder(in_channels=9, hidden_dim=32, num_layers=5, num_pre_layers=3, out_channels=64)
    enc = enc.to(META).train()
    points = _meta_randn(300, 9, requires_grad=True)
    rows = torch.empty(300, dtype=torch.long, device=META)
    out = split_point_stages(enc, points, rows, num_polylines=40, num_points=20, split_first_linear=split)
    assert out.device == META and out.shape == (40, 32)
    _backward(out, points)


def test_losses_and_nms_on_meta(on_meta):
    from mtr_kinematic.backbone import losses, motion_utils

    scores, trajs = _meta_randn(4, 64, requires_grad=True), _meta_randn(4, 64, 80, 7, requires_grad=True)
    gt, mask = _meta_randn(4, 80, 2), torch.empty(4, 80, dtype=torch.bool, device=META)
    nll, mode = losses.nll_loss_gmm_direct(scores, trajs[..., 0:5], gt, mask)
    vel = losses.masked_l1_velocity_loss(trajs[:, 0, :, 5:7], gt, mask)
    assert nll.device == mode.device == vel.device == META
    _backward(nll + vel, trajs)
    ret_trajs, ret_scores, ret_idx = motion_utils.batch_nms(trajs.detach(), scores.detach().softmax(-1), 2.5, 6)
    assert ret_trajs.shape == (4, 6, 80, 7) and ret_idx.device == META and ret_scores.shape == (4, 6)
    terms = motion_utils.ade_of_waymo_terms(trajs.detach()[..., 0:2], gt, mask)
    assert terms.device == META and terms.shape == (3,)


def test_knn_and_map_collection_run_on_meta(on_meta):
    from mtr_kinematic.backbone.ops import knn_dense, nearest_set_to_waypoints

    idx = knn_dense(_meta_randn(3, 50, 3), torch.empty(3, 50, dtype=torch.bool, device=META), 16, kernels="device")
    pts = _meta_randn(3, 100, 2)
    sets = nearest_set_to_waypoints(_meta_randn(3, 64, 80, 2), pts, 32, max_distance=1e7, kernels="device")
    assert idx.device == sets.device == META and idx.shape == (3, 50, 16) and sets.shape == (3, 64, 32)


# ------------------------------------------------------------------------- data-dependent shapes, whole model
@pytest.fixture
def no_numpy(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("Tensor.numpy() on the device path")

    monkeypatch.setattr(torch.Tensor, "numpy", refuse)


@pytest.mark.parametrize("method", ["base", "f3", "f4"])
def test_whole_model_makes_no_tensor_off_its_device(method, tmp_path: Path, no_numpy):
    """The device path of the whole model, a training step (dropout on) and an eval forward, on CPU inputs with the
    default device set to ``meta``: every tensor it makes is placed explicitly (a stray one would be meta and fail)."""
    cfg = load_config(ROOT_DIR / "cfgs" / "waymo" / f"mtr_{method}_100pct.yaml").MODEL
    cfg.MOTION_DECODER.INTENTION_POINTS_FILE = str(write_random_intention_points(tmp_path / "ip.pkl"))
    torch.manual_seed(0)
    model = MotionTransformer(cfg)
    batch = make_random_batch(num_scenes=2, centers_per_scene=(2, 1), num_objects=12, num_polylines=40, seed=1)
    set_kernels(model, "device")
    with torch.device(META):
        model.train()
        loss, tb_dict, _ = model(copy.deepcopy(batch))
        loss.backward()
        model.eval()
        with torch.no_grad():
            out = model(copy.deepcopy(batch))
    assert loss.device.type == "cpu" and torch.isfinite(loss) and isinstance(tb_dict["loss"], float)
    assert all(p.grad.device.type == "cpu" for p in model.parameters() if p.grad is not None)
    assert out["pred_trajs"].device.type == "cpu" and torch.isfinite(out["pred_trajs"]).all()


def test_the_meta_check_catches_a_stray_cpu_tensor(on_meta):
    """The premise of the tests above: a CPU tensor made inside code that works on meta tensors fails."""
    x = _meta_randn(4)
    with pytest.raises(RuntimeError, match="expected device meta|is not on the expected device"):
        x + torch.ones(4, device="cpu")
    with pytest.raises(RuntimeError):
        bool(x.sum() > 0)

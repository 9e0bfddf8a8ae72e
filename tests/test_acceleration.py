"""Opt-in compile / mixed precision / bucket padding (mtr_kinematic.backbone.acceleration) against float32 eager."""

from __future__ import annotations

import copy
import subprocess
import sys

import pytest
import torch
from easydict import EasyDict

from mtr_kinematic.backbone import MotionTransformer
from mtr_kinematic.backbone import acceleration as acc
from mtr_kinematic.backbone.layers import TransformerEncoderLayer
from mtr_kinematic.config import ROOT_DIR, load_config
from mtr_kinematic.testing import make_random_batch, write_random_intention_points

# measured on the tiny batch below with random weights (loss ~1e4..1e5): bf16 2-4e-2, fp16 about 1e-3
BF16_LOSS_RTOL = 0.1
FP16_LOSS_RTOL = 1e-2
COMPILE_RTOL = 1e-5  # compiling reorders float sums only


@pytest.fixture(scope="module")
def model_cfg(tmp_path_factory):
    ip = write_random_intention_points(tmp_path_factory.mktemp("acc") / "ip.pkl")
    cfg = copy.deepcopy(load_config(ROOT_DIR / "cfgs" / "waymo" / "_base_" / "mtr_2m.yaml").MODEL)
    cfg.MOTION_DECODER.INTENTION_POINTS_FILE = str(ip)
    return cfg


def _model(cfg, seed=0) -> MotionTransformer:
    torch.manual_seed(seed)
    model = MotionTransformer(cfg)
    for m in model.modules():  # dropout off so that runs are comparable
        if isinstance(m, torch.nn.Dropout):
            m.p = 0.0
        if isinstance(getattr(m, "dropout", None), float):
            m.dropout = 0.0
    return model


def _batch(seed=7, **kw):
    return make_random_batch(num_scenes=2, centers_per_scene=(2, 1), num_objects=10, num_polylines=30, seed=seed, **kw)


def _train_step(model, batch, amp="off", net=None, scaler=None):
    net = model if net is None else net
    model.train()
    model.zero_grad(set_to_none=True)
    with acc.autocast(amp, "cpu"):
        loss, tb_dict, _ = net(copy.deepcopy(batch))
    (scaler.scale(loss) if scaler is not None else loss).backward()
    if scaler is not None:
        opt = torch.optim.SGD(model.parameters(), lr=0.0)
        scaler.unscale_(opt)
    grads = {k: p.grad.detach().clone() for k, p in model.named_parameters() if p.grad is not None}
    return float(loss.detach()), tb_dict, grads


# ----------------------------------------------------------------------------- small pieces
def test_compile_requested_flag_and_config():
    assert acc.compile_requested(EasyDict(OPTIMIZATION={"COMPILE": False}), True)
    assert acc.compile_requested(EasyDict(OPTIMIZATION={"COMPILE": True}), False)
    assert acc.compile_requested(EasyDict(OPTIMIZATION={"COMPILE": True}), None)
    assert not acc.compile_requested(EasyDict(OPTIMIZATION={}), None)
    assert not acc.compile_requested(EasyDict(), False)
    with pytest.raises(TypeError, match="OPTIMIZATION.COMPILE must be true or false"):
        acc.compile_requested(EasyDict(OPTIMIZATION={"COMPILE": "yes"}), None)


def test_autocast_and_grad_scaler_choices():
    lin = torch.nn.Linear(4, 3)
    x = torch.randn(2, 4)
    with acc.autocast("off", torch.device("cpu")):
        assert lin(x).dtype == torch.float32
    with acc.autocast("bf16", "cpu"):
        assert lin(x).dtype == torch.bfloat16
    with acc.autocast("fp16", "cpu"):
        assert lin(x).dtype == torch.float16
    assert acc.make_grad_scaler("off", "cpu") is None and acc.make_grad_scaler("bf16", "cpu") is None
    assert isinstance(acc.make_grad_scaler("fp16", "cpu"), torch.amp.GradScaler)
    with pytest.raises(ValueError, match=r"\['off', 'bf16', 'fp16'\]"):
        with acc.autocast("fp8", "cpu"):
            pass
    with pytest.raises(ValueError, match="amp must be one of"):
        acc.make_grad_scaler("half", "cpu")


def test_compile_model_disabled_returns_the_model_itself(model_cfg):
    model = _model(model_cfg)
    assert acc.compile_model(model, enabled=False) is model
    assert not hasattr(model, "_mtr_bucket_hook")


def test_bucket_padding_changes_neither_outputs_nor_loss(model_cfg):
    model = _model(model_cfg)
    batch = _batch()
    padded = acc.pad_batch_to_buckets(batch, agent_bucket=16, polyline_bucket=64)
    d, p = batch["input_dict"], padded["input_dict"]
    assert p["obj_trajs"].shape[1] == 16 and p["map_polylines"].shape[1] == 64
    assert p["obj_trajs_future_mask"].shape[1] == 16 and p["map_polylines_center"].shape[1] == 64
    assert d["obj_trajs"].shape[1] == 10  # the input is not modified
    assert not p["obj_trajs_mask"][:, 10:].any() and not p["map_polylines_mask"][:, 30:].any()
    model.eval()
    with torch.no_grad():
        out = model(copy.deepcopy(batch))
        out_p = model(copy.deepcopy(padded))
    torch.testing.assert_close(out_p["pred_trajs"], out["pred_trajs"], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(out_p["pred_scores"], out["pred_scores"], rtol=1e-5, atol=1e-6)
    loss, _, grads = _train_step(model, batch)
    loss_p, _, grads_p = _train_step(model, padded)
    assert loss_p == pytest.approx(loss, rel=1e-5)
    assert grads.keys() == grads_p.keys()
    with pytest.raises(ValueError, match="buckets must be positive"):
        acc.pad_batch_to_buckets(batch, 0, 64)


@pytest.mark.parametrize("amp", ["bf16", pytest.param("fp16", marks=pytest.mark.slow)])  # fp16 on CPU: ~20 s
def test_amp_training_step_is_close_to_float32(model_cfg, amp):
    """One autocast training step (fp16 with a GradScaler, as the engine runs it): finite gradients of the
    same parameters, loss within the stated tolerance of the float32 eager step."""
    batch = _batch()
    ref_model, model = _model(model_cfg), _model(model_cfg)
    loss_ref, _, grads_ref = _train_step(ref_model, batch)
    scaler = acc.make_grad_scaler(amp, "cpu")
    loss, tb_dict, grads = _train_step(model, batch, amp=amp, scaler=scaler)
    rtol = BF16_LOSS_RTOL if amp == "bf16" else FP16_LOSS_RTOL
    assert abs(loss - loss_ref) <= rtol * abs(loss_ref), (loss, loss_ref)
    assert grads.keys() == grads_ref.keys()
    if scaler is not None:  # fp16: overflowing scaled gradients are detected and the scale backs off
        for _ in range(8):  # random weights give gradients up to ~1e5: back off by 2**-4 per try (engine: 0.5)
            if all(torch.isfinite(g).all() for g in grads.values()):
                break
            scaler.update(scaler.get_scale() / 16.0)
            loss, tb_dict, grads = _train_step(model, batch, amp=amp, scaler=scaler)
    assert all(torch.isfinite(g).all() for g in grads.values())
    rel = max((grads[k] - grads_ref[k]).abs().max().item() for k in grads_ref) / max(
        g.abs().max().item() for g in grads_ref.values()
    )
    print(
        f"{amp}: loss {loss:.6g} vs float32 {loss_ref:.6g} (rel {abs(loss - loss_ref) / abs(loss_ref):.2e}), "
        f"gradients rel {rel:.2e}"
    )
    assert torch.isfinite(torch.tensor(loss))


def test_compile_model_on_a_layer_matches_eager():
    """compile_model's plumbing on a small dense layer (aot_eager: graph capture without C++ codegen, seconds)."""
    torch.manual_seed(0)
    layer = TransformerEncoderLayer(d_model=16, nhead=2, dim_feedforward=32, dropout=0.0)
    src = torch.randn(5, 3, 16, requires_grad=True)
    pos = torch.randn(5, 3, 16)
    compiled = acc.compile_model(layer, enabled=True, pad_to_buckets=False, backend="aot_eager")
    assert compiled._orig_mod is layer
    out_c = compiled(src, pos=pos)
    g_c = torch.autograd.grad(out_c.square().sum(), [src] + list(layer.parameters()))
    out_e = layer(src, pos=pos)
    g_e = torch.autograd.grad(out_e.square().sum(), [src] + list(layer.parameters()))
    torch.testing.assert_close(out_c, out_e, rtol=COMPILE_RTOL, atol=1e-6)
    for a, b in zip(g_c, g_e):
        torch.testing.assert_close(a, b, rtol=COMPILE_RTOL, atol=1e-6)


_MALLINFO_CHILD = r"""
import ctypes, sys, torch
from mtr_kinematic.backbone import acceleration as acc

class MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2
applied = acc.tune_cpu_allocator() if sys.argv[1] == "tuned" else False
before = libc.mallinfo2().hblkhd  # bytes in mmap'd blocks already (imports, earlier allocations)
x = torch.ones(1 << 24)  # 64 MiB: above glibc's largest dynamic mmap threshold (32 MiB)
mmapped = libc.mallinfo2().hblkhd - before  # bytes x added to the mmap'd blocks
total = float(x.sum())
del x
kept = libc.mallinfo2().fordblks  # free bytes the heap keeps after x is freed
print(applied, mmapped, kept, total)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt: Linux only")
def test_tune_cpu_allocator_serves_large_blocks_from_the_heap():
    """What the tuning promises, read from glibc's own statistics (``mallinfo2``) in fresh processes (the setting
    is process-wide): untuned, a 64 MiB tensor is an ``mmap`` of its own, unmapped when freed (its pages faulted in
    afresh on every such allocation); tuned, it comes from the heap, and the heap keeps it when it is freed.
    Numbers are unaffected."""
    out = {}
    for mode in ("plain", "tuned"):
        res = subprocess.run([sys.executable, "-c", _MALLINFO_CHILD, mode], capture_output=True, text=True, check=True)
        applied, mmapped, kept, total = res.stdout.split()
        out[mode] = (applied == "True", int(mmapped), int(kept), float(total))
    size = (1 << 24) * 4
    assert out["tuned"][0] and not out["plain"][0]
    assert out["plain"][1] >= size and out["tuned"][1] < size // 16, out  # x an mmap'd block of its own vs not
    assert out["tuned"][2] >= size > out["plain"][2], out  # the freed 64 MiB kept in the heap vs returned
    assert out["plain"][3] == out["tuned"][3] == float(1 << 24)


# ----------------------------------------------------------------------------- whole model (slow on CPU)
@pytest.mark.slow
@pytest.mark.parametrize("backend", ["aot_eager", "inductor"])
def test_compiled_model_training_step_matches_eager(model_cfg, backend):
    """The whole MotionTransformer through compile_model (buckets on): loss, tb values and gradients match
    float32 eager (aot_eager about 2 min on the 2-core box, inductor longer: C++ codegen per graph)."""
    batch = _batch()
    ref_model, model = _model(model_cfg), _model(model_cfg)
    loss_ref, tb_ref, grads_ref = _train_step(ref_model, batch)
    net = acc.compile_model(model, enabled=True, backend=backend)
    loss, tb_dict, grads = _train_step(model, batch, net=net)
    assert loss == pytest.approx(loss_ref, rel=COMPILE_RTOL)
    assert tb_dict.keys() == tb_ref.keys()
    scale = max(g.abs().max().item() for g in grads_ref.values())
    worst = max((grads[k] - grads_ref[k]).abs().max().item() for k in grads_ref) / scale
    assert worst <= 1e-3, worst  # float32 gradients through train-mode BatchNorm, as the equivalence tests

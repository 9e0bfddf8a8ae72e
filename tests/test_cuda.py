"""The portable model and the kinematic heads on CUDA give the CPU's results (skipped without a GPU)."""
from __future__ import annotations

import copy
from pathlib import Path

import pytest
import torch

from mtr_kinematic.backbone import MotionTransformer
from mtr_kinematic.config import ROOT_DIR, load_config
from mtr_kinematic.testing import make_random_batch, write_random_intention_points

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


@pytest.mark.parametrize("method", ["base", "f3", "f4"])
def test_cuda_matches_cpu(method, tmp_path: Path):
    ip = write_random_intention_points(tmp_path / "ip.pkl")
    cfg = load_config(ROOT_DIR / "cfgs" / "waymo" / f"mtr_{method}_100pct.yaml")
    cfg.MODEL.MOTION_DECODER.INTENTION_POINTS_FILE = str(ip)
    torch.manual_seed(0)
    cpu = MotionTransformer(cfg.MODEL).eval()
    gpu = copy.deepcopy(cpu).to("cuda")
    assert gpu.motion_decoder.intention_points_table.device.type == "cuda"
    batch = make_random_batch(num_scenes=2, centers_per_scene=(2, 1), num_objects=10, num_polylines=30, seed=7)
    with torch.no_grad():
        out_cpu = cpu(copy.deepcopy(batch))
        out_gpu = gpu(copy.deepcopy(batch))  # input_dict stays on the CPU, as the dataloader gives it
    torch.testing.assert_close(out_gpu["pred_trajs"].cpu(), out_cpu["pred_trajs"], rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(out_gpu["pred_scores"].cpu(), out_cpu["pred_scores"], rtol=1e-3, atol=1e-4)
    gpu.train()
    loss, _, _ = gpu(copy.deepcopy(batch))
    loss.backward()
    assert torch.isfinite(loss) and all(torch.isfinite(p.grad).all() for p in gpu.parameters() if p.grad is not None)


@pytest.mark.parametrize("amp", ["bf16", "fp16"])
def test_cuda_autocast_training_step(amp, tmp_path: Path):
    """bf16 / fp16 autocast (fp16 with the GradScaler) on CUDA: a finite training step close to float32."""
    from mtr_kinematic.backbone import acceleration as acc

    ip = write_random_intention_points(tmp_path / "ip.pkl")
    cfg = load_config(ROOT_DIR / "cfgs" / "waymo" / "_base_" / "mtr_2m.yaml")
    cfg.MODEL.MOTION_DECODER.INTENTION_POINTS_FILE = str(ip)
    torch.manual_seed(0)
    model = MotionTransformer(cfg.MODEL).to("cuda").eval()
    batch = make_random_batch(num_scenes=2, centers_per_scene=(2, 1), num_objects=10, num_polylines=30, seed=7)
    with torch.no_grad():
        ref = model(copy.deepcopy(batch))["pred_trajs"].float()
        with acc.autocast(amp, "cuda"):
            out = model(copy.deepcopy(batch))["pred_trajs"].float()
    assert ((out - ref).abs().max() / ref.abs().max()).item() < 0.05
    model.train()
    scaler = acc.make_grad_scaler(amp, "cuda")
    with acc.autocast(amp, "cuda"):
        loss, _, _ = model(copy.deepcopy(batch))
    (scaler.scale(loss) if scaler is not None else loss).backward()
    assert torch.isfinite(loss)

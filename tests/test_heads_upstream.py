"""The kinematic head inside upstream MTR's own MotionTransformer (needs MTR_ROOT; CPU stand-ins for its ops)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

import mtr_kinematic
from mtr_kinematic.config import load_config
from mtr_kinematic.heads.adapter import KinematicAdapter
from mtr_kinematic.testing import make_random_batch
from mtr_kinematic.testing.upstream import STOCK_INTENTION_POINTS, import_upstream_mtr

CFG_DIR = Path(__file__).resolve().parents[1] / "cfgs" / "waymo"


@pytest.mark.upstream
@pytest.mark.parametrize("name, residual", [("mtr_f3_1pct.yaml", False), ("mtr_mixed_1pct.yaml", True)])
def test_upstream_builder_trains_and_evaluates_kinematic_head(name, residual, mtr_root, upstream_intention_points_path):
    """The paper's F3 head, and the per-type head (KINEMATICS.PER_TYPE) with KINEMATICS.RESIDUAL."""
    cfg = load_config(CFG_DIR / name)
    cfg.MODEL.MOTION_DECODER.INTENTION_POINTS_FILE = STOCK_INTENTION_POINTS  # served by the harness
    cfg.MODEL.MOTION_DECODER.KINEMATICS.RESIDUAL = residual
    with import_upstream_mtr(mtr_root, upstream_intention_points_path) as up:
        mtr_kinematic.register()
        mtr_kinematic.register()  # idempotent
        import sys

        upstream_decoders = sys.modules["mtr.models.motion_decoder"]
        cls = upstream_decoders.__all__["KinematicMTRDecoder"]
        assert issubclass(cls, upstream_decoders.MTRDecoder)
        assert upstream_decoders.KinematicMTRDecoder is cls

        torch.manual_seed(0)
        model = up.MotionTransformer(cfg.MODEL)  # upstream's own builder reads the registry
        assert type(model.motion_decoder) is cls
        assert isinstance(model.motion_decoder.motion_reg_heads[0][-1], KinematicAdapter)

        # centre types V, P | P | C: every type's rollout runs
        batch = make_random_batch(num_scenes=3, centers_per_scene=(2, 1, 1), num_objects=10, num_polylines=30, seed=3)
        opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
        model.train()
        loss, tb_dict, disp_dict = model(batch)
        assert torch.isfinite(loss) and "loss_layer1_reg_gmm" in tb_dict
        opt.zero_grad()
        loss.backward()
        head = model.motion_decoder.motion_reg_heads[-1]
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in head.parameters())
        before = [p.detach().clone() for p in head.parameters()]
        opt.step()
        assert any(not torch.equal(a, b) for a, b in zip(before, head.parameters()))

        model.eval()
        with torch.no_grad():
            out = model(
                make_random_batch(num_scenes=3, centers_per_scene=(2, 1, 1), num_objects=10, num_polylines=30, seed=4)
            )
        assert out["pred_trajs"].shape == (4, 6, 80, 7)
        assert torch.isfinite(out["pred_trajs"]).all() and torch.isfinite(out["pred_scores"]).all()

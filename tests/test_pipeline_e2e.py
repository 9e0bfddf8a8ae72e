"""End to end: synthetic Scenario TFRecords -> preprocessing -> intention points -> dataset -> collate ->
portable model (kinematic head) train step and eval -> result.pkl-style prediction dicts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mtr_kinematic.backbone import MotionTransformer
from mtr_kinematic.config import ROOT_DIR, load_config
from mtr_kinematic.data import build_dataloader
from mtr_kinematic.data.intention_points import compute_intention_points, load_intention_points, save_intention_points
from mtr_kinematic.data.preprocess import preprocess_dataset
from mtr_kinematic.synthetic import write_synthetic_shards


@pytest.fixture(scope="module")
def processed(tmp_path_factory):
    root = tmp_path_factory.mktemp("womd")
    write_synthetic_shards(root / "raw" / "training", num_scenarios=6, num_shards=2, seed=5, split="training")
    write_synthetic_shards(root / "raw" / "validation", num_scenarios=3, num_shards=1, seed=6, split="validation")
    reports = preprocess_dataset(root / "raw", root / "processed", splits=["training", "validation"], progress=False)
    assert [r.errors for r in reports] == [[], []]
    assert [r.num_scenarios for r in reports] == [6, 3]
    return root


def test_synthetic_to_model(processed):
    cfg = load_config(ROOT_DIR / "cfgs" / "waymo" / "mtr_f3_100pct.yaml")
    cfg.DATA_CONFIG.DATA_ROOT = str(processed / "processed")
    train_set, train_loader, _ = build_dataloader(cfg.DATA_CONFIG, batch_size=2, dist=False, workers=0, training=True)
    assert len(train_set) == 6
    points = compute_intention_points(train_set, num_points=64, seed=0, progress=False)
    ip_file = save_intention_points(points, processed / "cluster_64_center_dict.pkl")
    loaded = load_intention_points(ip_file)
    assert set(loaded) == {"TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST"}
    assert all(v.shape == (64, 2) and v.dtype == np.float64 for v in loaded.values())
    cfg.MODEL.MOTION_DECODER.INTENTION_POINTS_FILE = str(ip_file)

    torch.manual_seed(0)
    model = MotionTransformer(cfg.MODEL).train()
    batch = next(iter(train_loader))
    loss, tb_dict, _ = model(batch)
    assert torch.isfinite(loss)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)

    test_set, test_loader, _ = build_dataloader(cfg.DATA_CONFIG, batch_size=3, dist=False, workers=0, training=False)
    model.eval()
    with torch.no_grad():
        out = model(next(iter(test_loader)))
    n = out["input_dict"]["center_objects_type"].shape[0]
    assert out["pred_trajs"].shape == (n, 6, 80, 7) and torch.isfinite(out["pred_trajs"]).all()
    pred_dicts = test_set.generate_prediction_dicts(out)
    assert len(pred_dicts) == 3  # one list per scene
    first = pred_dicts[0][0]
    assert first["pred_trajs"].shape == (6, 80, 2) and first["gt_trajs"].shape == (91, 10)
    # the first predicted step lies within a few metres of the centre object's current world position
    cur = first["gt_trajs"][10, 0:2]
    assert np.linalg.norm(first["pred_trajs"][:, 0] - cur, axis=-1).max() < 20.0

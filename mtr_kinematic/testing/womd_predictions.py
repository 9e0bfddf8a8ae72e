"""Helpers shared by the evaluation tests (prediction dicts from the real WOMD scenario)."""

from __future__ import annotations

import math
from pathlib import Path

import torch
from easydict import EasyDict

from mtr_kinematic.data.collate import collate_batch
from mtr_kinematic.data.dataset import WaymoDataset
from mtr_kinematic.data.preprocess import preprocess_dataset

SCORES = [0.5, 0.2, 0.12, 0.09, 0.06, 0.03]
"""Distinct mode scores (no ties), the first the highest."""


def real_predictions(womd_scenario_path: Path, tmp_path: Path, with_covs: bool = True):
    """Preprocess the real scenario (as a validation split) and build prediction dicts from its ground
    truth: mode 0 is the ground truth, modes 1-5 lie 8, 16, ... m to the left, sigma 0.5 m, scores
    :data:`SCORES`. Returns ``(dataset, pred_dicts, processed_root)``."""
    raw = tmp_path / "raw" / "validation"
    raw.mkdir(parents=True)
    (raw / womd_scenario_path.name).symlink_to(womd_scenario_path)
    preprocess_dataset(tmp_path / "raw", tmp_path / "out", splits=["validation"], workers=1, progress=False)
    cfg = EasyDict(
        {
            "DATASET": "WaymoDataset",
            "DATA_ROOT": str(tmp_path / "out"),
            "SPLIT_DIR": {"train": "processed_scenarios_validation", "test": "processed_scenarios_validation"},
            "INFO_FILE": {"train": "processed_scenarios_val_infos.pkl", "test": "processed_scenarios_val_infos.pkl"},
            "SAMPLE_INTERVAL": {"train": 1, "test": 1},
            "INFO_FILTER_DICT": {"filter_info_by_object_type": ["TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST"]},
            "POINT_SAMPLED_INTERVAL": 1,
            "NUM_POINTS_EACH_POLYLINE": 20,
            "VECTOR_BREAK_DIST_THRESH": 1.0,
            "NUM_OF_SRC_POLYLINES": 768,
            "CENTER_OFFSET_OF_MAP": [30.0, 0],
        }
    )
    ds = WaymoDataset(cfg, training=False)
    batch = collate_batch([ds[0]])
    gt = batch["input_dict"]["center_gt_trajs"]  # (N, 80, 4) agent frame
    n = gt.shape[0]
    pred = torch.zeros(n, 6, 80, 7)
    pred[:, :, :, 0:2] = gt[:, None, :, 0:2]
    pred[:, 1:, :, 1] += 8.0 * torch.arange(1, 6)[:, None].float()  # other modes: 8 m, 16 m, ... to the left
    pred[:, :, :, 2:4] = math.log(0.5)
    batch["pred_trajs"] = pred
    batch["pred_scores"] = torch.tensor(SCORES).repeat(n, 1)
    return ds, ds.generate_prediction_dicts(batch, with_covs=with_covs), tmp_path / "out"

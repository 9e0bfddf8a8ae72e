"""Representation error (mtr_kinematic.evaluation.representation, tools/kinematic_fit.py)."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import torch

from mtr_kinematic.evaluation import representation as rep
from mtr_kinematic.kinematics import InitialState, rollout
from mtr_kinematic.testing.launchers import REPO_ROOT

F64 = torch.float64


def _tracks():
    """Four tracks: an F4 drive (representable by every formulation's fit), a pedestrian stepping sideways from
    standing (F4 cannot), a reversing car, and a late start."""
    T = 80
    k = torch.arange(1, T + 1, dtype=F64)
    acts = torch.zeros(1, T, 2, dtype=F64)
    acts[0, :, 1] = 0.1
    drive = rollout(
        "F4",
        acts,
        None,
        {
            "vx0": torch.tensor([8.0], dtype=F64),
            "vy0": torch.zeros(1, dtype=F64),
            "length": torch.tensor([4.5], dtype=F64),
        },
        variance="uniform",
    ).mu[0]
    side = torch.zeros(T, 2, dtype=F64)
    side[:, 1] = 1.2 * 0.1 * k
    back = torch.stack([-3.0 * 0.1 * k, torch.zeros(T, dtype=F64)], -1)
    late = drive.clone()
    pos = torch.stack([drive, side, back, late])
    valid = torch.ones(4, T, dtype=torch.bool)
    valid[3, :20] = False
    init = InitialState(
        vx0=torch.tensor([8.0, 0.0, -3.0, 8.0], dtype=F64),
        vy0=torch.zeros(4, dtype=F64),
        heading0=torch.zeros(4, dtype=F64),
        length=torch.tensor([4.5, 1.0, 4.5, 4.5], dtype=F64),
    )
    return pos, valid, init, np.array(["TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_VEHICLE", "TYPE_CYCLIST"])


def test_fit_tracks_errors_and_bound_shares():
    pos, valid, init, types = _tracks()
    fits = rep.fit_tracks(pos, valid, init)
    for f in ("F1", "F3"):
        assert fits[f"{f}/measured"]["ade"].max() < 1e-9
        assert fits[f"{f}/free"] is fits[f"{f}/measured"]
    f4 = fits["F4/measured"]
    assert f4["ade"][0] < 1e-9 and f4["ade"][2] < 1e-9  # the drive and the reversing car
    assert f4["ade"][1] > 0.1 and f4["steer_steps"][1] > 0  # the bicycle cannot start sideways
    assert fits["F4/free"]["ade"][1] < 1e-9  # ... unless its initial heading is free
    assert fits["F3/measured"]["reverse_steps"][2] == 80 and fits["F3/measured"]["moving_steps"][2] == 80
    assert fits["F2/measured"]["ade"].max() < 1e-9
    assert np.isnan(fits["F1/measured"]["fde3"][3]) is np.False_  # step 29 is valid in the late start
    summary = rep.summarize(fits, types)
    assert summary["ALL"]["tracks"] == 4 and summary["VEHICLE"]["tracks"] == 2
    ped = summary["PEDESTRIAN"]["F4/measured"]
    assert ped["steer_share"] > 0 and ped["ade"]["n"] == 1
    assert summary["VEHICLE"]["F3/measured"]["reverse_share"] == pytest.approx(0.5)  # one of two cars reverses
    table = rep.markdown_table(summary, "t")
    assert table.count("| F4 |") == 4 and "| PEDESTRIAN | 1 | F4 |" in table and "reverse 50.0 %" in table


def test_tool_on_hand_built_scenes(tmp_path):
    from test_dataset import make_scene, write_data_root

    root = write_data_root(
        tmp_path / "d",
        [make_scene(3), make_scene(4)],
        split="processed_scenarios_validation",
        info_file="processed_scenarios_val_infos.pkl",
    )
    sys.path.insert(0, str(REPO_ROOT / "tools"))
    import kinematic_fit

    out = tmp_path / "fit"
    assert kinematic_fit.main([str(root), "--out", str(out)]) == 0
    record = json.loads((out / "kinematic_fit.json").read_text())
    assert record["split"] == "validation" and record["scenes"] == 2 and record["summary"]["ALL"]["tracks"] > 0
    assert record["summary"]["ALL"]["F1/measured"]["ade"]["max"] < 1e-4  # float32 ground truth
    assert "| ALL |" in (out / "kinematic_fit.md").read_text()
    for name in ("ade_hist.png", "fde8_hist.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert kinematic_fit.main([str(root), "--out", str(out), "--tracks", "all", "--no_free_init", "--no_plots"]) == 0
    assert (
        json.loads((out / "kinematic_fit.json").read_text())["summary"]["ALL"]["tracks"]
        > record["summary"]["ALL"]["tracks"]
    )
    assert kinematic_fit.main([str(root), "--out", str(out), "--split", "nope"]) == 2
    assert kinematic_fit.main([str(tmp_path / "missing"), "--out", str(out)]) == 2


def test_tool_on_the_real_scenario(womd_scenario_path, tmp_path):
    from mtr_kinematic.data.preprocess import preprocess_dataset

    raw = tmp_path / "raw" / "validation"
    raw.mkdir(parents=True)
    (raw / womd_scenario_path.name).symlink_to(womd_scenario_path)
    preprocess_dataset(tmp_path / "raw", tmp_path / "proc", workers=1, progress=False)
    sys.path.insert(0, str(REPO_ROOT / "tools"))
    import kinematic_fit

    out = tmp_path / "fit"
    assert kinematic_fit.main([str(tmp_path / "proc"), "--out", str(out), "--no_plots"]) == 0
    summary = json.loads((out / "kinematic_fit.json").read_text())["summary"]
    assert summary["ALL"]["tracks"] > 0 and summary["VEHICLE"]["tracks"] > 0
    assert summary["ALL"]["F1/measured"]["ade"]["max"] < 1e-4 and summary["ALL"]["F3/measured"]["ade"]["max"] < 1e-4

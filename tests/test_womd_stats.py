"""Tests for the scene statistics (mtr_kinematic.data.stats, tools/womd_stats.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mtr_kinematic.data import stats as st

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def real_root(womd_scenario_path, tmp_path) -> Path:
    """The real WOMD scenario preprocessed into a temp folder (skips without it)."""
    from mtr_kinematic.data.preprocess import preprocess_dataset

    root = tmp_path / "real_womd"
    raw = root / "raw" / "training"
    raw.mkdir(parents=True)
    (raw / "training.tfrecord-00000-of-00001").symlink_to(womd_scenario_path)
    (report,) = preprocess_dataset(root / "raw", root / "out", splits=["training"], workers=1, progress=False)
    assert report.errors == []
    return root / "out"


def test_real_scenario_known_counts(real_root):
    (stats,) = st.collect_stats(real_root)
    sc = stats.scalars
    assert (sc["tracks"], sc["tracks_vehicle"], sc["tracks_pedestrian"], sc["tracks_cyclist"]) == (83, 70, 10, 3)
    assert sc["map_features"] == 301
    assert sc["map_points"] == 19636
    for kind in ("vehicle", "pedestrian", "cyclist"):
        assert sc[f"moving_{kind}"] + sc[f"static_{kind}"] == sc[f"tracks_{kind}"]
    assert sum(sc[f"map_{k}"] for k in st.MAP_KINDS) == 301
    assert sc["polylines_20"] > 768, "the real scene exceeds the dataset's 768-polyline budget"
    assert sc["ttp"] == sc["ttp_vehicle"] + sc["ttp_pedestrian"] + sc["ttp_cyclist"] >= 1
    # Moving vehicles of a real scene: city speeds, centimetre jitter, close to the lanes.
    pooled = stats.pooled
    assert 5.0 < np.median(pooled["speed_vehicle"]) < 20.0
    assert 0.005 < np.median(pooled["jitter_moving_vehicle"]) < 0.1
    assert np.median(pooled["lane_dist_moving_vehicle"]) < 1.0


def _sample(trajs: np.ndarray, types, lane_y: float = 0.0, ttp=(0,)) -> dict:
    """A hand-built sample dict: one straight lane along x at y = lane_y (0.5 m spacing)."""
    x = np.arange(-50.0, 300.0, 0.5)
    lane = np.stack([x, np.full_like(x, lane_y), np.zeros_like(x)], axis=1)
    polylines = np.concatenate([lane, np.zeros((len(x), 3)), np.full((len(x), 1), 2.0)], axis=1).astype(np.float32)
    return {
        "scenario_id": "hand",
        "track_infos": {
            "object_id": list(range(len(trajs))),
            "object_type": list(types),
            "trajs": trajs.astype(np.float32),
        },
        "map_infos": {
            "lane": [{"id": 1, "polyline_index": (0, len(x))}],
            "road_line": [],
            "road_edge": [],
            "stop_sign": [],
            "crosswalk": [],
            "speed_bump": [],
            "all_polylines": polylines,
        },
        "dynamic_map_infos": {"lane_id": [np.zeros((1, 0))] * 91},
        "tracks_to_predict": {
            "track_index": list(ttp),
            "difficulty": [1] * len(ttp),
            "object_type": [types[i] for i in ttp],
        },
        "objects_of_interest": [],
        "current_time_index": 10,
    }


def test_scene_stats_on_hand_built_tracks():
    t = np.arange(91) * 0.1
    trajs = np.zeros((3, 91, 10))
    # Track 0: vehicle at 10 m/s along x, 1.5 m left of the lane, fully valid.
    trajs[0, :, 0] = 10.0 * t
    trajs[0, :, 1] = 1.5
    trajs[0, :, 7] = 10.0
    trajs[0, :, 9] = 1
    # Track 1: parked vehicle 4 m from the lane, valid from step 20 (late) with a gap at 50-54.
    trajs[1, :, 0:2] = [30.0, -4.0]
    trajs[1, :, 9] = 1
    trajs[1, :20, 9] = 0
    trajs[1, 50:55, 9] = 0
    # Track 2: pedestrian walking in a circle of radius 5 m at 1 m/s (yaw rate 0.2 rad/s), ends at step 60.
    ang = 0.2 * t
    trajs[2, :, 0] = 5.0 * np.cos(ang)
    trajs[2, :, 1] = 20.0 + 5.0 * np.sin(ang)
    trajs[2, :, 6] = ang + np.pi / 2
    trajs[2, :, 7] = -np.sin(ang)
    trajs[2, :, 8] = np.cos(ang)
    trajs[2, :61, 9] = 1
    trajs[trajs[..., 9] == 0] = 0.0
    sc = st.scene_stats(_sample(trajs, ["TYPE_VEHICLE", "TYPE_VEHICLE", "TYPE_PEDESTRIAN"], ttp=(0, 2)))
    s = sc.scalars
    assert (s["tracks"], s["moving_vehicle"], s["static_vehicle"], s["moving_pedestrian"]) == (3, 1, 1, 1)
    assert s["static_share"] == pytest.approx(1 / 3)
    assert (s["ttp"], s["ttp_vehicle"], s["ttp_pedestrian"], s["ttp_moving_share"]) == (2, 1, 1, 1.0)
    assert (s["tracks_late"], s["tracks_early_end"], s["tracks_with_gap"], s["tracks_fully_valid"]) == (1, 1, 1, 1)
    valid_states = 91 + (91 - 20 - 5) + 61
    assert s["valid_share"] == pytest.approx(valid_states / (3 * 91))
    assert (s["map_features"], s["map_lane"], s["map_points"]) == (1, 1, 700)
    assert s["polylines_20"] == 35  # 700 points 0.5 m apart: one piece, 35 chunks of 20
    p = sc.pooled
    np.testing.assert_allclose(p["speed_vehicle"], 10.0, atol=1e-4)
    np.testing.assert_allclose(p["accel_vehicle"], 0.0, atol=1e-2)
    np.testing.assert_allclose(p["yaw_rate_vehicle"], 0.0, atol=1e-4)
    np.testing.assert_allclose(p["jitter_moving_vehicle"], 0.0, atol=1e-3)
    assert p["jitter_static_vehicle"].max() < 1e-6
    np.testing.assert_allclose(p["lane_dist_moving_vehicle"], 1.5, atol=1e-3)
    np.testing.assert_allclose(p["lane_dist_static_vehicle"], 4.0, atol=0.26)  # nearest lane point (0.5 m apart)
    np.testing.assert_allclose(p["yaw_rate_pedestrian"], 0.2, atol=1e-3)
    np.testing.assert_allclose(p["speed_pedestrian"], 1.0, atol=1e-4)
    # Second differences of a circle of radius r sampled every dt at speed v: r * (2 sin(v dt / 2r))^2.
    np.testing.assert_allclose(p["jitter_moving_pedestrian"], 5.0 * (2 * np.sin(0.01)) ** 2, rtol=1e-2)
    assert len(p["curvature_pedestrian"]) == 0  # 1 m/s is below the 2 m/s curvature threshold
    assert len(p["speed_cyclist"]) == 0


def test_summarize_and_table():
    a = st.SceneStats("a", {"tracks": 10.0}, {"speed_vehicle": np.array([1.0, 2.0, 3.0])})
    b = st.SceneStats("b", {"tracks": 30.0}, {"speed_vehicle": np.array([5.0])})
    summary = st.summarize([a, b])
    assert summary["scenes"] == 2
    assert summary["per_scene"]["tracks"]["median"] == 20.0 and summary["per_scene"]["tracks"]["max"] == 30.0
    assert summary["pooled"]["speed_vehicle"]["n"] == 4 and summary["pooled"]["speed_vehicle"]["median"] == 2.5
    table = st.format_table([summary, st.summarize([a])], ["two", "one"])
    assert "| statistic | two (2 scenes) | one (1 scenes) |" in table
    assert "| tracks | 20 [11, 29] (10-30) | 10 |" in table
    with pytest.raises(ValueError, match="no scenes"):
        st.summarize([])


def test_bad_root_names_the_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="processed_scenarios_training"):
        st.collect_stats(tmp_path)
    with pytest.raises(ValueError, match="split='train' is not one of"):
        st.collect_stats(tmp_path, split="train")
    bad = {"track_infos": {"object_type": ["TYPE_VEHICLE"], "trajs": np.zeros((1, 91, 9))}}
    with pytest.raises(ValueError, match=r"trajs must be \(N, T, 10\)"):
        st.scene_stats(bad)


def test_tool_table_json_histograms_and_compare(real_root, tmp_path):
    out_json = tmp_path / "s.json"
    res = subprocess.run(
        [
            sys.executable,
            str(REPO / "tools" / "womd_stats.py"),
            str(real_root),
            "--compare",
            str(real_root),
            "--names",
            "real",
            "again",
            "--json",
            str(out_json),
            "--hist-dir",
            str(tmp_path / "h"),
            "--hist-only",
            "speed_vehicle",
            "tracks",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr
    assert "| statistic | real (1 scenes) | again (1 scenes) |" in res.stdout
    assert "| map_points | 19636 | 19636 |" in res.stdout
    data = json.loads(out_json.read_text())
    assert data["real"]["per_scene"]["tracks"]["median"] == 83 == data["again"]["per_scene"]["tracks"]["max"]
    assert sorted(p.name for p in (tmp_path / "h").iterdir()) == ["speed_vehicle.png", "tracks.png"]
    bad = subprocess.run(
        [sys.executable, str(REPO / "tools" / "womd_stats.py"), str(tmp_path / "nothing")],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "processed_scenarios_training" in bad.stderr

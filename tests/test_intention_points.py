"""Intention points: upstream's file format, k-means, endpoints from data, the compute tool."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_dataset import make_cfg, make_scene, write_data_root

from mtr_kinematic.data.dataset import WaymoDataset
from mtr_kinematic.data.intention_points import (
    INTENTION_TYPES,
    cluster_endpoints,
    compute_intention_points,
    kmeans,
    load_intention_points,
    save_intention_points,
    scene_endpoints,
    validate_intention_points,
)

REPO = Path(__file__).resolve().parents[1]


def check_format(points: dict, k: int = 64) -> None:
    assert set(INTENTION_TYPES) <= set(points)
    for t in INTENTION_TYPES:
        assert isinstance(points[t], np.ndarray) and points[t].dtype == np.float64 and points[t].shape == (k, 2), t
        assert np.isfinite(points[t]).all()


def test_load_upstream_file(upstream_intention_points_path):
    pts = load_intention_points(upstream_intention_points_path)
    check_format(pts)
    raw = pickle.load(open(upstream_intention_points_path, "rb"))
    for t in INTENTION_TYPES:
        np.testing.assert_array_equal(pts[t], raw[t])
    veh = pts["TYPE_VEHICLE"]  # 8 s goals: mostly ahead, far for vehicles, near for pedestrians
    assert veh[:, 0].max() > 100 and veh[:, 0].min() > -60 and np.abs(veh[:, 1]).max() < 100
    assert np.abs(pts["TYPE_PEDESTRIAN"]).max() < np.abs(veh).max()


def test_format_validation_errors(tmp_path):
    good = {t: np.zeros((64, 2)) for t in INTENTION_TYPES}
    with pytest.raises(KeyError, match="TYPE_CYCLIST"):
        validate_intention_points({k: v for k, v in good.items() if k != "TYPE_CYCLIST"})
    with pytest.raises(ValueError, match=r"TYPE_VEHICLE.*\(64, 3\)"):
        validate_intention_points({**good, "TYPE_VEHICLE": np.zeros((64, 3))})
    with pytest.raises(ValueError, match="32 points, expected 64"):
        validate_intention_points({**good, "TYPE_PEDESTRIAN": np.zeros((32, 2))})
    with pytest.raises(ValueError, match="NaN"):
        validate_intention_points({**good, "TYPE_PEDESTRIAN": np.full((64, 2), np.nan)})
    with pytest.raises(TypeError, match="expected a dict"):
        validate_intention_points([1, 2])
    with pytest.raises(FileNotFoundError, match="compute_intention_points.py"):
        load_intention_points(tmp_path / "none.pkl")
    (tmp_path / "bad.pkl").write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="bad.pkl"):
        load_intention_points(tmp_path / "bad.pkl")
    out = save_intention_points(
        {t: np.arange(128, dtype=np.float32).reshape(64, 2) for t in INTENTION_TYPES}, tmp_path / "sub" / "p.pkl"
    )
    back = load_intention_points(out)
    check_format(back)
    np.testing.assert_array_equal(back["TYPE_CYCLIST"], np.arange(128).reshape(64, 2))
    assert list(out.parent.iterdir()) == [out]  # no temp file left behind


def test_kmeans_recovers_blobs_and_is_a_lloyd_fixed_point():
    rng = np.random.default_rng(0)
    true = np.array([[0.0, 0.0], [50.0, 0.0], [0.0, 40.0], [60.0, 60.0]])
    x = np.concatenate([c + rng.normal(0, 1.0, size=(300, 2)) for c in true])
    centres, labels, inertia = kmeans(x, 4, seed=1)
    d = np.linalg.norm(centres[:, None] - true[None], axis=-1)
    assert (d.min(1) < 0.3).all() and len(set(d.argmin(1))) == 4
    # fixed point: labels are nearest centres and each centre is the mean of its points
    np.testing.assert_array_equal(labels, np.linalg.norm(x[:, None] - centres[None], axis=-1).argmin(1))
    for j in range(4):
        np.testing.assert_allclose(centres[j], x[labels == j].mean(0), atol=1e-6)
    assert inertia == pytest.approx(((x - centres[labels]) ** 2).sum())
    again = kmeans(x, 4, seed=1)
    np.testing.assert_array_equal(again[0], centres)
    # a k-means++ + Lloyd solution is never worse than the blobs' own centres by much
    assert inertia <= ((x - true[np.linalg.norm(x[:, None] - true[None], axis=-1).argmin(1)]) ** 2).sum() * 1.001


def test_cluster_endpoints_small_counts():
    rng = np.random.default_rng(3)
    ten = rng.normal(size=(10, 2)) * 5
    pts = cluster_endpoints(np.concatenate([ten, ten]), 64)  # 20 endpoints, 10 distinct
    assert pts.shape == (64, 2) and pts.dtype == np.float64
    assert {tuple(p) for p in pts} == {tuple(p) for p in ten}
    with pytest.raises(ValueError, match="no endpoints"):
        cluster_endpoints(np.zeros((0, 2)), 64)


def test_compute_from_endpoints_format_extents_and_missing_type():
    rng = np.random.default_rng(7)
    vehicle = np.stack([rng.uniform(-5, 200, 3000), rng.normal(0, 12, 3000)], -1)
    ped = rng.normal(0, 6, size=(800, 2))
    pts = compute_intention_points({"TYPE_VEHICLE": vehicle, "TYPE_PEDESTRIAN": ped}, num_points=64, seed=0)
    check_format(pts)
    for t, src in (("TYPE_VEHICLE", vehicle), ("TYPE_PEDESTRIAN", ped)):
        # centres are means of points: inside the data's bounding box, and they spread over it
        assert (pts[t] >= src.min(0) - 1e-9).all() and (pts[t] <= src.max(0) + 1e-9).all()
        assert np.ptp(pts[t][:, 0]) > 0.5 * np.ptp(src[:, 0])
        assert len(np.unique(pts[t], axis=0)) == 64
    # no cyclist endpoint: the pooled centres
    pooled = cluster_endpoints(np.concatenate([vehicle, ped]), 64, seed=0)
    np.testing.assert_array_equal(pts["TYPE_CYCLIST"], pooled)
    again = compute_intention_points({"TYPE_VEHICLE": vehicle, "TYPE_PEDESTRIAN": ped}, num_points=64, seed=0)
    for t in INTENTION_TYPES:
        np.testing.assert_array_equal(again[t], pts[t])


def test_scene_endpoints_agree_with_dataset_ground_truth(tmp_path):
    scenes = [make_scene(60), make_scene(61, num_objects=10)]
    root = write_data_root(tmp_path / "d", scenes)
    ds = WaymoDataset(make_cfg(root), True)
    for k, scene in enumerate(scenes):
        item = ds[k]
        ends = scene_endpoints(scene)
        assert [t for t, _ in ends] == list(item["center_objects_type"])
        for i, (_, xy) in enumerate(ends):
            last = int(item["center_gt_final_valid_idx"][i])
            np.testing.assert_allclose(xy, item["center_gt_trajs"][i, last, 0:2], atol=2e-4)
    pts = compute_intention_points(ds, num_points=4, seed=0, progress=False)
    check_format(pts, k=4)


def test_compute_tool_on_synthetic_womd(tmp_path):
    synthetic = pytest.importorskip("mtr_kinematic.synthetic")
    preprocess = pytest.importorskip("mtr_kinematic.data.preprocess")
    raw = tmp_path / "raw"
    synthetic.write_synthetic_shards(raw / "training", num_scenarios=12, num_shards=2, seed=3, workers=1)
    preprocess.preprocess_dataset(raw, tmp_path / "out", splits=["training"], workers=1, progress=False)
    out = tmp_path / "ip.pkl"
    proc = subprocess.run(
        [
            sys.executable,
            str(REPO / "tools" / "compute_intention_points.py"),
            str(tmp_path / "out"),
            "--out",
            str(out),
            "--num-points",
            "16",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    assert "wrote" in proc.stdout
    pts = load_intention_points(out, num_points=16)
    check_format(pts, k=16)
    # sensible extents for 8 s goals in the agent frame
    assert np.abs(pts["TYPE_VEHICLE"]).max() < 300 and pts["TYPE_VEHICLE"][:, 0].max() > 5
    assert np.abs(pts["TYPE_PEDESTRIAN"]).max() < 40
    # the same data through the dataset gives the same endpoints
    cfg = make_cfg(tmp_path / "out")
    ds = WaymoDataset(cfg, True)
    direct = compute_intention_points(ds, num_points=16, seed=0, progress=False)
    for t in INTENTION_TYPES:
        np.testing.assert_allclose(direct[t], pts[t])
    proc = subprocess.run(
        [
            sys.executable,
            str(REPO / "tools" / "compute_intention_points.py"),
            str(tmp_path / "nope"),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "preprocess_waymo.py" in proc.stderr


def test_max_points_subsample_is_deterministic():
    rng = np.random.default_rng(1)
    ends = {
        "TYPE_VEHICLE": rng.normal(size=(500, 2)) * 30,
        "TYPE_PEDESTRIAN": rng.normal(size=(40, 2)),
        "TYPE_CYCLIST": rng.normal(size=(300, 2)) * 10,
    }
    a = compute_intention_points(ends, num_points=8, seed=2, max_points=100)
    b = compute_intention_points(ends, num_points=8, seed=2, max_points=100)
    full = compute_intention_points(ends, num_points=8, seed=2)
    for t in INTENTION_TYPES:
        np.testing.assert_array_equal(a[t], b[t])
    np.testing.assert_array_equal(a["TYPE_PEDESTRIAN"], full["TYPE_PEDESTRIAN"])  # fewer than max: all used
    assert not np.array_equal(a["TYPE_VEHICLE"], full["TYPE_VEHICLE"])

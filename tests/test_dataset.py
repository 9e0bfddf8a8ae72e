"""WaymoDataset, collate, subsets, filters, prediction export (tiny hand-built scene pickles in tmp_path)."""

from __future__ import annotations

import logging
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from easydict import EasyDict

from mtr_kinematic.data import DATASETS, build_dataloader, build_dataset
from mtr_kinematic.data.collate import collate_batch
from mtr_kinematic.data.dataset import AGENT_ATTRIBUTES, MAP_ATTRIBUTES, WaymoDataset

TYPES = ("TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST")
SIZES = {
    "TYPE_VEHICLE": (4.6, 1.9, 1.6),
    "TYPE_PEDESTRIAN": (0.8, 0.8, 1.8),
    "TYPE_CYCLIST": (1.9, 0.8, 1.7),
    "TYPE_OTHER": (1.0, 1.0, 1.0),
}


# --------------------------------------------------------------------------------------------------
# a small scene builder (upstream's pickle schema)


def make_scene(
    seed: int,
    num_objects: int = 7,
    num_roads: int = 6,
    future: bool = True,
    num_steps: int = 91,
    center_types: tuple[str, ...] | None = None,
    empty_map: bool = False,
) -> dict:
    """A random but well-formed scene dict with upstream's pickle schema.

    Tracks move with constant turn rate; velocity is not aligned with the heading; track 0 is the SDC; one
    track has no valid history step (filtered out by the dataset); a few random validity gaps.
    """
    rng = np.random.default_rng(seed)
    cur, dt = 10, 0.1
    types = [TYPES[i % 3] for i in range(num_objects)]
    types[-1] = "TYPE_OTHER"
    if center_types is not None:
        for i, t in enumerate(center_types):
            types[1 + i] = t
    trajs = np.zeros((num_objects, num_steps, 10), dtype=np.float32)
    for i, t in enumerate(types):
        x, y = rng.uniform(-60, 60, size=2)
        h = rng.uniform(-np.pi, np.pi)
        v = rng.uniform(0.5, 12.0) if t != "TYPE_PEDESTRIAN" else rng.uniform(0.3, 2.0)
        w = rng.uniform(-0.15, 0.15)
        z = rng.uniform(-1, 1)
        for s in range(num_steps):
            vx, vy = v * np.cos(h + 0.1) + rng.normal(0, 0.1), v * np.sin(h + 0.1) + rng.normal(0, 0.1)
            trajs[i, s] = [x, y, z, *SIZES[t], h, vx, vy, 1.0]
            x, y, h = x + v * np.cos(h) * dt, y + v * np.sin(h) * dt, h + w * dt
            v = max(0.0, v + rng.normal(0, 0.2))
    # validity gaps (never at the current step of tracks 0..3)
    for i in range(num_objects):
        for s in rng.choice(num_steps, size=4, replace=False):
            if not (i <= 3 and s == cur):
                trajs[i, s] = 0.0  # WOMD stores invalid states as zeros (valid = 0)
    trajs[num_objects - 2, : cur + 1] = 0.0  # no valid history: dropped by the dataset
    if not future:
        trajs[:, cur + 1 :] = 0.0
    ttp = [1, 2, 3] if num_objects > 4 else [1]
    # roads: polylines with 0.5 m spacing, straight or curved; features > 1 m apart
    points = []
    for _ in range(num_roads):
        n_pts = int(rng.integers(15, 70))
        x0, y0 = rng.uniform(-70, 70, size=2)
        h0, k = rng.uniform(-np.pi, np.pi), rng.uniform(-0.05, 0.05)
        s = np.arange(n_pts) * 0.5
        hh = h0 + k * s
        xs = x0 + np.cumsum(np.cos(hh) * 0.5)
        ys = y0 + np.cumsum(np.sin(hh) * 0.5)
        zs = np.full(n_pts, rng.uniform(-1, 1))
        xyz = np.stack([xs, ys, zs], -1)
        d = np.diff(xyz, axis=0, append=xyz[-1:] + (xyz[-1:] - xyz[-2:-1]))
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        typ = np.full((n_pts, 1), float(rng.choice([1, 2, 3, 6, 7, 15, 16, 18])))
        points.append(np.concatenate([xyz, d, typ], -1))
    all_polylines = np.zeros((0, 7), np.float32) if empty_map else np.concatenate(points).astype(np.float32)
    scenario_id = f"{seed:016x}"
    info = {
        "scenario_id": scenario_id,
        "timestamps_seconds": [round(0.1 * s, 1) for s in range(num_steps)],
        "current_time_index": cur,
        "sdc_track_index": 0,
        "objects_of_interest": [],
        "tracks_to_predict": {
            "track_index": ttp,
            "difficulty": [0] * len(ttp),
            "object_type": [types[i] for i in ttp],
        },
    }
    return {
        **info,
        "track_infos": {"object_id": [100 + 7 * i for i in range(num_objects)], "object_type": types, "trajs": trajs},
        "dynamic_map_infos": {"lane_id": [], "state": [], "stop_point": []},
        "map_infos": {
            "lane": [],
            "road_line": [],
            "road_edge": [],
            "stop_sign": [],
            "crosswalk": [],
            "speed_bump": [],
            "all_polylines": all_polylines,
        },
    }


def info_of(scene: dict) -> dict:
    keys = (
        "scenario_id",
        "timestamps_seconds",
        "current_time_index",
        "sdc_track_index",
        "objects_of_interest",
        "tracks_to_predict",
    )
    return {k: (dict(scene[k]) if isinstance(scene[k], dict) else scene[k]) for k in keys}


def write_data_root(
    root: Path,
    scenes: list[dict],
    split: str = "processed_scenarios_training",
    info_file: str = "processed_scenarios_training_infos.pkl",
    infos: list[dict] | None = None,
) -> Path:
    (root / split).mkdir(parents=True, exist_ok=True)
    for s in scenes:
        with open(root / split / f"sample_{s['scenario_id']}.pkl", "wb") as f:
            pickle.dump(s, f)
    with open(root / info_file, "wb") as f:
        pickle.dump(infos if infos is not None else [info_of(s) for s in scenes], f)
    return root


def make_cfg(root: Path, **extra) -> EasyDict:
    cfg = {
        "DATASET": "WaymoDataset",
        "DATA_ROOT": str(root),
        "SPLIT_DIR": {"train": "processed_scenarios_training", "test": "processed_scenarios_training"},
        "INFO_FILE": {
            "train": "processed_scenarios_training_infos.pkl",
            "test": "processed_scenarios_training_infos.pkl",
        },
        "SAMPLE_INTERVAL": {"train": 1, "test": 1},
        "INFO_FILTER_DICT": {"filter_info_by_object_type": list(TYPES)},
        "POINT_SAMPLED_INTERVAL": 1,
        "NUM_POINTS_EACH_POLYLINE": 20,
        "VECTOR_BREAK_DIST_THRESH": 1.0,
        "NUM_OF_SRC_POLYLINES": 768,
        "CENTER_OFFSET_OF_MAP": [30.0, 0],
    }
    cfg.update(extra)
    return EasyDict(cfg)


@pytest.fixture
def small_root(tmp_path):
    scenes = [make_scene(1), make_scene(2, num_objects=9, num_roads=9)]
    return write_data_root(tmp_path / "womd", scenes), scenes


# --------------------------------------------------------------------------------------------------
# references written from the definitions (float64, explicit formulas)


def local_xy(px, py, c):
    """World points -> frame of centre state c (x, y, heading = c[6])."""
    dx, dy = px - c[0], py - c[1]
    ch, sh = np.cos(c[6]), np.sin(c[6])
    return ch * dx + sh * dy, -sh * dx + ch * dy


def reference_agent_features(scene: dict, center: int, fix_ped: bool = False) -> tuple[np.ndarray, np.ndarray]:
    raw = scene["track_infos"]["trajs"].astype(np.float64)
    types = scene["track_infos"]["object_type"]
    cur, sdc = scene["current_time_index"], scene["sdc_track_index"]
    c = raw[center, cur]
    keep = [j for j in range(len(raw)) if raw[j, : cur + 1, 9].sum() != 0]
    out = np.zeros((len(keep), cur + 1, 29))
    for jj, j in enumerate(keep):
        lx, ly = local_xy(raw[j, : cur + 1, 0], raw[j, : cur + 1, 1], c)
        lvx, lvy = local_xy(raw[j, : cur + 1, 7] + c[0], raw[j, : cur + 1, 8] + c[1], c)
        ax, ay = np.diff(lvx, prepend=np.nan) / 0.1, np.diff(lvy, prepend=np.nan) / 0.1
        ax[0], ay[0] = ax[1], ay[1]
        for t in range(cur + 1):
            if raw[j, t, 9] == 0:
                continue
            row = [
                lx[t],
                ly[t],
                raw[j, t, 2] - c[2],
                *raw[j, t, 3:6],
                types[j] == "TYPE_VEHICLE",
                fix_ped and types[j] == "TYPE_PEDESTRIAN",
                types[j] == "TYPE_CYCLIST",
                j == center,
                j == sdc,
            ]
            row += [float(t == s) for s in range(cur + 1)] + [scene["timestamps_seconds"][t]]
            row += [np.sin(raw[j, t, 6] - c[6]), np.cos(raw[j, t, 6] - c[6]), lvx[t], lvy[t], ax[t], ay[t]]
            out[jj, t] = row
    return out, np.array(keep)


def reference_segments(points: np.ndarray, n: int = 20, gap: float = 1.0) -> list[np.ndarray]:
    segs, cur = [], []
    for k, p in enumerate(points.astype(np.float64)):
        if k > 0 and np.hypot(*(p[:2] - points[k - 1, :2])) > gap and cur:
            segs.append(np.array(cur))
            cur = []
        cur.append(p)
        if len(cur) == n:
            segs.append(np.array(cur))
            cur = []
    if cur:
        segs.append(np.array(cur))
    return segs


def reference_map(scene: dict, center: int, num_src: int, offset=(30.0, 0.0)) -> np.ndarray:
    """(S, 20, 9) reference map rows of one centre object (zero padded)."""
    c = scene["track_infos"]["trajs"][center, scene["current_time_index"]].astype(np.float64)
    segs = reference_segments(scene["map_infos"]["all_polylines"])
    if len(segs) > num_src:
        anchor = c[:2] + np.array(
            [np.cos(c[6]) * offset[0] - np.sin(c[6]) * offset[1], np.sin(c[6]) * offset[0] + np.cos(c[6]) * offset[1]]
        )
        d = [np.hypot(*(s[:, :2].mean(0) - anchor)) for s in segs]
        segs = [segs[i] for i in np.argsort(d)[:num_src]]
    out = np.zeros((len(segs), 20, 9))
    for si, s in enumerate(segs):
        lx, ly = local_xy(s[:, 0], s[:, 1], c)
        dx, dy = local_xy(s[:, 3] + c[0], s[:, 4] + c[1], c)
        px, py = np.r_[lx[:1], lx[:-1]], np.r_[ly[:1], ly[:-1]]
        out[si, : len(s)] = np.stack([lx, ly, s[:, 2] - c[2], dx, dy, s[:, 5], s[:, 6], px, py], -1)
    return out


# --------------------------------------------------------------------------------------------------
# tests


def test_registry_and_layout_names():
    assert DATASETS.get_checked("WaymoDataset") is WaymoDataset
    assert len(AGENT_ATTRIBUTES) == 29 and len(MAP_ATTRIBUTES) == 9
    with pytest.raises(KeyError, match="allowed values"):
        build_dataset(EasyDict({"DATASET": "NuScenes"}), True)


def test_collated_shapes_and_dtypes(small_root):
    root, scenes = small_root
    ds = WaymoDataset(make_cfg(root, NUM_OF_SRC_POLYLINES=8), training=True)
    items = [ds[0], ds[1]]
    batch = collate_batch(items)
    d = batch["input_dict"]
    n = sum(len(s["tracks_to_predict"]["track_index"]) for s in scenes)
    m = max(it["obj_trajs"].shape[1] for it in items)
    assert batch["batch_size"] == 2 and batch["batch_sample_count"] == [3, 3]
    expected = {
        "obj_trajs": ((n, m, 11, 29), torch.float32),
        "obj_trajs_mask": ((n, m, 11), torch.bool),
        "obj_trajs_pos": ((n, m, 11, 3), torch.float32),
        "obj_trajs_last_pos": ((n, m, 3), torch.float32),
        "track_index_to_predict": ((n,), torch.int64),
        "center_objects_world": ((n, 10), torch.float32),
        "obj_trajs_future_state": ((n, m, 80, 4), torch.float32),
        "obj_trajs_future_mask": ((n, m, 80), torch.float32),
        "center_gt_trajs": ((n, 80, 4), torch.float32),
        "center_gt_trajs_mask": ((n, 80), torch.float32),
        "center_gt_final_valid_idx": ((n,), torch.float32),
        "center_gt_trajs_src": ((n, 91, 10), torch.float32),
        "map_polylines": ((n, 8, 20, 9), torch.float32),
        "map_polylines_mask": ((n, 8, 20), torch.bool),
        "map_polylines_center": ((n, 8, 3), torch.float32),
    }
    for key, (shape, dtype) in expected.items():
        assert isinstance(d[key], torch.Tensor), key
        assert tuple(d[key].shape) == shape and d[key].dtype == dtype, (key, d[key].shape, d[key].dtype)
    m_obj = sum(it["obj_trajs"].shape[1] for it in items)
    for key, kind, size in (
        ("scenario_id", "U", n),
        ("center_objects_type", "U", n),
        ("center_objects_id", "i", n),
        ("obj_types", "U", m_obj),
        ("obj_ids", "i", m_obj),
    ):
        assert isinstance(d[key], np.ndarray) and d[key].dtype.kind == kind and d[key].shape == (size,), key
    # padding: the smaller scene's extra agents are zero with all-False masks
    small = min(range(2), key=lambda i: items[i]["obj_trajs"].shape[1])
    rows = slice(3 * small, 3 * small + 3)
    width = items[small]["obj_trajs"].shape[1]
    assert width < m
    assert not d["obj_trajs_mask"][rows, width:].any() and not d["obj_trajs"][rows, width:].any()
    assert torch.equal(d["obj_trajs"][rows, :width], torch.from_numpy(items[small]["obj_trajs"]))


@pytest.mark.parametrize("num_src", [8, 768])
def test_agent_and_map_attributes_match_reference(small_root, num_src):
    root, scenes = small_root
    ds = WaymoDataset(make_cfg(root, NUM_OF_SRC_POLYLINES=num_src), training=False)
    for idx, scene in enumerate(scenes):
        item = ds[idx]
        centers = scene["tracks_to_predict"]["track_index"]
        for i, c in enumerate(centers):
            ref, keep = reference_agent_features(scene, c)
            np.testing.assert_allclose(item["obj_trajs"][i], ref, rtol=1e-5, atol=3e-4)
            np.testing.assert_array_equal(item["obj_trajs_mask"][i], scene["track_infos"]["trajs"][keep, :11, 9] > 0)
            assert item["track_index_to_predict"][i] == list(keep).index(c)
            # the centre object sits at the origin facing +x at the current step
            j = item["track_index_to_predict"][i]
            np.testing.assert_array_equal(item["obj_trajs"][i, j, 10, 0:3], 0.0)
            assert item["obj_trajs"][i, j, 10, 23] == 0.0 and item["obj_trajs"][i, j, 10, 24] == 1.0
            ref_map = reference_map(scene, c, num_src)
            assert (
                item["map_polylines"].shape[1]
                == len(ref_map)
                == min(num_src, len(reference_segments(scene["map_infos"]["all_polylines"])))
            )
            np.testing.assert_allclose(item["map_polylines"][i], ref_map, rtol=1e-5, atol=3e-4)
            mask = np.abs(ref_map).sum(-1) > 0
            np.testing.assert_array_equal(item["map_polylines_mask"][i], mask)
            cnt = np.maximum(mask.sum(-1, keepdims=True), 1)
            np.testing.assert_allclose(
                item["map_polylines_center"][i], (ref_map[..., :3] * mask[..., None]).sum(1) / cnt, rtol=1e-5, atol=3e-4
            )
        np.testing.assert_array_equal(item["obj_ids"], np.array(scene["track_infos"]["object_id"])[keep])
        np.testing.assert_array_equal(item["obj_ids"][item["track_index_to_predict"]], item["center_objects_id"])


def test_pedestrian_flag_upstream_default_and_fix(small_root):
    root, scenes = small_root
    kept_types = WaymoDataset(make_cfg(root), True)[0]["obj_types"]
    assert (kept_types == "TYPE_PEDESTRIAN").any()
    valid = WaymoDataset(make_cfg(root), True)[0]["obj_trajs_mask"]
    off = WaymoDataset(make_cfg(root), True)[0]["obj_trajs"]
    on = WaymoDataset(make_cfg(root, FIX_PEDESTRIAN_FLAG=True), True)[0]["obj_trajs"]
    assert not off[..., 7].any()  # upstream: always 0
    ped = kept_types == "TYPE_PEDESTRIAN"
    np.testing.assert_array_equal(on[..., 7], (ped[None, :, None] & valid).astype(np.float32))
    np.testing.assert_array_equal(np.delete(on, 7, axis=-1), np.delete(off, 7, axis=-1))
    ref, _ = reference_agent_features(scenes[0], scenes[0]["tracks_to_predict"]["track_index"][0], fix_ped=True)
    np.testing.assert_allclose(on[0], ref, rtol=1e-5, atol=3e-4)


def test_future_and_ground_truth(small_root):
    root, scenes = small_root
    item = WaymoDataset(make_cfg(root), True)[1]
    scene = scenes[1]
    raw = scene["track_infos"]["trajs"].astype(np.float64)
    _, keep = reference_agent_features(scene, 1)
    for i, c in enumerate(scene["tracks_to_predict"]["track_index"]):
        cs = raw[c, 10]
        for jj, j in enumerate(keep):
            fx, fy = local_xy(raw[j, 11:, 0], raw[j, 11:, 1], cs)
            fvx, fvy = local_xy(raw[j, 11:, 7] + cs[0], raw[j, 11:, 8] + cs[1], cs)
            ref = np.stack([fx, fy, fvx, fvy], -1) * (raw[j, 11:, 9:10] > 0)
            np.testing.assert_allclose(item["obj_trajs_future_state"][i, jj], ref, rtol=1e-5, atol=3e-4)
            np.testing.assert_array_equal(item["obj_trajs_future_mask"][i, jj], raw[j, 11:, 9])
        jj = list(keep).index(c)
        np.testing.assert_array_equal(item["center_gt_trajs"][i], item["obj_trajs_future_state"][i, jj])
        np.testing.assert_array_equal(item["center_gt_trajs_mask"][i], raw[c, 11:, 9])
        assert item["center_gt_final_valid_idx"][i] == np.flatnonzero(raw[c, 11:, 9])[-1]
        np.testing.assert_array_equal(item["center_gt_trajs_src"][i], scene["track_infos"]["trajs"][c])
        np.testing.assert_array_equal(item["center_objects_world"][i], scene["track_infos"]["trajs"][c, 10])
        last = [max(t for t in range(11) if raw[j, t, 9] > 0) for j in keep]
        np.testing.assert_array_equal(
            item["obj_trajs_last_pos"][i], item["obj_trajs_pos"][i, np.arange(len(keep)), last]
        )


def test_subset_sizes_strided_before_filtering(tmp_path):
    base = make_scene(0)
    infos = []
    for k in range(230):
        info = info_of(base)
        info["scenario_id"] = f"{k:016x}"
        t = "TYPE_CYCLIST" if k % 2 == 0 else "TYPE_VEHICLE"
        info["tracks_to_predict"] = {"track_index": [1], "difficulty": [0], "object_type": [t]}
        infos.append(info)
    root = write_data_root(tmp_path / "d", [], infos=infos)
    for interval, expected in ((1, 230), (5, 46), (100, 3)):
        ds = WaymoDataset(make_cfg(root, SAMPLE_INTERVAL={"train": interval, "test": 1}), True)
        assert len(ds) == expected
        assert [i["scenario_id"] for i in ds.infos] == [f"{k:016x}" for k in range(0, 230, interval)]
    assert len(WaymoDataset(make_cfg(root, SAMPLE_INTERVAL={"train": 100, "test": 1}), False)) == 230
    # strided first, then filtered: every 2nd scene is a cyclist scene, so interval 2 + cyclist filter keeps all
    cfg = make_cfg(
        root, SAMPLE_INTERVAL={"train": 2, "test": 1}, INFO_FILTER_DICT={"filter_info_by_object_type": ["TYPE_CYCLIST"]}
    )
    assert len(WaymoDataset(cfg, True)) == 115
    cfg.SAMPLE_INTERVAL = {"train": 2, "test": 1}
    cfg.INFO_FILTER_DICT = {"filter_info_by_object_type": ["TYPE_VEHICLE"]}
    assert len(WaymoDataset(cfg, True)) == 0


def test_filter_by_object_type(tmp_path):
    scenes = [
        make_scene(10, center_types=("TYPE_VEHICLE", "TYPE_CYCLIST", "TYPE_VEHICLE")),
        make_scene(11, center_types=("TYPE_VEHICLE", "TYPE_VEHICLE", "TYPE_VEHICLE")),
        make_scene(12, center_types=("TYPE_PEDESTRIAN", "TYPE_CYCLIST", "TYPE_PEDESTRIAN")),
    ]
    root = write_data_root(tmp_path / "d", scenes)
    src_infos = pickle.load(open(root / "processed_scenarios_training_infos.pkl", "rb"))
    cfg = make_cfg(root, INFO_FILTER_DICT={"filter_info_by_object_type": ["TYPE_CYCLIST"]})
    ds = WaymoDataset(cfg, True)
    assert [i["scenario_id"] for i in ds.infos] == [scenes[0]["scenario_id"], scenes[2]["scenario_id"]]
    assert ds.infos[0]["tracks_to_predict"] == {"track_index": [2], "difficulty": [0], "object_type": ["TYPE_CYCLIST"]}
    assert ds.infos[1]["tracks_to_predict"]["track_index"] == [2]
    # upstream: centre objects still come from the scene pickle (the filter only drops scenes)
    assert list(ds[0]["center_objects_type"]) == ["TYPE_VEHICLE", "TYPE_CYCLIST", "TYPE_VEHICLE"]
    cfg.USE_FILTERED_TRACKS_TO_PREDICT = True
    filtered = WaymoDataset(cfg, True)[0]
    assert list(filtered["center_objects_type"]) == ["TYPE_CYCLIST"]
    np.testing.assert_array_equal(filtered["obj_trajs"][0], ds[0]["obj_trajs"][1])
    # the info file's content is not modified by filtering
    assert pickle.load(open(root / "processed_scenarios_training_infos.pkl", "rb")) == src_infos


def test_test_split_without_futures(tmp_path):
    scenes = [make_scene(20, future=False), make_scene(21, num_steps=11)]
    root = write_data_root(
        tmp_path / "d", scenes, split="processed_scenarios_testing", info_file="processed_scenarios_test_infos.pkl"
    )
    cfg = make_cfg(
        root,
        SPLIT_DIR={"train": "x", "test": "processed_scenarios_testing"},
        INFO_FILE={"train": "x", "test": "processed_scenarios_test_infos.pkl"},
    )
    ds = WaymoDataset(cfg, training=False)
    batch = collate_batch([ds[0], ds[1]])
    d = batch["input_dict"]
    assert d["obj_trajs_future_state"].shape[2] == 80 and d["center_gt_trajs"].shape == (6, 80, 4)
    assert not d["obj_trajs_future_mask"].any() and not d["center_gt_trajs_mask"].any()
    assert not d["center_gt_trajs"].any() and not d["center_gt_final_valid_idx"].any()
    assert d["center_gt_trajs_src"].shape == (6, 91, 10)
    assert d["obj_trajs_mask"].any() and d["map_polylines_mask"].any()
    # the history is unaffected by the missing future
    np.testing.assert_array_equal(ds[0]["obj_trajs"], WaymoDataset(cfg, False)[0]["obj_trajs"])


def test_empty_map_and_without_hdmap(tmp_path, caplog):
    root = write_data_root(tmp_path / "d", [make_scene(30, empty_map=True)])
    with caplog.at_level(logging.WARNING):
        item = WaymoDataset(make_cfg(root), True)[0]
    assert "empty HD map" in caplog.text
    assert item["map_polylines"].shape == (3, 1, 20, 9) and item["map_polylines_mask"].sum() == 6
    item = WaymoDataset(make_cfg(root, WITHOUT_HDMAP=True), True)[0]
    assert not any(k.startswith("map_") for k in item)


def test_config_and_path_errors(tmp_path, small_root):
    root, _ = small_root
    with pytest.raises(FileNotFoundError, match=r"INFO_FILE\.train.*nope\.pkl.*preprocess_waymo\.py"):
        WaymoDataset(make_cfg(root, INFO_FILE={"train": "nope.pkl", "test": "nope.pkl"}), True)
    with pytest.raises(FileNotFoundError, match=r"SPLIT_DIR\.test.*missing_dir.*preprocess_waymo\.py"):
        WaymoDataset(make_cfg(root, SPLIT_DIR={"train": "x", "test": "missing_dir"}), False)
    with pytest.raises(KeyError, match=r"SPLIT_DIR.*'test'"):
        WaymoDataset(make_cfg(root, SPLIT_DIR={"train": "processed_scenarios_training"}), False)
    cfg = make_cfg(root)
    del cfg["NUM_OF_SRC_POLYLINES"]
    with pytest.raises(KeyError, match="NUM_OF_SRC_POLYLINES"):
        WaymoDataset(cfg, True)
    with pytest.raises(ValueError, match=r"SAMPLE_INTERVAL\.train"):
        WaymoDataset(make_cfg(root, SAMPLE_INTERVAL={"train": 0, "test": 1}), True)
    with pytest.raises(KeyError, match="filter_info_by_object_type"):
        WaymoDataset(make_cfg(root, INFO_FILTER_DICT={"filter_by_magic": 1}), True)
    with pytest.raises(ValueError, match="TYPE_PEDESTRIAN"):
        WaymoDataset(make_cfg(root, INFO_FILTER_DICT={"filter_info_by_object_type": ["TYPE_PEDESTRAIN"]}), True)
    with pytest.raises(ValueError, match="CENTER_OFFSET_OF_MAP"):
        WaymoDataset(make_cfg(root, CENTER_OFFSET_OF_MAP=[30.0]), True)
    # a relative DATA_ROOT resolves against the repository root
    from mtr_kinematic.data.dataset import resolve_data_path

    assert resolve_data_path("data/waymo") == Path(__file__).resolve().parents[1] / "data" / "waymo"
    assert resolve_data_path(str(root)) == root
    # a listed scene whose pickle is missing
    (root / "processed_scenarios_training" / f"sample_{make_scene(1)['scenario_id']}.pkl").unlink()
    with pytest.raises(FileNotFoundError, match="sample_0000000000000001.pkl"):
        WaymoDataset(make_cfg(root), True)[0]


def test_generate_prediction_dicts_round_trip(small_root):
    root, scenes = small_root
    ds = WaymoDataset(make_cfg(root), False)
    batch = collate_batch([ds[0], ds[1]])
    d = batch["input_dict"]
    n, k = d["center_gt_trajs"].shape[0], 6
    pred = torch.zeros(n, k, 80, 7)
    pred[:, :, :, 0:2] = d["center_gt_trajs"][:, None, :, 0:2]
    pred[:, :, :, 5:7] = 3.0
    batch["pred_trajs"], batch["pred_scores"] = pred, torch.softmax(torch.randn(n, k), -1)
    out = ds.generate_prediction_dicts(batch)
    assert [len(s) for s in out] == [3, 3]
    for si, scene in enumerate(scenes):
        for oi, c in enumerate(scene["tracks_to_predict"]["track_index"]):
            e = out[si][oi]
            assert set(e) == {
                "scenario_id",
                "pred_trajs",
                "pred_scores",
                "object_id",
                "object_type",
                "gt_trajs",
                "track_index_to_predict",
            }
            assert e["scenario_id"] == scene["scenario_id"] and e["object_id"] == scene["track_infos"]["object_id"][c]
            assert e["object_type"] == scene["track_infos"]["object_type"][c]
            assert e["pred_trajs"].shape == (k, 80, 2) and e["pred_trajs"].dtype == np.float32
            assert e["pred_scores"].shape == (k,) and e["gt_trajs"].shape == (91, 10)
            assert e["track_index_to_predict"].shape == () and e["track_index_to_predict"].dtype == np.int64
            valid = scene["track_infos"]["trajs"][c, 11:, 9] > 0
            np.testing.assert_allclose(
                e["pred_trajs"][0][valid], scene["track_infos"]["trajs"][c, 11:, 0:2][valid], atol=2e-4
            )
    bad = dict(batch, pred_trajs=pred[..., :5])
    with pytest.raises(ValueError, match=r"\(N, K, T, 7\)"):
        ds.generate_prediction_dicts(bad)


def test_build_dataloader_semantics(small_root):
    root, _ = small_root
    cfg = make_cfg(root)
    ds, loader, sampler = build_dataloader(cfg, batch_size=2, dist=False, workers=0, training=False)
    assert sampler is None and isinstance(ds, WaymoDataset)
    batches = list(loader)
    assert len(batches) == 1 and batches[0]["batch_sample_count"] == [3, 3]
    assert list(batches[0]["input_dict"]["scenario_id"][::3]) == [i["scenario_id"] for i in ds.infos]
    _, loader, _ = build_dataloader(cfg, batch_size=1, dist=False, workers=0, training=True)
    assert isinstance(loader.sampler, torch.utils.data.RandomSampler)
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group("gloo", init_method=f"file://{root / 'pg'}", rank=0, world_size=1)
    try:
        _, _, s_train = build_dataloader(cfg, batch_size=1, dist=True, workers=0, training=True)
        _, _, s_eval = build_dataloader(cfg, batch_size=1, dist=True, workers=0, training=False)
        assert isinstance(s_train, torch.utils.data.DistributedSampler) and s_train.shuffle
        assert isinstance(s_eval, torch.utils.data.DistributedSampler) and not s_eval.shuffle
        assert list(s_eval) == [0, 1]
    finally:
        torch.distributed.destroy_process_group()


# --------------------------------------------------------------------------------------------------
# upstream parity


def _import_upstream_dataset(mtr_root: Path):
    if str(mtr_root) not in sys.path:
        sys.path.insert(0, str(mtr_root))
    from mtr.datasets.waymo.waymo_dataset import WaymoDataset as UpstreamWaymoDataset  # noqa: E402

    return UpstreamWaymoDataset


@pytest.mark.upstream
@pytest.mark.parametrize("num_src", [8, 768])
def test_identical_to_upstream(mtr_root, tmp_path, num_src):
    Upstream = _import_upstream_dataset(mtr_root)
    scenes = [make_scene(41), make_scene(42, num_objects=11, num_roads=12), make_scene(43, future=False)]
    root = write_data_root(tmp_path / "d", scenes)
    cfg = make_cfg(root, NUM_OF_SRC_POLYLINES=num_src)
    ours, theirs = WaymoDataset(cfg, True), Upstream(cfg, True, logging.getLogger("upstream"))
    assert len(ours) == len(theirs)
    for i in range(len(ours)):
        a, b = ours[i], theirs[i]
        assert list(a) == list(b)
        for key in a:
            assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    ba = collate_batch([ours[i] for i in range(3)])
    bb = theirs.collate_batch([theirs[i] for i in range(3)])
    assert ba["batch_sample_count"] == bb["batch_sample_count"] and ba["batch_size"] == bb["batch_size"]
    for key, val in bb["input_dict"].items():
        mine = ba["input_dict"][key]
        assert type(mine) is type(val) and mine.dtype == val.dtype, key
        assert torch.equal(mine, val) if isinstance(val, torch.Tensor) else np.array_equal(mine, val), key
    n = ba["input_dict"]["center_objects_world"].shape[0]
    g = torch.Generator().manual_seed(0)
    for bd in (ba, bb):
        bd["pred_trajs"] = torch.randn(n, 6, 80, 7, generator=g.manual_seed(1)) * 20
        bd["pred_scores"] = torch.rand(n, 6, generator=g.manual_seed(2))
    pa, pb = ours.generate_prediction_dicts(ba), theirs.generate_prediction_dicts(bb)
    for sa, sb in zip(pa, pb, strict=True):
        for ea, eb in zip(sa, sb, strict=True):
            assert list(ea) == list(eb)
            for key in ea:
                assert type(ea[key]) is type(eb[key]), key
                if key == "pred_trajs":
                    np.testing.assert_allclose(ea[key], eb[key], rtol=0, atol=1e-4)
                else:
                    np.testing.assert_array_equal(ea[key], eb[key])


def _preprocess_real(womd_scenario_path: Path, tmp_path: Path) -> Path:
    preprocess = pytest.importorskip("mtr_kinematic.data.preprocess")
    raw = tmp_path / "raw" / "validation"
    raw.mkdir(parents=True)
    (raw / womd_scenario_path.name).symlink_to(womd_scenario_path)
    preprocess.preprocess_dataset(tmp_path / "raw", tmp_path / "out", splits=["validation"], workers=1, progress=False)
    return tmp_path / "out"


def _real_cfg(root: Path):
    return make_cfg(
        root,
        SPLIT_DIR={"train": "processed_scenarios_validation", "test": "processed_scenarios_validation"},
        INFO_FILE={"train": "processed_scenarios_val_infos.pkl", "test": "processed_scenarios_val_infos.pkl"},
    )


def test_real_scenario_sample(womd_scenario_path, tmp_path):
    root = _preprocess_real(womd_scenario_path, tmp_path)
    ds = WaymoDataset(_real_cfg(root), training=False)
    assert len(ds) == 1
    item = ds[0]
    scene = ds.load_scene(0)
    n = len(scene["tracks_to_predict"]["track_index"])
    assert item["obj_trajs"].shape[0] == n and item["obj_trajs"].shape[2:] == (11, 29)
    assert item["map_polylines"].shape[1:] == (768, 20, 9)  # a real map has more than 768 segments
    j = item["track_index_to_predict"]
    np.testing.assert_array_equal(item["obj_trajs"][np.arange(n), j, 10, 0:3], 0.0)
    for i, c in enumerate(scene["tracks_to_predict"]["track_index"]):
        ref, _ = reference_agent_features(scene, c)
        np.testing.assert_allclose(item["obj_trajs"][i], ref, rtol=1e-5, atol=1e-3)


@pytest.mark.upstream
def test_real_scenario_identical_to_upstream(womd_scenario_path, mtr_root, tmp_path):
    Upstream = _import_upstream_dataset(mtr_root)
    root = _preprocess_real(womd_scenario_path, tmp_path)
    a = WaymoDataset(_real_cfg(root), False)[0]
    b = Upstream(_real_cfg(root), False, logging.getLogger("upstream"))[0]
    assert list(a) == list(b)
    for key in a:
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)

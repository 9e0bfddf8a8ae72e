"""Invariants of mtr_kinematic.testing.make_random_batch against the dataset contract (docs/dataset.md, "Sample layout")."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mtr_kinematic.testing import MAP_TYPE_IDS, make_random_batch, num_agent_attributes

EXPECTED = {  # key: (kind, dtype, shape builder)
    "obj_trajs": ("t", torch.float32, lambda n, a, p, T, F, P: (n, a, T, 29)),
    "obj_trajs_mask": ("t", torch.bool, lambda n, a, p, T, F, P: (n, a, T)),
    "obj_trajs_pos": ("t", torch.float32, lambda n, a, p, T, F, P: (n, a, T, 3)),
    "obj_trajs_last_pos": ("t", torch.float32, lambda n, a, p, T, F, P: (n, a, 3)),
    "obj_trajs_future_state": ("t", torch.float32, lambda n, a, p, T, F, P: (n, a, F, 4)),
    "obj_trajs_future_mask": ("t", torch.float32, lambda n, a, p, T, F, P: (n, a, F)),
    "center_gt_trajs": ("t", torch.float32, lambda n, a, p, T, F, P: (n, F, 4)),
    "center_gt_trajs_mask": ("t", torch.float32, lambda n, a, p, T, F, P: (n, F)),
    "center_gt_final_valid_idx": ("t", torch.float32, lambda n, a, p, T, F, P: (n,)),
    "center_objects_world": ("t", torch.float32, lambda n, a, p, T, F, P: (n, 10)),
    "center_gt_trajs_src": ("t", torch.float32, lambda n, a, p, T, F, P: (n, T + F, 10)),
    "map_polylines": ("t", torch.float32, lambda n, a, p, T, F, P: (n, p, P, 9)),
    "map_polylines_mask": ("t", torch.bool, lambda n, a, p, T, F, P: (n, p, P)),
    "map_polylines_center": ("t", torch.float32, lambda n, a, p, T, F, P: (n, p, 3)),
    "track_index_to_predict": ("t", torch.int64, lambda n, a, p, T, F, P: (n,)),
    "scenario_id": ("s", None, lambda n, a, p, T, F, P: (n,)),
    "center_objects_type": ("s", None, lambda n, a, p, T, F, P: (n,)),
    "center_objects_id": ("i", None, lambda n, a, p, T, F, P: (n,)),
}


@pytest.fixture(scope="module")
def batch():
    return make_random_batch(num_scenes=3, centers_per_scene=(2, 3), num_objects=12, num_polylines=40, seed=3)


def _rows_scene(batch):
    counts = batch["batch_sample_count"]
    return np.repeat(np.arange(len(counts)), counts)


def test_keys_dtypes_shapes(batch):
    d = batch["input_dict"]
    n = sum(batch["batch_sample_count"])
    assert batch["batch_size"] == 3 and batch["batch_sample_count"] == [2, 3, 2]
    assert set(d) == set(EXPECTED) | {"obj_types", "obj_ids"}
    for key, (kind, dtype, shape) in EXPECTED.items():
        v = d[key]
        assert tuple(v.shape) == shape(n, 12, 40, 11, 80, 20), key
        if kind == "t":
            assert isinstance(v, torch.Tensor) and v.dtype == dtype and v.device.type == "cpu", key
        elif kind == "s":
            assert isinstance(v, np.ndarray) and v.dtype.kind == "U", key
        else:
            assert isinstance(v, np.ndarray) and v.dtype == np.int64, key
    assert num_agent_attributes(11) == 29
    # per-scene concatenation of obj_types / obj_ids, agents of scene s are the first rows' valid agents
    valid_agents = d["obj_trajs_mask"].any(-1)
    per_scene = [int(valid_agents[np.flatnonzero(_rows_scene(batch) == s)[0]].sum()) for s in range(3)]
    assert d["obj_types"].shape == (sum(per_scene),) and d["obj_ids"].shape == (sum(per_scene),)
    assert d["obj_types"].dtype.kind == "U" and d["obj_ids"].dtype == np.int64


def test_deterministic_and_seed_dependent():
    a, b, c = make_random_batch(seed=7), make_random_batch(seed=7), make_random_batch(seed=8)
    for key, v in a["input_dict"].items():
        if isinstance(v, torch.Tensor):
            assert torch.equal(v, b["input_dict"][key]), key
        else:
            assert np.array_equal(v, b["input_dict"][key]), key
    assert not torch.equal(a["input_dict"]["obj_trajs"], c["input_dict"]["obj_trajs"])


def test_centre_object_at_origin_facing_x(batch):
    d = batch["input_dict"]
    rows = torch.arange(d["obj_trajs"].shape[0])
    cur = d["obj_trajs"][rows, d["track_index_to_predict"], 10]
    assert d["obj_trajs_mask"][rows, d["track_index_to_predict"], 10].all()
    assert torch.equal(cur[:, 0:3].abs(), torch.zeros_like(cur[:, 0:3]))
    assert torch.equal(cur[:, 23], torch.zeros_like(cur[:, 23])) and torch.equal(
        cur[:, 24], torch.ones_like(cur[:, 24])
    )
    # centre flag: exactly the centre object, at every valid step
    flag = d["obj_trajs"][..., 9]
    expect = torch.zeros_like(flag)
    expect[rows, d["track_index_to_predict"]] = 1.0
    assert torch.equal(flag, expect * d["obj_trajs_mask"])
    # agent-frame speed equals the world speed of center_objects_world
    assert torch.allclose(cur[:, 25:27].norm(dim=-1), d["center_objects_world"][:, 7:9].norm(dim=-1), atol=1e-4)
    assert torch.equal(d["center_objects_world"], d["center_gt_trajs_src"][:, 10])
    assert (d["center_objects_world"][:, 9] == 1).all()


def test_agent_attribute_layout(batch):
    d = batch["input_dict"]
    x, m = d["obj_trajs"], d["obj_trajs_mask"]
    assert torch.equal(x[~m], torch.zeros_like(x[~m])), "attributes must be zero at invalid steps"
    assert (~m).any() and m.any()
    t_idx = torch.arange(11)
    onehot = x[..., 11:22]
    expect = torch.eye(11)[t_idx].expand_as(onehot) * m[..., None]
    assert torch.equal(onehot, expect)
    assert torch.allclose(x[..., 22], (t_idx * 0.1).float().expand_as(x[..., 22]) * m)
    assert torch.allclose((x[..., 23] ** 2 + x[..., 24] ** 2)[m], torch.ones(int(m.sum())), atol=1e-5)
    assert torch.equal(d["obj_trajs_pos"], x[..., 0:3])
    # type one-hots against obj_types (concatenated per scene); pedestrian channel stays 0 like upstream
    scene_of_row = _rows_scene(batch)
    offsets = np.concatenate(
        [
            [0],
            np.cumsum([int(m[np.flatnonzero(scene_of_row == s)[0]].any(-1).sum()) for s in range(batch["batch_size"])]),
        ]
    )
    for i in range(x.shape[0]):
        s = scene_of_row[i]
        types = d["obj_types"][offsets[s] : offsets[s + 1]]
        valid = m[i, : len(types)]
        assert not m[i, len(types) :].any(), "padded agent rows must be all invalid"
        for ch, name in ((6, "TYPE_VEHICLE"), (8, "TYPE_CYCLIST")):
            expect = torch.from_numpy(types == name).float()[:, None] * valid
            assert torch.equal(x[i, : len(types), :, ch], expect), (i, name)
        assert torch.equal(x[i, ..., 7], torch.zeros_like(x[i, ..., 7]))
        assert d["center_objects_type"][i] == types[int(d["track_index_to_predict"][i])]
        assert d["center_objects_id"][i] == d["obj_ids"][offsets[s] + int(d["track_index_to_predict"][i])]
        sdc = (x[i, ..., 10] > 0).any(-1)
        assert int(sdc.sum()) <= 1
    # acceleration: finite difference of the rotated velocity where both steps are valid
    both = m[..., 1:] & m[..., :-1]
    acc_ref = (x[..., 1:, 25:27] - x[..., :-1, 25:27]) / 0.1
    assert torch.allclose(x[..., 1:, 27:29][both], acc_ref[both], atol=1e-3)


def test_last_pos_and_padding(batch):
    d = batch["input_dict"]
    m, pos = d["obj_trajs_mask"], d["obj_trajs_pos"]
    ref = torch.zeros_like(d["obj_trajs_last_pos"])
    for t in range(11):
        ref[m[:, :, t]] = pos[:, :, t][m[:, :, t]]
    assert torch.equal(d["obj_trajs_last_pos"], ref)
    assert (~m.any(-1)).any(), "expected padded agent rows"
    assert (~d["map_polylines_mask"].any(-1)).any(), "expected padded polyline rows"
    assert ((d["map_polylines_mask"].sum(-1) > 0) & (d["map_polylines_mask"].sum(-1) < 20)).any(), (
        "expected partial polylines"
    )


def test_future_and_gt_consistency(batch):
    d = batch["input_dict"]
    rows = torch.arange(d["center_gt_trajs"].shape[0])
    j = d["track_index_to_predict"]
    assert torch.equal(d["center_gt_trajs"], d["obj_trajs_future_state"][rows, j])
    assert torch.equal(d["center_gt_trajs_mask"], d["obj_trajs_future_mask"][rows, j])
    fm = d["obj_trajs_future_mask"] > 0
    assert torch.equal(d["obj_trajs_future_state"][~fm], torch.zeros_like(d["obj_trajs_future_state"][~fm]))
    gm = d["center_gt_trajs_mask"]
    last = torch.tensor([float(torch.nonzero(r).max()) if r.any() else 0.0 for r in gm])
    assert torch.equal(d["center_gt_final_valid_idx"], last)
    assert (d["center_gt_final_valid_idx"] < 79).any() and (gm == 0).any()
    # reference world -> agent transform of the world GT track reproduces center_gt_trajs
    src = d["center_gt_trajs_src"].double()
    c = d["center_objects_world"].double()
    cos, sin = torch.cos(-c[:, 6])[:, None], torch.sin(-c[:, 6])[:, None]
    dx, dy = src[:, 11:, 0] - c[:, None, 0], src[:, 11:, 1] - c[:, None, 1]
    vx, vy = src[:, 11:, 7], src[:, 11:, 8]
    ref = torch.stack([cos * dx - sin * dy, sin * dx + cos * dy, cos * vx - sin * vy, sin * vx + cos * vy], -1)
    valid = src[:, 11:, 9] > 0
    assert torch.equal(valid.float(), gm)
    assert torch.allclose(ref[valid].float(), d["center_gt_trajs"][valid], atol=2e-3)


def test_map_attributes(batch):
    d = batch["input_dict"]
    pl, m = d["map_polylines"], d["map_polylines_mask"]
    assert torch.equal(pl[~m], torch.zeros_like(pl[~m]))
    types = torch.unique(pl[..., 6][m]).tolist()
    assert set(int(t) for t in types) <= set(MAP_TYPE_IDS) and len(types) > 3
    norms = pl[..., 3:6].norm(dim=-1)[m]
    assert torch.all(((norms - 1).abs() < 1e-4) | (norms < 1e-6))
    # previous point xy (first point uses itself)
    assert torch.equal(pl[:, :, 0, 7:9], pl[:, :, 0, 0:2])
    both = m[:, :, 1:] & m[:, :, :-1]
    assert torch.equal(pl[:, :, 1:, 7:9][both], pl[:, :, :-1, 0:2][both])
    cnt = m.sum(-1, keepdim=True).clamp(min=1).float()
    center = (pl[..., 0:3] * m[..., None]).sum(-2) / cnt
    assert torch.allclose(d["map_polylines_center"], center, atol=1e-5)
    # the same map in every row of a scene: rotation-invariant point distances agree between rows
    r0, r1 = 0, 1  # both in scene 0
    seg0 = pl[r0, :, 1:, 0:2] - pl[r0, :, :-1, 0:2]
    seg1 = pl[r1, :, 1:, 0:2] - pl[r1, :, :-1, 0:2]
    assert torch.allclose(seg0.norm(dim=-1)[both[r0]], seg1.norm(dim=-1)[both[r1]], atol=1e-3)


def test_object_types_and_validation():
    b = make_random_batch(num_scenes=1, centers_per_scene=3, object_types=["TYPE_CYCLIST"], seed=1)
    assert set(b["input_dict"]["obj_types"].tolist()) == {"TYPE_CYCLIST"}
    b = make_random_batch(num_scenes=2, centers_per_scene=(3,), seed=1)
    assert set(b["input_dict"]["center_objects_type"].tolist()) == {"TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST"}
    with pytest.raises(ValueError, match="allowed values"):
        make_random_batch(object_types=["TYPE_CAR"])
    with pytest.raises(ValueError, match="num_objects"):
        make_random_batch(num_objects=2, centers_per_scene=3)
    b = make_random_batch(num_scenes=1, num_past=5, num_future=30, num_points=8, num_polylines=6, seed=2)
    assert b["input_dict"]["obj_trajs"].shape[-2:] == (5, num_agent_attributes(5))
    assert b["input_dict"]["map_polylines"].shape[1:] == (6, 8, 9)
    assert b["input_dict"]["center_gt_trajs"].shape[1] == 30

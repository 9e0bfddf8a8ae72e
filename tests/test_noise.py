"""Input perturbation (DATA_CONFIG.INPUT_NOISE): determinism, magnitude, what it touches and what it never does."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from mtr_kinematic.data.collate import collate_batch
from mtr_kinematic.data.dataset import WaymoDataset
from mtr_kinematic.data.noise import (
    InputNoiseConfig,
    history_position_noise,
    perturb_history_positions,
)
from test_dataset import local_xy, make_cfg, make_scene, write_data_root

NOISE = {"ENABLED": True, "STD": 1.0, "SEED": 0}


@pytest.fixture
def root(tmp_path):
    scenes = [make_scene(3), make_scene(4, num_objects=12), make_scene(5)]
    return write_data_root(tmp_path / "d", scenes), scenes


def test_config_parsing_and_errors():
    assert InputNoiseConfig.from_config(None) == InputNoiseConfig(enabled=False)
    cfg = InputNoiseConfig.from_config({"ENABLED": True, "STD": 0.5, "SEED": 7})
    assert (cfg.enabled, cfg.std, cfg.seed, cfg.keep_clean_frame) == (True, 0.5, 7, False)
    with pytest.raises(KeyError, match=r"SIGMA.*allowed keys.*STD"):
        InputNoiseConfig.from_config({"ENABLED": True, "SIGMA": 1.0})
    with pytest.raises(ValueError, match=r"INPUT_NOISE\.STD"):
        InputNoiseConfig.from_config({"STD": -1.0})
    with pytest.raises(ValueError, match=r"INPUT_NOISE\.SEED"):
        InputNoiseConfig.from_config({"SEED": 1.5})
    with pytest.raises(TypeError, match=r"INPUT_NOISE\.ENABLED"):
        InputNoiseConfig.from_config({"ENABLED": "yes"})


def test_noise_is_deterministic_per_scenario_and_seed():
    a = history_position_noise(5, 11, 1.0, seed=0, scenario_id="abc")
    np.testing.assert_array_equal(a, history_position_noise(5, 11, 1.0, seed=0, scenario_id="abc"))
    assert not np.allclose(a, history_position_noise(5, 11, 1.0, seed=0, scenario_id="abd"))
    assert not np.allclose(a, history_position_noise(5, 11, 1.0, seed=1, scenario_id="abc"))
    np.testing.assert_allclose(history_position_noise(5, 11, 2.5, seed=0, scenario_id="abc"), 2.5 * a)


def test_noise_magnitude_matches_sigma():
    sigma = 1.7
    x = np.concatenate([history_position_noise(50, 11, sigma, 3, f"s{k}").ravel() for k in range(40)])
    n = x.size  # 44,000 draws
    assert abs(x.mean()) < 5 * sigma / np.sqrt(n)
    assert abs(x.std() - sigma) < 5 * sigma / np.sqrt(2 * n)
    # x and y independent, and no correlation between neighbouring steps
    pts = history_position_noise(2000, 11, 1.0, 0, "corr")
    assert abs(np.corrcoef(pts[..., 0].ravel(), pts[..., 1].ravel())[0, 1]) < 5 / np.sqrt(pts[..., 0].size)
    assert abs(np.corrcoef(pts[:, :-1, 0].ravel(), pts[:, 1:, 0].ravel())[0, 1]) < 5 / np.sqrt(pts[:, 1:, 0].size)


def test_perturb_touches_only_valid_history_xy():
    scene = make_scene(9)
    trajs = scene["track_infos"]["trajs"]
    out = perturb_history_positions(trajs, 10, 1.0, 0, scene["scenario_id"])
    assert out.dtype == trajs.dtype and out.shape == trajs.shape
    np.testing.assert_array_equal(out[:, 11:], trajs[:, 11:])  # future untouched
    np.testing.assert_array_equal(out[..., 2:], trajs[..., 2:])  # z, sizes, heading, velocity, valid untouched
    valid = trajs[:, :11, 9] > 0
    np.testing.assert_array_equal(out[:, :11, :2][~valid], trajs[:, :11, :2][~valid])
    noise = history_position_noise(len(trajs), 11, 1.0, 0, scene["scenario_id"])
    np.testing.assert_allclose(out[:, :11, :2][valid], (trajs[:, :11, :2].astype(np.float64) + noise)[valid], atol=1e-5)


def test_dataset_noise_off_by_default_and_deterministic(root):
    data_root, _ = root
    clean = WaymoDataset(make_cfg(data_root), True)
    off = WaymoDataset(make_cfg(data_root, INPUT_NOISE={"ENABLED": False, "STD": 1.0, "SEED": 0}), True)
    for key, val in clean[1].items():
        np.testing.assert_array_equal(val, off[1][key])
    ds1 = WaymoDataset(make_cfg(data_root, INPUT_NOISE=NOISE), True)
    ds2 = WaymoDataset(make_cfg(data_root, INPUT_NOISE=NOISE), True)
    forward = [ds1[i]["obj_trajs"] for i in range(3)]
    backward = [ds2[i]["obj_trajs"] for i in (2, 1, 0)][::-1]  # other access order, other instance
    for a, b in zip(forward, backward):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(forward[0], clean[0]["obj_trajs"])
    other_seed = WaymoDataset(make_cfg(data_root, INPUT_NOISE={**NOISE, "SEED": 1}), True)
    assert not np.array_equal(other_seed[0]["obj_trajs"], forward[0])


def test_dataset_noise_independent_of_workers(root):
    data_root, _ = root
    cfg = make_cfg(data_root, INPUT_NOISE=NOISE)
    ds = WaymoDataset(cfg, True)
    ref = collate_batch([ds[i] for i in range(3)])["input_dict"]["obj_trajs"]
    loader = torch.utils.data.DataLoader(ds, batch_size=1, num_workers=2, collate_fn=ds.collate_batch, shuffle=False)
    got = [b["input_dict"]["obj_trajs"] for b in loader]
    starts = np.cumsum([0] + [g.shape[0] for g in got])
    for k, g in enumerate(got):
        assert torch.equal(g, ref[starts[k]:starts[k + 1], : g.shape[1]])


@pytest.mark.parametrize("keep_clean_frame", [False, True])
def test_noise_in_world_frame_and_ground_truth_untouched(root, keep_clean_frame):
    data_root, scenes = root
    clean = WaymoDataset(make_cfg(data_root), True)[1]
    noisy = WaymoDataset(make_cfg(data_root, INPUT_NOISE={**NOISE, "KEEP_CLEAN_FRAME": keep_clean_frame}), True)[1]
    scene = scenes[1]
    raw = scene["track_infos"]["trajs"]
    noise = history_position_noise(len(raw), 11, 1.0, 0, scene["scenario_id"])
    keep = raw[:, :11, 9].sum(-1) != 0
    # the clean world track (evaluation GT) is never perturbed
    np.testing.assert_array_equal(noisy["center_gt_trajs_src"], clean["center_gt_trajs_src"])
    for key in ("obj_trajs_mask", "obj_trajs_future_mask", "center_gt_trajs_mask", "center_gt_final_valid_idx",
                "track_index_to_predict", "obj_ids", "center_objects_id"):
        np.testing.assert_array_equal(noisy[key], clean[key], err_msg=key)
    # channels the noise must not change: z, sizes, flags, time, heading, velocity, acceleration
    np.testing.assert_array_equal(noisy["obj_trajs"][..., 2:], clean["obj_trajs"][..., 2:])
    world = noisy["center_objects_world"]
    for i, c in enumerate(scene["tracks_to_predict"]["track_index"]):
        expect_center = raw[c, 10].astype(np.float64).copy()
        if not keep_clean_frame:
            expect_center[:2] += noise[c, 10]
        np.testing.assert_allclose(world[i], expect_center, atol=1e-5)
        # positions in the frame are the noisy world positions, expressed in that frame
        ex, ey = local_xy(raw[keep, :11, 0] + noise[keep, :, 0], raw[keep, :11, 1] + noise[keep, :, 1], world[i].astype(np.float64))
        valid = noisy["obj_trajs_mask"][i]
        np.testing.assert_allclose(noisy["obj_trajs"][i, ..., 0][valid], ex[valid], atol=3e-4)
        np.testing.assert_allclose(noisy["obj_trajs"][i, ..., 1][valid], ey[valid], atol=3e-4)
        # the future, mapped back to the world, is the clean future
        fut = noisy["center_gt_trajs"][i].astype(np.float64)
        ch, sh = np.cos(world[i, 6]), np.sin(world[i, 6])
        wx = world[i, 0] + ch * fut[:, 0] - sh * fut[:, 1]
        wy = world[i, 1] + sh * fut[:, 0] + ch * fut[:, 1]
        m = raw[c, 11:, 9] > 0
        np.testing.assert_allclose(wx[m], raw[c, 11:, 0][m], atol=3e-4)
        np.testing.assert_allclose(wy[m], raw[c, 11:, 1][m], atol=3e-4)
    if keep_clean_frame:  # same frame: every future / map tensor is bit-identical
        for key in ("obj_trajs_future_state", "center_gt_trajs", "map_polylines", "map_polylines_center",
                    "center_objects_world"):
            np.testing.assert_array_equal(noisy[key], clean[key], err_msg=key)
    else:  # the centre object still sits at the origin at the current step
        j = noisy["track_index_to_predict"]
        np.testing.assert_array_equal(noisy["obj_trajs"][np.arange(len(j)), j, 10, 0:3], 0.0)


def test_noise_std_through_the_dataset(tmp_path):
    """Sample std of (noisy - clean) world history positions over many agents ~ sigma, within MC error."""
    sigma = 0.8
    scenes = [make_scene(100 + k, num_objects=30) for k in range(6)]
    data_root = write_data_root(tmp_path / "d", scenes)
    cfg = make_cfg(data_root, INPUT_NOISE={"ENABLED": True, "STD": sigma, "SEED": 5, "KEEP_CLEAN_FRAME": True})
    noisy_ds, clean_ds = WaymoDataset(cfg, True), WaymoDataset(make_cfg(data_root), True)
    diffs = []
    for k in range(len(scenes)):
        a, b = noisy_ds[k], clean_ds[k]
        valid = a["obj_trajs_mask"][0]
        d = a["obj_trajs"][0, ..., 0:2] - b["obj_trajs"][0, ..., 0:2]  # frame is a rotation: norms preserved
        diffs.append(d[valid])
    d = np.concatenate(diffs).astype(np.float64).ravel()
    n = d.size
    assert n > 2000
    assert abs(d.std() - sigma) < 5 * sigma / np.sqrt(2 * n)
    assert abs(d.mean()) < 5 * sigma / np.sqrt(n)

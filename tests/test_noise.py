"""Input perturbation (DATA_CONFIG.INPUT_NOISE): determinism, magnitude, what it touches and what it never does."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_dataset import local_xy, make_cfg, make_scene, write_data_root

from mtr_kinematic.data.collate import collate_batch
from mtr_kinematic.data.dataset import WaymoDataset
from mtr_kinematic.data.noise import (
    ALLOWED_KEYS,
    InputNoiseConfig,
    default_section,
    finite_difference_noise,
    history_position_noise,
    perturb_history_positions,
)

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
    full = InputNoiseConfig.from_config({"CONSISTENT_VELOCITY": True, "VELOCITY_WINDOW": 3})
    assert (full.consistent_velocity, full.velocity_window) == (True, 3)
    assert InputNoiseConfig.from_config(full.section()) == full and set(default_section()) == set(ALLOWED_KEYS)
    with pytest.raises(TypeError, match=r"INPUT_NOISE\.CONSISTENT_VELOCITY must be True or False"):
        InputNoiseConfig.from_config({"CONSISTENT_VELOCITY": 1})
    with pytest.raises(ValueError, match=r"INPUT_NOISE\.VELOCITY_WINDOW must be an int >= 1"):
        InputNoiseConfig.from_config({"VELOCITY_WINDOW": 0})


def test_every_noise_key_is_settable_with_set(tmp_path):
    """On the shipped configs and on a config whose INPUT_NOISE leaves keys (or the section) out."""
    from mtr_kinematic.config import ConfigError, load_config

    values = {
        "ENABLED": "True",
        "STD": "0.5",
        "SEED": "3",
        "KEEP_CLEAN_FRAME": "True",
        "CONSISTENT_VELOCITY": "True",
        "VELOCITY_WINDOW": "2",
    }
    sets = [x for k, v in values.items() for x in (f"DATA_CONFIG.INPUT_NOISE.{k}", v)]
    bare = tmp_path / "bare.yaml"
    bare.write_text("DATA_CONFIG:\n    DATA_ROOT: data/waymo\n")
    partial = tmp_path / "partial.yaml"
    partial.write_text("DATA_CONFIG:\n    INPUT_NOISE: {ENABLED: False}\n")
    for cfg_file in ("cfgs/waymo/mtr_f3_100pct.yaml", bare, partial):
        cfg = load_config(cfg_file, sets)
        parsed = InputNoiseConfig.from_config(cfg.DATA_CONFIG.INPUT_NOISE)
        assert parsed == InputNoiseConfig(True, 0.5, 3, True, True, 2), cfg_file
    with pytest.raises(
        ConfigError,
        match=r"no key 'SIGMA' under DATA_CONFIG.INPUT_NOISE; allowed keys there: "
        r"\['CONSISTENT_VELOCITY', 'ENABLED'",
    ):
        load_config(bare, ["DATA_CONFIG.INPUT_NOISE.SIGMA", "1.0"])
    with pytest.raises(ConfigError, match=r"VELOCITY_WINDOW: value 'x'"):
        load_config(bare, ["DATA_CONFIG.INPUT_NOISE.VELOCITY_WINDOW", "x"])


def test_finite_difference_noise_pairs_valid_steps():
    noise = np.zeros((1, 6, 2))
    noise[0, :, 0] = [0.0, 1.0, 3.0, 6.0, 10.0, 15.0]
    valid = np.array([[True, True, False, True, True, True]])
    out = finite_difference_noise(noise, valid, window=1, dt=0.1)
    # step 0: no earlier fix -> the next one (step 1); step 3 pairs with step 1 across the gap; step 2 invalid
    np.testing.assert_allclose(out[0, :, 0], [10.0, 10.0, 0.0, 25.0, 40.0, 50.0])
    out2 = finite_difference_noise(noise, valid, window=2, dt=0.1)
    np.testing.assert_allclose(out2[0, :, 0], [20.0, 25.0, 0.0, 25.0, 30.0, 45.0])  # step 0 pairs with step 3
    lonely = finite_difference_noise(noise, np.array([[False, False, True, False, False, False]]))
    assert not lonely.any()


def test_consistent_velocity_matches_the_noisy_positions_differences():
    scene = make_scene(9)
    trajs = scene["track_infos"]["trajs"]
    plain = perturb_history_positions(trajs, 10, 1.0, 0, scene["scenario_id"])
    out = perturb_history_positions(trajs, 10, 1.0, 0, scene["scenario_id"], consistent_velocity=True)
    np.testing.assert_array_equal(out[..., [0, 1, 2, 3, 4, 5, 6, 9]], plain[..., [0, 1, 2, 3, 4, 5, 6, 9]])
    np.testing.assert_array_equal(out[:, 11:], trajs[:, 11:])  # the future untouched
    valid = trajs[:, :11, 9] > 0
    both = valid[:, 1:] & valid[:, :-1]  # consecutive valid history steps: a backward difference
    dv = (out[:, 1:11, 7:9].astype(np.float64) - trajs[:, 1:11, 7:9])[both]
    dp_noisy = np.diff(out[:, :11, 0:2].astype(np.float64), axis=1)[both] / 0.1
    dp_clean = np.diff(trajs[:, :11, 0:2].astype(np.float64), axis=1)[both] / 0.1
    np.testing.assert_allclose(dv, dp_noisy - dp_clean, atol=2e-3)
    assert np.abs(dv).mean() > 5.0  # sqrt(2) * 1 m / 0.1 s per component


def test_consistent_velocity_through_the_dataset_and_the_initial_state(tmp_path):
    from mtr_kinematic.heads.config import parse_kinematics_config
    from mtr_kinematic.heads.initial_state import center_initial_state

    sigma = 0.5
    scenes = [make_scene(200 + k, num_objects=30) for k in range(5)]
    data_root = write_data_root(tmp_path / "d", scenes)
    base = {"ENABLED": True, "STD": sigma, "SEED": 2, "KEEP_CLEAN_FRAME": True}
    pos_only = WaymoDataset(make_cfg(data_root, INPUT_NOISE=base), True)
    both = WaymoDataset(make_cfg(data_root, INPUT_NOISE={**base, "CONSISTENT_VELOCITY": True}), True)
    clean = WaymoDataset(make_cfg(data_root), True)
    kin = parse_kinematics_config({"FORMULATION": "F2"})
    dv = []
    for k in range(len(scenes)):
        a, b, c = pos_only[k], both[k], clean[k]
        np.testing.assert_array_equal(a["obj_trajs"][..., 0:2], b["obj_trajs"][..., 0:2])  # the same position noise
        np.testing.assert_array_equal(a["obj_trajs"][..., 25:27], c["obj_trajs"][..., 25:27])  # the second reading
        valid = b["obj_trajs_mask"]
        d = (b["obj_trajs"][..., 25:27] - c["obj_trajs"][..., 25:27])[valid]
        assert (np.abs(b["obj_trajs"][..., 27:29] - c["obj_trajs"][..., 27:29])[valid] > 0).any()  # ax, ay follow
        dv.append(d[np.abs(d).sum(-1) > 0])
        # the kinematic initial state reads the perturbed velocity channels
        batch = collate_batch([b])["input_dict"]
        init = center_initial_state(batch, kin, torch.device("cpu"))
        rows = np.arange(len(b["track_index_to_predict"]))
        cur = b["obj_trajs"][rows, b["track_index_to_predict"], -1]
        np.testing.assert_array_equal(init.vx0.numpy(), cur[:, 25])
        assert not np.array_equal(cur[:, 25:27], c["obj_trajs"][rows, c["track_index_to_predict"], -1, 25:27])
    d = np.concatenate(dv).astype(np.float64).ravel()
    expect = np.sqrt(2.0) * sigma / 0.1  # per component, window 1 (gaps make a few differences smaller)
    assert d.size > 1000 and abs(d.std() - expect) < 0.1 * expect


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
        assert torch.equal(g, ref[starts[k] : starts[k + 1], : g.shape[1]])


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
    for key in (
        "obj_trajs_mask",
        "obj_trajs_future_mask",
        "center_gt_trajs_mask",
        "center_gt_final_valid_idx",
        "track_index_to_predict",
        "obj_ids",
        "center_objects_id",
    ):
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
        ex, ey = local_xy(
            raw[keep, :11, 0] + noise[keep, :, 0], raw[keep, :11, 1] + noise[keep, :, 1], world[i].astype(np.float64)
        )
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
        for key in (
            "obj_trajs_future_state",
            "center_gt_trajs",
            "map_polylines",
            "map_polylines_center",
            "center_objects_world",
        ):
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

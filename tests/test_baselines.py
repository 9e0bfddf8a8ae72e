"""The constant-velocity baseline: exact extrapolation, result.pkl schema, the sigma fit, its calibration,
one mode == six modes padded with zero-score copies in the official metrics, and the dataset's rows."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from mtr_kinematic.evaluation import baselines as B
from mtr_kinematic.evaluation.calibration import CALIBRATED_WITHIN_2SIGMA, calibration_metrics
from mtr_kinematic.evaluation.predictions import REQUIRED_KEYS, check_object_arrays, flatten_predictions
from mtr_kinematic.testing import synthetic_track


def straight_tracks(n: int, speed: float = 8.0) -> np.ndarray:
    """(n, 91, 10) world tracks at constant velocity, object i along heading 0.4 * i from (10 i, -5 i)."""
    t = (np.arange(91) - 10) * 0.1
    tracks = np.zeros((n, 91, 10))
    for i in range(n):
        d = np.array([math.cos(0.4 * i), math.sin(0.4 * i)])
        tracks[i, :, 0:2] = np.array([10.0 * i, -5.0 * i]) + t[:, None] * speed * d
        tracks[i, :, 3:6] = (4.5, 2.0, 1.6)
        tracks[i, :, 6] = 0.4 * i
        tracks[i, :, 7:9] = speed * d
        tracks[i, :, 9] = 1.0
    return tracks


def sample(tracks: np.ndarray, sid: str = "s0", types=None) -> dict:
    """A build_scene_sample-like dict of the tracks (every track a centre object)."""
    n = len(tracks)
    types = types or ["TYPE_VEHICLE"] * n
    return {
        "scenario_id": np.array([sid] * n),
        "center_objects_world": tracks[:, 10].copy(),
        "center_objects_id": np.arange(100, 100 + n),
        "center_objects_type": np.array(types),
        "center_gt_trajs_src": tracks,
        "track_index_to_predict": np.arange(n),
    }


def test_trajectories_are_exact():
    xy, v = np.array([[1.0, 2.0], [-3.0, 0.5]]), np.array([[3.0, -1.0], [0.0, 0.0]])
    out = B.constant_velocity_trajectories(xy, v)
    assert out.shape == (2, 80, 2)
    t = np.arange(1, 81) * 0.1
    np.testing.assert_array_equal(out[0], np.stack([1.0 + 3.0 * t, 2.0 - 1.0 * t], -1))
    np.testing.assert_array_equal(out[1], np.broadcast_to(xy[1], (80, 2)))
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        B.constant_velocity_trajectories(np.zeros((2, 3)), np.zeros((2, 3)))


def test_straight_line_track_predicted_exactly_in_the_result_schema():
    tracks = straight_tracks(3)
    preds = B.constant_velocity_predictions([sample(tracks[:2], "a"), sample(tracks[2:], "b")])
    assert [len(s) for s in preds] == [2, 1]
    flat = flatten_predictions(preds)
    for i, obj in enumerate(flat):
        assert set(REQUIRED_KEYS) <= set(obj) and "pred_covs" not in obj
        check_object_arrays(obj)
        assert obj["pred_trajs"].shape == (1, 80, 2) and obj["pred_trajs"].dtype == np.float32
        np.testing.assert_array_equal(obj["pred_scores"], [1.0])
        np.testing.assert_allclose(obj["pred_trajs"][0], tracks[i, 11:, 0:2], rtol=0, atol=1e-4)  # float32 of ~100 m
        np.testing.assert_array_equal(obj["gt_trajs"], tracks[i])
        assert obj["object_id"] == 100 + (i if i < 2 else 0) and obj["object_type"] == "TYPE_VEHICLE"
    assert [o["scenario_id"] for o in flat] == ["a", "a", "b"]
    assert pickle.loads(pickle.dumps(preds))[1][0]["object_id"] == 100  # plain types: a result.pkl round trip


def test_sigma_is_the_ml_estimate_of_known_residuals():
    tracks = straight_tracks(2)
    lateral = np.array([[-math.sin(0.0), math.cos(0.0)], [-math.sin(0.4), math.cos(0.4)]])
    a = np.linspace(0.1, 8.0, 80)
    tracks[0, 11:, 0:2] += a[:, None] * lateral[0]  # residual |e| = a_t
    tracks[1, 11:, 0:2] += 2 * a[:, None] * lateral[1]  # residual |e| = 2 a_t
    tracks[1, 50, 9] = 0.0  # an invalid point is left out
    sigma = B.fit_isotropic_sigma([sample(tracks)], min_points=1)
    expected = np.sqrt((a**2 + 4 * a**2) / 4)  # sum |e|^2 / (2 n), n = 2
    expected[50 - 11] = np.sqrt(a[39] ** 2 / 2)
    np.testing.assert_allclose(sigma["ALL"], expected, rtol=1e-9)
    np.testing.assert_allclose(sigma["TYPE_VEHICLE"], expected, rtol=1e-9)
    # a type with fewer points than min_points takes the pooled value
    mixed = B.fit_isotropic_sigma([sample(tracks, types=["TYPE_VEHICLE", "TYPE_CYCLIST"])], min_points=2)
    np.testing.assert_allclose(mixed["TYPE_CYCLIST"], mixed["ALL"])
    with pytest.raises(ValueError, match="every future step"):
        no_future = tracks.copy()
        no_future[:, 11:, 9] = 0.0
        B.fit_isotropic_sigma([sample(no_future)])


def test_covariances_and_their_calibration_monte_carlo():
    """Residuals drawn from N(0, s_t^2 I): sigma fitted on one half covers the other half's points at the
    calibrated 2-sigma share (1 - e^-2), within Monte Carlo error."""
    rng = np.random.default_rng(0)
    n = 400
    tracks = np.stack([synthetic_track(rng, "TYPE_VEHICLE", dropout=0.0) for _ in range(n)]).astype(np.float64)
    tracks[:, :, 9] = 1.0
    tracks[:, 10, 7:9] = (tracks[:, 10, 0:2] - tracks[:, 9, 0:2]) / 0.1
    cv = B.constant_velocity_trajectories(tracks[:, 10, 0:2], tracks[:, 10, 7:9])
    s = np.linspace(0.2, 6.0, 80)
    tracks[:, 11:, 0:2] = cv + rng.normal(size=(n, 80, 2)) * s[None, :, None]
    train, val = sample(tracks[: n // 2], "t"), sample(tracks[n // 2 :], "v")
    sigma = B.fit_isotropic_sigma([train])
    np.testing.assert_allclose(sigma["ALL"], s, rtol=0.25)  # 200 draws per step
    preds = B.constant_velocity_predictions([val], sigma)
    obj = preds[0][0]
    assert obj["pred_covs"].shape == (1, 80, 2, 2) and obj["pred_covs"].dtype == np.float32
    np.testing.assert_allclose(obj["pred_covs"][0, :, 0, 0], sigma["TYPE_VEHICLE"] ** 2, rtol=1e-6)
    np.testing.assert_array_equal(obj["pred_covs"][0, :, 0, 1], 0.0)
    calib = calibration_metrics(preds)
    # 200 objects x 80 correlated points; the fitted sigma's own error widens the band
    assert abs(calib["within_2sigma_all"] - CALIBRATED_WITHIN_2SIGMA) < 0.03, calib["within_2sigma_all"]
    with pytest.raises(KeyError, match="TYPE_CYCLIST"):
        B.constant_velocity_predictions([sample(tracks[:1], types=["TYPE_CYCLIST"])], {"TYPE_VEHICLE": s})
    assert B.sigma_from_json(B.sigma_to_json(sigma)).keys() == sigma.keys()


def test_one_mode_equals_six_modes_padded_with_zero_score_copies():
    """Evaluating the single mode with num_modes_for_eval=1 gives the official metrics that six modes (the
    mode and five zero-score copies) give at num_modes_for_eval=6: the choice of one mode costs nothing."""
    from mtr_kinematic.evaluation import evaluate_predictions

    rng = np.random.default_rng(3)
    scenes = []
    for k in range(6):
        types = list(rng.choice(["TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST"], size=4))
        tracks = np.stack([synthetic_track(rng, t, dropout=0.0) for t in types]).astype(np.float64)
        scenes.append(sample(tracks, f"s{k}", types))
    one = B.constant_velocity_predictions(scenes)
    six = [
        [
            {
                **o,
                "pred_trajs": np.repeat(o["pred_trajs"], 6, 0),
                "pred_scores": np.array([1, 0, 0, 0, 0, 0], np.float32),
            }
            for o in s
        ]
        for s in one
    ]
    r1, _ = evaluate_predictions(one, num_modes_for_eval=1)
    r6, _ = evaluate_predictions(six, num_modes_for_eval=6)
    for key in ("minADE", "minFDE", "MissRate", "mAP"):
        assert r1[key] == pytest.approx(r6[key], rel=1e-6, abs=1e-7), key
    assert r1["MissRate"] < 1.0 and r1["minADE"] > 0.0  # a real case: some hits, some error


def test_dataset_rows_are_the_models_rows(tmp_path):
    from mtr_kinematic.config import load_config
    from mtr_kinematic.data.dataset import WaymoDataset
    from mtr_kinematic.synthetic.workspace import workspace_overrides
    from mtr_kinematic.testing.launchers import make_workspace

    ws = make_workspace(tmp_path / "ws", num_train=2, num_val=2)
    data_cfg = load_config("cfgs/waymo/demo/mtr_base_demo.yaml", workspace_overrides(ws)).DATA_CONFIG
    ds = WaymoDataset(data_cfg, training=False)
    samples = list(B.dataset_scene_samples(data_cfg, training=False))
    assert len(samples) == len(ds) == 2
    for i, got in enumerate(samples):
        full = ds[i]
        assert "map_polylines" not in got and "map_polylines" in full
        for key in (
            "scenario_id",
            "center_objects_id",
            "center_objects_type",
            "center_objects_world",
            "center_gt_trajs_src",
            "track_index_to_predict",
        ):
            np.testing.assert_array_equal(got[key], full[key], err_msg=key)
    preds = B.constant_velocity_predictions(samples)
    assert sum(len(s) for s in preds) == sum(len(s["center_objects_id"]) for s in samples)

"""Official Waymo motion metrics: hand-built cases with known answers, input validation before the op,
batched == single call, the real scenario end to end, and (marked upstream) equality with upstream's
waymo_eval.py."""

from __future__ import annotations

import copy
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from mtr_kinematic.evaluation import evaluate_predictions, waymo_metrics
from mtr_kinematic.evaluation import official_metrics as wm
from mtr_kinematic.testing import synthetic_result
from mtr_kinematic.testing.womd_predictions import SCORES, real_predictions

REPO = Path(__file__).resolve().parents[1]


def straight_track(speed: float = 10.0, heading: float = 0.3, valid: np.ndarray | None = None) -> np.ndarray:
    """(91, 10) world track at constant speed along ``heading`` from (100, -50); current step 10 at t=0."""
    t = (np.arange(91) - 10) * 0.1
    d = np.array([math.cos(heading), math.sin(heading)])
    track = np.zeros((91, 10), np.float32)
    track[:, 0:2] = np.array([100.0, -50.0]) + t[:, None] * speed * d
    track[:, 3:6] = (4.5, 2.0, 1.6)
    track[:, 6] = heading
    track[:, 7:9] = speed * d
    track[:, 9] = 1.0 if valid is None else valid
    return track


def obj(track: np.ndarray, trajs: np.ndarray, scores, sid: str = "s0", oid: int = 7, otype: str = "TYPE_VEHICLE"):
    return {
        "scenario_id": sid,
        "pred_trajs": trajs.astype(np.float32),
        "pred_scores": np.asarray(scores, np.float32),
        "object_id": oid,
        "object_type": otype,
        "gt_trajs": track,
        "track_index_to_predict": np.array(0),
    }


def lateral(track: np.ndarray) -> np.ndarray:
    h = float(track[10, 6])
    return np.array([-math.sin(h), math.cos(h)])


def breakdown(result: dict, metric: str, type_: str = "VEHICLE") -> list[float]:
    return [result[f"{metric} - TYPE_{type_}_{s}\t"] for s in (5, 9, 15)]


def test_perfect_prediction():
    track = straight_track()
    trajs = np.repeat(track[None, 11:, 0:2], 6, 0) + np.arange(6)[:, None, None] * 10.0 * lateral(track)
    result, table = waymo_metrics([[obj(track, trajs, SCORES)]])
    assert breakdown(result, "minADE") == pytest.approx([0, 0, 0], abs=1e-5)
    assert breakdown(result, "minFDE") == pytest.approx([0, 0, 0], abs=1e-5)
    assert breakdown(result, "MissRate") == [0.0, 0.0, 0.0]
    assert breakdown(result, "mAP") == [1.0, 1.0, 1.0]
    assert breakdown(result, "mAP", "PEDESTRIAN") == [-1.0, -1.0, -1.0]  # no pedestrian: the op's -1
    assert result["mAP - VEHICLE"] == 1.0 and result["TYPE_VEHICLE"] == 1
    assert "VEHICLE" in table and "1.0000," in table


def test_constant_offset_known_errors():
    track = straight_track()
    offset = 0.5 * lateral(track)
    trajs = np.repeat(track[None, 11:, 0:2] + offset, 6, 0) + np.arange(6)[:, None, None] * 3.0 * lateral(track)
    result, _ = waymo_metrics([[obj(track, trajs, SCORES)]])
    assert breakdown(result, "minADE") == pytest.approx([0.5] * 3, abs=1e-5)
    assert breakdown(result, "minFDE") == pytest.approx([0.5] * 3, abs=1e-5)
    assert breakdown(result, "MissRate") == [0.0, 0.0, 0.0]  # 0.5 m < 1.0 m * speed scale 0.95


def test_growing_offset_known_ade():
    track = straight_track()
    grow = 0.1 * np.arange(1, 81)[:, None] * lateral(track)  # 0.1 m per 10 Hz step
    trajs = np.repeat(track[None, 11:, 0:2] + grow, 6, 0) + np.arange(6)[:, None, None] * 50.0 * lateral(track)
    result, _ = waymo_metrics([[obj(track, trajs, SCORES)]])
    for (step, _, _), ade, fde in zip(wm.STEP_CONFIGS[8], breakdown(result, "minADE"), breakdown(result, "minFDE")):
        offsets = [0.1 * 5 * (i + 1) for i in range(step + 1)]  # 2 Hz step i is the (5 i + 5)-th future step
        assert ade == pytest.approx(np.mean(offsets), abs=1e-5)
        assert fde == pytest.approx(offsets[-1], abs=1e-5)


def test_miss_beyond_threshold():
    track = straight_track()
    trajs = np.repeat(track[None, 11:, 0:2] + 6.5 * lateral(track), 6, 0)
    trajs += np.arange(6)[:, None, None] * 0.01 * lateral(track)
    result, _ = waymo_metrics([[obj(track, trajs, SCORES)]])
    assert breakdown(result, "MissRate") == [1.0, 1.0, 1.0]  # 6.5 m lateral > 3.0 m at every horizon
    assert breakdown(result, "mAP") == [0.0, 0.0, 0.0]


def test_invalid_horizon_is_not_counted():
    """An object whose ground truth is invalid at 8 s counts at 3 s and 5 s but not at 8 s."""
    valid = np.ones(91, np.float32)
    valid[85:] = 0
    track = straight_track(valid=valid)
    far = np.repeat(track[None, 11:, 0:2] + 20.0 * lateral(track), 6, 0)
    good = straight_track()
    good_trajs = np.repeat(good[None, 11:, 0:2], 6, 0)
    report = wm.compute_waymo_metrics([[obj(track, far, SCORES, oid=1)], [obj(good, good_trajs, SCORES, sid="s1")]])
    j = report.breakdown_names.index("TYPE_VEHICLE_15")
    assert report.counts[1, j] == 1 and report.counts[1, j - 1] == 2  # minFDE objects at 8 s / 5 s
    assert report.values[2, j] == 0.0 and report.values[2, j - 1] == 0.5  # MissRate


def _inputs(n_scenes: int = 2):
    batch = wm.build_batch(
        [[obj(straight_track(), np.zeros((6, 80, 2)), SCORES, sid=f"s{i}")] for i in range(n_scenes)],
        wm.MetricsSetup(),
        6,
    )
    return dict(batch.inputs)


@pytest.mark.parametrize(
    "name, change, message",
    [
        ("prediction_trajectory", lambda a: a[..., 0, :, :], "rank 6"),
        ("prediction_score", lambda a: a.astype(np.float64), "float32"),
        ("ground_truth_is_valid", lambda a: a.astype(np.int64), "bool"),
        ("object_type", lambda a: a[:, :, None], "rank 2"),
        ("ground_truth_trajectory", lambda a: a[:, :, :80], "shape"),
        ("prediction_ground_truth_indices", lambda a: a + 5, r"\[0, 1\)"),
        ("prediction_score", lambda a: np.full_like(a, np.nan), "non-finite"),
    ],
)
def test_bad_inputs_are_refused_before_the_op(monkeypatch, name, change, message):
    def never(*_a, **_k):
        raise AssertionError("the op must not be reached")

    monkeypatch.setattr(wm, "_metrics_ops", never)
    inputs = _inputs()
    inputs[name] = change(inputs[name])
    with pytest.raises(ValueError, match=name) as err:
        wm.call_motion_metrics_op(inputs, wm.MetricsSetup())
    assert err.match(message)


def test_bad_prediction_dicts_are_named():
    track = straight_track()
    with pytest.raises(ValueError, match=r"scenario s0 object 7: pred_trajs must be \(K, 80, 2\)"):
        waymo_metrics([[obj(track, np.zeros((6, 80, 3)), SCORES)]])
    with pytest.raises(ValueError, match="object_type 'TYPE_BUS' is not one of"):
        waymo_metrics([[obj(track, np.zeros((6, 80, 2)), SCORES, otype="TYPE_BUS")]])
    nan_trajs = np.zeros((6, 80, 2))
    nan_trajs[2, 39] = np.nan  # a sampled step (4::5); the op never sees the others
    with pytest.raises(ValueError, match="scenario s0 object 7: has non-finite pred_trajs"):
        waymo_metrics([[obj(track, nan_trajs, SCORES)]])
    with pytest.raises(ValueError, match="scenario s0 object 7: pred_scores must be finite, >= 0"):
        waymo_metrics([[obj(track, np.zeros((6, 80, 2)), [0.5, -0.1, 0.2, 0.1, 0.1, 0.2])]])
    no_track = track.copy()
    no_track[:, 9] = 0
    with pytest.raises(ValueError, match="object 7: has no valid ground-truth state"):
        waymo_metrics([[obj(no_track, np.zeros((6, 80, 2)), SCORES)]])
    with pytest.raises(ValueError, match="lacks key"):
        waymo_metrics([[{"scenario_id": "x"}]])
    with pytest.raises(ValueError, match="eval_second must be one of"):
        waymo_metrics([[obj(track, np.zeros((6, 80, 2)), SCORES)]], eval_second=4)


def test_batched_equals_single_call():
    result = synthetic_result(90, seed=3)
    one = wm.compute_waymo_metrics(result, batch_size=None)
    many = wm.compute_waymo_metrics(result, batch_size=7)
    assert one.num_batches == 1 and many.num_batches == 13
    np.testing.assert_array_equal(one.counts[:4], many.counts[:4])
    np.testing.assert_allclose(many.values, one.values, rtol=1e-6, atol=1e-7)
    # the op's own mAP per batch equals the pooled NumPy re-statement per batch
    assert many.map_crosscheck_max_abs_diff < 1e-6 and one.map_crosscheck_max_abs_diff < 1e-6
    assert (one.values[2] > 0).any() and (one.values[4] > 0).all()  # some misses, informative mAP
    assert list(one.result_dict) == list(many.result_dict)


def test_result_dict_layout():
    result, table = waymo_metrics(synthetic_result(6, seed=1))
    keys = list(result)
    assert keys[0] == "minADE - TYPE_VEHICLE_5\t" and keys[44] == "mAP - TYPE_CYCLIST_15\t" and keys[45] == "-" * 61
    assert keys[46:49] == ["minADE - VEHICLE", "minADE - PEDESTRIAN", "minADE - CYCLIST"]
    assert keys[61:67] == ["-" * 62, "minADE", "minFDE", "MissRate", "mAP", "-" * 63]
    assert keys[67:72] == ["TYPE_UNSET", "TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST", "TYPE_OTHER"]
    assert keys[72] == wm.NOTE_KEY and len(keys) == 73
    assert result["mAP"] == pytest.approx(np.mean([result[f"mAP - {t}"] for t in ("VEHICLE", "PEDESTRIAN", "CYCLIST")]))
    assert table.split()[:5] == ["Waymo", "mAP", "minADE", "minFDE", "MissRate"]


def test_evaluate_predictions_text_and_testing_split():
    result, text = evaluate_predictions(synthetic_result(8, seed=2))
    for key in ("mAP", "minADE", "minFDE", "MissRate"):
        assert f"\n{key}: {result[key]:.4f}" in text
    assert result["has_ground_truth"] == 1.0 and result["calib/available"] == 1.0
    test_result, test_text = evaluate_predictions(synthetic_result(3, seed=2, with_future=False))
    assert test_result["has_ground_truth"] == 0.0 and math.isnan(test_result["mAP"])
    assert "mAP: nan" in test_text


def test_real_scenario_end_to_end(womd_scenario_path, tmp_path):
    _, pred_dicts, _ = real_predictions(womd_scenario_path, tmp_path)
    result, text = evaluate_predictions(pred_dicts, batch_size=1)
    types = {o["object_type"].replace("TYPE_", "") for s in pred_dicts for o in s}
    assert types
    for t in types:  # mode 0 is the ground truth (up to the float32 world transform)
        assert max(breakdown(result, "minADE", t)) < 1e-3 and max(breakdown(result, "minFDE", t)) < 1e-3
        assert breakdown(result, "MissRate", t) == [0.0, 0.0, 0.0]
        assert breakdown(result, "mAP", t) == [1.0, 1.0, 1.0]
    for t in {"VEHICLE", "PEDESTRIAN", "CYCLIST"} - types:
        assert breakdown(result, "mAP", t) == [-1.0, -1.0, -1.0]
    assert result["calib/available"] == 1.0 and result["calib/num_objects"] == sum(len(s) for s in pred_dicts)
    assert "mAP: " in text


# --------------------------------------------------------------------------------------------------
# upstream's waymo_eval.py


def _upstream_waymo_eval(mtr_root: Path, monkeypatch):
    for name, value in (("int", int), ("bool", bool), ("object", object)):  # NumPy >= 1.24 removed the aliases
        monkeypatch.setattr(np, name, value, raising=False)
    spec = importlib.util.spec_from_file_location("upstream_waymo_eval", mtr_root / "mtr/datasets/waymo/waymo_eval.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.upstream
@pytest.mark.parametrize("eval_second", [8, 5, 3])
def test_equal_to_upstream_waymo_eval(mtr_root, eval_second, monkeypatch):
    upstream = _upstream_waymo_eval(mtr_root, monkeypatch)
    result = synthetic_result(150, seed=11)
    theirs, their_table = upstream.waymo_evaluation(copy.deepcopy(result), eval_second=eval_second)
    for batch_size in (None, 16):
        ours, our_table = waymo_metrics(result, eval_second=eval_second, batch_size=batch_size)
        assert list(ours) == list(theirs)
        for key in theirs:
            assert ours[key] == pytest.approx(theirs[key], abs=1e-6), key
        if batch_size is None:
            assert ours == theirs and our_table == their_table


@pytest.mark.upstream
def test_equal_to_upstream_more_modes_than_evaluated(mtr_root, monkeypatch):
    """10 modes per object (no NMS), 3 evaluated: upstream normalises over all 10, then the op reads 3."""
    upstream = _upstream_waymo_eval(mtr_root, monkeypatch)
    result = synthetic_result(60, num_modes=10, seed=12, with_covs=False)
    for modes in (6, 3):
        theirs, _ = upstream.waymo_evaluation(copy.deepcopy(result), num_modes_for_eval=modes)
        assert waymo_metrics(result, num_modes_for_eval=modes, batch_size=None)[0] == theirs
        batched, _ = waymo_metrics(result, num_modes_for_eval=modes, batch_size=9)
        assert max(abs(batched[k] - theirs[k]) for k in theirs) < 1e-6


@pytest.mark.upstream
def test_real_scenario_equal_to_upstream(mtr_root, womd_scenario_path, tmp_path, monkeypatch):
    upstream = _upstream_waymo_eval(mtr_root, monkeypatch)
    _, pred_dicts, _ = real_predictions(womd_scenario_path, tmp_path, with_covs=False)
    for scene in pred_dicts:  # give the non-GT modes scores that make the mAP informative
        for o in scene:
            o["pred_scores"] = np.array([0.1, 0.5, 0.2, 0.1, 0.05, 0.05], np.float32)
    theirs, _ = upstream.waymo_evaluation(copy.deepcopy(pred_dicts))
    ours, _ = waymo_metrics(pred_dicts)
    assert ours == theirs

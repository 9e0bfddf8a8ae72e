"""Challenge submission writer: round trip through the official proto, the testing split, coverage
refusals with the missing ids, META validation, parameter counting and the command line."""

from __future__ import annotations

import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from mtr_kinematic.evaluation import load_meta, write_submission
from mtr_kinematic.evaluation.submission import META_FIELDS, count_checkpoint_parameters, read_submission
from mtr_kinematic.testing import synthetic_result
from mtr_kinematic.testing.womd_predictions import real_predictions

REPO = Path(__file__).resolve().parents[1]
EXAMPLE_META = REPO / "cfgs" / "submission_meta_example.yaml"


def meta(**changes):
    m = yaml.safe_load(EXAMPLE_META.read_text())
    m["num_model_parameters"] = "2.1M"
    m.update(changes)
    return {k: v for k, v in m.items() if v is not None}


def infos_for(result):
    return [
        {
            "scenario_id": s[0]["scenario_id"],
            "tracks_to_predict": {
                "track_index": list(range(len(s))),
                "difficulty": [1] * len(s),
                "object_type": [o["object_type"] for o in s],
            },
        }
        for s in result
    ]


def test_round_trip_every_field(tmp_path):
    result = synthetic_result(10, num_modes=8, seed=4)
    m = meta(public_model_names=[], authors=["A. Author", "B. Author"])
    out = write_submission(result, m, tmp_path / "sub" / "s.tar.gz", infos=infos_for(result), shard_size=3)
    shards = read_submission(out)
    assert len(shards) == 4 and [len(s.scenario_predictions) for s in shards] == [3, 3, 3, 1]
    from waymo_open_dataset.protos import motion_submission_pb2 as pb

    for shard in shards:
        assert shard.submission_type == pb.MotionChallengeSubmission.MOTION_PREDICTION
        for name in META_FIELDS:
            value = getattr(shard, name)
            assert (list(value) if name in ("authors", "public_model_names") else value) == m[name], name
    preds = [p for s in shards for p in s.scenario_predictions]
    assert [p.scenario_id for p in preds] == [s[0]["scenario_id"] for s in result]
    for p, scene in zip(preds, result):
        objs = p.single_predictions.predictions
        assert [o.object_id for o in objs] == [o["object_id"] for o in scene]
        for o, src in zip(objs, scene):
            order = np.argsort(-src["pred_scores"], kind="stable")[:6]
            assert len(o.trajectories) == 6
            for traj, k in zip(o.trajectories, order):
                assert traj.confidence == pytest.approx(float(src["pred_scores"][k]), rel=1e-7)
                np.testing.assert_array_equal(
                    np.array(traj.trajectory.center_x, np.float32), src["pred_trajs"][k, 4::5, 0]
                )
                np.testing.assert_array_equal(
                    np.array(traj.trajectory.center_y, np.float32), src["pred_trajs"][k, 4::5, 1]
                )
                assert len(traj.trajectory.center_x) == 16


def test_testing_split_from_the_real_scenario(womd_scenario_path, tmp_path):
    """Preprocessed real scenario -> predictions with its future removed (as on the testing split) ->
    submission checked against the split's info pkl."""
    _, pred_dicts, root = real_predictions(womd_scenario_path, tmp_path, with_covs=False)
    for scene in pred_dicts:
        for o in scene:
            o["gt_trajs"] = o["gt_trajs"].copy()
            o["gt_trajs"][11:] = 0.0
    info_pkl = root / "processed_scenarios_val_infos.pkl"
    out = write_submission(pred_dicts, meta(), tmp_path / "test_sub.tar.gz", infos=info_pkl)
    (shard,) = read_submission(out)
    (pred,) = shard.scenario_predictions
    with info_pkl.open("rb") as f:
        (info,) = pickle.load(f)
    assert pred.scenario_id == info["scenario_id"]
    assert len(pred.single_predictions.predictions) == len(info["tracks_to_predict"]["track_index"])
    assert {o.object_id for o in pred.single_predictions.predictions} == {o["object_id"] for o in pred_dicts[0]}


def test_missing_scenario_and_track_are_refused(tmp_path):
    result = synthetic_result(5, objects_per_scene=(2, 3), seed=5)
    infos = infos_for(result)
    with pytest.raises(ValueError, match=rf"1 scenario\(s\) without predictions: \['{result[2][0]['scenario_id']}'\]"):
        write_submission(result[:2] + result[3:], meta(), tmp_path / "a.tar.gz", infos=infos)
    short = [list(s) for s in result]
    dropped = short[1].pop()
    n = len(result[1])
    with pytest.raises(
        ValueError, match=rf"missing tracks_to_predict: \['{dropped['scenario_id']} \({n - 1} of {n}\)'\]"
    ):
        write_submission(short, meta(), tmp_path / "b.tar.gz", infos=infos)
    with pytest.raises(ValueError, match="not in the info list"):
        write_submission(
            result,
            meta(),
            tmp_path / "c.tar.gz",
            infos=infos[1:] + [{"scenario_id": "zz", "tracks_to_predict": {"track_index": [0]}}],
        )
    assert not list(tmp_path.iterdir())  # nothing written for a refused submission


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"account_name": None}, "field 'account_name' is missing"),
        ({"uses_lidar_data": "no"}, "field 'uses_lidar_data' must be true or false"),
        ({"authors": []}, "field 'authors' must name at least one author"),
        ({"authors": "me"}, "field 'authors' must be a list of non-empty strings"),
        ({"description": ""}, "field 'description' must be a non-empty string"),
        ({"uses_public_model_pretraining": True}, "'public_model_names' must list the models"),
        ({"num_parameters": 3}, r"unknown field\(s\) \['num_parameters'\]"),
    ],
)
def test_bad_meta_is_named(tmp_path, changes, message):
    path = tmp_path / "meta.yaml"
    path.write_text(yaml.safe_dump(meta(**changes)))
    with pytest.raises(ValueError, match=message) as err:
        load_meta(path)
    assert str(path) in str(err.value)


def test_example_meta_and_num_model_parameters(tmp_path):
    example = load_meta(EXAMPLE_META)
    assert "num_model_parameters" not in example and example["public_model_names"] == []
    result = synthetic_result(2, seed=6)
    with pytest.raises(ValueError, match="'num_model_parameters' is missing"):
        write_submission(result, EXAMPLE_META, tmp_path / "x.tar.gz")
    out = write_submission(result, EXAMPLE_META, tmp_path / "x.tar.gz", num_model_parameters=2_130_000)
    assert read_submission(out)[0].num_model_parameters == "2.13M"
    assert load_meta(meta(num_model_parameters=950))["num_model_parameters"] == "950"


def test_count_checkpoint_parameters_skips_buffers(tmp_path):
    model = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.BatchNorm1d(8), torch.nn.Linear(8, 2))
    torch.save({"epoch": 1, "model_state": model.state_dict()}, tmp_path / "ckpt.pth")
    assert count_checkpoint_parameters(tmp_path / "ckpt.pth") == sum(p.numel() for p in model.parameters())


def test_make_submission_cli_from_another_directory(tmp_path):
    result = synthetic_result(3, seed=7)
    (tmp_path / "result.pkl").write_bytes(pickle.dumps(result))
    (tmp_path / "infos.pkl").write_bytes(pickle.dumps(infos_for(result)))
    model = torch.nn.Linear(10, 10)
    torch.save({"model_state": model.state_dict()}, tmp_path / "m.pth")
    run = subprocess.run(
        [
            sys.executable,
            str(REPO / "tools" / "make_submission.py"),
            "result.pkl",
            "--meta",
            str(EXAMPLE_META),
            "--out",
            "out/sub.tar.gz",
            "--infos",
            "infos.pkl",
            "--ckpt",
            "m.pth",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    )
    assert "wrote out/sub.tar.gz" in run.stdout
    (shard,) = read_submission(tmp_path / "out" / "sub.tar.gz")
    assert shard.num_model_parameters == "110" and len(shard.scenario_predictions) == 3

"""Launcher flags and messages, result.pkl schema, checkpoint format, schedules and samplers."""

from __future__ import annotations

import pickle
import time

import numpy as np
import pytest
import torch

from mtr_kinematic.engine import checkpoint as ck
from mtr_kinematic.engine.commands.test import build_test_parser
from mtr_kinematic.engine.commands.test import test_main as eval_main  # not test_*: pytest would collect it
from mtr_kinematic.engine.commands.train import build_train_parser, train_main
from mtr_kinematic.engine.data import EpochSampler, ShardSampler
from mtr_kinematic.engine.eval_loop import merge_shards
from mtr_kinematic.engine.optimization import build_optimizer, build_scheduler
from mtr_kinematic.engine.train_loop import should_save_epoch, update_best_record
from mtr_kinematic.testing.launchers import CFG, eval_args, load_ckpt, make_workspace, run_dir, train_args


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    return make_workspace(tmp_path_factory.mktemp("ws_cli"), num_train=4, num_val=2, num_test=2)


@pytest.fixture(scope="module")
def trained(ws, tmp_path_factory):
    """One epoch with evaluation during training: checkpoints, best model, eval records, result.pkl."""
    out = tmp_path_factory.mktemp("out_cli")
    assert train_main(train_args(ws, out, "run", "--batch_size", "2", "--epochs", "1", "--seed", "4")) == 0
    return out


# ------------------------------------------------------------------------------------------- layout
def test_training_writes_upstreams_layout(trained):
    run = run_dir(trained, "run")
    assert (run / "mtr_f3_100pct.yaml").is_file() and (run / "config_merged.yaml").is_file()
    assert list(run.glob("log_train_*.txt")) and list((run / "tensorboard").glob("events.out.tfevents.*"))
    ckpt = load_ckpt(run / "ckpt" / "checkpoint_epoch_1.pth")
    assert set(ckpt) >= {"epoch", "it", "model_state", "optimizer_state", "version"}
    assert (ckpt["epoch"], ckpt["it"]) == (1, 2) and all(v.device.type == "cpu" for v in ckpt["model_state"].values())
    best = load_ckpt(run / "ckpt" / "best_model.pth")
    assert best["optimizer_state"] is None and best["epoch"] == 0  # upstream: the 0-based epoch, no optimizer
    lines = (run / "eval" / "eval_with_train" / "best_eval_record.txt").read_text().split("\n")
    assert lines[0].startswith("epoch_1 mAP ") and lines[1].startswith("best_epoch_1 mAP ")
    ewt = run / "eval" / "eval_with_train"
    assert (ewt / "result.pkl").is_file() and (ewt / "epoch_1" / "result.pkl").is_file()
    assert (ewt / "eval_list_val.txt").read_text().split() == ["1"]  # the final evaluation reused, not rerun
    # the merged config is self-contained: it loads without its bases and builds the same model
    from mtr_kinematic.config import load_config

    merged = load_config(run / "config_merged.yaml")
    assert merged.MODEL.MOTION_DECODER.KINEMATICS.FORMULATION == "F3" and "_BASE_CONFIG_" not in merged


def test_result_pkl_has_upstreams_schema(trained):
    res = pickle.loads((run_dir(trained, "run") / "eval" / "eval_with_train" / "result.pkl").read_bytes())
    assert isinstance(res, list) and len(res) == 2 and all(isinstance(scene, list) and scene for scene in res)
    obj = res[0][0]
    assert {
        "scenario_id",
        "pred_trajs",
        "pred_scores",
        "object_id",
        "object_type",
        "gt_trajs",
        "track_index_to_predict",
    } <= set(obj)
    assert obj["pred_trajs"].shape == (6, 80, 2) and obj["pred_trajs"].dtype == np.float32
    assert obj["pred_scores"].shape == (6,) and obj["gt_trajs"].shape == (91, 10)
    assert isinstance(obj["scenario_id"], str) and obj["object_type"].startswith("TYPE_")
    assert np.asarray(obj["track_index_to_predict"]).ndim == 0


def test_test_py_on_a_checkpoint_and_eval_all(ws, trained):
    ckpt = run_dir(trained, "run") / "ckpt" / "checkpoint_epoch_1.pth"
    assert eval_main(eval_args(ws, trained, "run", "--ckpt", str(ckpt), "--batch_size", "2")) == 0
    out = run_dir(trained, "run") / "eval" / "epoch_1" / "default"
    assert (out / "result.pkl").is_file() and (out / "eval_metrics.json").is_file() and list(out.glob("log_eval_*"))
    assert eval_main(eval_args(ws, trained, "run", "--eval_all", "--max_waiting_mins", "0", "--batch_size", "2")) == 0
    all_dir = run_dir(trained, "run") / "eval" / "eval_all_default" / "default"
    assert (all_dir / "epoch_1" / "result.pkl").is_file()
    assert (all_dir / "eval_list_val.txt").read_text().split() == ["1"]


def test_test_py_on_the_testing_split_without_ground_truth(ws, trained):
    ckpt = run_dir(trained, "run") / "ckpt" / "checkpoint_epoch_1.pth"
    assert (
        eval_main(
            eval_args(
                ws, trained, "run", "--ckpt", str(ckpt), "--batch_size", "2", "--eval_tag", "testing", split="testing"
            )
        )
        == 0
    )
    res = pickle.loads((run_dir(trained, "run") / "eval" / "epoch_1" / "testing" / "result.pkl").read_bytes())
    assert len(res) == 2 and all(o["pred_trajs"].shape == (6, 80, 2) for scene in res for o in scene)


# ------------------------------------------------------------------------------------ clear messages
def _fails_with(main, argv, capsys, *fragments, early=True):
    """Exit code 2, no traceback, the error on the last line; ``early``: it is the only line, and quick."""
    t0 = time.monotonic()
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert "Traceback" not in err and lines[-1].startswith("tools/"), err
    assert not early or len(lines) == 1, err
    for fragment in fragments:
        assert fragment in lines[-1], err
    assert not early or time.monotonic() - t0 < 20  # before any model is built or data is loaded
    return lines[-1]


def test_missing_data_names_path_and_command(tmp_path, capsys):
    argv = ["--cfg_file", CFG, "--output_root", str(tmp_path), "--set", "DATA_CONFIG.DATA_ROOT", str(tmp_path / "nope")]
    _fails_with(train_main, argv, capsys, "DATA_CONFIG.DATA_ROOT", str(tmp_path / "nope"), "tools/preprocess_waymo.py")


def test_missing_intention_points_names_path_and_command(ws, tmp_path, capsys):
    argv = train_args(ws, tmp_path, "x", sets=["MODEL.MOTION_DECODER.INTENTION_POINTS_FILE", str(tmp_path / "ip.pkl")])
    _fails_with(
        train_main,
        argv,
        capsys,
        "INTENTION_POINTS_FILE",
        str(tmp_path / "ip.pkl"),
        "tools/compute_intention_points.py",
        "cluster_64_center_dict.pkl",
    )


def test_bad_flags_are_one_line(ws, tmp_path, trained, capsys):
    _fails_with(train_main, train_args(ws, tmp_path, "x", "--backend", "tensorflow"), capsys, "--backend", "portable")
    _fails_with(train_main, train_args(ws, tmp_path, "x", "--ckpt", str(tmp_path / "no.pth")), capsys, "no.pth")
    _fails_with(train_main, train_args(ws, tmp_path, "x", "--amp", "fp8"), capsys, "--amp", "bf16")
    _fails_with(
        train_main, train_args(ws, tmp_path, "x", "--dist_timeout_min", "0"), capsys, "--dist_timeout_min", "positive"
    )
    _fails_with(eval_main, eval_args(ws, tmp_path, "x"), capsys, "--ckpt")
    _fails_with(train_main, ["--cfg_file", "cfgs/waymo/nope.yaml"], capsys, "nope.yaml")
    _fails_with(
        train_main, train_args(ws, tmp_path, "x", sets=["OPTIMIZATION.NO_SUCH_KEY", "1"]), capsys, "NO_SUCH_KEY"
    )


def test_checkpoint_of_another_model_is_refused(ws, trained, tmp_path, capsys):
    ckpt = run_dir(trained, "run") / "ckpt" / "checkpoint_epoch_1.pth"
    bigger = ["MODEL.MOTION_DECODER.D_MODEL", "48"]
    err = _fails_with(
        eval_main,
        eval_args(ws, tmp_path, "x", "--ckpt", str(ckpt), sets=bigger),
        capsys,
        "does not match the model",
        early=False,
    )
    assert "another shape" in err


def test_flags_keep_upstreams_defaults():
    a = build_train_parser().parse_args(["--cfg_file", "x"])
    assert (
        a.workers,
        a.extra_tag,
        a.launcher,
        a.tcp_port,
        a.ckpt_save_interval,
        a.max_ckpt_save_num,
        a.max_waiting_mins,
        a.logger_iter_interval,
        a.ckpt_save_time_interval,
    ) == (8, "default", "none", 18888, 2, 5, 0, 50, 300)
    t = build_test_parser().parse_args(["--cfg_file", "x", "--set", "A", "1"])
    assert (t.workers, t.max_waiting_mins, t.eval_tag, t.set_cfgs) == (4, 30, "default", ["A", "1"])


def test_cpu_allocator_tuning_is_on_by_default_and_can_be_turned_off():
    for build in (build_train_parser, build_test_parser):
        assert build().parse_args(["--cfg_file", "x"]).tune_cpu_allocator is True
        assert build().parse_args(["--cfg_file", "x", "--tune_cpu_allocator"]).tune_cpu_allocator is True
        assert build().parse_args(["--cfg_file", "x", "--no_tune_cpu_allocator"]).tune_cpu_allocator is False


# --------------------------------------------------------------------------------- checkpoint format
def test_checkpoint_round_trip_and_pruning(tmp_path):
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    for epoch in range(1, 5):
        ck.prune_epoch_checkpoints(tmp_path, 3)
        ck.save_checkpoint(
            ck.checkpoint_state(model, opt, epoch, epoch * 10, seed=9), ck.epoch_checkpoint_name(tmp_path, epoch)
        )
        time.sleep(0.01)
    assert sorted(p.name for p in tmp_path.glob("checkpoint_epoch_*.pth")) == [
        "checkpoint_epoch_2.pth",
        "checkpoint_epoch_3.pth",
        "checkpoint_epoch_4.pth",
    ]
    state = torch.load(tmp_path / "checkpoint_epoch_4.pth", weights_only=True)  # the safe loader suffices
    assert state["version"].startswith("mtr_kinematic+") and state["seed"] == 9
    other = torch.nn.Linear(3, 2)
    opt2 = torch.optim.AdamW(other.parameters(), lr=1e-3)
    assert ck.load_params_with_optimizer(other, tmp_path / "checkpoint_epoch_4.pth", opt2) == (40, 4, 9)
    assert torch.equal(other.weight, model.weight) and opt2.state_dict()["state"][0]["step"] == 1
    (tmp_path / f"{ck.TEMP_PREFIX}x.part").write_bytes(b"")
    ck.save_checkpoint(ck.checkpoint_state(model), tmp_path / "best_model")
    assert [p.name for p in ck.list_resume_candidates(tmp_path)][0] == "checkpoint_epoch_4.pth"


def test_best_record_follows_upstream(tmp_path):
    assert update_best_record(tmp_path, 1, {"mAP": 0.2})
    assert not update_best_record(tmp_path, 2, {"mAP": 0.1})
    assert update_best_record(tmp_path, 3, {"mAP": 0.3})
    assert (tmp_path / "best_eval_record.txt").read_text().split("\n")[:6] == [
        "epoch_1 mAP 0.2",
        "best_epoch_1 mAP 0.2",
        "epoch_2 mAP 0.1",
        "best_epoch_1 mAP 0.2",
        "epoch_3 mAP 0.3",
        "best_epoch_3 mAP 0.3",
    ]
    with pytest.raises(KeyError, match="mAP"):
        update_best_record(tmp_path, 4, {"minADE": 1.0})


def test_checkpoint_cadence_is_upstreams():
    saved = [e for e in range(1, 31) if should_save_epoch(e, 30, 2)]
    assert saved == [1, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20] + list(range(21, 31))


# ----------------------------------------------------------------------------------------- schedules
@pytest.mark.parametrize("rule", ["lambdaLR", "linearLR", "cosine"])
def test_schedule_equals_torchs_scheduler_stepped_with_the_iteration(rule):
    cfg = {
        "OPTIMIZER": "AdamW",
        "LR": 1e-3,
        "WEIGHT_DECAY": 0.01,
        "SCHEDULER": rule,
        "DECAY_STEP_LIST": [2, 3],
        "LR_DECAY": 0.5,
        "LR_CLIP": 1e-6,
    }
    e, epochs = 7, 5
    ours = build_scheduler(build_optimizer(torch.nn.Linear(2, 2), cfg), cfg, e, epochs)
    opt = torch.optim.AdamW(torch.nn.Linear(2, 2).parameters(), lr=1e-3)
    if rule == "lambdaLR":
        steps = [d * e for d in cfg["DECAY_STEP_LIST"]]
        ref = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda it: max(0.5 ** sum(it >= s for s in steps), cfg["LR_CLIP"] / cfg["LR"])
        )
    elif rule == "linearLR":
        ref = torch.optim.lr_scheduler.LinearLR(opt, 1.0, cfg["LR_CLIP"] / cfg["LR"], total_iters=e * epochs)
    else:
        ref = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(opt, T_0=2 * e, T_mult=1, eta_min=1e-5)
    for it in range(e * epochs + 3):
        assert ours.lr_at(it) == pytest.approx(opt.param_groups[0]["lr"], rel=1e-9, abs=1e-15), (rule, it)
        opt.step()
        ref.step()
    with pytest.raises(ValueError, match="SCHEDULER"):
        build_scheduler(opt, {**cfg, "SCHEDULER": "step"}, e, epochs)
    with pytest.raises(ValueError, match="OPTIMIZER"):
        build_optimizer(torch.nn.Linear(2, 2), {**cfg, "OPTIMIZER": "SGD"})


# ------------------------------------------------------------------------------------------ samplers
@pytest.mark.parametrize("n,world", [(10, 1), (10, 3), (7, 2), (2, 4)])
def test_epoch_sampler_covers_the_data_and_resumes(n, world):
    ranks = [EpochSampler(n, 2, r, world, seed=5) for r in range(world)]
    for s in ranks:
        s.set_epoch(3)
    orders = [s.order() for s in ranks]
    assert len({len(o) for o in orders}) == 1 and set(sum(orders, [])) == set(range(n))
    again = EpochSampler(n, 2, 0, world, seed=5)
    again.set_epoch(3, start_batch=1)
    assert list(again) == orders[0][2:]
    if world == 1:  # another epoch, another order
        other = EpochSampler(n, 2, 0, world, seed=5)
        other.set_epoch(4)
        assert other.order() != orders[0] and sorted(other.order()) == sorted(orders[0])


@pytest.mark.parametrize("n,world", [(10, 3), (1, 2), (5, 5), (3, 8)])
def test_shard_sampler_and_merge_give_every_scene_once(n, world):
    shards = [[(i, [{"i": i}]) for i in ShardSampler(n, r, world)] for r in range(world)]
    merged = merge_shards(shards, n)
    assert [scene[0]["i"] for scene in merged] == list(range(n))
    with pytest.raises(RuntimeError, match="missing"):
        merge_shards(shards[1:], n)
    with pytest.raises(RuntimeError, match="twice"):
        merge_shards(shards + shards[:1], n)

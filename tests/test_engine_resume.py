"""Exact resume: a run stopped mid-epoch and resumed equals the uninterrupted run (CPU, bit for bit)."""

from __future__ import annotations

import pytest

from mtr_kinematic.engine.commands.train import train_main
from mtr_kinematic.testing.launchers import assert_same_checkpoint, load_ckpt, make_workspace, run_dir, train_args


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    return make_workspace(tmp_path_factory.mktemp("ws_resume"), num_train=6, num_val=2)


def _record(log):
    def hook(state):
        log.append((state.accumulated_iter, tuple(state.last_scenario_ids)))

    return hook


def test_stop_and_resume_mid_epoch_equals_uninterrupted(ws, tmp_path):
    # dropout stays on: the per-iteration generator makes it a function of (seed, iteration) too
    common = ("--batch_size", "2", "--epochs", "2", "--not_eval_with_train", "--seed", "11")
    full_log, part_log = [], []
    assert train_main(train_args(ws, tmp_path, "full", *common), hook=_record(full_log)) == 0
    # 6 scenes / batch 2 = 3 iterations per epoch; stop after 4 (one into epoch 2) -> latest_model.pth
    assert train_main(train_args(ws, tmp_path, "part", *common, "--max_iters", "4"), hook=_record(part_log)) == 0
    ckpt_dir = run_dir(tmp_path, "part") / "ckpt"
    latest = load_ckpt(ckpt_dir / "latest_model.pth")
    assert (latest["epoch"], latest["it"]) == (1, 4)
    assert train_main(train_args(ws, tmp_path, "part", *common), hook=_record(part_log)) == 0  # auto-resume

    assert [it for it, _ in full_log] == [1, 2, 3, 4, 5, 6]
    assert part_log == full_log  # the same batches in the same order, resumed mid-epoch
    for name in ("checkpoint_epoch_1.pth", "checkpoint_epoch_2.pth"):
        assert_same_checkpoint(load_ckpt(run_dir(tmp_path, "full") / "ckpt" / name), load_ckpt(ckpt_dir / name))
    lr = load_ckpt(ckpt_dir / "checkpoint_epoch_2.pth")["optimizer_state"]["param_groups"][0]["lr"]
    assert lr == pytest.approx(1e-4)


def test_resume_skips_a_corrupt_newest_checkpoint(ws, tmp_path, caplog):
    common = ("--batch_size", "2", "--epochs", "1", "--not_eval_with_train", "--seed", "3", "--ckpt_save_interval", "1")
    assert train_main(train_args(ws, tmp_path, "c", *common)) == 0
    ckpt_dir = run_dir(tmp_path, "c") / "ckpt"
    good = load_ckpt(ckpt_dir / "checkpoint_epoch_1.pth")
    (ckpt_dir / "latest_model.pth").write_bytes(b"not a checkpoint")  # newest by mtime, unreadable
    log = []
    # 2 epochs now: resumes from checkpoint_epoch_1 (after a warning about latest_model) and trains epoch 2 only
    assert (
        train_main(
            train_args(
                ws,
                tmp_path,
                "c",
                "--batch_size",
                "2",
                "--epochs",
                "2",
                "--not_eval_with_train",
                "--ckpt_save_interval",
                "1",
            ),
            hook=_record(log),
        )
        == 0
    )
    assert [it for it, _ in log] == [4, 5, 6]
    after = load_ckpt(ckpt_dir / "checkpoint_epoch_2.pth")
    assert after["seed"] == good["seed"] == 3 and after["it"] == 6

"""Crash safety: SIGKILL while a checkpoint is being written leaves the previous one loadable and the run resumable."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from mtr_kinematic.engine.checkpoint import TEMP_PREFIX, list_resume_candidates
from mtr_kinematic.engine.commands.train import train_main
from mtr_kinematic.testing.launchers import REPO_ROOT, load_ckpt, make_workspace, run_dir, train_args

WRITER = textwrap.dedent("""
    import sys, torch
    from mtr_kinematic.engine.checkpoint import checkpoint_state, save_checkpoint
    path, n = sys.argv[1], int(sys.argv[2])
    for i in range(1, 10_000):
        state = {"epoch": 0, "it": i, "model_state": {"w": torch.full((n,), float(i))}, "optimizer_state": None,
                 "version": "test"}
        save_checkpoint(state, path)
        print(i, flush=True)
""")


def _temp_files(folder: Path):
    return [p for p in folder.iterdir() if p.name.startswith(TEMP_PREFIX)]


def _kill_when(proc: subprocess.Popen, folder: Path, condition, timeout: float = 60.0) -> str:
    """SIGKILL ``proc`` as soon as ``condition(temp files)`` holds; returns what was seen."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        temps = _temp_files(folder)
        try:
            hit = condition(temps)
        except FileNotFoundError:  # renamed between the listing and the stat: look again
            hit = False
        if hit:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            return ",".join(p.name for p in temps)
        if proc.poll() is not None:
            raise AssertionError(f"writer ended early: {proc.stderr.read()}")
    os.kill(proc.pid, signal.SIGKILL)
    raise AssertionError("the kill point was never reached")


@pytest.mark.parametrize("point", ["temp_created", "half_written", "fully_written"])
def test_sigkill_during_write_keeps_previous_checkpoint(tmp_path, point):
    target = tmp_path / "latest_model.pth"
    n = 4_000_000  # 16 MB of float32: a write takes long enough to be caught half-way
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(target), str(n)],
        cwd=REPO_ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    # let two versions land so that "the previous checkpoint" exists and we know a full file's size
    while True:
        line = proc.stdout.readline()
        if line.strip() == "2":
            break
        assert line, proc.stderr.read()
    full_size = target.stat().st_size
    conditions = {
        "temp_created": lambda temps: len(temps) > 0,
        "half_written": lambda temps: any(0 < p.stat().st_size < full_size for p in temps if p.exists()),
        "fully_written": lambda temps: any(p.stat().st_size >= full_size for p in temps if p.exists()),
    }
    _kill_when(proc, tmp_path, conditions[point])
    ckpt = load_ckpt(target)  # the last complete version, never a torn one
    assert ckpt["it"] >= 1 and torch.equal(ckpt["model_state"]["w"], torch.full((n,), float(ckpt["it"])))
    assert list_resume_candidates(tmp_path) == [target]  # leftover temporaries are never resume candidates


def test_training_killed_while_saving_resumes(tmp_path_factory, tmp_path):
    ws = make_workspace(tmp_path_factory.mktemp("ws_crash"), num_train=6, num_val=2)
    args = train_args(
        ws,
        tmp_path,
        "k",
        "--batch_size",
        "2",
        "--epochs",
        "2",
        "--not_eval_with_train",
        "--seed",
        "5",
        "--ckpt_save_time_interval",
        "0",
    )  # latest_model.pth after every iteration
    env = dict(os.environ, TQDM_DISABLE="1", OMP_NUM_THREADS="1")
    proc = subprocess.Popen(
        [sys.executable, "tools/train.py", *args],
        cwd=REPO_ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    ckpt_dir = run_dir(tmp_path, "k") / "ckpt"
    t0 = time.monotonic()
    while not (ckpt_dir / "latest_model.pth").is_file():  # one complete save first
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() - t0 < 300
        time.sleep(0.01)
    _kill_when(proc, ckpt_dir, lambda temps: len(temps) > 0, timeout=300)  # then die inside the next save
    before = load_ckpt(ckpt_dir / "latest_model.pth")
    assert 1 <= before["it"] < 6

    log = []
    assert train_main(args, hook=lambda s: log.append(s.accumulated_iter)) == 0
    assert log[0] == before["it"] + 1 and log[-1] == 6
    final = load_ckpt(ckpt_dir / "checkpoint_epoch_2.pth")
    assert final["it"] == 6 and final["seed"] == 5

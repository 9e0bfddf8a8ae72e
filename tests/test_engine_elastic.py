"""A dead worker and a Slurm job near its time limit.

* tools/dist_train.sh (torchrun --max-restarts): two gloo processes, one SIGKILLed at a random iteration; the
  group restarts, resumes from the newest checkpoint and ends bit-identical to an uninterrupted run;
* tools/slurm_train.sh / slurm_test.sh with stand-in sbatch / srun / scontrol (no Slurm here): the submission
  asks for SIGUSR1 ahead of the time limit and requeueing; inside the job, SIGUSR1 makes the task save and the
  job requeue itself, and the requeued job finishes like an uninterrupted run.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from fault_report import record

from mtr_kinematic.engine.preemption import PREEMPTED_EXIT_CODE
from mtr_kinematic.testing.launchers import (
    REPO_ROOT,
    assert_same_checkpoint,
    kill_tree,
    load_ckpt,
    make_workspace,
    process_tree,
    run_dir,
    train_args,
)

SEED = int(os.environ.get("MTRK_FAULT_SEED", random.SystemRandom().randrange(10**6)))
COMMON = (
    "--epochs",
    "2",
    "--not_eval_with_train",
    "--seed",
    "21",
    "--logger_iter_interval",
    "1",
    "--dist_timeout_min",
    "3",
)


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    # one track to predict per scene, 8 scenes: total batch 2 over 2 processes = 4 iterations per epoch
    return make_workspace(tmp_path_factory.mktemp("ws_elastic"), num_train=8, num_val=2, centres_per_scene=1)


def _env() -> dict:
    return dict(os.environ, TQDM_DISABLE="1", OMP_NUM_THREADS="1", PYTHON=sys.executable)


def _rank_of(pid: int):
    try:
        env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    except OSError:
        return None
    for item in env:
        if item.startswith(b"RANK="):
            return int(item[5:])
    return None


def _dist_train(args, kill_rank_at=None, timeout=420):
    """Run tools/dist_train.sh 2; with ``kill_rank_at=(rank, k)`` SIGKILL that worker once rank 0 logged iteration
    k. Returns (exit code, stderr, whether a worker was killed)."""
    proc = subprocess.Popen(
        ["bash", "tools/dist_train.sh", "2", *args],
        cwd=REPO_ROOT,
        env=_env(),
        text=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    lines, killed, t0 = [], False, time.monotonic()
    try:
        for line in proc.stderr:
            lines.append(line)
            if kill_rank_at and not killed and f"acc_iter={kill_rank_at[1]}," in line:
                for child in process_tree(proc.pid):  # torchrun's workers
                    if _rank_of(child) == kill_rank_at[0]:
                        os.kill(child, signal.SIGKILL)
                        killed = True
            assert time.monotonic() - t0 < timeout, "".join(lines[-40:])
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            kill_tree(proc.pid)
            os.killpg(proc.pid, signal.SIGKILL)
    return rc, "".join(lines), killed


def test_a_killed_worker_restarts_the_group_which_ends_like_an_uninterrupted_run(ws, tmp_path):
    k = random.Random(f"{SEED}-elastic").randint(1, 7)
    where = f"rank 1 SIGKILLed after iteration {k} (MTRK_FAULT_SEED={SEED})"
    ref_rc, ref_log, _ = _dist_train(train_args(ws, tmp_path, "ref", "--batch_size", "2", *COMMON))
    assert ref_rc == 0, ref_log[-3000:]
    args = train_args(ws, tmp_path, "kill", "--batch_size", "2", "--ckpt_save_time_interval", "0", *COMMON)
    rc, log, killed = _dist_train(args, kill_rank_at=(1, k))
    assert killed, (where, log[-3000:])
    assert rc == 0, (where, log[-4000:])
    assert "up to 3 restart(s)" in log and "restart 1 of this job" in log, (where, log[-3000:])
    resumed = [ln for ln in log.splitlines() if "resumed from" in ln]
    # the newest checkpoint: rank 0 saved iteration k (perhaps k + 1) before the dead peer stopped it
    assert len(resumed) == 1 and any(f"iteration {i}," in resumed[0] for i in (k, k + 1)), (where, resumed)
    for name in ("checkpoint_epoch_2.pth",):
        assert_same_checkpoint(
            load_ckpt(run_dir(tmp_path, "ref") / "ckpt" / name), load_ckpt(run_dir(tmp_path, "kill") / "ckpt" / name)
        )
    record("faults injected and survived with nothing lost", where)


def test_max_restarts_is_validated_and_passed():
    res = subprocess.run(
        ["bash", "tools/dist_train.sh", "2", "--cfg_file", "x"],
        cwd=REPO_ROOT,
        text=True,
        capture_output=True,
        env=dict(_env(), MAX_RESTARTS="many"),
        timeout=60,
    )
    assert res.returncode == 2 and "MAX_RESTARTS=many must be an integer >= 0" in res.stderr
    launcher = (REPO_ROOT / "tools" / "_dist_launch.sh").read_text()
    assert '--max-restarts="$restarts"' in launcher and 'restarts="${MAX_RESTARTS:-3}"' in launcher


# ------------------------------------------------------------------------------------------------------ Slurm
FAKE_SLURM = {
    # records its arguments; a real sbatch queues the script
    "sbatch": 'printf "%s\\n" "$@" > "$FAKE_SLURM_DIR/sbatch.args"; echo "Submitted batch job 4242"',
    # one task on this machine, as srun would start it (srun's own options dropped)
    "srun": textwrap.dedent('''\
        while [ "${1#--}" != "$1" ]; do shift; done
        export SLURM_PROCID=0 SLURM_NTASKS=1 SLURM_NODELIST=localhost
        exec "$@"'''),
    "scontrol": textwrap.dedent("""\
        if [ "$1" = show ]; then echo 127.0.0.1; else echo "$@" >> "$FAKE_SLURM_DIR/scontrol.log"; fi"""),
}


@pytest.fixture
def fake_slurm(tmp_path):
    bin_dir = tmp_path / "fake_slurm"
    bin_dir.mkdir()
    for name, body in FAKE_SLURM.items():
        path = bin_dir / name
        path.write_text("#!/usr/bin/env bash\n" + body + "\n")
        path.chmod(0o755)
    return dict(_env(), PATH=f"{bin_dir}:{os.environ['PATH']}", FAKE_SLURM_DIR=str(bin_dir)), bin_dir


def test_slurm_scripts_submit_in_upstreams_order_with_signal_and_requeue(fake_slurm, tmp_path):
    env, bin_dir = fake_slurm
    res = subprocess.run(
        ["bash", "tools/slurm_train.sh", "gpu", "mtr_f3", "16", "--cfg_file", "CFG", "--epochs", "3"],
        cwd=REPO_ROOT,
        env=dict(env, TIME_LIMIT="2-00:00:00", LOG_DIR=str(tmp_path)),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    args = (bin_dir / "sbatch.args").read_text().splitlines()
    for flag in (
        "--partition=gpu",
        "--job-name=mtr_f3",
        "--nodes=2",
        "--ntasks=16",
        "--ntasks-per-node=8",
        "--gres=gpu:8",
        "--requeue",
        "--signal=B:USR1@300",
        "--time=2-00:00:00",
        "--open-mode=append",
        f"--export=ALL,MTRK_SLURM_IN_JOB=1,MTRK_REPO={REPO_ROOT}",
    ):
        assert flag in args, (flag, args)
    script_at = args.index(str(REPO_ROOT / "tools" / "_slurm_launch.sh"))
    assert args[script_at + 1 :] == ["train.py", "gpu", "mtr_f3", "16", "--cfg_file", "CFG", "--epochs", "3"]
    res = subprocess.run(
        ["bash", "tools/slurm_test.sh", "gpu", "eval", "4", "--cfg_file", "CFG", "--ckpt", "C"],
        cwd=REPO_ROOT,
        env=dict(env, LOG_DIR=str(tmp_path)),
        capture_output=True,
        text=True,
        timeout=60,
    )
    args = (bin_dir / "sbatch.args").read_text().splitlines()
    assert res.returncode == 0 and "--ntasks=4" in args and "--requeue" not in args, (res.stderr, args)
    assert not any(a.startswith("--signal") for a in args)
    bad = subprocess.run(
        ["bash", "tools/slurm_train.sh", "gpu", "mtr_f3"],
        cwd=REPO_ROOT,
        env=env,
        text=True,
        capture_output=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "usage: bash tools/slurm_train.sh PARTITION JOB_NAME NUM_GPUS" in bad.stderr


def test_slurm_job_near_its_time_limit_saves_requeues_and_resumes(ws, fake_slurm, tmp_path):
    """Inside the job: SIGUSR1 to the batch shell (what --signal=B:USR1 does) reaches the task, which saves and
    exits 75; the script requeues the job; the requeued job (SLURM_RESTART_COUNT=1) finishes the run."""
    env, bin_dir = fake_slurm
    rng = random.Random(f"{SEED}-slurm")
    job = str(rng.randint(1000, 40000))  # the job id picks the master port: vary it
    env = dict(env, MTRK_SLURM_IN_JOB="1", SLURM_JOB_ID=job)
    k = rng.randint(1, 6)
    one = subprocess.run(
        [
            "bash",
            "tools/slurm_train.sh",
            "gpu",
            "mtr",
            "1",
            *train_args(ws, tmp_path, "one", "--batch_size", "2", *COMMON),
        ],
        cwd=REPO_ROOT,
        env=env,
        text=True,
        capture_output=True,
        timeout=300,
    )
    assert one.returncode == 0 and not (bin_dir / "scontrol.log").exists(), one.stderr[-2000:]
    args = train_args(ws, tmp_path, "slurm", "--batch_size", "2", *COMMON)
    proc = subprocess.Popen(
        ["bash", "tools/slurm_train.sh", "gpu", "mtr", "1", *args],
        cwd=REPO_ROOT,
        env=env,
        text=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    lines = []
    try:
        for line in proc.stderr:
            lines.append(line)
            if f"acc_iter={k}," in line:
                os.kill(proc.pid, signal.SIGUSR1)  # the batch shell, as Slurm's B:USR1
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            kill_tree(proc.pid)
            os.killpg(proc.pid, signal.SIGKILL)
    log = "".join(lines)
    where = f"SIGUSR1 to the job after iteration {k} (MTRK_FAULT_SEED={SEED})"
    assert rc == PREEMPTED_EXIT_CODE, (where, log[-3000:])
    assert "SIGUSR1: the time limit is near" in log and f"requeueing job {job}" in log, log[-2000:]
    assert (bin_dir / "scontrol.log").read_text().split() == ["requeue", job]
    requeued = subprocess.run(
        ["bash", "tools/slurm_train.sh", "gpu", "mtr", "1", *args],
        cwd=REPO_ROOT,
        env=dict(env, SLURM_RESTART_COUNT="1"),
        text=True,
        capture_output=True,
        timeout=300,
    )
    assert requeued.returncode == 0, requeued.stderr[-3000:]
    assert "restart 1 of this job" in requeued.stderr and "resumed from" in requeued.stderr
    assert (bin_dir / "scontrol.log").read_text().split() == ["requeue", job]  # finished: not requeued again
    assert_same_checkpoint(
        load_ckpt(run_dir(tmp_path, "one") / "ckpt" / "checkpoint_epoch_2.pth"),
        load_ckpt(run_dir(tmp_path, "slurm") / "ckpt" / "checkpoint_epoch_2.pth"),
    )
    record("faults injected and survived with nothing lost", where)

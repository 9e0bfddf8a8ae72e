"""Faults during training: preemption signals, non-finite steps, a full disk.

* SIGTERM / SIGUSR1 at a random iteration: the run saves, exits 75, and the restarted run ends bit-identical
  (parameters, buffers, Adam's moments, LR, batch order) to an uninterrupted one;
* a batch that makes the loss NaN leaves every weight and buffer as it was, on one rank and on two;
* checkpoint and result.pkl writes that fail with ENOSPC leave the previous file intact and training goes on.

The iteration to signal is drawn at random (seed in MTRK_FAULT_SEED, else fresh; printed on failure).
"""

from __future__ import annotations

import contextlib
import errno
import os
import random
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from fault_report import record

from mtr_kinematic.engine.commands.test import test_main as eval_main  # not test_*: pytest would collect it
from mtr_kinematic.engine.commands.train import train_main
from mtr_kinematic.engine.preemption import PREEMPTED_EXIT_CODE
from mtr_kinematic.engine.step_guard import NONFINITE_EXIT_CODE
from mtr_kinematic.testing.launchers import (
    REPO_ROOT,
    assert_same_checkpoint,
    eval_args,
    load_ckpt,
    make_workspace,
    run_dir,
    train_args,
)

SEED = int(os.environ.get("MTRK_FAULT_SEED", random.SystemRandom().randrange(10**6)))
ITERS_PER_EPOCH = 4  # 8 scenes, batch 2
COMMON = ("--batch_size", "2", "--epochs", "2", "--not_eval_with_train", "--seed", "13")


def _survived(what: str) -> None:
    record("faults injected and survived with nothing lost", what)


def _rng(name: str) -> random.Random:
    return random.Random(f"{SEED}-{name}")


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    return make_workspace(tmp_path_factory.mktemp("ws_faults"), num_train=8, num_val=2)


def _record(log):
    def hook(state):
        log.append((state.accumulated_iter, tuple(state.last_scenario_ids), state.last_step_skipped))

    return hook


@pytest.fixture(scope="module")
def reference(ws, tmp_path_factory):
    """The uninterrupted run: its output root and its (iteration, scenarios, skipped) log."""
    out = tmp_path_factory.mktemp("out_ref")
    log: list = []
    assert train_main(train_args(ws, out, "ref", *COMMON), hook=_record(log)) == 0
    assert [it for it, _, _ in log] == list(range(1, 2 * ITERS_PER_EPOCH + 1))
    return out, log


def _assert_equals_reference(reference, out: Path, tag: str, where: str) -> None:
    ref_out, _ = reference
    for name in ("checkpoint_epoch_1.pth", "checkpoint_epoch_2.pth"):
        try:
            assert_same_checkpoint(
                load_ckpt(run_dir(ref_out, "ref") / "ckpt" / name), load_ckpt(run_dir(out, tag) / "ckpt" / name)
            )
        except AssertionError as err:
            raise AssertionError(f"{where} (MTRK_FAULT_SEED={SEED}): {name} differs: {err}") from err


# ----------------------------------------------------------------------------------------------- preemption
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGUSR1], ids=["SIGTERM", "SIGUSR1"])
def test_signal_at_a_random_iteration_then_restart_equals_uninterrupted(ws, reference, tmp_path, sig):
    k = _rng(sig.name).randint(1, 2 * ITERS_PER_EPOCH - 2)  # signalled after iteration k: stops after k + 1
    where = f"{sig.name} after iteration {k}"
    log: list = []

    def hook(state):
        log.append((state.accumulated_iter, tuple(state.last_scenario_ids), state.last_step_skipped))
        if state.accumulated_iter == k:
            os.kill(os.getpid(), sig)  # delivered to the handler at once, handled at the next agreement point

    args = train_args(ws, tmp_path, "sig", *COMMON)
    previous = signal.getsignal(sig)
    assert train_main(args, hook=hook) == PREEMPTED_EXIT_CODE, where
    assert log[-1][0] == k + 1, (where, log)
    ckpt_dir = run_dir(tmp_path, "sig") / "ckpt"
    newest = max(ckpt_dir.glob("*.pth"), key=lambda p: p.stat().st_mtime)
    assert load_ckpt(newest)["it"] == k + 1, (where, newest)
    assert signal.getsignal(sig) == previous, "the handler outlived the run"
    assert train_main(args, hook=_record(log)) == 0, where  # the restart: same command
    assert log == reference[1], where  # every batch once, in the uninterrupted order
    _assert_equals_reference(reference, tmp_path, "sig", where)
    _survived(where)


def test_sigterm_to_the_process_group_with_loader_workers(ws, reference, tmp_path):
    """As a scheduler does it: the whole process group (a data-loader worker included) gets SIGTERM mid-run."""
    k = _rng("group").randint(1, 2 * ITERS_PER_EPOCH - 2)
    args = train_args(ws, tmp_path, "grp", *COMMON, "--logger_iter_interval", "1")
    args[args.index("--workers") + 1] = "1"
    # the reference ran in this process: the same thread count, so that float sums add up in the same order
    env = dict(os.environ, TQDM_DISABLE="1", OMP_NUM_THREADS=str(torch.get_num_threads()))
    proc = subprocess.Popen(
        [sys.executable, "tools/train.py", *args],
        cwd=REPO_ROOT,
        env=env,
        text=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    seen = []
    try:
        for line in proc.stderr:
            seen.append(line)
            if f"acc_iter={k}," in line:
                os.killpg(proc.pid, signal.SIGTERM)
        rc = proc.wait(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    where = f"SIGTERM to the group after iteration {k}"
    assert rc == PREEMPTED_EXIT_CODE, (where, "".join(seen[-20:]))
    assert "Traceback" not in "".join(seen), "".join(seen[-30:])
    ckpt_dir = run_dir(tmp_path, "grp") / "ckpt"
    newest = max(ckpt_dir.glob("*.pth"), key=lambda p: p.stat().st_mtime)
    assert load_ckpt(newest)["it"] in (k, k + 1), where  # the iteration in flight when the signal came
    assert train_main(train_args(ws, tmp_path, "grp", *COMMON)) == 0
    _assert_equals_reference(reference, tmp_path, "grp", where)
    _survived(where)


# ------------------------------------------------------------------------------------------ non-finite steps
@contextlib.contextmanager
def _poisoned(monkeypatch, scenario_ids):
    """Batches holding one of ``scenario_ids`` get NaN agent features (the loss and the BatchNorm inputs turn NaN)."""
    from mtr_kinematic.data.dataset import WaymoDataset

    original = WaymoDataset.collate_batch

    def collate(items):
        batch = original(items)
        if set(map(str, batch["input_dict"]["scenario_id"])) & set(scenario_ids):
            batch["input_dict"]["obj_trajs"] = torch.full_like(batch["input_dict"]["obj_trajs"], float("nan"))
        return batch

    monkeypatch.setattr(WaymoDataset, "collate_batch", staticmethod(collate))
    yield


def test_a_nan_batch_leaves_every_weight_and_buffer_untouched(ws, reference, tmp_path, monkeypatch):
    k = _rng("nan").randint(2, ITERS_PER_EPOCH)
    bad_ids = reference[1][k - 1][1]
    out = tmp_path / "out"
    snapshots, log = {}, []
    ckpt_dir = run_dir(out, "nan") / "ckpt"

    def hook(state):
        log.append((state.accumulated_iter, state.last_step_skipped, dict(state.last_losses)))
        snapshots[state.accumulated_iter] = load_ckpt(ckpt_dir / "latest_model.pth")

    args = train_args(
        ws,
        out,
        "nan",
        "--batch_size",
        "2",
        "--epochs",
        "1",
        "--not_eval_with_train",
        "--seed",
        "13",
        "--ckpt_save_time_interval",
        "0",
    )
    with _poisoned(monkeypatch, bad_ids):
        assert train_main(args, hook=hook) == 0
    where = f"NaN batch at iteration {k} (MTRK_FAULT_SEED={SEED})"
    assert [skipped for _, skipped, _ in log] == [i == k for i in range(1, ITERS_PER_EPOCH + 1)], where
    assert not np.isfinite(log[k - 1][2]["loss"]), (where, log[k - 1])  # the batch really made the loss NaN
    before, after = snapshots[k - 1], snapshots[k]
    assert after["skipped_steps"] == 1 and after["nonfinite_streak"] == 1 and after["it"] == k
    buffers = [key for key in before["model_state"] if key.endswith(("running_mean", "running_var"))]
    assert buffers, "the model has BatchNorm statistics"
    for key in before["model_state"]:  # parameters and BatchNorm statistics
        assert torch.equal(before["model_state"][key], after["model_state"][key]), (where, key)
    for pid, moments in before["optimizer_state"]["state"].items():  # no optimizer update either
        for name, value in moments.items():
            assert torch.equal(torch.as_tensor(value), torch.as_tensor(after["optimizer_state"]["state"][pid][name]))
    if k < ITERS_PER_EPOCH:  # and training goes on: the next step moves the weights, streak reset
        nxt = snapshots[k + 1]
        assert nxt["nonfinite_streak"] == 0 and nxt["skipped_steps"] == 1
        assert any(not torch.equal(after["model_state"][key], nxt["model_state"][key]) for key in after["model_state"])
    text = next(run_dir(out, "nan").glob("log_train_*.txt")).read_text()
    assert f"iteration {k}: non-finite loss or gradient norm" in text and all(s in text for s in bad_ids), where
    events = b"".join(p.read_bytes() for p in (run_dir(out, "nan") / "tensorboard").glob("events.*"))
    assert b"train/skipped_steps" in events and b"train/nonfinite_streak" in events
    _survived(where)


def test_too_many_nonfinite_steps_in_a_row_stop_the_run(ws, reference, tmp_path, monkeypatch, capsys):
    every_id = {sid for _, ids, _ in reference[1] for sid in ids}
    args = train_args(
        ws,
        tmp_path,
        "stop",
        "--batch_size",
        "2",
        "--epochs",
        "1",
        "--not_eval_with_train",
        sets=["OPTIMIZATION.MAX_NONFINITE_STEPS", "2"],
    )
    with _poisoned(monkeypatch, every_id):
        rc = train_main(args)
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc == NONFINITE_EXIT_CODE, last
    assert (
        last.startswith("tools/train.py: error: 2 training steps in a row had a non-finite loss")
        and "MAX_NONFINITE_STEPS = 2" in last
    ), last
    assert not (run_dir(tmp_path, "stop") / "ckpt" / "checkpoint_epoch_1.pth").exists()


def test_bad_max_nonfinite_steps_is_one_line(ws, tmp_path, capsys):
    assert train_main(train_args(ws, tmp_path, "bad", sets=["OPTIMIZATION.MAX_NONFINITE_STEPS", "0"])) == 2
    assert "OPTIMIZATION.MAX_NONFINITE_STEPS must be an int >= 1" in capsys.readouterr().err


class _Toy(torch.nn.Module):
    """The engine's model interface on a Linear + BatchNorm: ``model(batch) -> (loss, tb_dict, disp_dict)``."""

    def __init__(self) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4), torch.nn.Linear(4, 1))

    def forward(self, batch):
        loss = self.net(batch["input_dict"]["x"]).square().mean()
        return loss, {"loss": loss.item()}, {"loss": loss.item()}


def _toy_worker(rank: int, port: int, bad_rank: int, bad_iteration: int, out: dict) -> None:
    import logging

    from mtr_kinematic.engine.data import EpochSampler
    from mtr_kinematic.engine.distributed import DistInfo
    from mtr_kinematic.engine.optimization import IterationSchedule
    from mtr_kinematic.engine.train_loop import TrainSettings, TrainState, train_one_epoch

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=2)
    info = DistInfo(rank=rank, world_size=2, backend="gloo")
    model = _Toy()
    net = torch.nn.parallel.DistributedDataParallel(model)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    g = torch.Generator().manual_seed(rank)
    batches = []
    for it in range(4):
        x = torch.randn(5, 3, generator=g)
        if rank == bad_rank and it + 1 == bad_iteration:
            x[0, 0] = float("nan")
        batches.append({"input_dict": {"x": x, "scenario_id": [f"r{rank}_it{it + 1}"]}})
    params = []
    records = []
    logging.basicConfig(level=logging.INFO)
    logger = logging.getLogger(f"toy{rank}")

    class Capture(logging.Handler):
        def emit(self, record):
            records.append(record.getMessage())

    logger.addHandler(Capture())
    state = TrainState(seed=1)
    train_one_epoch(
        net,
        optimizer,
        batches,
        EpochSampler(8, 1, rank, 2),
        IterationSchedule(optimizer, None, 1e-2, 4, 1),
        state,
        TrainSettings(total_epochs=1, progress=False, ckpt_save_time_interval=1e9),
        info,
        Path(os.environ["TOY_DIR"]),
        4,
        logger=logger,
        hook=lambda s: params.append(
            ([p.detach().clone() for p in model.parameters()], [b.detach().clone() for b in model.buffers()])
        ),
    )
    out[rank] = (params, state.skipped_steps, records)
    dist.destroy_process_group()


def test_a_nan_on_one_rank_skips_the_step_on_every_rank(tmp_path, monkeypatch):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setenv("TOY_DIR", str(tmp_path))
    out = mp.Manager().dict()
    bad_iteration = 2
    mp.spawn(_toy_worker, args=(port, 1, bad_iteration, out), nprocs=2, join=True)
    (p0, skipped0, log0), (p1, skipped1, _) = out[0], out[1]
    assert skipped0 == skipped1 == 1
    for it in range(4):  # identical parameters on both ranks at every iteration (buffers: each rank's own batch)
        assert all(torch.equal(a, b) for a, b in zip(p0[it][0], p1[it][0])), it
    for rank_params in (p0, p1):  # the skipped step left parameters and BatchNorm statistics as they were
        before, after = rank_params[bad_iteration - 2], rank_params[bad_iteration - 1]
        assert all(torch.equal(a, b) for a, b in zip(before[0] + before[1], after[0] + after[1]))
    assert any(not torch.equal(a, b) for a, b in zip(p0[2][0], p0[1][0])), "the next step trains again"
    warning = [r for r in log0 if "non-finite" in r]
    assert len(warning) == 1 and "rank 1" in warning[0] and "r1_it2" in warning[0], log0  # rank 0 names rank 1's batch
    _survived("NaN on rank 1 of 2")


# ------------------------------------------------------------------------------------------------ full disk
class _FullDisk:
    """Writes through :func:`mtr_kinematic.utils.atomic.atomic_open` fail with ENOSPC after ``budget`` bytes
    while ``full`` is set (the target's folder as the disk)."""

    def __init__(self, budget: int = 4096) -> None:
        from mtr_kinematic.utils import atomic

        self.real, self.budget, self.full, self.failures = atomic.atomic_open, budget, False, 0

    @contextlib.contextmanager
    def open(self, path, prefix=".tmp_"):
        with self.real(path, prefix) as f:
            if not self.full:
                yield f
                return
            outer = self
            left = [self.budget]

            class Writer:
                def write(self, data):
                    data = bytes(data)
                    if len(data) > left[0]:
                        f.write(data[: left[0]])
                        left[0] = 0
                        outer.failures += 1
                        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                    left[0] -= len(data)
                    return f.write(data)

                def __getattr__(self, name):
                    return getattr(f, name)

            yield Writer()


def test_checkpoint_writes_on_a_full_disk_keep_training_and_retry(ws, reference, tmp_path, monkeypatch):
    disk = _FullDisk()
    monkeypatch.setattr("mtr_kinematic.engine.checkpoint.atomic_open", disk.open)
    full_from, full_to = 2, 5  # the saves after iterations 2..5 fail, checkpoint_epoch_1 (after 4) among them
    ckpt_dir = run_dir(tmp_path, "full") / "ckpt"
    seen = []

    def hook(state):
        disk.full = full_from - 1 <= state.accumulated_iter < full_to  # for the save after the next iteration
        latest = load_ckpt(ckpt_dir / "latest_model.pth")
        seen.append((state.accumulated_iter, latest["it"]))
        assert not [p for p in ckpt_dir.iterdir() if p.name.startswith(".tmp_")], "a temporary file was left"

    args = train_args(ws, tmp_path, "full", *COMMON, "--ckpt_save_time_interval", "0")
    assert train_main(args, hook=hook) == 0
    # while the disk was full the previous latest_model.pth stayed intact (iteration 1), then the retry succeeded
    assert seen == [(1, 1), (2, 1), (3, 1), (4, 1), (5, 1), (6, 6), (7, 7), (8, 8)], seen
    assert disk.failures == 4 + 1  # four latest_model.pth and checkpoint_epoch_1.pth
    assert not (ckpt_dir / "checkpoint_epoch_1.pth").exists()
    assert_same_checkpoint(
        load_ckpt(run_dir(reference[0], "ref") / "ckpt" / "checkpoint_epoch_2.pth"),
        load_ckpt(ckpt_dir / "checkpoint_epoch_2.pth"),
    )  # training itself was not disturbed
    text = next(run_dir(tmp_path, "full").glob("log_train_*.txt")).read_text()
    assert text.count("No space left on device") == 5 and "the previous file is intact" in text
    _survived("ENOSPC on 5 checkpoint writes")


def test_result_pkl_on_a_full_disk_keeps_the_previous_file(ws, reference, tmp_path, monkeypatch, capsys):
    ckpt = run_dir(reference[0], "ref") / "ckpt" / "checkpoint_epoch_2.pth"
    args = eval_args(ws, tmp_path, "ev", "--ckpt", str(ckpt), "--batch_size", "2")
    assert eval_main(args) == 0
    result = run_dir(tmp_path, "ev") / "eval" / "epoch_2" / "default" / "result.pkl"
    before = result.read_bytes()
    metrics_before = (result.parent / "eval_metrics.json").read_bytes()
    result.write_bytes(before)  # the same content, a new mtime: a rewrite would show
    stamp = result.stat().st_mtime_ns
    disk = _FullDisk(budget=100)
    disk.full = True
    monkeypatch.setattr("mtr_kinematic.engine.eval_loop.atomic_open", disk.open)
    capsys.readouterr()
    assert eval_main(args) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "No space left on device" in last and str(result) in last and "previous file is intact" in last, last
    assert result.read_bytes() == before and result.stat().st_mtime_ns == stamp and disk.failures == 1
    assert (result.parent / "eval_metrics.json").read_bytes() == metrics_before  # not pointed at a missing result
    assert not [p for p in result.parent.iterdir() if p.name.startswith(".tmp_")]
    _survived("ENOSPC on result.pkl")


_LIVE_WORKERS_AT_EXIT = """
import sys, time, torch
from mtr_kinematic.engine.data import EpochSampler, _loader

class Slow(torch.utils.data.Dataset):
    def __len__(self): return 64
    def __getitem__(self, i): time.sleep(0.01); return i
    def collate_batch(self, items): return items

loader = _loader(Slow(), 2, EpochSampler(64, 2, 0, 1, seed=0, shuffle=False), 2, 0, False)
it = iter(loader)
next(it)
KEPT = [it]  # as a traceback keeps an iterator alive when training fails mid-epoch
print("workers alive at exit:", len(it._workers), flush=True)
"""


def test_process_exits_with_data_loader_workers_alive():
    """Workers ignore SIGTERM (preemption), so multiprocessing's exit handler could never end them: ours kills them."""
    res = subprocess.run(
        [sys.executable, "-c", _LIVE_WORKERS_AT_EXIT],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    assert res.returncode == 0 and "workers alive at exit: 2" in res.stdout, res.stderr[-2000:]
    assert "Traceback" not in res.stderr and "Exception ignored" not in res.stderr, res.stderr[-2000:]
    record("faults injected and survived with nothing lost", "exit with data-loader workers alive")

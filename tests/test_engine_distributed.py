"""Two gloo processes on the CPU through tools/dist_train.sh and tools/dist_test.sh."""

from __future__ import annotations

import json
import os
import pickle
import socket

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from mtr_kinematic.engine.sync_bn import DistributedBatchNorm, convert_sync_batchnorm
from mtr_kinematic.testing.launchers import (
    NO_DROPOUT,
    eval_args,
    load_ckpt,
    make_workspace,
    run_dir,
    run_tool,
    train_args,
)

#: upstream's loss sums the classification CE over centre objects, so data-parallel averaging weights it 1/W
#: against one process with the same total batch (as in upstream MTR); with it at 0 the two must agree.
EQUAL_OBJECTIVE = [
    *NO_DROPOUT,
    "MODEL.MOTION_DECODER.LOSS_WEIGHTS.cls",
    "0.0",
    # a tiny LR: Adam moves near-zero-gradient weights by +-LR whatever their rounding, which would
    # make the second step's gradients differ by more than rounding; the moments stay comparable
    "OPTIMIZATION.LR",
    "1e-8",
    "OPTIMIZATION.LR_CLIP",
    "1e-10",
]


#: a collective that waits this long fails its process (and torchrun restarts the group) instead of hanging the test
DIST_TIMEOUT = ("--dist_timeout_min", "3")


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    # one track to predict per scene: each process then holds the same number of centre objects
    return make_workspace(tmp_path_factory.mktemp("ws_dist"), num_train=8, num_val=3, centres_per_scene=1)


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).norm() / b.double().norm().clamp_min(1e-30))


def test_two_gloo_processes_train_like_one_process(ws, tmp_path):
    common = ("--epochs", "1", "--not_eval_with_train", "--seed", "7", "--ckpt_save_interval", "1")
    dist_run = run_tool(
        [
            "bash",
            "tools/dist_train.sh",
            "2",
            *train_args(
                ws,
                tmp_path,
                "ddp",
                "--batch_size",
                "4",
                "--sync_check_interval",
                "1",
                *common,
                *DIST_TIMEOUT,
                sets=EQUAL_OBJECTIVE,
            ),
        ]
    )
    assert dist_run.returncode == 0, dist_run.stderr[-3000:]
    log = dist_run.stderr
    assert "processes: 2 (backend gloo" in log and "total batch 4" in log
    for it in (1, 2):  # 8 scenes / total batch 4
        assert f"parameters identical on all 2 ranks at iteration {it}" in log
    single = run_tool(
        [
            "python",
            "tools/train.py",
            *train_args(ws, tmp_path, "one", "--batch_size", "4", *common, sets=EQUAL_OBJECTIVE),
        ]
    )
    assert single.returncode == 0, single.stderr[-3000:]

    a = load_ckpt(run_dir(tmp_path, "ddp") / "ckpt" / "checkpoint_epoch_1.pth")
    b = load_ckpt(run_dir(tmp_path, "one") / "ckpt" / "checkpoint_epoch_1.pth")
    assert a["it"] == b["it"] == 2 and a["model_state"].keys() == b["model_state"].keys()
    bn_stats = [k for k in a["model_state"] if k.endswith(("running_mean", "running_var"))]
    assert bn_stats
    for key in bn_stats:  # synchronised BatchNorm: the statistics of the whole batch, not of one process
        assert _rel(a["model_state"][key], b["model_state"][key]) < 1e-3, key  # per-process stats: ~1e-2 off
    # Adam's moments are functions of the gradients alone: equal moments mean equal (all-reduced) gradients
    pids = list(b["optimizer_state"]["state"])
    for moment in ("exp_avg", "exp_avg_sq"):
        xa = torch.cat([a["optimizer_state"]["state"][p][moment].flatten() for p in pids])
        xb = torch.cat([b["optimizer_state"]["state"][p][moment].flatten() for p in pids])
        assert _rel(xa, xb) < 1e-3, moment  # float32 rounding of a 1e5-sized loss: ~2e-4 measured
        for p in pids:
            ta, tb = a["optimizer_state"]["state"][p][moment], b["optimizer_state"]["state"][p][moment]
            if tb.double().norm() > 1e-3 * xb.double().norm():  # below that: rounding-level gradients
                assert _rel(ta, tb) < 5e-2, (moment, p)  # small tensors of cancelling sums: 2e-2 seen
    for key in a["model_state"]:
        torch.testing.assert_close(a["model_state"][key], b["model_state"][key], rtol=1e-4, atol=1e-6)


def test_batch_not_divisible_by_world_size_is_one_clear_line(ws, tmp_path):
    res = run_tool(["bash", "tools/dist_train.sh", "2", *train_args(ws, tmp_path, "bad", "--batch_size", "3")])
    assert res.returncode != 0
    assert "--batch_size 3 (the total batch) is not divisible by the 2 process(es)" in res.stderr
    assert "Traceback" not in res.stderr


def test_dist_test_predicts_every_object_once_like_one_process(ws, tmp_path):
    train = run_tool(
        [
            "python",
            "tools/train.py",
            *train_args(
                ws,
                tmp_path,
                "m",
                "--batch_size",
                "4",
                "--epochs",
                "1",
                "--not_eval_with_train",
                "--seed",
                "2",
                "--ckpt_save_interval",
                "1",
            ),
        ]
    )
    assert train.returncode == 0, train.stderr[-3000:]
    ckpt = run_dir(tmp_path, "m") / "ckpt" / "checkpoint_epoch_1.pth"
    one = run_tool(
        [
            "python",
            "tools/test.py",
            *eval_args(ws, tmp_path, "m", "--ckpt", str(ckpt), "--batch_size", "2", "--eval_tag", "one"),
        ]
    )
    assert one.returncode == 0, one.stderr[-3000:]
    two = run_tool(
        [
            "bash",
            "tools/dist_test.sh",
            "2",
            *eval_args(ws, tmp_path, "m", "--ckpt", str(ckpt), "--batch_size", "2", "--eval_tag", "two", *DIST_TIMEOUT),
        ]
    )
    assert two.returncode == 0, two.stderr[-3000:]
    base = run_dir(tmp_path, "m") / "eval" / "epoch_1"
    res_one = pickle.loads((base / "one" / "result.pkl").read_bytes())
    res_two = pickle.loads((base / "two" / "result.pkl").read_bytes())
    assert len(res_one) == len(res_two) == 3  # scenes, each once
    keys_one = [(o["scenario_id"], o["object_id"]) for scene in res_one for o in scene]
    keys_two = [(o["scenario_id"], o["object_id"]) for scene in res_two for o in scene]
    assert keys_one == keys_two and len(set(keys_one)) == len(keys_one) == 3
    for s1, s2 in zip(res_one, res_two):
        for o1, o2 in zip(s1, s2):
            np.testing.assert_allclose(o1["pred_trajs"], o2["pred_trajs"], rtol=1e-5, atol=1e-4)
            np.testing.assert_allclose(o1["pred_scores"], o2["pred_scores"], rtol=1e-5, atol=1e-6)
    m1 = json.loads((base / "one" / "eval_metrics.json").read_text())
    m2 = json.loads((base / "two" / "eval_metrics.json").read_text())
    assert m1["num_objects"] == m2["num_objects"] == 3
    assert m1["metrics"]["mAP"] == pytest.approx(m2["metrics"]["mAP"], abs=1e-6)
    assert "mAP: " in one.stderr and "minADE: " in one.stderr


# ----------------------------------------------------------------------------- synchronised BatchNorm
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _bn_worker(rank: int, port: int, x: torch.Tensor, w: torch.Tensor, out: dict) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=2)
    torch.manual_seed(0)
    bn = convert_sync_batchnorm(torch.nn.Sequential(torch.nn.BatchNorm1d(x.shape[1])), torch.device("cpu"))
    assert isinstance(bn[0], DistributedBatchNorm)
    part = x[:5].clone().requires_grad_(True) if rank == 0 else x[5:].clone().requires_grad_(True)
    y = bn(part)
    (y * (w[:5] if rank == 0 else w[5:])).sum().backward()
    out[rank] = (
        y.detach(),
        part.grad,
        bn[0].weight.grad.clone(),
        bn[0].running_mean.clone(),
        bn[0].running_var.clone(),
    )
    dist.destroy_process_group()


def test_distributed_batchnorm_equals_batchnorm_of_the_whole_batch():
    torch.manual_seed(1)
    x = torch.randn(12, 3, dtype=torch.float64) * 3 + 1  # rank 0 gets 5 rows, rank 1 gets 7: unequal shares
    w = torch.randn(12, 3, dtype=torch.float64)
    manager = mp.Manager()
    out = manager.dict()
    mp.spawn(_bn_worker, args=(_free_port(), x.float(), w.float(), out), nprocs=2, join=True)
    ref = torch.nn.BatchNorm1d(3)
    xr = x.float().clone().requires_grad_(True)
    y = ref(xr)
    (y * w.float()).sum().backward()
    torch.testing.assert_close(torch.cat([out[0][0], out[1][0]]), y.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(torch.cat([out[0][1], out[1][1]]), xr.grad, rtol=1e-4, atol=1e-5)
    # every rank's parameter gradient is its share; DDP sums them across ranks (then divides by W)
    torch.testing.assert_close(out[0][2] + out[1][2], ref.weight.grad, rtol=1e-4, atol=1e-5)
    for r in (0, 1):
        torch.testing.assert_close(out[r][3], ref.running_mean, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(out[r][4], ref.running_var, rtol=1e-5, atol=1e-6)

"""Helpers for the engine tests: a tiny synthetic workspace, a small model, and launcher invocations."""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Sequence

import torch

from mtr_kinematic.synthetic.workspace import SyntheticWorkspace, build_synthetic_workspace, workspace_overrides

REPO_ROOT = Path(__file__).resolve().parents[2]
CFG = "cfgs/waymo/mtr_f3_100pct.yaml"

#: A ~120k-parameter model of the same structure: the engine's behaviour, not the model's, is under test.
SMALL_MODEL = [
    "MODEL.CONTEXT_ENCODER.D_MODEL",
    "32",
    "MODEL.CONTEXT_ENCODER.NUM_ATTN_LAYERS",
    "1",
    "MODEL.CONTEXT_ENCODER.NUM_CHANNEL_IN_MLP_AGENT",
    "32",
    "MODEL.CONTEXT_ENCODER.NUM_CHANNEL_IN_MLP_MAP",
    "16",
    "MODEL.MOTION_DECODER.D_MODEL",
    "32",
    "MODEL.MOTION_DECODER.NUM_DECODER_LAYERS",
    "1",
    "MODEL.MOTION_DECODER.MAP_D_MODEL",
    "16",
    "MODEL.MOTION_DECODER.NUM_BASE_MAP_POLYLINES",
    "32",
    "MODEL.MOTION_DECODER.NUM_WAYPOINT_MAP_POLYLINES",
    "16",
    "DATA_CONFIG.NUM_OF_SRC_POLYLINES",
    "128",
]

#: No dropout: a data-parallel step can then be compared with a single-process one.
NO_DROPOUT = ["MODEL.CONTEXT_ENCODER.DROPOUT_OF_ATTN", "0.0", "MODEL.MOTION_DECODER.DROPOUT_OF_ATTN", "0.0"]


def make_workspace(
    root: Path, num_train: int = 6, num_val: int = 3, num_test: int = 0, seed: int = 1, centres_per_scene: int = 0
) -> SyntheticWorkspace:
    """A simple-preset workspace; ``centres_per_scene > 0`` keeps exactly that many tracks to predict per scene."""
    ws = build_synthetic_workspace(
        root, num_train=num_train, num_val=num_val, num_test=num_test, seed=seed, preset="simple", progress=False
    )
    if centres_per_scene:
        _limit_tracks_to_predict(ws.data_root, centres_per_scene)
    return ws


def _limit_tracks_to_predict(data_root: Path, k: int) -> None:
    for info_file in data_root.glob("*_infos.pkl"):
        split_dir = data_root / info_file.name.replace("_infos.pkl", "").replace("_val", "_validation").replace(
            "_test", "_testing"
        )
        infos = pickle.loads(info_file.read_bytes())
        for info in infos:
            ttp = info["tracks_to_predict"]
            if len(ttp["track_index"]) < k:
                raise ValueError(f"scene {info['scenario_id']} has only {len(ttp['track_index'])} tracks to predict")
            info["tracks_to_predict"] = {key: list(val)[:k] for key, val in ttp.items()}
            scene_path = split_dir / f"sample_{info['scenario_id']}.pkl"
            scene = pickle.loads(scene_path.read_bytes())
            scene["tracks_to_predict"] = info["tracks_to_predict"]
            scene_path.write_bytes(pickle.dumps(scene))
        info_file.write_bytes(pickle.dumps(infos))


def train_args(ws: SyntheticWorkspace, out: Path, tag: str, *extra: str, sets: Sequence[str] = ()) -> List[str]:
    """``tools/train.py`` arguments for the small model on ``ws`` (``--set`` last)."""
    return [
        "--cfg_file",
        CFG,
        "--workers",
        "0",
        "--extra_tag",
        tag,
        "--output_root",
        str(out),
        *extra,
        "--set",
        *workspace_overrides(ws),
        *SMALL_MODEL,
        *sets,
    ]


def eval_args(
    ws: SyntheticWorkspace, out: Path, tag: str, *extra: str, sets: Sequence[str] = (), split: str = "validation"
) -> List[str]:
    """``tools/test.py`` arguments for the small model on ``ws``."""
    return [
        "--cfg_file",
        CFG,
        "--workers",
        "0",
        "--extra_tag",
        tag,
        "--output_root",
        str(out),
        *extra,
        "--set",
        *workspace_overrides(ws, split),
        *SMALL_MODEL,
        *sets,
    ]


def process_tree(pid: int) -> List[int]:
    """``pid``'s descendants (children first, then theirs), read from ``/proc`` (empty where there is none).

    torchrun starts its workers in sessions of their own, so a process-group kill of the launcher misses them.
    """
    parents: Dict[int, List[int]] = {}
    for entry in os.listdir("/proc") if os.path.isdir("/proc") else []:
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
            except OSError:
                continue
            parents.setdefault(int(stat.rsplit(")", 1)[1].split()[1]), []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        kids = parents.get(todo.pop(0), [])
        out += kids
        todo += kids
    return out


def signal_all(pids: Sequence[int], sig: int) -> None:
    """Send ``sig`` to every process of ``pids`` that still exists."""
    for target in pids:
        try:
            os.kill(target, sig)
        except (ProcessLookupError, PermissionError):
            pass


def kill_tree(pid: int, sig: int = signal.SIGKILL) -> None:
    """Send ``sig`` to ``pid`` and every descendant (collected first: orphans are re-parented once it dies)."""
    signal_all([*process_tree(pid), pid], sig)


def run_tool(
    args: Sequence[str], timeout: float = 600, env: Dict[str, str] | None = None
) -> subprocess.CompletedProcess:
    """Run a command from the repository root with tqdm quiet (``python``: this interpreter); returns the result.

    Past ``timeout`` seconds every process of the command's tree (torchrun's workers included) first dumps its
    Python stack (faulthandler on SIGABRT) into the captured stderr, then is killed, and the test fails with the
    stacks: a hung run neither outlives the test nor leaves without saying where it hung.
    """
    full_env = dict(os.environ, TQDM_DISABLE="1", OMP_NUM_THREADS="1", PYTHON=sys.executable, PYTHONFAULTHANDLER="1")
    full_env.update(env or {})
    args = [sys.executable if a == "python" else a for a in args]
    proc = subprocess.Popen(
        args, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=full_env
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        tree = [*process_tree(proc.pid), proc.pid]  # collected once: the aborted processes' children re-parent
        signal_all(tree, signal.SIGABRT)
        time.sleep(3)
        signal_all(tree, signal.SIGKILL)
        out, err = proc.communicate()
        raise AssertionError(
            f"{' '.join(args[:4])} ... ran past {timeout:g} s; the stacks of its processes "
            f"(SIGABRT) and the end of its stderr:\n{err[-12000:]}"
        ) from None
    finally:
        if proc.poll() is None:
            kill_tree(proc.pid)
    return subprocess.CompletedProcess(args, proc.returncode, out, err)


def run_dir(out: Path, tag: str) -> Path:
    """The output folder of ``tag`` for :data:`CFG`."""
    return out / "waymo" / "mtr_f3_100pct" / tag


def load_ckpt(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def assert_same_checkpoint(a: dict, b: dict) -> None:
    """Bit-identical training state: iteration, epoch, seed, every model entry, the LR and Adam's moments."""
    assert a["it"] == b["it"] and a["epoch"] == b["epoch"] and a["seed"] == b["seed"]
    assert a["model_state"].keys() == b["model_state"].keys()
    for key in a["model_state"]:
        assert torch.equal(a["model_state"][key], b["model_state"][key]), key
    sa, sb = a["optimizer_state"], b["optimizer_state"]
    assert [g["lr"] for g in sa["param_groups"]] == [g["lr"] for g in sb["param_groups"]]
    assert sa["state"].keys() == sb["state"].keys()
    for pid in sa["state"]:
        for key, value in sa["state"][pid].items():
            assert torch.equal(torch.as_tensor(value), torch.as_tensor(sb["state"][pid][key])), (pid, key)

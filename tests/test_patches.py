"""The patch series on a scratch copy of an upstream MTR checkout (needs MTR_ROOT; never modifies it).

- the tool: apply, "already patched", status, reverse byte for byte (git and GNU patch backends, git work
  tree and plain folder), refusal before any change on a conflicting edit, base-commit checks, and that
  every patch applies on its own (the series' hunks are disjoint);
- the patched upstream: imports on the CPU without compiled ops and without any stand-in (fresh
  interpreter), its own MotionTransformer built from cfgs/waymo/mtr_f3_1pct.yaml trains and evaluates a
  step, and its own tools/train.py trains an epoch on synthetic data with the F3 head (slow).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from mtr_kinematic.patches import (
    EXIT_BAD_CHECKOUT,
    EXIT_CONFLICT,
    EXIT_NOT_APPLIED,
    EXIT_OK,
    apply_series,
    load_series,
    reverse_series,
    status,
)
from mtr_kinematic.patches.backends import choose_backend
from mtr_kinematic.patches.tool import classify

pytestmark = pytest.mark.upstream

REPO = Path(__file__).resolve().parents[1]
F3_1PCT = REPO / "cfgs" / "waymo" / "mtr_f3_1pct.yaml"


def _copy(mtr_root: Path, dest: Path, with_git: bool = True) -> Path:
    ignore = shutil.ignore_patterns("__pycache__", "output", *(() if with_git else (".git",)))
    shutil.copytree(mtr_root, dest, symlinks=True, ignore=ignore)
    return dest


def _snapshot(root: Path) -> dict:
    """relative path -> (mode, sha256) of every file outside .git."""
    out = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root)
        if rel.parts[0] == ".git" or "__pycache__" in rel.parts or not path.is_file():
            continue
        out[str(rel)] = (stat.S_IMODE(path.stat().st_mode), hashlib.sha256(path.read_bytes()).hexdigest())
    return out


@pytest.fixture
def checkout(mtr_root, tmp_path) -> Path:
    return _copy(mtr_root, tmp_path / "MTR")


@pytest.fixture
def patched(mtr_root, tmp_path) -> Path:
    """A patched scratch copy."""
    root = _copy(mtr_root, tmp_path / "patched")
    out = apply_series(root)
    assert out.code == EXIT_OK, out.text()
    return root


# ------------------------------------------------------------------------------------------ the tool
def test_every_patch_applies_on_its_own(checkout):
    backend = choose_backend()
    series = load_series()
    assert [p.number for p in series] == [f"{i:04d}" for i in range(1, len(series) + 1)]
    for patch in series:
        assert classify(patch, checkout, backend).state == "pending", patch.name
    # and no two patches touch overlapping lines (that is what makes per-patch checks exact)
    spans = {}
    for patch in series:
        for h in patch.hunks:
            spans.setdefault(h.file, []).append((h.old_start, h.old_start + len(h.old), patch.name))
    for file, ranges in spans.items():
        ranges.sort()
        for (a0, a1, pa), (b0, b1, pb) in zip(ranges, ranges[1:]):
            assert pa == pb or a1 <= b0, f"{file}: {pa} and {pb} overlap ({a0}-{a1} vs {b0}-{b1})"


@pytest.mark.parametrize("backend, with_git", [("git", True), ("git", False), ("patch", False)])
def test_apply_twice_status_and_reverse_byte_for_byte(mtr_root, tmp_path, backend, with_git):
    if shutil.which(backend) is None:
        pytest.skip(f"{backend} is not installed")
    root = _copy(mtr_root, tmp_path / "MTR", with_git=with_git)
    before = _snapshot(root)
    first = status(root, backend=backend)
    assert first.code == EXIT_NOT_APPLIED and first.text().count("pending") == len(load_series())

    out = apply_series(root, backend=backend)
    print(out.text())
    assert out.code == EXIT_OK and out.text().count("\napplied ") + out.text().startswith("applied ") == len(
        load_series()
    )
    after = _snapshot(root)
    assert after != before
    assert set(after) - set(before) == {"tools/scripts/dist_test.sh"}
    assert after["tools/scripts/dist_test.sh"][0] & stat.S_IXUSR  # executable, as the patch says

    again = apply_series(root, backend=backend)
    assert again.code == EXIT_OK and "already patched" in again.text()
    assert _snapshot(root) == after
    assert status(root, backend=backend).code == EXIT_OK

    back = reverse_series(root, backend=backend)
    print(back.text())
    assert back.code == EXIT_OK
    assert _snapshot(root) == before  # every file, its bytes and its mode; the new file is gone
    assert "not patched" in reverse_series(root, backend=backend).text()


def test_conflicting_edit_is_refused_before_anything_changes(checkout):
    target = checkout / "tools" / "eval_utils" / "eval_utils.py"  # patch 0005 changes the merge lines
    text = target.read_text()
    edited = text.replace("pred_dicts = common_utils.merge_results_dist(", "pred_dicts = my_merge(", 1)
    assert edited != text
    target.write_text(edited)
    before = _snapshot(checkout)
    out = apply_series(checkout)
    print(out.text())
    assert out.code == EXIT_CONFLICT
    assert "0005-eval-nonzero-ranks.patch does not apply" in out.text()
    assert "tools/eval_utils/eval_utils.py, hunk 1/1" in out.text()
    assert "0001" not in out.text().split("refusing")[1].split("0005")[0]  # only the blocking patch is named
    assert _snapshot(checkout) == before  # the other six were not applied either
    assert status(checkout).code == EXIT_CONFLICT
    # the rest of the series can still be applied on purpose, leaving the conflicting one out
    subset = apply_series(checkout, only=["0001", "0002", "0003", "0004", "0006", "0007"])
    assert subset.code == EXIT_OK, subset.text()


class _FailingBackend:
    """The real backend, except that applying (not checking) the named patches fails, as if the
    checkout changed between the check and the write."""

    def __init__(self, real, fail_apply=(), fail_reverse=()):
        self.real, self.name = real, real.name
        self.fail_apply, self.fail_reverse = set(fail_apply), set(fail_reverse)

    def run(self, patch, root, reverse=False, check=False):
        stem = Path(patch).stem[:4]
        if not check and stem in (self.fail_reverse if reverse else self.fail_apply):
            return False, f"simulated failure of {stem}"
        return self.real.run(patch, root, reverse=reverse, check=check)


def test_failure_half_way_rolls_back(checkout, monkeypatch):
    from mtr_kinematic.patches import tool

    before = _snapshot(checkout)
    real = choose_backend()
    monkeypatch.setattr(tool, "choose_backend", lambda name="auto": _FailingBackend(real, fail_apply={"0004"}))
    out = apply_series(checkout)
    print(out.text())
    assert out.code == tool.EXIT_ROLLED_BACK
    assert "error: 0004-numpy-1.24-evaluation.patch failed while applying" in out.text()
    assert "rolled back the 3 patch(es) of this run" in out.text()
    assert _snapshot(checkout) == before  # 0001-0003 were applied, then reversed


def test_failed_rollback_says_what_stays_applied(checkout, monkeypatch):
    from mtr_kinematic.patches import tool

    real = choose_backend()
    monkeypatch.setattr(
        tool, "choose_backend", lambda name="auto": _FailingBackend(real, fail_apply={"0004"}, fail_reverse={"0002"})
    )
    out = apply_series(checkout)
    assert out.code == tool.EXIT_ROLLBACK_FAILED
    assert "could not undo 0002-device-agnostic-tensors.patch" in out.text() and "fix them by hand" in out.text()
    monkeypatch.undo()
    states = {p.number: classify(p, checkout, real).state for p in load_series()}
    assert states == {
        "0001": "pending",
        "0002": "applied",
        "0003": "pending",
        "0004": "pending",
        "0005": "pending",
        "0006": "pending",
        "0007": "pending",
    }


def test_partly_patched_checkout_gets_the_rest(checkout):
    assert apply_series(checkout, only=["0002", "0004"]).code == EXIT_OK
    out = apply_series(checkout)
    assert out.code == EXIT_OK
    assert "already applied: 0002-device-agnostic-tensors, 0004-numpy-1.24-evaluation" in out.text()
    assert status(checkout).code == EXIT_OK


def test_checkout_checks(checkout, tmp_path):
    not_mtr = tmp_path / "elsewhere"
    not_mtr.mkdir()
    out = apply_series(not_mtr)
    assert out.code == EXIT_BAD_CHECKOUT and "is not an MTR checkout: missing mtr/models/motion_decoder" in out.text()
    assert "HEAD contains the base commit a5ba7bd" in status(checkout).text()
    # a checkout older than the base commit is refused with what to do
    subprocess.run(["git", "-C", str(checkout), "checkout", "-q", "HEAD~1"], check=True)
    old = apply_series(checkout)
    assert old.code == EXIT_BAD_CHECKOUT and "predates the base commit a5ba7bd" in old.text()


def test_command_line(checkout):
    run = [sys.executable, "-m", "mtr_kinematic.patches"]
    listed = subprocess.run(run + ["list"], capture_output=True, text=True, cwd=str(REPO))
    assert listed.returncode == 0 and "0001-optional-compiled-ops.patch" in listed.stdout
    applied = subprocess.run(run + ["apply", str(checkout)], capture_output=True, text=True)
    assert applied.returncode == EXIT_OK, applied.stderr
    st = subprocess.run(run + ["status", str(checkout)], capture_output=True, text=True)
    assert st.returncode == EXIT_OK and "patched: every patch is applied" in st.stdout
    bad = subprocess.run(run + ["apply", str(checkout / "mtr")], capture_output=True, text=True)
    assert bad.returncode == EXIT_BAD_CHECKOUT and "not an MTR checkout" in bad.stderr


# ------------------------------------------------------------------------------------------ patched upstream
def _run_python(code: str, root: Path, *args: str, timeout: int = 600) -> dict:
    """Run ``code`` in a fresh interpreter with only the patched checkout added to sys.path; its JSON line."""
    env = dict(os.environ, PYTHONPATH=str(root), TF_CPP_MIN_LOG_LEVEL="2", CUDA_VISIBLE_DEVICES="")
    proc = subprocess.run(
        [sys.executable, "-c", code, *args], cwd=str(root), env=env, capture_output=True, text=True, timeout=timeout
    )
    assert proc.returncode == 0, f"stdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-6000:]}"
    return json.loads(proc.stdout.strip().splitlines()[-1])


_IMPORT_PROBE = r"""
import json, sys
import torch
import mtr.models.model                                   # upstream alone: no compiled op, no mtr_kinematic
from mtr.ops.knn import knn_utils
from mtr.ops.attention import attention_utils, attention_utils_v2
import mtr.models.motion_decoder as decoders
plugin_during_import = sorted(m for m in sys.modules if m.startswith("mtr_kinematic"))
extensions = sorted(m for m in sys.modules if m.endswith("_cuda"))
before = sorted(decoders.__all__)
xyz = torch.randn(6, 3)
idx = knn_utils.knn_batch_mlogk(xyz, xyz, torch.zeros(6, dtype=torch.int32), torch.tensor([0, 6], dtype=torch.int32), 2)
import mtr_kinematic                                      # upstream's decoder is imported: registers at once
print(json.dumps({
    "knn_cuda": knn_utils.knn_cuda is None, "attention_cuda": attention_utils_v2.attention_cuda is None
                                                            and attention_utils.attention_cuda is None,
    "plugin_during_import": plugin_during_import, "extension_modules": extensions,
    "knn_self_first": bool((idx[:, 0] == torch.arange(6)).all()), "knn_dtype": str(idx.dtype),
    "decoders_before": before, "decoders_after": sorted(decoders.__all__),
    "torch_cuda": torch.cuda.is_available(),
}))
"""


def test_patched_upstream_imports_on_cpu_without_compiled_ops(patched):
    assert not list(patched.rglob("*.so")), "the copy must have no built extension"
    got = _run_python(_IMPORT_PROBE, patched)
    assert got["knn_cuda"] and got["attention_cuda"]
    assert got["plugin_during_import"] == []  # the fallbacks load mtr_kinematic at their first call
    assert got["extension_modules"] == []  # no stand-in module anywhere
    assert got["knn_self_first"] and got["knn_dtype"] == "torch.int32"  # the fallback kNN answered
    assert got["decoders_before"] == ["MTRDecoder"]
    assert got["decoders_after"] == ["KinematicMTRDecoder", "MTRDecoder"]


_MODEL_PROBE = r"""
import json, sys, tempfile
from pathlib import Path
import torch
import mtr.models.model as upstream_model                  # upstream's builder (patched checkout)
from mtr_kinematic.config import load_config
from mtr_kinematic.heads.adapter import KinematicAdapter
from mtr_kinematic.testing import make_random_batch, write_random_intention_points
import mtr.models.motion_decoder as decoders

cfg = load_config(sys.argv[1])
cfg.MODEL.MOTION_DECODER.INTENTION_POINTS_FILE = str(write_random_intention_points(Path(tempfile.mkdtemp()) / "ip.pkl"))
torch.manual_seed(0)
model = upstream_model.MotionTransformer(config=cfg.MODEL)
head = model.motion_decoder.motion_reg_heads[-1]
opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
model.train()
loss, tb_dict, _ = model(make_random_batch(num_scenes=2, centers_per_scene=(2, 1), num_objects=10, num_polylines=30, seed=3))
opt.zero_grad(); loss.backward()
grads_ok = all(p.grad is not None and bool(torch.isfinite(p.grad).all()) for p in head.parameters())
before = [p.detach().clone() for p in head.parameters()]
opt.step()
moved = any(not torch.equal(a, b) for a, b in zip(before, head.parameters()))
model.eval()
with torch.no_grad():
    out = model(make_random_batch(num_scenes=2, centers_per_scene=(2, 1), num_objects=10, num_polylines=30, seed=4))
print(json.dumps({
    "decoder": type(model.motion_decoder).__name__,
    "upstream_subclass": isinstance(model.motion_decoder, decoders.MTRDecoder),
    "adapter": isinstance(head[-1], KinematicAdapter),
    "device": str(next(model.parameters()).device),
    "loss": float(loss), "grads_ok": grads_ok, "moved": moved,
    "pred_trajs": list(out["pred_trajs"].shape), "finite": bool(torch.isfinite(out["pred_trajs"]).all()),
    "extension_modules": sorted(m for m in sys.modules if m.endswith("_cuda")),
}))
"""


def test_upstream_builder_trains_and_evaluates_f3_on_cpu(patched):
    got = _run_python(_MODEL_PROBE, patched, str(F3_1PCT))
    print(got)
    assert got["decoder"] == "KinematicMTRDecoder" and got["upstream_subclass"] and got["adapter"]
    assert got["device"] == "cpu" and got["extension_modules"] == []
    assert got["grads_ok"] and got["moved"] and got["loss"] == got["loss"]  # finite (not NaN)
    assert got["pred_trajs"] == [3, 6, 80, 7] and got["finite"]


def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


@pytest.mark.slow
def test_upstream_train_py_and_dist_test_sh_with_f3_head_on_cpu(patched, tmp_path):
    """Upstream's own tools/train.py (patched): one epoch (one iteration) + its evaluation, F3 head, CPU;
    then its evaluation on two torchrun processes (gloo) with scripts/dist_test.sh."""
    import torch
    import yaml

    from mtr_kinematic.config import load_config
    from mtr_kinematic.data import build_dataloader
    from mtr_kinematic.data.intention_points import compute_intention_points, save_intention_points
    from mtr_kinematic.data.preprocess import preprocess_dataset
    from mtr_kinematic.kinematics import num_raw_channels
    from mtr_kinematic.synthetic import write_synthetic_shards

    data = tmp_path / "womd"
    write_synthetic_shards(
        data / "raw" / "training", num_scenarios=4, num_shards=1, seed=11, split="training", preset="simple"
    )
    write_synthetic_shards(
        data / "raw" / "validation", num_scenarios=1, num_shards=1, seed=12, split="validation", preset="simple"
    )
    reports = preprocess_dataset(data / "raw", data / "processed", splits=["training", "validation"], progress=False)
    assert [r.errors for r in reports] == [[], []]

    cfg = load_config(F3_1PCT)
    cfg.DATA_CONFIG.DATA_ROOT = str(data / "processed")
    cfg.DATA_CONFIG.SAMPLE_INTERVAL = {"train": 2, "test": 1}  # 2 training scenes: one batch of 2
    train_set, _, _ = build_dataloader(cfg.DATA_CONFIG, batch_size=2, dist=False, workers=0, training=True)
    points = compute_intention_points(train_set, num_points=64, seed=0, progress=False)
    cfg.MODEL.MOTION_DECODER.INTENTION_POINTS_FILE = str(save_intention_points(points, data / "ip.pkl"))
    cfg_file = patched / "tools" / "cfgs" / "waymo" / "mtr_f3_tiny.yaml"
    cfg_file.write_text(yaml.safe_dump({k: _plain(cfg[k]) for k in ("DATA_CONFIG", "MODEL", "OPTIMIZATION")}))

    env = dict(os.environ, CUDA_VISIBLE_DEVICES="", TF_CPP_MIN_LOG_LEVEL="2")
    env.pop("PYTHONPATH", None)
    proc = subprocess.run(
        [
            sys.executable,
            "train.py",
            "--cfg_file",
            "cfgs/waymo/mtr_f3_tiny.yaml",
            "--batch_size",
            "2",
            "--epochs",
            "1",
            "--workers",
            "0",
            "--ckpt_save_interval",
            "1",
            "--max_waiting_mins",
            "0",
            "--extra_tag",
            "cpu",
        ],
        cwd=str(patched / "tools"),
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    out_dir = patched / "output" / "waymo" / "mtr_f3_tiny" / "cpu"
    logs = sorted(out_dir.glob("log_train_*.txt"))
    log = logs[-1].read_text() if logs else ""
    assert proc.returncode == 0, f"{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}\n{log[-3000:]}"
    print(log[-2500:])
    assert "(motion_decoder): KinematicMTRDecoder(" in log and "KinematicAdapter(formulation=F3" in log
    ckpt = torch.load(out_dir / "ckpt" / "checkpoint_epoch_1.pth", map_location="cpu", weights_only=False)
    assert ckpt["epoch"] == 1 and ckpt["it"] == 1  # one iteration: 2 scenes, batch 2
    p = num_raw_channels("F3", "paper")
    prefix = "motion_decoder.motion_reg_heads.0."
    last = max(
        (
            k
            for k in ckpt["model_state"]
            if k.startswith(prefix) and k.endswith(".weight") and ckpt["model_state"][k].dim() == 2
        ),
        key=lambda k: int(k[len(prefix) :].split(".")[0]),
    )
    assert ckpt["model_state"][last].shape[0] == cfg.MODEL.MOTION_DECODER.NUM_FUTURE_FRAMES * p  # kinematic width
    assert (out_dir / "eval" / "eval_with_train" / "epoch_1" / "result.pkl").is_file()  # its evaluation ran
    assert "mAP" in log

    # upstream's evaluation on 2 processes (torchrun, gloo on the CPU) through the new dist_test.sh
    def dist_test(tag: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [
                "bash",
                "scripts/dist_test.sh",
                "2",
                "--cfg_file",
                "cfgs/waymo/mtr_f3_tiny.yaml",
                "--ckpt",
                str(out_dir / "ckpt" / "checkpoint_epoch_1.pth"),
                "--batch_size",
                "2",
                "--workers",
                "0",
                "--extra_tag",
                "cpu",
                "--eval_tag",
                tag,
            ],
            cwd=str(patched / "tools"),
            env=dict(env, PATH=f"{Path(sys.executable).parent}:{env['PATH']}"),
            capture_output=True,
            text=True,
            timeout=600,
        )

    dist = dist_test("two_ranks")
    eval_dir = out_dir / "eval" / "epoch_1" / "two_ranks"
    eval_log = "".join(p.read_text() for p in eval_dir.glob("log_eval_*.txt"))
    assert dist.returncode == 0, f"{dist.stdout[-3000:]}\n{dist.stderr[-4000:]}"
    assert "total_batch_size: 2" in eval_log  # the true world size (2 processes x 1), not a GPU count
    assert (eval_dir / "result.pkl").is_file() and "mAP" in eval_log
    # without patch 0005 the rank-1 process dies after merging the results (upstream's crash)
    assert reverse_series(patched, only=["0005"]).code == EXIT_OK
    crashed = dist_test("without_0005")
    assert crashed.returncode != 0 and "object of type 'NoneType' has no len()" in crashed.stdout + crashed.stderr


_PREPROCESS_PROBE = r"""
import json, os, sys
sys.path.insert(0, os.path.join(sys.argv[1], "mtr", "datasets", "waymo"))
import data_preprocess
os.makedirs(sys.argv[3], exist_ok=True)
try:
    infos = data_preprocess.process_waymo_data_with_scenario_proto(sys.argv[2], output_path=sys.argv[3])
    print(json.dumps({"ok": True, "scenes": len(infos), "files": len(os.listdir(sys.argv[3]))}))
except TypeError as err:
    print(json.dumps({"ok": False, "error": str(err)}))
"""


def test_patched_preprocessing_runs_with_protobuf_4(patched, mtr_root, tmp_path):
    pytest.importorskip("waymo_open_dataset", reason="the [waymo] extra (TensorFlow 2.13, protobuf 4) is needed")
    from mtr_kinematic.synthetic import write_synthetic_shards

    shard = write_synthetic_shards(
        tmp_path / "raw", num_scenarios=2, num_shards=1, seed=3, split="validation", preset="simple"
    )[0]  # "womd" has driveways, which upstream rejects
    got = _run_python(_PREPROCESS_PROBE, patched, str(patched), str(shard), str(tmp_path / "out_patched"))
    assert got == {"ok": True, "scenes": 2, "files": 2}
    stock_copy = _copy(mtr_root, tmp_path / "stock", with_git=False)  # never run code inside MTR_ROOT itself
    stock = _run_python(_PREPROCESS_PROBE, patched, str(stock_copy), str(shard), str(tmp_path / "out_stock"))
    assert not stock["ok"] and "bytearray" in stock["error"]  # what patch 0007 fixes

"""``scripts/gpu_checks.sh --dry-run``: every step of the GPU checks runs on the CPU with the device kernels forced.

So the one-command check of a GPU box cannot rot on machines without one: the CUDA tests (run on the CPU), the
synthetic data, ``tools/train.py`` in float32 and bf16, ``tools/test.py`` and both training-step benchmarks must
succeed and land in the JSON with their figures; only the upstream build is skipped, with its reason.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_gpu_checks_dry_run(tmp_path: Path):
    out = tmp_path / "gpu_checks"
    res = subprocess.run(
        ["bash", str(REPO / "scripts" / "gpu_checks.sh"), "--dry-run", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=1200,
        env={"PYTHON": sys.executable, "PATH": "/usr/bin:/bin"},
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    summary = json.loads((out / "gpu_checks.json").read_text())
    steps = {s["name"]: s for s in summary["steps"]}
    assert list(steps) == [
        "tests",
        "data",
        "train fp32",
        "train bf16",
        "test",
        "upstream build",
        "bench 2M",
        "bench full",
    ]
    assert summary["ok"] and summary["device"]["dry_run"]
    assert steps["tests"]["rc"] == 0 and steps["tests"].get("passed", 0) >= 4 and not steps["tests"].get("failed")
    for name in ("train fp32", "train bf16"):
        assert steps[name]["rc"] == 0 and Path(steps[name]["checkpoint"]).is_file()
    assert set(steps["test"]["metrics"]) == {"mAP", "minADE", "minFDE", "MissRate"}
    assert "dry run" in steps["upstream build"]["skipped"]
    for name in ("bench 2M", "bench full"):
        ((label, result),) = steps[name]["results"].items()
        assert label == "ours (device)" and result["it_per_s"] > 0 and result["finite"]
    assert "all steps passed" in res.stdout

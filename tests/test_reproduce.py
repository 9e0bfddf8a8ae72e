"""tools/reproduce.py --suite smoke end to end; resuming re-runs nothing; a failed run does not stop the others."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from engine_support import REPO_ROOT
from mtr_kinematic.study import RunSpec, SuiteSpec, build_suite, run_suite


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke")
    proc = subprocess.run([sys.executable, "tools/reproduce.py", "--suite", "smoke", "--out", str(out)], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=1200, env=dict(os.environ, TQDM_DISABLE="1"))
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return out, proc.stdout


def test_smoke_suite_writes_tables_curves_and_results(smoke):
    out, stdout = smoke
    results = json.loads((out / "results.json").read_text())
    assert results["suite"] == "smoke" and set(results["runs"]) == {"base_100pct_s0", "f3_100pct_s0"}
    for run in results["runs"].values():
        assert run["status"] == "ok" and set(run["evals"]) == {"clean", "noisy"}
        for path in run["evals"].values():
            record = json.loads(open(path).read())
            assert "mAP" in record["metrics"]
    noisy = json.loads(open(results["runs"]["f3_100pct_s0"]["evals"]["noisy"]).read())
    assert noisy["input_noise"]["ENABLED"] is True and noisy["input_noise"]["STD"] == 1.0
    assert set(results["aggregate"]) == {"base_100pct", "f3_100pct"}
    tables = (out / "tables.md").read_text()
    assert "base_100pct_s0" in tables and "f3_100pct_s0" in tables
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_resume_reruns_nothing_and_failures_are_reported(smoke):
    out, _ = smoke
    before = {p: p.stat().st_mtime for p in (out / "runs").rglob("*") if p.suffix in (".pth", ".json") and p.is_file()}
    suite = build_suite("smoke", out)
    bad = RunSpec("f4", "100pct", 0, "cfgs/waymo/does_not_exist.yaml")
    lines = []
    results = run_suite(SuiteSpec("smoke", runs=[bad, *suite.runs]), out, log=lines.append)
    assert results["runs"]["f4_100pct_s0"]["status"].startswith("failed")
    assert all(results["runs"][k]["status"] == "ok" for k in ("base_100pct_s0", "f3_100pct_s0"))
    assert sum("trained (skipped)" in line for line in lines) == 2 and not any("evaluating" in line for line in lines)
    after = {p: p.stat().st_mtime for p in before}
    assert after == before  # no checkpoint or evaluation was written again
    assert any("failed: f4_100pct_s0" in line for line in lines)

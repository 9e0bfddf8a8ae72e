"""tools/reproduce.py --suite smoke end to end; resuming re-runs nothing; a failed run does not stop the others."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from engine_support import REPO_ROOT
from mtr_kinematic.evaluation.tables import EvalEntry
from mtr_kinematic.study import ALL_METHODS, VARIANTS, RunSpec, SuiteSpec, build_suite, mean_entry, run_suite


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke")
    proc = subprocess.run([sys.executable, "tools/reproduce.py", "--suite", "smoke", "--out", str(out), "--jobs", "2"],
                          cwd=REPO_ROOT,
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


def _entry(name, mAP, ade, nll):
    return EvalEntry(name, {"metrics": {"mAP": mAP, "minADE": ade},
                            "per_type": {"VEHICLE": {"mAP": 2 * mAP, "minADE": float("nan")}},
                            "calibration": {"available": True, "nll_mixture": nll}})


def test_mean_entry_averages_metrics_per_type_and_calibration():
    mean = mean_entry([_entry("a", 0.1, 2.0, 10.0), _entry("b", 0.3, 4.0, 20.0), _entry("c", 0.2, 3.0, 30.0)], "f3")
    assert mean.name == "f3" and mean.record["seeds"] == 3
    assert mean.metric("mAP") == pytest.approx(0.2) and mean.metric("minADE") == pytest.approx(3.0)
    assert mean.metric("mAP", "VEHICLE") == pytest.approx(0.4) and mean.metric("minADE", "VEHICLE") is None
    assert mean.calibration("nll_mixture") == pytest.approx(20.0)
    unavailable = _entry("d", 0.2, 3.0, 1.0)
    unavailable.record["calibration"]["available"] = False
    assert mean_entry([_entry("a", 0.1, 2.0, 10.0), unavailable], "x").calibration("nll_mixture") is None
    with pytest.raises(ValueError, match="no evaluations"):
        mean_entry([], "f3")


def test_cpu_suite_matrix(tmp_path, monkeypatch):
    import mtr_kinematic.study as study

    monkeypatch.setattr(study, "_synthetic", lambda *a, **k: ["DATA_CONFIG.DATA_ROOT", str(tmp_path)])
    suite = build_suite("cpu", tmp_path)
    mini = study.CPU_MINIATURE
    per_seed = len(mini["fractions"]) * len(study.METHODS) + len(mini["variant_fractions"]) * len(VARIANTS)
    assert len(suite.runs) == len(mini["seeds"]) * per_seed and len(mini["seeds"]) >= 3
    assert len({r.name for r in suite.runs}) == len(suite.runs)
    first = suite.runs[:per_seed]  # seed by seed: an interrupted suite has whole seeds
    assert {r.seed for r in first} == {mini["seeds"][0]}
    ekf = [r for r in suite.runs if r.method == "f4_ekf"][0]
    assert ekf.cfg_file == "cfgs/waymo/mtr_f4_100pct.yaml"
    assert ekf.sets[-2:] == ("MODEL.MOTION_DECODER.KINEMATICS.VARIANCE", "ekf")
    ten = [r for r in suite.runs if r.fraction == "10pct"][0]
    i = ten.sets.index("DATA_CONFIG.SAMPLE_INTERVAL.train")
    assert ten.sets[i + 1] == "10"
    assert set(ALL_METHODS) >= {r.method for r in suite.runs}
    with pytest.raises(ValueError, match="unknown method"):
        build_suite("cpu", tmp_path, methods=["f5"])


def test_jobs_flag_is_validated(capsys):
    sys.path.insert(0, str(REPO_ROOT / "tools"))
    import reproduce

    for argv, message in ((["--jobs", "2", "--gpus", "8"], "each run already uses all the GPUs"),
                          (["--jobs", "0"], "--jobs must be >= 1")):
        with pytest.raises(SystemExit) as exc:
            reproduce.main(["--suite", "paper", "--out", "/nonexistent/never-made", *argv])
        assert exc.value.code == 2 and message in capsys.readouterr().err

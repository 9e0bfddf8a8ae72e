"""tools/reproduce.py --suite smoke end to end; resuming re-runs nothing; a failed run does not stop the others."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from engine_support import REPO_ROOT
from mtr_kinematic.evaluation.tables import EvalEntry
from mtr_kinematic.study import (
    ALL_METHODS,
    CONDITIONS,
    READINGS,
    VARIANTS,
    RunSpec,
    SuiteSpec,
    best_epoch,
    build_suite,
    mean_entry,
    run_suite,
    verdicts,
)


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
        assert run["status"] == "ok" and set(run["evals"]) == set(CONDITIONS) == set(run["evals_best"])
        assert run["epochs"] == {"last": 1, "best": 1}  # one epoch: the best is the last
        for path in run["evals"].values():
            record = json.loads(open(path).read())
            assert "mAP" in record["metrics"]
    evals = results["runs"]["f3_100pct_s0"]["evals"]
    noise = {cond: json.loads(open(evals[cond]).read())["input_noise"] for cond in READINGS}
    assert all(n["ENABLED"] is True and n["STD"] == 1.0 for n in noise.values())
    assert [(n["KEEP_CLEAN_FRAME"], n["CONSISTENT_VELOCITY"]) for n in noise.values()] == \
        [(False, False), (True, False), (False, True)]
    assert json.loads(open(evals["clean"]).read())["input_noise"] is None
    assert set(results["aggregate"]) == {"base_100pct", "f3_100pct"}
    assert set(results["aggregate"]["f3_100pct"]["best_epoch"]) == set(CONDITIONS)
    claims = {(v["claim"], v["reading"], v["metric"]) for v in results["verdicts"]["100pct"]}
    assert ("f3 better than base", "clean", "minADE") in claims
    assert {("f3 degrades less than base", label, "minADE") for label, _ in READINGS.values()} <= claims
    tables = (out / "tables.md").read_text()
    assert "base_100pct_s0" in tables and "f3_100pct_s0" in tables
    assert "three readings side by side (world frame, clean frame, consistent velocity" in tables
    assert "Verdicts, accuracy (clean inputs)" in tables and "Verdicts, robustness to input noise" in tables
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
    res = [r for r in suite.runs if r.method == "f3_residual"][0]
    assert res.cfg_file == "cfgs/waymo/mtr_f3_100pct.yaml" and res.sets[-2:] == ("MODEL.MOTION_DECODER.KINEMATICS.RESIDUAL", "True")
    mixed = [r for r in suite.runs if r.method == "mixed"]
    assert len(mixed) == len(mini["seeds"]) and mixed[0].cfg_file == "cfgs/waymo/mtr_mixed_100pct.yaml"
    assert {"f1_residual", "f3_residual", "mixed"} <= set(VARIANTS)
    # the schedule ends settled (an LR decay), the same for every run
    from mtr_kinematic.config import load_config

    import torch

    from mtr_kinematic.engine.optimization import build_scheduler

    cfg = load_config(mixed[0].cfg_file, list(mixed[0].sets[2:]))  # without the synthetic data root
    opt = torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=1.0)
    sched = build_scheduler(opt, cfg.OPTIMIZATION, iters_per_epoch=24, total_epochs=mini["epochs"])
    assert sched.lr_at(0) == 0.003 and sched.lr_at(24 * mini["epochs"] - 1) <= 0.1 * 0.003
    ten = [r for r in suite.runs if r.fraction == "10pct"][0]
    i = ten.sets.index("DATA_CONFIG.SAMPLE_INTERVAL.train")
    assert ten.sets[i + 1] == "10"
    assert set(ALL_METHODS) >= {r.method for r in suite.runs}
    with pytest.raises(ValueError, match="unknown method"):
        build_suite("cpu", tmp_path, methods=["f5"])


def test_a_run_folder_trained_with_other_settings_is_refused(tmp_path):
    import mtr_kinematic.study as study

    run = RunSpec("f3", "100pct", 0, "cfgs/waymo/mtr_f3_100pct.yaml", ("OPTIMIZATION.LR", "0.003"), epochs=8)
    run_dir = study._run_dir(tmp_path, run)
    study._check_spec(run, run_dir)  # a new folder: the spec is recorded
    study._check_spec(run, run_dir)  # the same settings again: fine
    other = RunSpec("f3", "100pct", 0, run.cfg_file, ("OPTIMIZATION.LR", "0.003", "OPTIMIZATION.SCHEDULER", "linearLR"),
                    epochs=8)
    lines = []
    results = run_suite(SuiteSpec("cpu", runs=[other]), tmp_path, log=lines.append)
    assert "trained with other settings (sets differ" in results["runs"]["f3_100pct_s0"]["status"]
    old = tmp_path / "old"
    (study._run_dir(old, run) / "ckpt").mkdir(parents=True)
    (study._run_dir(old, run) / "ckpt" / "checkpoint_epoch_8.pth").write_bytes(b"")
    with pytest.raises(RuntimeError, match="holds checkpoints but no study_run.json"):
        study._check_spec(run, study._run_dir(old, run))


def _record(ade, mAP):
    return {"metrics": {"mAP": mAP, "minADE": ade}, "per_type": {}}


def _entries(values):
    return [EvalEntry(f"r{i}", _record(*v)) for i, v in enumerate(values)]


def test_verdicts_count_seeds_at_the_last_and_the_best_epoch():
    seeds = {m: [0, 1, 2] for m in ("base", "f1", "f3", "f3_residual", "mixed")}
    clean_last = {"base": _entries([(10, 0.1)] * 3), "f1": _entries([(3, 0.2), (4, 0.2), (5, 0.2)]),
                  "f3": _entries([(2, 0.3), (12, 0.05), (3, 0.3)]), "f3_residual": _entries([(1, 0.4)] * 3),
                  "mixed": _entries([(1.5, 0.1), (1.5, 0.1), (1.5, 0.1)])}
    clean_best = {**clean_last, "f3": _entries([(2, 0.3), (2.5, 0.3), (2.2, 0.3)])}  # f3's bad seed had a good epoch
    # noise, world frame: base +10 %, f1 +20 %, f3 +5 %, f3_residual +15 %
    factors = (("base", 1.1), ("f1", 1.2), ("f3", 1.05), ("f3_residual", 1.15), ("mixed", 1.0))
    last = {"clean": clean_last, "noisy": {m: _entries([(e.metric("minADE") * f, 0.0) for e in clean_last[m]])
                                           for m, f in factors}}
    best = {"clean": clean_best, "noisy": {m: _entries([(e.metric("minADE") * f, 0.0) for e in clean_best[m]])
                                           for m, f in factors}}
    rows = {(r["claim"], r["reading"], r["metric"]): r for r in verdicts(last, best, seeds)}
    f3 = rows[("f3 better than base", "clean", "minADE")]
    assert (f3["last"], f3["best"], f3["verdict"]) == ([2, 3], [3, 3], "best epoch only")
    assert rows[("f1 better than base", "clean", "minADE")]["verdict"] == "holds (every seed, best and last epoch)"
    assert rows[("f3_residual better than f3", "clean", "minADE")]["last"] == [3, 3]
    # mixed against the best single formulation: f1 (mean 4) at the last epoch, f3 (2.23) at the best
    mixed = [r for r in rows.values() if r["claim"].startswith("mixed better than the best single")]
    assert mixed and "f1 (last) / f3 (best)" in mixed[0]["claim"] and mixed[0]["last"] == [3, 3]
    assert rows[("f1 degrades less than base", "world frame", "minADE")]["last"] == [0, 3]
    assert rows[("f3 degrades less than base", "world frame", "minADE")]["verdict"].startswith("holds")
    assert rows[("f3_residual degrades less than base", "world frame", "minADE")]["verdict"] == \
        "reversed (no seed, either epoch)"


def test_best_epoch_reads_the_in_training_curve(tmp_path):
    from tensorboardX import SummaryWriter

    run = tmp_path / "run"
    with SummaryWriter(log_dir=str(run / "tensorboard")) as tb:
        for epoch, ade in enumerate([9.0, 4.0, 2.5, 3.0, 2.5], start=1):
            tb.add_scalar("eval/minADE", ade, epoch)
    with SummaryWriter(log_dir=str(run / "eval" / "epoch_5" / "noisy" / "tensorboard_val")) as tb:
        tb.add_scalar("eval/minADE", 1.0, 5)  # an evaluation after training: not the curve
    assert best_epoch(run) == 3  # the lowest, the earliest on a tie
    assert best_epoch(tmp_path / "none") is None


def test_jobs_flag_is_validated(capsys):
    sys.path.insert(0, str(REPO_ROOT / "tools"))
    import reproduce

    for argv, message in ((["--jobs", "2", "--gpus", "8"], "each run already uses all the GPUs"),
                          (["--jobs", "0"], "--jobs must be >= 1")):
        with pytest.raises(SystemExit) as exc:
            reproduce.main(["--suite", "paper", "--out", "/nonexistent/never-made", *argv])
        assert exc.value.code == 2 and message in capsys.readouterr().err

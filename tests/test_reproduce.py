"""tools/reproduce.py --suite smoke end to end; resuming re-runs nothing; a failed run does not stop the others;
the per-run records rebuild the tables alone and a record of other settings is refused."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from mtr_kinematic.evaluation.tables import EvalEntry
from mtr_kinematic.study import (
    ALL_METHODS,
    CONDITIONS,
    CONSTANT_VELOCITY,
    METHODS,
    READINGS,
    VARIANTS,
    WINDOWED_READING,
    RecordError,
    RunSpec,
    SuiteSpec,
    best_epoch,
    build_suite,
    mean_entry,
    records_folder,
    run_suite,
    verdicts,
)
from mtr_kinematic.testing.launchers import REPO_ROOT


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """The smoke suite run once with ``--records OUT/records``; its first tables and results are kept as
    ``tables_first.md`` and ``results_first.json`` (later tests write ``tables.md`` and ``results.json`` again)."""
    out = tmp_path_factory.mktemp("smoke")
    proc = subprocess.run(
        [
            sys.executable,
            "tools/reproduce.py",
            "--suite",
            "smoke",
            "--out",
            str(out),
            "--jobs",
            "2",
            "--records",
            str(out / "records"),
        ],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=1200,
        env=dict(os.environ, TQDM_DISABLE="1"),
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    shutil.copy(out / "tables.md", out / "tables_first.md")
    shutil.copy(out / "results.json", out / "results_first.json")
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
    assert [(n["KEEP_CLEAN_FRAME"], n["CONSISTENT_VELOCITY"]) for n in noise.values()] == [
        (False, False),
        (True, False),
        (False, True),
    ]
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
    return EvalEntry(
        name,
        {
            "metrics": {"mAP": mAP, "minADE": ade},
            "per_type": {"VEHICLE": {"mAP": 2 * mAP, "minADE": float("nan")}},
            "calibration": {"available": True, "nll_mixture": nll},
        },
    )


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
    import mtr_kinematic.study.suites as suites

    monkeypatch.setattr(suites, "_synthetic", lambda *a, **k: ["DATA_CONFIG.DATA_ROOT", str(tmp_path)])
    suite = build_suite("cpu", tmp_path)
    mini = suites.CPU_MINIATURE
    per_seed = len(mini["fractions"]) * len(suites.METHODS) + len(mini["variant_fractions"]) * len(VARIANTS)
    assert len(suite.runs) == len(mini["seeds"]) * per_seed and len(mini["seeds"]) >= 3
    assert len({r.name for r in suite.runs}) == len(suite.runs)
    first = suite.runs[:per_seed]  # seed by seed: an interrupted suite has whole seeds
    assert {r.seed for r in first} == {mini["seeds"][0]}
    ekf = [r for r in suite.runs if r.method == "f4_ekf"][0]
    assert ekf.cfg_file == "cfgs/waymo/mtr_f4_100pct.yaml"
    assert ekf.sets[-2:] == ("MODEL.MOTION_DECODER.KINEMATICS.VARIANCE", "ekf")
    res = [r for r in suite.runs if r.method == "f3_residual"][0]
    assert res.cfg_file == "cfgs/waymo/mtr_f3_100pct.yaml" and res.sets[-2:] == (
        "MODEL.MOTION_DECODER.KINEMATICS.RESIDUAL",
        "True",
    )
    mixed = [r for r in suite.runs if r.method == "mixed"]
    assert len(mixed) == len(mini["seeds"]) and mixed[0].cfg_file == "cfgs/waymo/mtr_mixed_100pct.yaml"
    assert {"f1_residual", "f3_residual", "mixed"} <= set(VARIANTS)
    # the schedule ends settled (an LR decay), the same for every run
    import torch

    from mtr_kinematic.config import load_config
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
    from mtr_kinematic.study import runner
    from mtr_kinematic.study.suites import run_folder

    run = RunSpec("f3", "100pct", 0, "cfgs/waymo/mtr_f3_100pct.yaml", ("OPTIMIZATION.LR", "0.003"), epochs=8)
    run_dir = run_folder(tmp_path, run)
    runner._check_spec(run, run_dir)  # a new folder: the spec is recorded
    runner._check_spec(run, run_dir)  # the same settings again: fine
    other = RunSpec(
        "f3", "100pct", 0, run.cfg_file, ("OPTIMIZATION.LR", "0.003", "OPTIMIZATION.SCHEDULER", "linearLR"), epochs=8
    )
    lines = []
    results = run_suite(SuiteSpec("cpu", runs=[other]), tmp_path, log=lines.append)
    assert "trained with other settings (sets differ" in results["runs"]["f3_100pct_s0"]["status"]
    old = tmp_path / "old"
    (run_folder(old, run) / "ckpt").mkdir(parents=True)
    (run_folder(old, run) / "ckpt" / "checkpoint_epoch_8.pth").write_bytes(b"")
    with pytest.raises(RuntimeError, match="holds checkpoints but no study_run.json"):
        runner._check_spec(run, run_folder(old, run))


def _record(ade, mAP):
    return {"metrics": {"mAP": mAP, "minADE": ade}, "per_type": {}}


def _entries(values):
    return [EvalEntry(f"r{i}", _record(*v)) for i, v in enumerate(values)]


def test_verdicts_count_seeds_at_the_last_and_the_best_epoch():
    seeds = {m: [0, 1, 2] for m in ("base", "f1", "f3", "f3_residual", "mixed")}
    clean_last = {
        "base": _entries([(10, 0.1)] * 3),
        "f1": _entries([(3, 0.2), (4, 0.2), (5, 0.2)]),
        "f3": _entries([(2, 0.3), (12, 0.05), (3, 0.3)]),
        "f3_residual": _entries([(1, 0.4)] * 3),
        "mixed": _entries([(1.5, 0.1), (1.5, 0.1), (1.5, 0.1)]),
    }
    clean_best = {**clean_last, "f3": _entries([(2, 0.3), (2.5, 0.3), (2.2, 0.3)])}  # f3's bad seed had a good epoch
    # noise, world frame: base +10 %, f1 +20 %, f3 +5 %, f3_residual +15 %
    factors = (("base", 1.1), ("f1", 1.2), ("f3", 1.05), ("f3_residual", 1.15), ("mixed", 1.0))
    last = {
        "clean": clean_last,
        "noisy": {m: _entries([(e.metric("minADE") * f, 0.0) for e in clean_last[m]]) for m, f in factors},
    }
    best = {
        "clean": clean_best,
        "noisy": {m: _entries([(e.metric("minADE") * f, 0.0) for e in clean_best[m]]) for m, f in factors},
    }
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
    assert (
        rows[("f3_residual degrades less than base", "world frame", "minADE")]["verdict"]
        == "reversed (no seed, either epoch)"
    )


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

    for argv, message in (
        (["--jobs", "2", "--gpus", "8"], "each run already uses all the GPUs"),
        (["--jobs", "0"], "--jobs must be >= 1"),
    ):
        with pytest.raises(SystemExit) as exc:
            reproduce.main(["--suite", "paper", "--out", "/nonexistent/never-made", *argv])
        assert exc.value.code == 2 and message in capsys.readouterr().err


RUN_NAMES = ("base_100pct_s0", "f3_100pct_s0")


def test_smoke_suite_writes_a_record_per_run_and_for_constant_velocity(smoke):
    out, stdout = smoke
    records = out / "records"
    assert sorted(p.name for p in records.iterdir()) == sorted(
        [f"{n}.json" for n in RUN_NAMES] + ["constant_velocity.json"]
    )
    results = json.loads((out / "results_first.json").read_text())
    for name in RUN_NAMES:
        path = records / f"{name}.json"
        assert path.stat().st_size < 50_000  # no weights, no predictions
        record = json.loads(path.read_text())
        assert (record["schema"], record["kind"], record["suite"], record["name"]) == (
            "mtr_kinematic.study_record/1",
            "run",
            "smoke",
            name,
        )
        assert record["spec"]["sets"][1] == "<out>/data/processed"  # portable across machines
        settings = record["settings"]
        assert (settings["epochs"], settings["batch_size"], settings["seed"], settings["scenes"]) == (
            1,
            2,
            0,
            {"train": 4, "val": 2},
        )
        assert record["epochs"] == {"last": 1, "best": 1} and "evals_best" not in record  # the best is the last
        assert [e for e, _ in record["curves"]["eval/minADE"]] == [1] and all(
            tag.startswith("eval/") for tag in record["curves"]
        )
        assert set(record["evals"]) == set(CONDITIONS)
        evaluated = json.loads(open(results["runs"][name]["evals"]["clean"]).read())
        clean = record["evals"]["clean"]
        assert clean["metrics"] == evaluated["metrics"] and clean["per_type"] == evaluated["per_type"]
        assert clean["calibration"] == evaluated["calibration"] and "result_dict" not in clean
        assert record["evals"]["noisy"]["input_noise"]["STD"] == 1.0 and clean["input_noise"] is None
        assert results["runs"][name]["record"] == str(path)
    cv = json.loads((records / "constant_velocity.json").read_text())
    assert cv["kind"] == "constant_velocity" and set(cv["evals"]) == set(CONDITIONS) and len(cv["sigma"]["ALL"]) == 80
    assert cv["evals"]["clean"]["num_modes_for_eval"] == 1 and cv["evals"]["noisy"]["input_noise"]["ENABLED"] is True
    assert results["constant_velocity"]["status"] == "ok"
    assert results["constant_velocity"]["clean"]["minADE"] == pytest.approx(cv["evals"]["clean"]["metrics"]["minADE"])
    tables = (out / "tables_first.md").read_text()
    assert f"| {CONSTANT_VELOCITY} | - |" in tables and "Seed means against constant velocity" in tables


def _elsewhere(smoke, tmp_path, monkeypatch):
    """A second machine: another suite folder, the same synthetic data (the records' paths under ``<out>``),
    not generated again."""
    import mtr_kinematic.study.suites as suites

    out, _ = smoke
    data = json.loads((out / "records" / "base_100pct_s0.json").read_text())["spec"]["sets"][:4]
    there = tmp_path / "elsewhere"
    there.mkdir()
    monkeypatch.setattr(suites, "_synthetic", lambda folder, *a: [s.replace("<out>", str(folder)) for s in data])
    return there


def test_a_rerun_rebuilds_the_tables_from_the_records_alone(smoke, tmp_path, monkeypatch):
    out, _ = smoke
    there = _elsewhere(smoke, tmp_path, monkeypatch)
    lines = []
    results = run_suite(build_suite("smoke", there), there, log=lines.append, records=out / "records")
    assert sum("recorded (skipped" in line for line in lines) == 3  # the two runs and constant velocity
    assert not any(
        word in line for line in lines for word in ("training", "evaluating", "trained (skipped)", "fitting")
    )
    assert not (there / "runs").exists()  # no run folder was made
    assert all(results["runs"][n]["status"] == "ok" and results["runs"][n]["skipped"] == "record" for n in RUN_NAMES)
    assert (there / "tables.md").read_text() == (out / "tables_first.md").read_text()
    assert (there / "curves.png").is_file()


@pytest.mark.parametrize(
    "record, field, edit",
    [
        ("f3_100pct_s0.json", "spec.seed", lambda r: r["spec"].update(seed=1)),
        ("base_100pct_s0.json", "spec.cfg_file", lambda r: r["spec"].update(cfg_file="cfgs/waymo/mtr_f1_100pct.yaml")),
        ("base_100pct_s0.json", "settings.scenes.train", lambda r: r["settings"]["scenes"].update(train=8)),
        ("f3_100pct_s0.json", "evals.noisy", lambda r: r["evals"].pop("noisy")),
        (
            "constant_velocity.json",
            "settings.data_config.SAMPLE_INTERVAL.train",
            lambda r: r["settings"]["data_config"]["SAMPLE_INTERVAL"].update(train=10),
        ),
    ],
)
def test_a_record_of_other_settings_is_refused(smoke, tmp_path, monkeypatch, capsys, record, field, edit):
    out, _ = smoke
    there = _elsewhere(smoke, tmp_path, monkeypatch)
    records = shutil.copytree(out / "records", tmp_path / "records")
    content = json.loads((records / record).read_text())
    edit(content)
    (records / record).write_text(json.dumps(content))
    with pytest.raises(RecordError) as err:
        run_suite(build_suite("smoke", there), there, log=lambda line: None, records=records)
    assert str(records / record) in str(err.value) and f"{field} (" in str(err.value)
    sys.path.insert(0, str(REPO_ROOT / "tools"))
    import reproduce

    assert reproduce.main(["--suite", "smoke", "--out", str(there), "--records", str(records)]) == 2
    assert str(records / record) in capsys.readouterr().err
    assert not (there / "runs").exists() and not (there / "tables.md").exists()  # refused before anything ran


def test_converged_suite_matrix_and_its_records_folder(tmp_path, monkeypatch):
    import mtr_kinematic.study.suites as suites
    from mtr_kinematic.study.tables import readings_table

    monkeypatch.setattr(suites, "_synthetic", lambda *a, **k: ["DATA_CONFIG.DATA_ROOT", str(tmp_path)])
    suite = build_suite("converged", tmp_path)
    assert {(r.method, r.fraction, r.seed) for r in suite.runs} == {
        (m, f, s) for m in METHODS for f in ("100pct", "10pct") for s in (0, 1)
    }
    assert len(suite.runs) == 2 * 2 * 7 and {(r.epochs, r.batch_size) for r in suite.runs} == {(12, 4)}
    assert [r.seed for r in suite.runs[:14]] == [0] * 14  # seed by seed
    assert suite.scenes == suites.CONVERGED["scenes"] and suite.jobs == 1
    tag, (label, sets) = WINDOWED_READING
    assert list(suite.conditions) == [*CONDITIONS, tag] and suite.conditions[tag] == sets
    assert sets[-2:] == ("DATA_CONFIG.INPUT_NOISE.VELOCITY_WINDOW", "10")
    assert records_folder("converged") == REPO_ROOT / "docs" / "results" / "converged"
    assert records_folder("cpu") is None and records_folder("cpu", tmp_path) == tmp_path
    # the extra reading is judged and tabled as the others are
    clean = {"base": _entries([(10, 0.1)] * 2), "f3": _entries([(5, 0.2)] * 2)}
    windowed = {"base": _entries([(11, 0.1)] * 2), "f3": _entries([(5.1, 0.2)] * 2)}
    rows = verdicts({"clean": clean, tag: windowed}, {"clean": clean, tag: windowed}, {"base": [0, 1], "f3": [0, 1]})
    assert [r["verdict"] for r in rows if r["reading"] == label] == ["holds (every seed, best and last epoch)"]
    table = readings_table(clean, {"noisy": windowed, tag: windowed}).to_markdown()
    assert f"two readings side by side (world frame, {label};" in table


def test_scenes_flag_draws_the_finished_runs_side_by_side_and_trains_nothing(smoke, capsys):
    out, _ = smoke
    from mtr_kinematic.evaluation import load_result_file

    sys.path.insert(0, str(REPO_ROOT / "tools"))
    import reproduce

    run_dir = out / "runs" / "waymo" / "mtr_base_100pct" / "base_100pct_s0"
    ckpts = sorted((run_dir / "ckpt").iterdir())
    sid = str(load_result_file(run_dir / "eval" / "epoch_1" / "clean" / "result.pkl")[0][0]["scenario_id"])
    common = ["--suite", "smoke", "--out", str(out), "--records", str(out / "records")]
    assert reproduce.main([*common, "--scenes", sid, "--methods", "base", "f3"]) == 0
    png = out / "scenes" / f"{sid}.png"
    assert f"wrote {png}" in capsys.readouterr().out and png.stat().st_size > 10_000
    assert sorted((run_dir / "ckpt").iterdir()) == ckpts  # nothing trained

    assert reproduce.main([*common, "--scenes", "ffffffffffffffff", "--methods", "base"]) == 2  # not in the split
    assert "scenario ffffffffffffffff is not in the predictions of constant velocity" in capsys.readouterr().err
    assert reproduce.main([*common, "--scenes", sid, "--methods", "f2"]) == 2  # a run that was never trained
    err = capsys.readouterr().err
    assert "f2_100pct_s0: no clean predictions of its last epoch" in err and "--methods f2 --seeds 0" in err


def test_tables_only_rebuilds_the_tables_from_the_records_and_trains_nothing(smoke, tmp_path, capsys):
    out, _ = smoke
    sys.path.insert(0, str(REPO_ROOT / "tools"))
    import reproduce

    records = tmp_path / "records"
    records.mkdir()
    for path in (out / "records").iterdir():
        if path.name != "f3_100pct_s0.json":  # one run without a record: left out, not trained
            shutil.copy(path, records / path.name)
    ckpts = sorted((out / "runs").rglob("*.pth"))
    mtimes = [p.stat().st_mtime_ns for p in ckpts]
    common = ["--suite", "smoke", "--out", str(out)]
    assert reproduce.main([*common, "--records", str(records), "--tables-only"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert set(results["runs"]) == {"base_100pct_s0"} and results["runs"]["base_100pct_s0"]["status"] == "ok"
    assert "base_100pct_s0: recorded (skipped" in capsys.readouterr().out
    assert "base" in (out / "tables.md").read_text()
    assert sorted((out / "runs").rglob("*.pth")) == ckpts and [p.stat().st_mtime_ns for p in ckpts] == mtimes
    with pytest.raises(SystemExit):  # the smoke suite has no default records folder
        reproduce.main([*common, "--tables-only"])
    assert "--tables-only builds the tables from records: give --records DIR" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert reproduce.main([*common, "--records", str(empty), "--tables-only"]) == 2
    assert "holds no record of the smoke suite's runs" in capsys.readouterr().err

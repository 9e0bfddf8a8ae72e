"""Paper tables from evaluation records: known percentages from hand-built records, name and format
handling, and the evaluate.py -> make_tables.py flow."""

from __future__ import annotations

import json
import os
import pickle
import time
from pathlib import Path

import pytest

from mtr_kinematic.evaluation import tables
from mtr_kinematic.evaluation.tables import EvalEntry, load_entry, percent_change

TYPES = ("VEHICLE", "PEDESTRIAN", "CYCLIST")


def record(name, avg, per_type=None, calib=None, noise=None):
    """A schema record: ``avg`` = (mAP, minADE, minFDE, MissRate); ``per_type`` the same per type."""
    per_type = per_type or {t: avg for t in TYPES}
    keys = ("mAP", "minADE", "minFDE", "MissRate")
    return {
        "schema": "mtr_kinematic.eval/1",
        "name": name,
        "input_noise": noise,
        "metrics": dict(zip(keys, avg)),
        "per_type": {t: dict(zip(keys, v)) for t, v in per_type.items()},
        "calibration": {"available": calib is not None, **(calib or {})},
    }


BASE = record(
    "MTR",
    (0.40, 1.00, 2.00, 0.20),
    {"VEHICLE": (0.50, 1.0, 2.0, 0.10), "PEDESTRIAN": (0.40, 0.5, 1.0, 0.20), "CYCLIST": (0.30, 1.5, 3.0, 0.30)},
)
F3 = record(
    "F3",
    (0.44, 0.80, 2.20, 0.15),
    {"VEHICLE": (0.55, 0.9, 2.0, 0.12), "PEDESTRIAN": (0.36, 0.5, 1.1, 0.20), "CYCLIST": (0.33, 1.2, 3.3, 0.24)},
    calib={"nll_mixture": 3.25, "nll_nearest_mode": 4.5, "within_1sigma_8s": 0.31, "within_2sigma_8s": 0.79},
)


def entries():
    return [EvalEntry("MTR", BASE), EvalEntry("F3", F3)]


def test_percent_change_known_values():
    assert percent_change(0.44, 0.40) == pytest.approx(10.0)
    assert percent_change(0.8, 1.0) == pytest.approx(-20.0)
    assert percent_change(1.0, 0.0) is None and percent_change(None, 1.0) is None


def test_change_table_known_percentages():
    t = tables.change_table(entries(), "MTR")
    assert len(t.rows) == 1 and t.rows[0][0] == "F3"
    cells = dict(zip([f"{g} {m}" for g, _ in t.groups for m in tables.METRICS], t.rows[0][1:]))
    assert cells["Avg mAP"] == "+10.0%" and cells["Avg minADE"] == "-20.0%" and cells["Avg minFDE"] == "+10.0%"
    assert cells["Avg MissRate"] == "-25.0%"
    assert cells["Vehicle mAP"] == "+10.0%" and cells["Vehicle MissRate"] == "+20.0%"
    assert cells["Pedestrian mAP"] == "-10.0%" and cells["Pedestrian minADE"] == "+0.0%"
    assert cells["Cyclist minADE"] == "-20.0%" and cells["Cyclist MissRate"] == "-20.0%"
    md = t.to_markdown()
    assert "| Method | Avg mAP | Avg minADE |" in md and "+10.0%" in md
    tex = t.to_latex()
    assert r"\multicolumn{4}{c}{Pedestrian}" in tex and r"+10.0\%" in tex and tex.count(r"\\") == 3
    with pytest.raises(ValueError, match=r"baseline 'DKM' is not one of the methods \['MTR', 'F3'\]"):
        tables.change_table(entries(), "DKM")


def test_absolute_noise_and_calibration_tables():
    absolute = tables.absolute_table(entries())
    assert absolute.rows == [
        ["MTR", "0.4000", "1.0000", "2.0000", "0.2000"],
        ["F3", "0.4400", "0.8000", "2.2000", "0.1500"],
    ]
    noisy = [
        EvalEntry("MTR", record("MTR", (0.30, 1.50, 3.00, 0.30), noise=1.0)),
        EvalEntry("F3", record("F3", (0.396, 0.88, 2.42, 0.18), noise=1.0)),
    ]
    t = tables.noise_table(entries(), noisy)
    assert t.rows[0][1:4] == ["0.4000", "0.3000", "-25.0%"] and t.rows[0][4:7] == ["1.0000", "1.5000", "+50.0%"]
    assert t.rows[1][1:4] == ["0.4400", "0.3960", "-10.0%"] and t.rows[1][-1] == "+20.0%"
    assert "INPUT_NOISE 1.0" in t.caption
    with pytest.raises(ValueError, match="one noisy evaluation per method"):
        tables.noise_table(entries(), noisy[:1])
    calib = tables.calibration_table(entries())
    assert calib.rows[0][1:] == ["-"] * 8  # the baseline has no calibration
    assert calib.rows[1][1:3] == ["3.250", "4.500"] and calib.rows[1][7:9] == ["0.310", "0.790"]


def test_load_entry_names_and_newest_json(tmp_path):
    run = tmp_path / "output" / "waymo" / "mtr_f3_100pct" / "default"
    old = run / "eval" / "epoch_10" / "default" / "eval_metrics.json"
    new = run / "eval" / "epoch_30" / "default" / "eval_metrics.json"
    for path, rec in ((old, BASE), (new, {**F3, "name": None})):
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps(rec))
    os.utime(old, (time.time() - 100, time.time() - 100))
    e = load_entry(run)
    assert e.path == new and e.name == "mtr_f3_100pct" and e.metric("mAP") == 0.44
    assert load_entry(old).name == "MTR"  # the record's own name wins
    assert load_entry(new, name="custom").name == "custom"
    (tmp_path / "empty_run").mkdir()
    with pytest.raises(FileNotFoundError, match="no eval_metrics.json under"):
        load_entry(tmp_path / "empty_run")
    (tmp_path / "bad.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="not an evaluation record"):
        load_entry(tmp_path / "bad.json")


def test_evaluate_then_make_tables(tmp_path, capsys):
    """tools/evaluate.py writes the schema JSON; make_tables reads it and a bare engine-style record."""
    import importlib.util

    from mtr_kinematic.testing import synthetic_result

    repo = Path(__file__).resolve().parents[1]

    def tool(name):
        spec = importlib.util.spec_from_file_location(f"tool_{name}", repo / "tools" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    evaluate, make_tables = tool("evaluate"), tool("make_tables")
    result = synthetic_result(12, seed=9)
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "result.pkl").write_bytes(pickle.dumps(result))
    assert evaluate.main([str(tmp_path / "a" / "result.pkl"), "--name", "F3-ekf", "--input_noise", "1.0"]) == 0
    printed = capsys.readouterr().out
    written = json.loads((tmp_path / "a" / "eval_metrics.json").read_text())
    assert written["schema"] == "mtr_kinematic.eval/1" and written["input_noise"] == 1.0
    assert f"mAP: {written['metrics']['mAP']:.4f}" in printed and "wrote" in printed
    assert written["calibration"]["available"] and written["num_scenarios"] == 12
    assert written["per_breakdown"]["TYPE_VEHICLE_15"]["mAP"] == written["result_dict"]["mAP - TYPE_VEHICLE_15\t"]
    # an engine-style record: {"metrics": <the flat evaluate_predictions dict>}
    bare = {"epoch_id": "3", "metrics": {k: v for k, v in written["result_dict"].items()}}
    bare["metrics"]["mAP"] = written["metrics"]["mAP"] * 0.5
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "eval_metrics.json").write_text(json.dumps(bare))
    md, tex = tmp_path / "t.md", tmp_path / "t.tex"
    assert (
        make_tables.main(
            [
                str(tmp_path / "a" / "eval_metrics.json"),
                str(tmp_path / "b"),
                "--names",
                "F3",
                "MTR",
                "--baseline",
                "MTR",
                "--out-md",
                str(md),
                "--out-tex",
                str(tex),
            ]
        )
        == 0
    )
    text = md.read_text()
    assert "+100.0%" in text  # F3's mAP is twice the bare record's
    assert "Calibration of the predicted uncertainty" in text and r"\begin{tabular}" in tex.read_text()

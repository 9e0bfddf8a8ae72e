"""benchmarks/dev/bench_checkouts.py, compare_checkouts.py and bench_model_ops.py: argument checks, a failing checkout reported with its
error, the comparison's report, one real run of each (slow)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _module(name: str = "bench_checkouts", folder: str = "benchmarks/dev"):
    spec = importlib.util.spec_from_file_location(name, ROOT / folder / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _fake_checkout(path: Path, init: str) -> Path:
    (path / "mtr_kinematic").mkdir(parents=True)
    (path / "mtr_kinematic" / "__init__.py").write_text(init)
    (path / "cfgs/waymo/_base_").mkdir(parents=True)
    (path / "cfgs/waymo/_base_/mtr_2m.yaml").write_text("MODEL: {}\n")
    return path


def test_a_folder_that_is_not_a_checkout_is_refused_with_what_to_do(tmp_path):
    with pytest.raises(SystemExit, match="not a checkout of this repository.*git worktree add"):
        _module().main([str(tmp_path)])


def test_rounds_and_steps_must_be_positive():
    with pytest.raises(SystemExit, match="at least 1"):
        _module().main([str(ROOT), "--rounds", "0"])


def test_a_checkout_whose_run_fails_is_named_with_its_error(tmp_path):
    fake = _fake_checkout(tmp_path / "broken", "raise RuntimeError('broken on purpose')\n")
    with pytest.raises(SystemExit, match=r"(?s)the run on .*broken failed.*broken on purpose"):
        _module().main([str(fake), "--rounds", "1", "--steps", "1"])


def test_the_child_refuses_a_package_imported_from_elsewhere(tmp_path):
    # a checkout whose package lives elsewhere (its __init__ re-points __file__): the child must not time it
    fake = _fake_checkout(tmp_path / "elsewhere", "__file__ = '/somewhere/else/mtr_kinematic/__init__.py'\n")
    with pytest.raises(SystemExit, match="imported mtr_kinematic from /somewhere/else"):
        _module().run_checkout(fake, steps=1, threads=1)


@pytest.mark.slow
def test_one_round_on_this_checkout(capsys):
    _module().main([str(ROOT), "--rounds", "1", "--steps", "1", "--threads", "2"])
    out = capsys.readouterr().out
    assert "round 1" in out and "1.00x  1.00x  RSS +0%" in out


# ------------------------------------------------------------------------------------------- compare_checkouts.py
def test_compare_needs_two_checkouts_and_names_a_failing_one(tmp_path):
    mod = _module("compare_checkouts")
    with pytest.raises(SystemExit, match="not a checkout of this repository.*git worktree add"):
        mod.main([str(tmp_path), str(ROOT)])
    with pytest.raises(SystemExit, match="at least two checkouts"):
        mod.main([str(ROOT)])
    fake = _fake_checkout(tmp_path / "broken", "raise RuntimeError('broken on purpose')\n")
    with pytest.raises(SystemExit, match=r"(?s)compare_checkouts: the run on .*broken failed.*broken on purpose"):
        mod.run_checkout(fake, threads=1, out_path=tmp_path / "out.pt")


def test_compare_reports_identical_and_different_tensors():
    import torch

    mod = _module("compare_checkouts")
    ref = {
        "eval/pred_trajs": torch.arange(6.0).view(2, 3),
        "eval/pred_scores": torch.ones(4),
        "loss": torch.tensor(2.0),
        "grad/a": torch.full((3,), 4.0, dtype=torch.float64),
        "grad/b": torch.zeros(2),
    }
    same = {k: v.clone() for k, v in ref.items()}
    assert mod.compare(ref, same) == [
        "  eval  2/2 bit-identical",
        "  loss  1/1 bit-identical",
        "  grad  2/2 bit-identical",
    ]
    other = {k: v.clone() for k, v in ref.items()}
    other["eval/pred_trajs"][1, 2] += 0.05  # 0.05 / max |5| = 1e-2
    other["grad/a"][0] = 4.0 + 4e-6  # 1e-6 relative
    other["grad/b"] = torch.zeros(3)
    del other["loss"]
    lines = mod.compare(ref, other)
    assert lines[0] == "  tensors in only one of the two: loss"
    assert lines[1] == "  eval  1/2 bit-identical, largest relative difference 1.0e-02 (eval/pred_trajs)"
    assert lines[2] == "  grad  0/2 bit-identical, largest relative difference 1.0e-06 (grad/a), shapes differ: grad/b"


@pytest.mark.slow
def test_compare_this_checkout_with_itself(capsys):
    _module("compare_checkouts").main([str(ROOT), str(ROOT), "--threads", "2"])
    out = capsys.readouterr().out
    assert "eval  2/2 bit-identical" in out and "loss  1/1 bit-identical" in out
    grads = [ln for ln in out.splitlines() if ln.strip().startswith("grad")][0].split()[1]
    assert grads.split("/")[0] == grads.split("/")[1]  # every gradient


# ------------------------------------------------------------------------------------------- bench_model_ops.py
def test_model_ops_refuses_non_checkouts_and_bad_counts_and_names_a_failing_checkout(tmp_path):
    mod = _module("bench_model_ops")
    with pytest.raises(SystemExit, match="not a checkout of this repository.*git worktree add"):
        mod.main([str(tmp_path)])
    with pytest.raises(SystemExit, match="at least 1"):
        mod.main([str(ROOT), "--repeats", "0"])
    fake = _fake_checkout(tmp_path / "broken", "raise RuntimeError('broken on purpose')\n")
    with pytest.raises(SystemExit, match=r"(?s)bench_model_ops: the run on .*broken failed.*broken on purpose"):
        mod.main([str(fake), "--rounds", "1", "--repeats", "1"])


@pytest.mark.slow
def test_model_ops_one_round_on_this_checkout_records_every_op(capsys):
    mod = _module("bench_model_ops")
    res = mod.run_checkout(ROOT, repeats=1, threads=2)
    # the 2M model: one kNN, a map collection per decoder layer, attention products in encoder and decoder
    assert res["knn"]["calls"] == 1 and res["map_collection"]["calls"] >= 1
    assert res["attn_weights"]["calls"] == res["attn_values"]["calls"] >= 2
    assert all(res[op]["fwd"] > 0 for op in res) and all(res[op]["fwd+bwd"] > 0 for op in mod.BACKWARD_OPS)
    mod.main([str(ROOT), "--rounds", "1", "--repeats", "1"])
    out = capsys.readouterr().out
    assert "round 1" in out and "knn fwd" in out and "attn_values fwd+bwd" in out and "(1.00x)" in out

"""benchmarks/bench_checkouts.py: argument checks, a failing checkout reported with its error, one real run (slow)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("bench_checkouts", ROOT / "benchmarks" / "bench_checkouts.py")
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

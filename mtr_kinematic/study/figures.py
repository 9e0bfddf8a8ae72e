"""The suite's figures: validation scenes drawn side by side for constant velocity and the trained runs
(:func:`scene_figures`, ``tools/reproduce.py --scenes``) and the training curves of ``curves.png``
(:func:`plot_suite_curves`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from mtr_kinematic.engine.checkpoint import epoch_of, last_epoch_checkpoint

from .records import CONSTANT_VELOCITY_RECORD, constant_velocity_source
from .suites import SuiteSpec, run_folder

__all__ = ["scene_figures", "plot_suite_curves"]


def _method_title(method: str) -> str:
    """How figures name a method: ``base`` is the MTR head, ``f2`` the F2 head; others as they are spelled."""
    if method == "base":
        return "MTR head"
    return f"{method.upper()} head" if method in ("f1", "f2", "f3", "f4") else method


def scene_figures(
    suite: SuiteSpec,
    out: Path,
    ids: Sequence[str],
    methods: Sequence[str] = ("base", "f2"),
    fraction: str = "100pct",
    seed: int = 0,
    records: Optional[Path] = None,
    fig_dir: Optional[Path] = None,
) -> List[Path]:
    """The validation scenes ``ids`` drawn side by side for constant velocity and each of ``methods`` (the
    ``fraction`` / ``seed`` run, its last epoch, clean inputs): ``<fig_dir or out/scenes>/<id>.png``, world frame.

    The runs' clean predictions are read from their folders under ``out`` (a run known only by its record has none);
    constant velocity predicts the same split with the sigma of its record in ``records`` (fitted again without one).

    Raises:
        ValueError: a method or fraction the suite has no run of, or a scenario not in the validation split.
        FileNotFoundError: a run without its last epoch's clean predictions (names the file and the command).
    """
    from mtr_kinematic.config import load_config
    from mtr_kinematic.evaluation import load_result_file
    from mtr_kinematic.evaluation.baselines import (
        constant_velocity_predictions,
        dataset_scene_samples,
        fit_isotropic_sigma,
        sigma_from_json,
    )
    from mtr_kinematic.visualization.scenario import plot_side_by_side

    models = []  # every run's predictions are found before constant velocity predicts the split
    for method in methods:
        run = next((r for r in suite.runs if (r.method, r.fraction, r.seed) == (method, fraction, seed)), None)
        if run is None:
            raise ValueError(
                f"suite {suite.name} has no run of method {method!r} at {fraction}, seed {seed}; "
                f"its runs: {sorted(r.name for r in suite.runs)}"
            )
        run_dir = run_folder(out, run)
        ckpt = last_epoch_checkpoint(run_dir / "ckpt") if (run_dir / "ckpt").is_dir() else None
        result = None if ckpt is None else run_dir / "eval" / f"epoch_{epoch_of(ckpt)}" / "clean" / "result.pkl"
        if result is None or not result.is_file():
            raise FileNotFoundError(
                f"{run.name}: no clean predictions of its last epoch under {run_dir}; train and evaluate it first "
                f"(python tools/reproduce.py --suite {suite.name} --out {out} --methods {method} --seeds {seed})"
            )
        models.append((f"{_method_title(method)}, {epoch_of(ckpt)} epochs ({suite.name} suite)", result))
    source = constant_velocity_source(suite)
    data_cfg = load_config(source.cfg_file, list(source.sets)).DATA_CONFIG
    cv_path = None if records is None else Path(records) / CONSTANT_VELOCITY_RECORD
    sigma = (
        sigma_from_json(json.loads(cv_path.read_text())["sigma"])
        if cv_path is not None and cv_path.is_file()
        else fit_isotropic_sigma(dataset_scene_samples(data_cfg, training=True))
    )
    panels = [
        (
            "constant velocity (sigma fitted on training)",
            constant_velocity_predictions(dataset_scene_samples(data_cfg, training=False), sigma),
        ),
        *[(title, load_result_file(path)) for title, path in models],
    ]
    scenes_dir = Path(data_cfg.DATA_ROOT) / data_cfg.SPLIT_DIR["test"]
    return plot_side_by_side(panels, fig_dir or out / "scenes", scenes_dir, ids=ids)


def plot_suite_curves(panels: Dict[str, Dict[str, Any]], path: Path, log=print) -> Optional[Path]:
    """``curves.png`` at ``path``: per fraction and method, the seed mean of every in-training eval curve
    (``panels``: fraction -> method -> eval key -> curve, :func:`~mtr_kinematic.visualization.curves.
    mean_scalar_curves`); None, logged, where the runs logged no eval scalars (trained without evaluation)."""
    from mtr_kinematic.visualization.curves import plot_mean_curves

    try:
        return plot_mean_curves(panels, path)
    except ValueError as err:  # no eval scalars (runs trained without evaluation)
        log(f"curves: {err}")
        return None

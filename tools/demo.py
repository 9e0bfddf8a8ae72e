#!/usr/bin/env python
"""The end-to-end demo: synthetic WOMD -> preprocessing -> intention points -> train a 2M F3 model on the CPU
-> evaluate (official Waymo metrics, calibration) -> figures -> a leaderboard submission of the testing split.

    python tools/demo.py            # about 10 minutes on 2 cores (training gets --minutes 6)
    python tools/demo.py --quick    # about 2 minutes (a smaller set, 1 minute of training)

Training and evaluation go through tools/train.py's and tools/test.py's code (``train_main`` /
``test_main``) with the stock config ``cfgs/waymo/mtr_f3_100pct.yaml``, so the run lands where
``tools/train.py`` puts it: ``output/waymo/mtr_f3_100pct/demo/``. The data goes to ``output/demo/``.
An interrupted demo resumes its training when started again; a finished one starts afresh.
At the end it prints every output and where it went (also written to ``output/demo/summary.json``).
The kinematic rollout plot of the paper's formulations is its own tool: ``tools/plot_rollouts.py``.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, Dict, List

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # run from a checkout without an install
    sys.path.insert(0, str(REPO_ROOT))

CFG = "cfgs/waymo/mtr_f3_100pct.yaml"
META = REPO_ROOT / "cfgs" / "submission_meta_example.yaml"

#: (train, validation, testing scenes, training minutes, total batch)
SIZES = {"full": (48, 16, 8, 6.0, 4), "quick": (12, 6, 4, 1.0, 4)}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="a smaller set and 1 minute of training (about 2 minutes)")
    p.add_argument("--minutes", type=float, default=None, help="training time budget (default 6, --quick 1)")
    p.add_argument("--data-root", type=Path, default=REPO_ROOT / "output" / "demo",
                   help="where the synthetic data and the summary go (default output/demo)")
    p.add_argument("--output_root", type=Path, default=None,
                   help="root of the run's output tree (default: tools/train.py's, <repo>/output)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="processes for generating and preprocessing the data (default min(2, CPUs))")
    p.add_argument("--preset", default=None, help="synthetic scene preset (default: the generator's, WOMD-like)")
    return p


def _step(i: int, n: int, text: str) -> None:
    print(f"\n[{i}/{n}] {text}", flush=True)


def _check(code: int, what: str) -> None:
    if code != 0:
        raise SystemExit(f"demo: {what} failed (exit code {code}); see the messages above")


def run_demo(args: argparse.Namespace) -> Dict[str, Any]:
    from mtr_kinematic.config import ROOT_DIR
    from mtr_kinematic.data.workspace import build_synthetic_workspace, workspace_overrides
    from mtr_kinematic.engine.cli import test_main, train_main

    size = "quick" if args.quick else "full"
    n_train, n_val, n_test, minutes, batch = SIZES[size]
    minutes = args.minutes if args.minutes is not None else minutes
    tag = "demo_quick" if args.quick else "demo"
    out_root = (args.output_root or ROOT_DIR / "output").resolve()
    run_dir = out_root / "waymo" / "mtr_f3_100pct" / tag
    data_root = args.data_root.resolve() / size
    summary_file = args.data_root.resolve() / f"summary_{size}.json"
    t_start = time.monotonic()
    steps = 6

    _step(1, steps, f"synthetic WOMD: {n_train} training, {n_val} validation, {n_test} testing scenes -> "
                    f"preprocessing -> intention points ({data_root})")
    ws = build_synthetic_workspace(data_root, num_train=n_train, num_val=n_val, num_test=n_test, seed=0,
                                   workers=max(1, args.workers), preset=args.preset, progress=True)

    if summary_file.is_file() and run_dir.exists():  # a finished demo: start the run afresh
        shutil.rmtree(run_dir)
    _step(2, steps, f"training the 2M F3 model on the CPU for about {minutes:g} minutes (tools/train.py's engine; "
                    "an interrupted demo resumes here)")
    common = ["--cfg_file", CFG, "--extra_tag", tag, "--workers", "1", "--tune_cpu_allocator"]
    if args.output_root is not None:
        common += ["--output_root", str(out_root)]
    code = train_main([*common, "--batch_size", str(batch), "--max_minutes", str(minutes), "--ckpt_save_interval", "1",
                       "--logger_iter_interval", "10", "--ckpt_save_time_interval", "60",
                       "--set", *workspace_overrides(ws)])
    _check(code, "training")
    from mtr_kinematic.engine.checkpoint import epoch_of, last_epoch_checkpoint

    ckpt = last_epoch_checkpoint(run_dir / "ckpt")
    if ckpt is None:
        raise SystemExit(f"demo: training wrote no checkpoint_epoch_*.pth into {run_dir / 'ckpt'}")
    epoch_id = str(epoch_of(ckpt))

    _step(3, steps, f"evaluating {ckpt.name} on the validation split (tools/test.py: official Waymo metrics, calibration)")
    _check(test_main([*common, "--ckpt", str(ckpt), "--batch_size", str(batch), "--eval_tag", "validation",
                      "--set", *workspace_overrides(ws)]), "evaluation")
    val_dir = run_dir / "eval" / f"epoch_{epoch_id}" / "validation"

    _step(4, steps, "predicting the testing split and writing a submission (tools/test.py --submission)")
    _check(test_main([*common, "--ckpt", str(ckpt), "--batch_size", str(batch), "--eval_tag", "testing",
                      "--submission", str(META), "--set", *workspace_overrides(ws, "testing")]), "the submission")
    test_dir = run_dir / "eval" / f"epoch_{epoch_id}" / "testing"

    _step(5, steps, "figures: predictions with 1-sigma ellipses, training curves")
    from mtr_kinematic.visualization.curves import plot_training_curves
    from mtr_kinematic.evaluation import load_result_file
    from mtr_kinematic.visualization.scenario import plot_result_file

    pred_dicts = load_result_file(val_dir / "result.pkl")
    fig_dir = run_dir / "figures"
    scene_pngs = plot_result_file(pred_dicts, fig_dir, scenes_dir=ws.data_root / "processed_scenarios_validation",
                                  num=2)
    iters_per_epoch = -(-n_train // batch)
    curve_png = plot_training_curves([run_dir], fig_dir / "training_curves.png", names=["F3 (demo)"],
                                     iters_per_epoch=iters_per_epoch)

    _step(6, steps, "summary")
    metrics = json.loads((val_dir / "eval_metrics.json").read_text())
    outputs: List[tuple] = [
        ("synthetic Scenario TFRecords", ws.raw_root),
        ("preprocessed data (DATA_ROOT)", ws.data_root),
        ("intention points", ws.intention_points),
        ("training log", sorted(run_dir.glob("log_train_*.txt"))[-1]),
        ("tensorboard", run_dir / "tensorboard"),
        ("checkpoint", ckpt),
        ("validation predictions", val_dir / "result.pkl"),
        ("validation metrics (JSON)", val_dir / "eval_metrics.json"),
        ("testing-split predictions", test_dir / "result.pkl"),
        ("submission (tar.gz)", test_dir / "submission.tar.gz"),
        *[(f"prediction figure {i + 1}", p) for i, p in enumerate(scene_pngs)],
        ("training curves", curve_png),
    ]
    headline = {k: metrics["metrics"].get(k) for k in ("mAP", "minADE", "minFDE", "MissRate")}
    calib = metrics.get("calibration", {})
    summary = {
        "run": str(run_dir), "checkpoint": str(ckpt), "epochs_trained": int(epoch_id),
        "minutes": round((time.monotonic() - t_start) / 60, 1), "validation": headline,
        "calibration": {k: calib.get(k) for k in sorted(calib) if not isinstance(calib.get(k), dict)},
        "outputs": {name: str(path) for name, path in outputs},
    }
    width = max(len(name) for name, _ in outputs)
    print(f"\ndemo finished in {summary['minutes']} min: {epoch_id} epoch(s) of {n_train} synthetic scenes")
    print("validation: " + ", ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}"
                                      for k, v in headline.items()))
    for type_name, values in metrics.get("per_type", {}).items():
        count = metrics.get("object_counts", {}).get(f"TYPE_{type_name}", 0)
        if not count:  # the op reports -1 for a type without objects; upstream's averages include it
            print(f"  {type_name}: no objects in this validation set (its -1 enters the averages, as upstream's)")
        else:
            print(f"  {type_name} ({count} objects): " + ", ".join(
                f"{k} {v:.4f}" for k, v in values.items() if k in headline and isinstance(v, float)))
    for name, path in outputs:
        print(f"  {name:<{width}}  {path}")
    summary_file.parent.mkdir(parents=True, exist_ok=True)
    summary_file.write_text(json.dumps(summary, indent=1))
    print(f"  {'this summary (JSON)':<{width}}  {summary_file}")
    return summary


def main(argv: List[str] | None = None) -> int:
    run_demo(build_parser().parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())

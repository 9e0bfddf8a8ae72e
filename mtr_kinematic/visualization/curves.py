"""The paper's training-curve figure: eval minADE (and mAP) and the training loss of several runs.

Scalars come from the tensorboard event files anywhere under each run folder (``tensorboard/`` holds
``train/loss`` per iteration and the in-training ``eval/<key>`` per epoch; ``eval/**/tensorboard_val/``
the after-training evaluations), read with tensorboard's ``EventAccumulator``. When several files hold a
tag at the same step, the newest file wins. Eval scalars are logged per epoch: give ``iters_per_epoch``
to put them on the iteration axis of the loss.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Iterable, Mapping, Sequence, Tuple

DEFAULT_EVAL_KEYS: tuple[str, ...] = ("eval/minADE", "eval/mAP")
DEFAULT_TRAIN_KEY = "train/loss"


def read_scalars(run_dir: str | Path) -> dict[str, list[tuple[int, float]]]:
    """``tag -> [(step, value), ...]`` (sorted by step) from every event file under ``run_dir``."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run folder {run_dir} does not exist")
    files = sorted(run_dir.rglob("events.out.tfevents.*"), key=lambda p: p.stat().st_mtime)
    merged: dict[str, dict[int, float]] = {}
    for path in files:
        acc = EventAccumulator(str(path), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags().get("scalars", []):
            for ev in acc.Scalars(tag):
                merged.setdefault(tag, {})[int(ev.step)] = float(ev.value)
    return {tag: sorted(steps.items()) for tag, steps in merged.items()}


def plot_training_curves(
    run_dirs: Sequence[str | Path],
    out_path: str | Path,
    names: Sequence[str] | None = None,
    eval_keys: Sequence[str] = DEFAULT_EVAL_KEYS,
    train_key: str = DEFAULT_TRAIN_KEY,
    iters_per_epoch: int | None = None,
) -> Path:
    """Write one PNG with a panel per eval key and one for the training loss, a line per run.

    Raises ``ValueError`` when no run has any of the requested scalars (naming the tags it found).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    names = list(names) if names else [Path(r).name for r in run_dirs]
    if len(names) != len(run_dirs):
        raise ValueError(f"{len(names)} names for {len(run_dirs)} runs")
    data = [read_scalars(r) for r in run_dirs]
    keys = [*eval_keys, train_key]
    if not any(k in d for d in data for k in keys):
        found = sorted({t for d in data for t in d})
        raise ValueError(f"none of the tags {keys} in the runs' event files; found {found}")
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(5.0 * len(keys), 4.2), dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(keys), squeeze=False)[0]
    for ax, key in zip(axes, keys):
        is_eval = key != train_key
        for name, d in zip(names, data):
            if key not in d:
                continue
            steps, values = zip(*d[key])
            if is_eval and iters_per_epoch:
                steps = [s * iters_per_epoch for s in steps]
            ax.plot(steps, values, marker="o" if is_eval else None, ms=3, lw=1.2, label=name)
        ax.set_title(key)
        ax.set_xlabel("iteration" if (not is_eval or iters_per_epoch) else "epoch")
        ax.grid(True, lw=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    return out


Curve = list[tuple[int, float, float, float, int]]
"""``[(step, mean, min, max, n), ...]`` of one scalar over several runs, per step."""


def mean_curves(run_dirs: Sequence[str | Path], keys: Sequence[str]) -> dict[str, Curve]:
    """``key -> Curve`` of each scalar in ``keys`` over several runs (e.g. seeds); every run's event files
    are read once."""
    return mean_scalar_curves([read_scalars(r) for r in run_dirs], keys)


def mean_scalar_curves(
    runs: Sequence[Mapping[str, Sequence[Sequence[float]]]], keys: Sequence[str]
) -> dict[str, Curve]:
    """``key -> Curve`` of each scalar in ``keys`` over several runs given as :func:`read_scalars`' dicts
    (``tag -> [(step, value), ...]``; e.g. the per-epoch scalars a study record keeps)."""
    per_step: dict[str, dict[int, list[float]]] = {k: {} for k in keys}
    for scalars in runs:
        for k in keys:
            for step, value in scalars.get(k, []):
                per_step[k].setdefault(int(step), []).append(float(value))
    return {
        k: [(s, sum(v) / len(v), min(v), max(v), len(v)) for s, v in sorted(steps.items())]
        for k, steps in per_step.items()
    }


def mean_curve(run_dirs: Sequence[str | Path], key: str) -> Curve:
    """The :data:`Curve` of scalar ``key`` over several runs."""
    return mean_curves(run_dirs, [key])[key]


def _family(label: str) -> str:
    """The method a group label belongs to: ``f4_ekf`` -> ``f4``, ``f3_residual`` -> ``f3``."""
    for suffix in ("_ekf", "_residual"):
        if label.endswith(suffix):
            return label[: -len(suffix)]
    return label


def line_looks(labels: Iterable[str]) -> Dict[str, Tuple[str, str]]:
    """``label -> (matplotlib colour, line style)`` for the groups of a curves figure.

    A variant (``f4_ekf``, ``f3_residual``) takes its method's colour and its own style (``--`` ekf, ``:``
    residual; ``-.`` for ``mixed``), so the 10-colour cycle is spent on methods: up to 10 methods get distinct
    colours, and no two labels share both colour and style.
    """
    families = sorted({_family(g) for g in labels})
    return {
        g: (
            f"C{families.index(_family(g)) % 10}",
            "--" if g.endswith("_ekf") else ":" if g.endswith("_residual") else "-." if g == "mixed" else "-",
        )
        for g in labels
    }


def plot_mean_curves(
    curves: Mapping[str, Mapping[str, Mapping[str, Curve]]],
    out_path: str | Path,
    eval_keys: Sequence[str] = DEFAULT_EVAL_KEYS,
) -> Path:
    """One PNG: a row per panel (e.g. data fraction), a column per eval key; per group of runs (a method
    over its seeds) the mean against the epoch with a min-max band.

    Args:
        curves: ``row title -> {group label -> {key -> Curve}}``, e.g. from :func:`mean_curves`.
        out_path: the PNG.
        eval_keys: the columns, tensorboard tags logged per epoch (``eval/minADE``, ``eval/mAP``).

    Raises ``ValueError`` when no group has any point of ``eval_keys``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not any(g.get(k) for groups in curves.values() for g in groups.values() for k in eval_keys):
        raise ValueError(f"none of the tags {list(eval_keys)} in the runs' event files")
    looks = line_looks({g for groups in curves.values() for g in groups})
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(5.2 * len(eval_keys), 4.0 * len(curves)), dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(curves), len(eval_keys), squeeze=False)
    for r, (row, groups) in enumerate(curves.items()):
        for c, key in enumerate(eval_keys):
            ax = axes[r][c]
            for g, by_key in groups.items():
                pts = by_key.get(key)
                if not pts:
                    continue
                steps, mean, lo, hi, n = zip(*pts)
                color, style = looks[g]
                ax.plot(steps, mean, style, color=color, marker="o", ms=3, lw=1.3, label=f"{g} (n={max(n)})")
                ax.fill_between(steps, lo, hi, color=color, alpha=0.12, lw=0)
            ax.set_title(f"{row}: {key} (mean, min-max band)")
            ax.set_xlabel("epoch")
            ax.grid(True, lw=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out)
    return out

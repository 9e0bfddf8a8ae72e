"""Representation error: how close each formulation can come to real motion at all.

For every track to predict, :func:`fit_tracks` fits each formulation (F1-F4, with the decoder's bounds)
to the ground-truth future by inverse kinematics (:func:`mtr_kinematic.kinematics.inverse`) from the
initial state the heads read (``KINEMATICS.INITIAL_STATE``: the centre's velocity channels, heading 0,
the wheelbase rule), and from the best of a set of free initial states (what the initial state alone
costs). :func:`summarize` aggregates the per-track errors per object type; :func:`markdown_table` prints
them. Used by ``tools/kinematic_fit.py``.

Errors are in metres at the valid ground-truth steps of the agent frame (the frame the heads predict
in): ADE is the mean over a track's valid future steps, FDE@h s the error at step ``10 h - 1`` (tracks
whose step is invalid are left out of that column).

Free initial states (F2 and F4; F1 does not use one and F3 only for its forward / reverse reference):

- F2: the measured velocity, the first future step's velocity, and the mean velocity of the first
  five future steps;
- F4: headings ``{0, psi_1, psi_1 +- 0.15, psi_1 +- 0.3}`` (``psi_1`` the first future step's motion
  heading) times speeds ``{s_0, s_1, 0.9 s_1, 1.1 s_1}`` (``s_0`` the measured signed speed, ``s_1``
  the first step's); the wheelbase stays the measured one.

The best candidate is the one with the smallest ADE, per track.
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
from torch import Tensor

from mtr_kinematic.kinematics import (
    FORMULATIONS,
    Formulation,
    InitialState,
    get_formulation,
    inverse,
    motion_heading,
    signed_speed,
)

HORIZONS_S: tuple[int, ...] = (3, 5, 8)
"""FDE horizons, seconds (steps ``10 h - 1`` at 10 Hz)."""
TYPES: tuple[str, ...] = ("VEHICLE", "PEDESTRIAN", "CYCLIST")
INITS: tuple[str, ...] = ("measured", "free")
REVERSE_MIN_SPEED: float = 0.5
"""F3's reverse share counts the steps whose ground-truth speed is above this (m/s): a stop's jitter has no sign."""
_F4_HEADING_OFFSETS = (0.0, -0.15, 0.15, -0.3, 0.3)
_F4_SPEED_FACTORS = (1.0, 0.9, 1.1)


def _has_free_init(form: Formulation) -> bool:
    """Whether a free initial state can change the fit: the formulation integrates from the velocity or speed."""
    return "velocity" in form.needs or "speed" in form.needs


def _bound_kind(form: Formulation, bound: Tensor, kind: str) -> Tensor:
    """``(..., T)`` bool: a quantity of bound kind ``kind`` hit its bound (False where it has none)."""
    channels = [i for i, k in enumerate(form.kinds) if k == kind]
    if not channels:
        return torch.zeros_like(bound[..., 0])
    return bound[..., channels].any(-1)


def _track_metrics(form: Formulation, result: Any, valid: Tensor, moving: Tensor, dt: float) -> Dict[str, Tensor]:
    """Per-track numbers ``(..., )`` of one fit: errors and how often the bounds bind (numerators and
    denominators, so that :func:`summarize` can pool the shares over steps)."""
    v = valid.to(result.error.dtype)
    n_valid = v.sum(-1)
    err = torch.where(valid, result.error, torch.zeros_like(result.error))
    out = {
        "ade": torch.where(n_valid > 0, err.sum(-1) / n_valid.clamp(min=1), torch.full_like(n_valid, math.nan)),
        "valid_steps": n_valid,
    }
    T = valid.shape[-1]
    for h in HORIZONS_S:
        k = int(round(h / dt)) - 1
        if k < T:
            out[f"fde{h}"] = torch.where(valid[..., k], result.error[..., k], torch.full_like(n_valid, math.nan))
    steer = _bound_kind(form, result.bound, "steer")
    accel = _bound_kind(form, result.bound, "accel")
    out["steer_steps"] = (steer & valid).sum(-1).to(v.dtype)
    out["accel_steps"] = (accel & valid).sum(-1).to(v.dtype)
    out["steer_moving_steps"] = (steer & valid & moving).sum(-1).to(v.dtype)
    out["reverse_steps"] = (result.reverse & valid & moving).sum(-1).to(v.dtype)
    out["moving_steps"] = (valid & moving).sum(-1).to(v.dtype)
    return out


def _free_inits(form: Formulation, init: InitialState, target: Tensor, dt: float) -> InitialState:
    """Candidate initial states ``(N, C)`` (see the module docstring): velocities for a formulation that
    integrates from the velocity, a heading x speed grid for one that integrates from the speed."""
    v1 = target[:, 0] / dt  # (N, 2): the first future step's velocity
    if "speed" not in form.needs:
        v5 = target[:, min(4, target.shape[1] - 1)] / (dt * min(5, target.shape[1]))
        vx = torch.stack([init.vx0, v1[:, 0], v5[:, 0]], dim=1)
        vy = torch.stack([init.vy0, v1[:, 1], v5[:, 1]], dim=1)
        return InitialState(vx0=vx, vy0=vy, heading0=torch.zeros_like(vx), length=init.length[:, None].expand_as(vx))
    zero = torch.zeros_like(init.vx0)
    psi1 = motion_heading(v1[:, 0], v1[:, 1], zero)
    s1 = signed_speed(v1[:, 0], v1[:, 1], psi1)
    s0 = signed_speed(init.vx0, init.vy0, zero)
    headings = torch.stack([zero] + [psi1 + d for d in _F4_HEADING_OFFSETS], dim=1)  # (N, 6)
    speeds = torch.stack([s0] + [s1 * f for f in _F4_SPEED_FACTORS], dim=1)  # (N, 4)
    h = headings[:, :, None].expand(-1, -1, speeds.shape[1]).flatten(1)
    s = speeds[:, None, :].expand(-1, headings.shape[1], -1).flatten(1)
    return InitialState(
        vx0=s * torch.cos(h), vy0=s * torch.sin(h), heading0=h, length=init.length[:, None].expand_as(h)
    )


def fit_tracks(
    positions: Tensor,
    valid: Tensor,
    init: InitialState,
    dt: float = 0.1,
    steer_bound: Optional[float] = None,
    free_init: bool = True,
) -> Dict[str, Dict[str, np.ndarray]]:
    """Fit every formulation to every track.

    Args:
        positions: ``(N, T, 2)`` ground-truth future, agent frame, m (float64 recommended).
        valid: ``(N, T)`` bool.
        init: the heads' initial state, fields ``(N,)`` (length = the wheelbase L).
        dt: step, s.
        steer_bound: the F4 steering bound (None: the kinematic core's default).
        free_init: also fit from the best free initial state (F2, F4).

    Returns:
        ``{"F3/measured": {"ade": (N,), "fde3": (N,), ..., "steer_steps": (N,), ...}, "F4/free": ..., ...}``
        as numpy float64 arrays.
    """
    kwargs = {} if steer_bound is None else {"steer_bound": steer_bound}
    valid = valid.to(torch.bool)
    step_speed = (
        torch.linalg.vector_norm(torch.diff(positions, dim=-2, prepend=torch.zeros_like(positions[:, :1])), dim=-1) / dt
    )
    moving = step_speed > REVERSE_MIN_SPEED
    out: Dict[str, Dict[str, np.ndarray]] = {}
    for formulation in FORMULATIONS:
        form = get_formulation(formulation)
        result = inverse(form, positions, init, dt=dt, valid=valid, **kwargs)
        metrics = _track_metrics(form, result, valid, moving, dt)
        out[f"{formulation}/measured"] = {k: v.detach().cpu().double().numpy() for k, v in metrics.items()}
        if not free_init:
            continue
        if not _has_free_init(form):
            out[f"{formulation}/free"] = out[f"{formulation}/measured"]  # the initial state does not enter
            continue
        cands = _free_inits(form, init, result.target, dt)
        C = cands.vx0.shape[1]
        many = inverse(
            form,
            positions[:, None].expand(-1, C, -1, -1),
            cands,
            dt=dt,
            valid=valid[:, None].expand(-1, C, -1),
            **kwargs,
        )
        m = _track_metrics(form, many, valid[:, None].expand(-1, C, -1), moving[:, None].expand(-1, C, -1), dt)
        ade = torch.nan_to_num(m["ade"], nan=math.inf)
        best = ade.argmin(dim=1, keepdim=True)  # (N, 1)
        out[f"{formulation}/free"] = {
            k: torch.gather(v, 1, best).squeeze(1).detach().cpu().double().numpy() for k, v in m.items()
        }
    return out


def merge(parts: Sequence[Mapping[str, Mapping[str, np.ndarray]]]) -> Dict[str, Dict[str, np.ndarray]]:
    """Concatenate the per-track arrays of several :func:`fit_tracks` results (batches)."""
    if not parts:
        return {}
    return {key: {m: np.concatenate([p[key][m] for p in parts]) for m in parts[0][key]} for key in parts[0]}


def _stats(values: np.ndarray) -> Dict[str, Optional[float]]:
    vals = values[np.isfinite(values)]
    if vals.size == 0:
        return {"mean": None, "median": None, "p95": None, "max": None, "n": 0}
    return {
        "mean": float(vals.mean()),
        "median": float(np.median(vals)),
        "p95": float(np.percentile(vals, 95)),
        "max": float(vals.max()),
        "n": int(vals.size),
    }


def _share(num: np.ndarray, den: np.ndarray) -> Optional[float]:
    total = float(den.sum())
    return None if total == 0 else float(num.sum()) / total


def summarize(fits: Mapping[str, Mapping[str, np.ndarray]], types: np.ndarray) -> Dict[str, Any]:
    """Per object type (and ``ALL``), per formulation and initial state: error statistics and shares.

    ``types``: ``(N,)`` the tracks' ``center_objects_type`` (``TYPE_VEHICLE`` or ``VEHICLE`` spellings).
    Shares are pooled over the valid steps (F3's reverse share over the moving valid steps); ``*_tracks``
    are the shares of tracks with at least one such step.
    """
    names = np.array([str(t).upper().replace("TYPE_", "") for t in types])
    out: Dict[str, Any] = {}
    for group in ("ALL",) + TYPES:
        sel = np.ones(len(names), bool) if group == "ALL" else names == group
        entry: Dict[str, Any] = {"tracks": int(sel.sum())}
        for key, metrics in fits.items():
            m = {k: v[sel] for k, v in metrics.items()}
            row: Dict[str, Any] = {"ade": _stats(m["ade"])}
            for h in HORIZONS_S:
                if f"fde{h}" in m:
                    row[f"fde{h}"] = _stats(m[f"fde{h}"])
            for what, den in (
                ("steer", "valid_steps"),
                ("accel", "valid_steps"),
                ("reverse", "moving_steps"),
                ("steer_moving", "moving_steps"),
            ):
                row[f"{what}_share"] = _share(m[f"{what}_steps"], m[den])
                row[f"{what}_tracks"] = None if sel.sum() == 0 else float((m[f"{what}_steps"] > 0).mean())
            entry[key] = row
        out[group] = entry
    return out


def _num(value: Optional[float]) -> str:
    """Metres: 3 decimals from 1 mm on, 2 significant digits below, ``< 1e-6`` for round-off."""
    if value is None:
        return "-"
    if value >= 1e-3:
        return f"{value:.3f}"
    return "< 1e-6" if value < 1e-6 else f"{value:.1e}"


def _m(row: Mapping[str, Any], key: str, stat: str = "mean") -> str:
    return _num((row.get(key) or {}).get(stat))


def _pct(value: Optional[float]) -> str:
    return "-" if value is None else f"{100.0 * value:.1f} %"


def _binds(form: Formulation, row: Mapping[str, Any]) -> str:
    """The bound shares worth a column for ``form``: steering and acceleration bounds, else reversing."""
    parts = []
    if "steer" in form.kinds:
        parts.append(f"steer {_pct(row['steer_share'])} (moving {_pct(row['steer_moving_share'])})")
    if "accel" in form.kinds:
        parts.append(f"accel {_pct(row['accel_share'])}")
    if not parts and form.signed_speed:
        parts.append(f"reverse {_pct(row['reverse_share'])}")
    return ", ".join(parts) or "-"


def markdown_table(summary: Mapping[str, Any], title: str) -> str:
    """The summary as one Markdown table (rows: type x formulation)."""
    head = (
        "| type | tracks | formulation | ADE | FDE@3s | FDE@5s | FDE@8s | ADE p95 | ADE max | bound binds (share of "
        "steps) | ADE, best free init | FDE@8s, best free init |"
    )
    lines = [f"**{title}**", "", head, "|" + "---|" * 12]
    for group in ("ALL",) + TYPES:
        entry = summary.get(group)
        if not entry or not entry["tracks"]:
            continue
        for formulation in FORMULATIONS:
            row = entry[f"{formulation}/measured"]
            free = entry.get(f"{formulation}/free")
            form = get_formulation(formulation)
            free_ade = "= measured" if not _has_free_init(form) else (_m(free, "ade") if free else "-")
            free_fde = "= measured" if not _has_free_init(form) else (_m(free, "fde8") if free else "-")
            lines.append(
                f"| {group} | {entry['tracks']} | {formulation} | {_m(row, 'ade')} | {_m(row, 'fde3')} | "
                f"{_m(row, 'fde5')} | {_m(row, 'fde8')} | {_m(row, 'ade', 'p95')} | {_m(row, 'ade', 'max')} | "
                f"{_binds(form, row)} "
                f"| {free_ade} | {free_fde} |"
            )
    lines.append("")
    lines.append(
        "Metres, agent frame, mean over tracks (ADE p95: the 95th percentile over tracks); FDE@h s over the "
        "tracks valid at that step. Bound shares over the valid steps: F2 the acceleration bound, F3 the "
        "steps with a negative fitted speed (among those moving faster than 0.5 m/s), F4 the steering bound "
        "(all steps, and among the moving ones) and the acceleration bound."
    )
    return "\n".join(lines) + "\n"


def save_histograms(
    fits: Mapping[str, Mapping[str, np.ndarray]], types: np.ndarray, out_dir: Any, floor: float = 1e-4
) -> List[Any]:
    """``ade_hist.png`` and ``fde8_hist.png``: a panel per object type, a histogram per formulation
    (measured initial state; log x axis, errors below ``floor`` metres counted at ``floor``)."""
    from pathlib import Path

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter, LogLocator

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = np.array([str(t).upper().replace("TYPE_", "") for t in types])
    groups = [g for g in TYPES if (names == g).any()] or ["ALL"]
    paths = []
    for metric, label in (("ade", "ADE"), ("fde8", "FDE@8s")):
        fig = Figure(figsize=(4.6 * len(groups), 3.6), dpi=110)
        FigureCanvasAgg(fig)
        axes = fig.subplots(1, len(groups), squeeze=False)[0]
        every = np.concatenate([fits[f"{f}/measured"].get(metric, np.zeros(0)) for f in FORMULATIONS])
        top = max(100.0 * floor, 1.5 * float(np.nanmax(every))) if np.isfinite(every).any() else 100.0 * floor
        bins = np.logspace(math.log10(floor), math.log10(top), 40)
        for ax, group in zip(axes, groups):
            sel = np.ones(len(names), bool) if group == "ALL" else names == group
            for i, formulation in enumerate(FORMULATIONS):
                values = fits[f"{formulation}/measured"].get(metric)
                if values is None:
                    continue
                vals = values[sel]
                vals = np.clip(vals[np.isfinite(vals)], floor, None)
                if vals.size:
                    ax.hist(
                        vals, bins=bins, histtype="step", lw=1.4, color=f"C{i}", label=f"{formulation} (n={vals.size})"
                    )
            ax.set_xscale("log")
            ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))  # no mathtext, no minor ticks: fast
            ax.xaxis.set_minor_locator(LogLocator(subs=[]))
            ax.set_title(f"{group}: {label} of the best fit")
            ax.set_xlabel(f"{label} (m; < {floor:g} m shown at {floor:g})")
            ax.grid(True, lw=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
        fig.tight_layout()
        path = out_dir / f"{metric}_hist.png"
        fig.savefig(path)
        paths.append(path)
    return paths

"""Rollout demo: F1-F4 mean trajectories with 1-sigma / 2-sigma ellipses every second, as one PNG.

From a fixed initial state (a 4.5 m car at 10 m/s heading +x) and fixed per-step action distributions,
each formulation is rolled out for 8 s with the ``ekf`` variance mode (full covariance, so the ellipses
are tilted by rho); the 2-sigma ellipse of the ``paper`` mode is drawn dashed for comparison.
The per-step means of F1-F3 are derived from the F4 mean path, so all four panels share one mean
trajectory and differ only in how the uncertainty of their own per-step quantities propagates.

Uses matplotlib's object-oriented Agg canvas (no pyplot, no global backend switch); matplotlib is
imported only when the demo runs.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Union

import torch

from mtr_kinematic.kinematics import InitialState, RolloutResult, get_formulation, rollout

DT = 0.1
T = 80
#: Initial state of the demo agent (agent frame).
DEMO_INIT = InitialState(vx0=10.0, vy0=0.0, heading0=0.0, length=4.5)
#: Per-step standard deviations of the two quantities of each formulation (units as in each formulation's ``quantities``).
DEMO_STD = {"F1": (3.0, 3.0), "F2": (0.5, 0.5), "F3": (3.0, 0.25), "F4": (0.5, 0.02)}


def demo_inputs() -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Fixed per-step ``(mean, std)``, each ``(1, T, 2)`` float64, for F1..F4.

    F4: accelerate at 0.8 m/s^2 for 3 s, then coast; steer 0 for 1 s, then 0.04 rad left.
    F1 (velocity), F2 (acceleration, finite differences) and F3 (speed, heading) reproduce F4's mean path.
    """
    k = torch.arange(T, dtype=torch.float64)
    accel = torch.where(k < 30, 0.8, 0.0)
    steer = torch.where(k < 10, 0.0, 0.04)
    f4_mean = torch.stack([accel, steer], -1)[None].to(torch.float64)
    path = rollout("F4", f4_mean, None, DEMO_INIT, dt=DT, variance="uniform")
    vel = path.vel
    v_prev = torch.cat([torch.tensor([[[DEMO_INIT.vx0, DEMO_INIT.vy0]]], dtype=torch.float64), vel[:, :-1]], 1)
    speed = vel.norm(dim=-1)
    heading = torch.atan2(vel[..., 1], vel[..., 0])
    means = {
        "F1": vel,
        "F2": (vel - v_prev) / DT,
        "F3": torch.stack([speed, heading], -1),
        "F4": f4_mean,
    }
    return {f: (m, torch.tensor(DEMO_STD[f], dtype=torch.float64).expand(1, T, 2)) for f, m in means.items()}


def demo_rollouts(variance: str = "ekf") -> dict[str, RolloutResult]:
    """Roll out :func:`demo_inputs` with one variance mode."""
    return {f: rollout(f, m, s, DEMO_INIT, dt=DT, variance=variance) for f, (m, s) in demo_inputs().items()}


def _ellipse(cov: torch.Tensor, centre, k: float, **style):
    from matplotlib.patches import Ellipse

    evals, evecs = torch.linalg.eigh(cov)
    angle = math.degrees(math.atan2(evecs[1, 1].item(), evecs[0, 1].item()))
    w, h = 2 * k * math.sqrt(max(evals[1].item(), 0.0)), 2 * k * math.sqrt(max(evals[0].item(), 0.0))
    return Ellipse(centre, width=w, height=h, angle=angle, **style)


def run_rollout_demo(out_path: Union[str, Path], variance: str = "ekf", every: int = 10) -> Path:
    """Write the demo PNG to ``out_path`` (parent folders are created) and return its resolved path.

    Args:
        out_path: PNG file to write.
        variance: mode of the filled ellipses (default ``ekf``); the ``paper`` mode's 2-sigma ellipse is
            drawn dashed beside it.
        every: ellipse spacing in steps (10 = every second).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    out = Path(out_path).expanduser().resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    main = demo_rollouts(variance)
    paper = demo_rollouts("paper")
    fig = Figure(figsize=(12, 10), dpi=110)
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 2).ravel()
    colours = {"F1": "tab:blue", "F2": "tab:orange", "F3": "tab:green", "F4": "tab:red"}
    for ax, (f, res) in zip(axes, main.items()):
        mu = res.mu[0]
        cov = res.covariance()[0]
        cov_p = paper[f].covariance()[0]
        col = colours[f]
        ax.plot([0.0] + mu[:, 0].tolist(), [0.0] + mu[:, 1].tolist(), color=col, lw=2)
        for t in range(every - 1, T, every):
            c = (mu[t, 0].item(), mu[t, 1].item())
            ax.add_patch(_ellipse(cov[t], c, 2.0, facecolor=col, alpha=0.15, edgecolor=col, lw=0.8))
            ax.add_patch(_ellipse(cov[t], c, 1.0, facecolor=col, alpha=0.35, edgecolor=col, lw=0.8))
            ax.add_patch(_ellipse(cov_p[t], c, 2.0, fill=False, edgecolor="k", lw=0.8, ls="--"))
            ax.plot(*c, "o", color=col, ms=3)
            ax.annotate(f"{(t + 1) * DT:.0f}s", c, textcoords="offset points", xytext=(4, -10), fontsize=7)
        ax.plot(0, 0, marker=(3, 0, -90), color="k", ms=10)
        q1, q2 = get_formulation(f).quantities
        s1, s2 = DEMO_STD[f]
        ax.set_title(f"{f}: per-step ({q1}, {q2}), sigma = ({s1}, {s2})", fontsize=10)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, lw=0.3)
        ax.set_xlabel("x [m] (agent frame)")
        ax.set_ylabel("y [m]")
        sx, sy = res.std[0, -1].tolist()
        ax.text(
            0.02,
            0.97,
            f"8 s: sigma_x {sx:.2f} m, sigma_y {sy:.2f} m, rho {res.rho[0, -1].item():+.2f}",
            transform=ax.transAxes,
            va="top",
            fontsize=8,
            bbox=dict(fc="white", alpha=0.8, lw=0),
        )
    handles = [
        Line2D([], [], color="gray", lw=2, label="mean trajectory"),
        Patch(facecolor="gray", alpha=0.45, label=f"1-sigma ({variance})"),
        Patch(facecolor="gray", alpha=0.2, label=f"2-sigma ({variance})"),
        Line2D([], [], color="k", lw=0.8, ls="--", label="2-sigma (paper equations)"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=4, frameon=False)
    fig.suptitle(
        f"Stochastic kinematic rollouts, 8 s at dt = {DT} s, ellipses every {every * DT:.0f} s; "
        f"start: 10 m/s along +x, L = {DEMO_INIT.length} m",
        fontsize=12,
    )
    fig.tight_layout(rect=(0, 0.04, 1, 0.96))
    fig.savefig(out)
    return out

"""Benchmark of the kinematic rollouts: forward + backward time per formulation x variance mode.

Compares, for N centre agents x Q modes x T steps (default 256 x 64 x 80, the MTR decoder's size):

- ``vectorised``: :func:`mtr_kinematic.kinematics.decode_raw` on raw reg-head outputs (N*Q, T, P);
- ``loop``: the same math as a straightforward Python loop over the T steps
  (:func:`mtr_kinematic.testing.stepwise.rollout_stepwise`);
- ``head+kin`` vs ``head 7ch``: a reg-head MLP (D -> D -> D -> T*P) followed by the rollout, against the
  same MLP producing MTR's 7 channels directly (D -> D -> D -> T*7) with no kinematics.

Prints a Markdown table; times are the best of ``--repeats`` runs in milliseconds (the minimum is the
statistic least disturbed by other processes on a shared machine). The direct 7-channel head is re-timed
beside every row so that each ratio compares runs made under the same load.

    python benchmarks/bench_kinematics.py [--n 256 --q 64 --t 80 --repeats 3 --device cpu --no-loop]

``--mc-gap`` instead prints the Monte Carlo gap table of docs/kinematics.md: relative error of the analytic
sigma_x, sigma_y at 8 s (and the max over all steps) of each propagating mode against 100k samples of the
nonlinear Euler model, and the MC x-y correlation beside the analytic rho.

    python benchmarks/bench_kinematics.py --mc-gap [--samples 100000]
"""

from __future__ import annotations

import argparse
import time

import torch
from torch import nn

from mtr_kinematic.kinematics import FORMULATIONS, VARIANCE_MODES, decode_actions, decode_raw, num_raw_channels
from mtr_kinematic.testing.stepwise import rollout_stepwise


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, repeats: int, device: torch.device) -> float:
    """Best (minimum) wall time of ``fn()`` in ms over ``repeats`` runs after one warm-up."""
    fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return min(times)


def reg_head(d: int, out: int, device, dtype) -> nn.Module:
    return nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, d), nn.ReLU(), nn.Linear(d, out)).to(device, dtype)


def euler_samples(formulation: str, q: torch.Tensor, init: dict, dt: float) -> torch.Tensor:
    """Nonlinear Euler rollout of sampled per-step quantities q (S, T, 2) -> positions (S, T, 2)."""
    n = q.shape[0]
    x = torch.zeros(n, dtype=q.dtype)
    y = torch.zeros_like(x)
    vx, vy = torch.full_like(x, init["vx0"]), torch.full_like(x, init["vy0"])
    s = torch.full_like(x, (init["vx0"] ** 2 + init["vy0"] ** 2) ** 0.5)
    th = torch.zeros_like(x)
    out = []
    for k in range(q.shape[1]):
        a, b = q[:, k, 0], q[:, k, 1]
        if formulation == "F1":
            ux, uy = a, b
        elif formulation == "F2":
            vx, vy = vx + a * dt, vy + b * dt
            ux, uy = vx, vy
        elif formulation == "F3":
            ux, uy = a * torch.cos(b), a * torch.sin(b)
        else:
            th = th + s * torch.tan(b) / init["length"] * dt
            s = s + a * dt
            ux, uy = s * torch.cos(th), s * torch.sin(th)
        x, y = x + ux * dt, y + uy * dt
        out.append(torch.stack([x, y], -1))
    return torch.stack(out, 1)


def mc_gap(samples: int) -> None:
    from mtr_kinematic.kinematics import rollout

    T, dt = 80, 0.1
    init = dict(vx0=10.0, vy0=0.0, heading0=0.0, length=4.5)
    t = torch.arange(T, dtype=torch.float64)
    means = {
        "F2": torch.stack([0.5 * torch.sin(t / 7), -0.2 + 0.0 * t], -1),
        "F3": torch.stack([8 + 2 * torch.sin(t / 10), 0.8 * t / T], -1),
        "F4": torch.stack([0.5 * torch.sin(t / 8), 0.05 + 0.0 * t], -1),
    }
    sigmas = {
        "F2": [(0.5, 0.5)],
        "F3": [(0.5, 0.02), (0.5, 0.05), (1.0, 0.1), (1.0, 0.2)],
        "F4": [(0.5, 0.02), (0.5, 0.05), (1.0, 0.1), (1.0, 0.2)],
    }
    g = torch.Generator().manual_seed(0)
    print(f"# analytic vs Monte Carlo ({samples} samples), 8 s horizon, start 10 m/s, L = 4.5 m")
    print(
        "# F2: a = (0.5 sin(t/7), -0.2); F3: s = 8 + 2 sin(t/10), heading 0 -> 0.8 rad; "
        "F4: a = 0.5 sin(t/8), steering 0.05 rad\n"
    )
    print(
        "| formulation | per-step sigma | mode | sigma_x gap @8s | sigma_y gap @8s | max abs gap (all steps) | rho @8s (MC / model) |"
    )
    print("|---|---|---|---:|---:|---:|---|")
    for f, mean in means.items():
        for sig in sigmas[f]:
            std = torch.tensor(sig, dtype=torch.float64).expand(T, 2)
            pos = euler_samples(f, mean + std * torch.randn(samples, T, 2, generator=g, dtype=torch.float64), init, dt)
            d = pos - pos.mean(0)
            var = (d * d).mean(0)
            mc_std = var.sqrt()
            mc_rho = (d[..., 0] * d[..., 1]).mean(0) / mc_std.prod(-1)
            for mode in ("paper", "independent", "ekf"):
                if f != "F4" and mode == "independent":
                    continue  # identical to paper for F1-F3
                out = rollout(f, mean[None], std[None], init, dt=dt, variance=mode)
                gap = out.std[0] / mc_std - 1
                print(
                    f"| {f} | {sig} | {mode} | {gap[-1, 0]:+.1%} | {gap[-1, 1]:+.1%} | {gap.abs().max():.1%} | "
                    f"{mc_rho[-1]:+.2f} / {out.rho[0, -1]:+.2f} |",
                    flush=True,
                )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=256, help="centre agents")
    ap.add_argument("--q", type=int, default=64, help="modes (queries) per agent")
    ap.add_argument("--t", type=int, default=80, help="future steps")
    ap.add_argument("--d", type=int, default=128, help="decoder width D of the reg-head MLP")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--no-loop", action="store_true", help="skip the (slow) per-step loop baseline")
    ap.add_argument("--formulations", default=",".join(FORMULATIONS))
    ap.add_argument("--modes", default=",".join(VARIANCE_MODES))
    ap.add_argument("--mc-gap", action="store_true", help="print the Monte Carlo gap table instead")
    ap.add_argument("--samples", type=int, default=100_000, help="Monte Carlo samples for --mc-gap")
    args = ap.parse_args()
    if args.mc_gap:
        mc_gap(args.samples)
        return

    device, dtype = torch.device(args.device), getattr(torch, args.dtype)
    rows, T = args.n * args.q, args.t
    g = torch.Generator().manual_seed(0)
    init = dict(
        vx0=(5.0 + 5.0 * torch.rand(rows, generator=g)).to(device, dtype),
        vy0=(0.5 * torch.randn(rows, generator=g)).to(device, dtype),
        heading0=torch.zeros(rows, device=device, dtype=dtype),
        length=(4.0 + torch.rand(rows, generator=g)).to(device, dtype),
    )
    feats = torch.randn(rows, args.d, generator=g).to(device, dtype)
    grad7 = torch.randn(rows, T, 7, generator=g).to(device, dtype)

    head7 = reg_head(args.d, T * 7, device, dtype)

    def direct():
        head7.zero_grad(set_to_none=True)
        out = head7(feats).view(rows, T, 7)
        (out * grad7).sum().backward()

    t_direct = timed(direct, args.repeats, device)
    threads = torch.get_num_threads()
    print(
        f"# kinematic rollouts, fwd+bwd, N*Q = {args.n}*{args.q} = {rows} rows, T = {T}, {args.dtype}, "
        f"{device}, {threads} threads, best of {args.repeats}"
    )
    print(f"# direct 7-channel reg head (MLP D={args.d} -> T*7, no kinematics): {t_direct:.1f} ms\n")
    print(
        "| formulation | mode | vectorised (ms) | per-step loop (ms) | loop / vectorised | head+kin (ms) | head 7ch (ms) | head+kin / head 7ch |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for formulation in args.formulations.split(","):
        for mode in args.modes.split(","):
            P = num_raw_channels(formulation, mode)
            raw = (0.5 * torch.randn(rows, T, P, generator=g)).to(device, dtype).requires_grad_()

            def vec():
                raw.grad = None
                out = decode_raw(formulation, mode, raw, init).to_mtr()
                (out * grad7).sum().backward()

            def loop():
                raw.grad = None
                mean, std, learned = decode_actions(formulation, mode, raw)
                out = rollout_stepwise(formulation, mean, std, init, variance=mode, learned=learned).to_mtr()
                (out * grad7).sum().backward()

            headP = reg_head(args.d, T * P, device, dtype)

            def head_kin():
                headP.zero_grad(set_to_none=True)
                r = headP(feats).view(rows, T, P)
                out = decode_raw(formulation, mode, r, init).to_mtr()
                (out * grad7).sum().backward()

            t_vec = timed(vec, args.repeats, device)
            t_loop = float("nan") if args.no_loop else timed(loop, max(1, args.repeats // 2), device)
            t_head = timed(head_kin, args.repeats, device)
            t_direct = timed(direct, args.repeats, device)
            loop_cols = "- | -" if args.no_loop else f"{t_loop:.1f} | {t_loop / t_vec:.1f}x"
            print(
                f"| {formulation} | {mode} | {t_vec:.1f} | {loop_cols} | "
                f"{t_head:.1f} | {t_direct:.1f} | {t_head / t_direct:.2f}x |",
                flush=True,
            )


if __name__ == "__main__":
    main()

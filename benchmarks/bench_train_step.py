"""Training iterations per second and peak memory of the portable MTR against upstream MTR with its real CUDA ops.

One batch (``make_random_batch``: 10 scenes x 8 centre agents, 128 agents, 768 polylines of 20 points: upstream's
per-GPU batch), the same initial weights for both models; each iteration is forward + loss + backward + gradient
clipping + AdamW, timed with the device synchronised, after ``--warmup`` iterations. Peak memory on CUDA:
``torch.cuda.max_memory_allocated`` over the timed iterations (on other devices: not measured).

- ``ours``: :class:`mtr_kinematic.backbone.MotionTransformer`, its kernels as configured (``auto``: the ``device``
  kernels on a GPU, the ``cpu`` ones on the CPU; ``$MTR_KINEMATIC_KERNELS`` or ``--kernels`` force a path);
- ``upstream``: upstream MTR's model from ``MTR_ROOT`` with its compiled ``knn_cuda`` / ``attention_cuda``
  extensions (build them in the work tree first: ``python setup.py build_ext --inplace``; ``scripts/gpu_checks.sh``
  does); only on a CUDA device, skipped with the reason otherwise.

``--full`` measures upstream's full MTR config (65.8M parameters) instead of the 2M one.

Examples::

    python benchmarks/bench_train_step.py --device cuda --json out.json
    MTR_ROOT=/path/to/built/MTR python benchmarks/bench_train_step.py --device cuda --full
    python benchmarks/bench_train_step.py --device cpu --kernels device --scenes 1 --objects 16 --polylines 32 --steps 2
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, Optional

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mtr_kinematic.backbone import MotionTransformer  # noqa: E402
from mtr_kinematic.backbone.kernels import set_kernels  # noqa: E402
from mtr_kinematic.config import load_config  # noqa: E402
from mtr_kinematic.testing import make_random_batch, write_random_intention_points  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
from bench_device_path import FULL_OVERRIDES  # noqa: E402


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_steps(model: torch.nn.Module, batch: dict, device: torch.device, steps: int, warmup: int) -> Dict[str, Any]:
    """Seconds per training iteration (best and median of ``steps``) and the peak memory of those iterations."""
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.01)
    model.train()

    def step() -> float:
        opt.zero_grad(set_to_none=True)
        loss, _, _ = model(copy.copy(batch))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1000.0)
        opt.step()
        return float(loss.detach())

    for _ in range(warmup):
        step()
    _sync(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times, losses = [], []
    for _ in range(steps):
        _sync(device)
        t = time.perf_counter()
        losses.append(step())
        _sync(device)
        times.append(time.perf_counter() - t)
    peak = torch.cuda.max_memory_allocated(device) if device.type == "cuda" else None
    return {
        "best_s": min(times),
        "median_s": statistics.median(times),
        "it_per_s": 1.0 / statistics.median(times),
        "peak_bytes": peak,
        "finite": all(map(lambda v: v == v and abs(v) != float("inf"), losses)),
    }


def upstream_compiled(
    stack: contextlib.ExitStack, cfg: Any, points: str, like: MotionTransformer, device: torch.device
):
    """``(model, note)``: upstream's model with its compiled ops and ``like``'s weights (kept importable by
    ``stack``), or ``(None, the reason it is not measured)``."""
    root = os.environ.get("MTR_ROOT")
    if device.type != "cuda":
        return None, "upstream's compiled ops run on CUDA only"
    if not root:
        return None, "MTR_ROOT is not set"
    from mtr_kinematic.testing.upstream import import_upstream_mtr

    up = stack.enter_context(import_upstream_mtr(root, points, ops="compiled"))
    try:
        model = up.MotionTransformer(config=copy.deepcopy(cfg))
    except ImportError as err:
        return (
            None,
            f"upstream's CUDA extensions are not built in {root} ({err}); run python setup.py build_ext --inplace there",
        )
    model.load_state_dict(like.state_dict(), strict=True)
    return model.to(device), f"upstream MTR at {root} with its compiled CUDA ops"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(REPO / "cfgs/waymo/_base_/mtr_2m.yaml"))
    ap.add_argument("--full", action="store_true", help="upstream's full MTR config (65.8M parameters)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument(
        "--kernels",
        default=None,
        help="force our model's kernel path (auto, cpu, device, reference; default: MODEL.KERNELS, or "
        "$MTR_KINEMATIC_KERNELS when set)",
    )
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--centers", type=int, default=8)
    ap.add_argument("--objects", type=int, default=128)
    ap.add_argument("--polylines", type=int, default=768)
    ap.add_argument("--points", type=int, default=20)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--no-upstream", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit("--device cuda requested but CUDA is not available")

    cfg = copy.deepcopy(load_config(args.config).MODEL)
    if args.full:
        for section, values in FULL_OVERRIDES.items():
            cfg[section].update(values)
    dec = cfg.MOTION_DECODER
    points = str(
        write_random_intention_points(
            Path(tempfile.mkdtemp(prefix="bench_train_step_")) / "ip.pkl",
            object_types=dec.OBJECT_TYPE,
            x_range=(-10, 120),
            y_range=(-40, 40),
        )
    )
    dec.INTENTION_POINTS_FILE = points
    batch = make_random_batch(
        num_scenes=args.scenes,
        centers_per_scene=args.centers,
        num_objects=args.objects,
        num_polylines=args.polylines,
        num_points=args.points,
        pad_scenes=False,
        seed=0,
    )
    torch.manual_seed(0)
    ours = MotionTransformer(copy.deepcopy(cfg))
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"{torch.get_num_threads()} CPU threads"
    n_params = sum(p.numel() for p in ours.parameters())
    print(f"device  {device} ({name}); torch {torch.__version__}")
    print(
        f"config  {'upstream full MTR' if args.full else args.config} ({n_params:,} parameters); batch "
        f"{args.scenes} scenes x {args.centers} centres, {args.objects} agents, {args.polylines} polylines"
    )
    results: Dict[str, Optional[Dict[str, Any]]] = {}
    model = copy.deepcopy(ours).to(device)
    if args.kernels:
        set_kernels(model, args.kernels)
    label = f"ours ({model.kernels})"
    results[label] = time_steps(model, batch, device, args.steps, args.warmup)
    note = "skipped (--no-upstream)"
    if not args.no_upstream:
        with contextlib.ExitStack() as stack:
            theirs, note = upstream_compiled(stack, cfg, points, ours, device)
            if theirs is not None:
                results["upstream"] = time_steps(theirs, batch, device, args.steps, args.warmup)
    if "upstream" not in results:
        print(f"upstream: not measured: {note}")
    print(f"{'model':16s} {'it/s':>8s} {'best s':>8s} {'median s':>9s} {'peak memory':>12s}")
    for key, r in results.items():
        peak = f"{r['peak_bytes'] / 2**30:9.2f} GiB" if r["peak_bytes"] is not None else f"{'-':>12s}"
        print(
            f"{key:16s} {r['it_per_s']:8.2f} {r['best_s']:8.3f} {r['median_s']:9.3f} {peak}"
            + ("" if r["finite"] else "  (non-finite loss!)")
        )
    if "upstream" in results:
        a, b = results[label], results["upstream"]
        print(
            f"ours / upstream: {a['it_per_s'] / b['it_per_s']:.2f}x the iterations per second"
            + (
                f", {a['peak_bytes'] / b['peak_bytes']:.2f}x the peak memory"
                if a["peak_bytes"] and b["peak_bytes"]
                else ""
            )
        )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "device": str(device),
                    "device_name": name,
                    "full": args.full,
                    "parameters": n_params,
                    "upstream_note": note,
                    "results": results,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()

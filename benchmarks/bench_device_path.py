"""What a GPU would launch and wait for: ops, host synchronisations and live tensors of the ``device`` kernel path.

Measured on the CPU (no GPU needed): a training step (forward + loss + backward) and an eval forward of the portable
MTR with the ``device`` kernels forced (``set_kernels(model, 'device')`` on CPU tensors), and, with ``MTR_ROOT`` set,
the same for upstream MTR's model with its two compiled ops replaced by stand-ins that count as the CUDA
extension's launches: per call one kernel plus the ``zero_`` of each buffer upstream's Python wrapper allocates (kNN
and the attention forwards: 2 ops, the attention backwards: 3). Per step:

- ``compute``: compute ops dispatched (``DispatchCounter`` of ``benchmarks/dispatch_count.py``): on a GPU each is
  about one kernel launch; ``views`` (no kernel) and ``allocs`` (``empty*``) apart;
- ``syncs``: host-device synchronisations: ``_local_scalar_dense`` (``.item()``, ``bool(t)``), ``nonzero``,
  boolean-mask indexing (an implicit nonzero), other data-dependent shapes, device-to-host copies and ``tolist`` /
  ``numpy`` reads; the breakdown is printed;
- ``live peak``: the peak of the live tensors during the step (torch's memory profiler, ``torch.profiler`` with
  ``profile_memory``: its memory timeline), ``--memory`` only (slow). A batch whose tensors do not fit this machine's
  memory (the full config at 10 scenes needs about 24 GiB of CPU memory) is measured with ``--memory-fit 1,2,4``:
  the peak of our model's training step at those scene counts, a least-squares line through them (every tensor of a
  step is proportional to the batch's centre rows, plus the gradients), its value at ``--scenes`` and the largest
  residual of the measured points. On the CPU the ``device`` path's dropout keeps float masks, 4 bytes an entry
  (CUDA's ``native_dropout`` keeps 1-byte masks), so the CPU figure is an upper bound of the GPU's.

The op and sync counts do not depend on the tensor sizes (no data-dependent loops on the device path; upstream's
``get_batch_offsets`` loops over the batch's samples), so ``--full`` (upstream's full MTR config, 65.8M parameters)
counts at the same 10 scenes with ``--objects`` / ``--polylines`` as given; memory is measured at the sizes given.

Targets (issue 25): compute ops per training step <= 1.5x upstream's, synchronisations <= upstream's; live-tensor
peak of the full config at 10 scenes <= 40 GiB.

Examples::

    python benchmarks/bench_device_path.py                         # 2M config, 10 scenes, ours (+ upstream with MTR_ROOT)
    MTR_ROOT=/path/to/MTR python benchmarks/bench_device_path.py --memory
    python benchmarks/bench_device_path.py --full --objects 16 --polylines 64       # counts (size-independent)
    python benchmarks/bench_device_path.py --full --no-counts --memory-fit 1,2,4   # memory at 10 scenes, fitted
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Dict, Optional

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mtr_kinematic.backbone import MotionTransformer  # noqa: E402
from mtr_kinematic.backbone.kernels import set_kernels  # noqa: E402
from mtr_kinematic.config import load_config  # noqa: E402
from mtr_kinematic.testing import make_random_batch, write_random_intention_points  # noqa: E402

sys.path.insert(0, str(REPO / "benchmarks"))
from dispatch_count import DispatchCounter  # noqa: E402

#: Upstream MTR's full model (tools/cfgs/waymo/mtr+100_percent_data.yaml) over our 2M config.
FULL_OVERRIDES: Dict[str, Dict[str, Any]] = {
    "CONTEXT_ENCODER": {"D_MODEL": 256, "NUM_ATTN_LAYERS": 6, "NUM_ATTN_HEAD": 8, "NUM_CHANNEL_IN_MLP_AGENT": 256},
    "MOTION_DECODER": {"D_MODEL": 512, "NUM_DECODER_LAYERS": 6, "NUM_ATTN_HEAD": 8, "MAP_D_MODEL": 256},
}
TARGET_OPS_RATIO = 1.5
TARGET_FULL_PEAK_GIB = 40.0


# ----------------------------------------------------------------------------- upstream's compiled ops, counted
class _Counting:
    counter: Optional[DispatchCounter] = None


def _counted(name: str, compute: int, allocations: int):
    counter = _Counting.counter
    return counter.as_ops(name, compute=compute, allocations=allocations) if counter else contextlib.nullcontext()


def _absolute_rows(key_batch_cnt, index_pair_batch, index_pair):
    counts = key_batch_cnt.long()
    starts = counts.cumsum(0) - counts
    valid = index_pair.long() >= 0
    rows = starts[index_pair_batch.long()][:, None] + index_pair.long().clamp_min(0)
    return rows, valid


class _UpstreamWeights(torch.autograd.Function):
    """``attention_weight_computation``: ``(Q, L, H)`` logits, one listed key at a time (no ``(Q, L, H, D)`` temporary,
    as the CUDA kernel)."""

    @staticmethod
    def forward(ctx, query_batch_cnt, key_batch_cnt, index_pair_batch, index_pair, q, k):
        with _counted("attention_weight_computation (CUDA op)", 2, 1), torch.no_grad():
            rows, valid = _absolute_rows(key_batch_cnt, index_pair_batch, index_pair)
            out = q.new_zeros(index_pair.shape[0], index_pair.shape[1], q.shape[1])
            for l in range(index_pair.shape[1]):
                out[:, l] = (q * k[rows[:, l]]).sum(-1) * valid[:, l, None]
        ctx.save_for_backward(rows, valid, q, k)
        return out

    @staticmethod
    def backward(ctx, grad):
        rows, valid, q, k = ctx.saved_tensors
        with _counted("attention_weight_computation backward (CUDA op)", 3, 2), torch.no_grad():
            gq, gk = torch.zeros_like(q), torch.zeros_like(k)
            for l in range(rows.shape[1]):
                g = (grad[:, l] * valid[:, l, None])[..., None]  # (Q, H, 1)
                gq += g * k[rows[:, l]]
                gk.index_add_(0, rows[:, l], g * q)
        return None, None, None, None, gq, gk


class _UpstreamValues(torch.autograd.Function):
    """``attention_value_computation``: ``(Q, H, Dv)`` weighted sums, one listed value at a time."""

    @staticmethod
    def forward(ctx, query_batch_cnt, key_batch_cnt, index_pair_batch, index_pair, w, v):
        with _counted("attention_value_computation (CUDA op)", 2, 1), torch.no_grad():
            rows, valid = _absolute_rows(key_batch_cnt, index_pair_batch, index_pair)
            out = v.new_zeros(index_pair.shape[0], v.shape[1], v.shape[2])
            for l in range(index_pair.shape[1]):
                out += (w[:, l] * valid[:, l, None])[..., None] * v[rows[:, l]]
        ctx.save_for_backward(rows, valid, w, v)
        return out

    @staticmethod
    def backward(ctx, grad):
        rows, valid, w, v = ctx.saved_tensors
        with _counted("attention_value_computation backward (CUDA op)", 3, 2), torch.no_grad():
            gw, gv = torch.zeros_like(w), torch.zeros_like(v)
            for l in range(rows.shape[1]):
                gw[:, l] = (grad * v[rows[:, l]]).sum(-1) * valid[:, l, None]
                gv.index_add_(0, rows[:, l], (w[:, l] * valid[:, l, None])[..., None] * grad)
        return None, None, None, None, gw, gv


def _upstream_knn(xyz, query_xyz, batch_idxs, query_batch_offsets, k):
    """``knn_batch_mlogk``: per sample, the k nearest candidates (int32, local indices, -1 padded)."""
    with _counted("knn_batch_mlogk (CUDA op)", 2, 1), torch.no_grad():
        out = torch.full((xyz.shape[0], k), -1, dtype=torch.int32)
        offsets = query_batch_offsets.long().tolist()
        order = torch.argsort(batch_idxs.long(), stable=True)
        counts = torch.bincount(batch_idxs.long(), minlength=len(offsets) - 1).tolist()
        start = 0
        for b in range(len(offsets) - 1):
            rows = order[start : start + counts[b]]
            start += counts[b]
            cand = query_xyz[offsets[b] : offsets[b + 1]]
            if rows.numel() == 0 or cand.shape[0] == 0:
                continue
            d = ((xyz[rows][:, None, :] - cand[None]) ** 2).sum(-1)
            kk = min(k, cand.shape[0])
            out[rows, :kk] = d.topk(kk, dim=1, largest=False).indices.int()
    return out


@contextlib.contextmanager
def upstream_model(cfg: Any, points: str, like: MotionTransformer):
    """Upstream's ``MotionTransformer`` (``MTR_ROOT``) on the CPU with the counted stand-ins, ``like``'s weights."""
    from mtr_kinematic.testing.upstream import import_upstream_mtr

    with import_upstream_mtr(os.environ["MTR_ROOT"], points) as up:
        import importlib

        knn_utils = importlib.import_module("mtr.ops.knn.knn_utils")
        attention_v2 = importlib.import_module("mtr.ops.attention.attention_utils_v2")
        saved = [
            (knn_utils, "knn_batch_mlogk"),
            (attention_v2, "attention_weight_computation"),
            (attention_v2, "attention_value_computation"),
        ]
        old = [getattr(m, a) for m, a in saved]
        knn_utils.knn_batch_mlogk = _upstream_knn
        attention_v2.attention_weight_computation = _UpstreamWeights.apply
        attention_v2.attention_value_computation = _UpstreamValues.apply
        try:
            model = up.MotionTransformer(config=copy.deepcopy(cfg))
            model.load_state_dict(like.state_dict(), strict=True)
            yield model
        finally:
            for (m, a), fn in zip(saved, old):
                setattr(m, a, fn)


# ----------------------------------------------------------------------------- measurements
def _step(model: torch.nn.Module, batch: dict, mode: str) -> None:
    if mode == "train":
        model.train()
        model.zero_grad(set_to_none=True)
        loss, _, _ = model(copy.copy(batch))
        loss.backward()
    else:
        model.eval()
        with torch.no_grad():
            model(copy.copy(batch))


def count(model: torch.nn.Module, batch: dict, mode: str) -> Dict[str, Any]:
    """Op and sync counts of one step (after a warm-up step)."""
    _step(model, batch, mode)
    counter = DispatchCounter()
    _Counting.counter = counter
    t = time.perf_counter()
    try:
        with counter:
            _step(model, batch, mode)
    finally:
        _Counting.counter = None
    out = counter.summary()
    out["seconds"] = time.perf_counter() - t
    return out


def live_peak(model: torch.nn.Module, batch: dict, mode: str) -> float:
    """Peak bytes of live tensors during one step, from torch.profiler's memory timeline."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True, record_shapes=True, with_stack=True) as prof:
        _step(model, batch, mode)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "memory.json"
        prof.export_memory_timeline(str(path), device="cpu")
        _, sizes = json.loads(path.read_text())
    return float(max(sum(s) for s in sizes)) if sizes else 0.0


def memory_fit(model: torch.nn.Module, args: argparse.Namespace, scene_counts) -> Dict[str, Any]:
    """Our training step's live-tensor peak at each scene count, and the least-squares line's value at
    ``args.scenes``."""
    peaks = []
    for scenes in scene_counts:
        batch = make_random_batch(
            num_scenes=scenes,
            centers_per_scene=args.centers,
            num_objects=args.objects,
            num_polylines=args.polylines,
            num_points=args.points,
            pad_scenes=False,
            seed=0,
        )
        _step(model, batch, "train")
        peaks.append(live_peak(model, batch, "train"))
        print(f"memory fit   {scenes:3d} scenes: live-tensor peak {peaks[-1] / 2**30:.3f} GiB", flush=True)
    n = len(peaks)
    mx, my = sum(scene_counts) / n, sum(peaks) / n
    sxx = sum((x - mx) ** 2 for x in scene_counts)
    slope = sum((x - mx) * (y - my) for x, y in zip(scene_counts, peaks)) / sxx if sxx else 0.0
    intercept = my - slope * mx
    residual = max(abs(y - (intercept + slope * x)) / y for x, y in zip(scene_counts, peaks))
    at = intercept + slope * args.scenes
    print(
        f"memory fit   {slope / 2**30:.3f} GiB per scene + {intercept / 2**30:.3f} GiB; at {args.scenes} scenes "
        f"{at / 2**30:.2f} GiB (largest residual of the measured points {residual:.1%})"
    )
    return {
        "scenes": list(scene_counts),
        "peak_bytes": peaks,
        "slope_bytes_per_scene": slope,
        "intercept_bytes": intercept,
        "max_relative_residual": residual,
        "at_scenes_bytes": at,
    }


def _syncs_text(c: Dict[str, Any]) -> str:
    reasons = c["syncs_by_reason"]
    return ", ".join(f"{k.replace('aten::', '')} {v}" for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])) or "-"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(REPO / "cfgs/waymo/_base_/mtr_2m.yaml"), help="YAML with a MODEL section")
    ap.add_argument(
        "--full", action="store_true", help="upstream's full MTR model (65.8M parameters) instead of the 2M"
    )
    ap.add_argument("--scenes", type=int, default=10, help="scenes per step (10: upstream's per-GPU batch)")
    ap.add_argument("--centers", type=int, default=8, help="centre agents per scene")
    ap.add_argument("--objects", type=int, default=128)
    ap.add_argument("--polylines", type=int, default=768)
    ap.add_argument("--points", type=int, default=20)
    ap.add_argument("--modes", default="train,eval", help="comma-separated: train (forward + loss + backward), eval")
    ap.add_argument(
        "--kernels", default="device", help="kernel path of our model (device; cpu or reference to compare)"
    )
    ap.add_argument("--memory", action="store_true", help="also the live-tensor peak (torch.profiler; slow)")
    ap.add_argument(
        "--memory-fit",
        default=None,
        metavar="S1,S2,...",
        help="our training step's live-tensor peak at these scene counts, extrapolated to --scenes",
    )
    ap.add_argument("--no-upstream", action="store_true", help="skip upstream even with MTR_ROOT set")
    ap.add_argument("--no-counts", action="store_true", help="skip the op counts (e.g. only --memory-fit)")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    ap.add_argument("--json", default=None, help="write every figure to this JSON file")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.kernels == "cpu":
        torch.set_num_threads(1)  # the counter sees the thread it runs on: the cpu kernels' blocks must run there
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not modes or any(m not in ("train", "eval") for m in modes):
        sys.exit(f"--modes: a comma-separated subset of train, eval; got {args.modes!r}")

    cfg = copy.deepcopy(load_config(args.config).MODEL)
    if args.full:
        for section, values in FULL_OVERRIDES.items():
            cfg[section].update(values)
    dec = cfg.MOTION_DECODER
    tmp = Path(tempfile.mkdtemp(prefix="bench_device_path_"))
    points = str(
        write_random_intention_points(
            tmp / "intention_points.pkl", object_types=dec.OBJECT_TYPE, x_range=(-10, 120), y_range=(-40, 40)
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
    ours = set_kernels(MotionTransformer(copy.deepcopy(cfg)), args.kernels)
    n_params = sum(p.numel() for p in ours.parameters())
    rows = len(batch["input_dict"]["center_objects_type"])
    print(f"config     {'upstream full MTR' if args.full else args.config} ({n_params:,} parameters)")
    print(
        f"batch      {args.scenes} scenes x {args.centers} centres = {rows} rows, {args.objects} agents, "
        f"{args.polylines} polylines x {args.points} points; torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads"
    )

    results: Dict[str, Dict[str, Any]] = {}

    def measure(name: str, model: torch.nn.Module, wrap: Callable[[], contextlib.AbstractContextManager]) -> None:
        for mode in modes:
            with wrap():
                c = count(model, batch, mode)
                if args.memory:
                    c["live_peak_bytes"] = live_peak(model, batch, mode)
            results[f"{name} {mode}"] = c
            peak = f"{c['live_peak_bytes'] / 2**30:8.2f} GiB" if "live_peak_bytes" in c else f"{'-':>12s}"
            print(
                f"{name:18s} {mode:5s} {c['compute']:8d} {c['views']:7d} {c['allocations']:7d} {c['syncs']:6d} "
                f"{peak}  {c['seconds']:6.1f} s  syncs: {_syncs_text(c)}",
                flush=True,
            )

    if not args.no_counts:
        print(
            f"{'model':18s} {'step':5s} {'compute':>8s} {'views':>7s} {'allocs':>7s} {'syncs':>6s} {'live peak':>12s}  "
            f"{'time':>8s}"
        )
        measure(f"ours ({args.kernels})", ours, contextlib.nullcontext)
        if os.environ.get("MTR_ROOT") and not args.no_upstream:
            with upstream_model(cfg, points, ours) as theirs:
                measure("upstream", theirs, contextlib.nullcontext)
        else:
            print("upstream   skipped (set MTR_ROOT to an upstream MTR work tree)")

    for mode in modes:
        a, b = results.get(f"ours ({args.kernels}) {mode}"), results.get(f"upstream {mode}")
        if a and b:
            ratio = a["compute"] / max(1, b["compute"])
            line = f"{mode:5s} ours / upstream: compute ops {ratio:.2f}x, syncs {a['syncs']} vs {b['syncs']}"
            if mode == "train":
                ok = ratio <= TARGET_OPS_RATIO and a["syncs"] <= b["syncs"]
                line += f"  (targets: <= {TARGET_OPS_RATIO}x and <= upstream's: {'met' if ok else 'NOT met'})"
            print(line)
    fit = None
    if args.memory_fit:
        fit = memory_fit(ours, args, [int(v) for v in args.memory_fit.split(",") if v.strip()])
        results[f"ours ({args.kernels}) train memory fit"] = fit
    if args.full:
        peak = fit["at_scenes_bytes"] if fit else results.get(f"ours ({args.kernels}) train", {}).get("live_peak_bytes")
        if peak is not None:
            how = f"extrapolated from {fit['scenes']} scenes" if fit else "measured"
            print(
                f"full config training step live-tensor peak at {args.scenes} scenes: {peak / 2**30:.2f} GiB ({how}; "
                f"target <= {TARGET_FULL_PEAK_GIB:.0f} GiB: {'met' if peak / 2**30 <= TARGET_FULL_PEAK_GIB else 'NOT met'})"
            )
    for name, c in results.items():
        if "top_compute_ops" not in c:
            continue
        print(
            f"top compute ops, {name}: "
            + ", ".join(f"{k.replace('aten::', '')} {v}" for k, v in list(c["top_compute_ops"].items())[:10])
        )
    if args.json:
        Path(args.json).write_text(
            json.dumps({"args": vars(args), "parameters": n_params, "rows": rows, "results": results}, indent=2)
        )
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

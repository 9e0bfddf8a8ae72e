"""Training-step time and peak memory of the portable MTR backbone (default: the 2M config).

A batch of ``--scenes`` random scenes (``make_random_batch``: ``--centers`` centre agents per scene,
``--objects`` agents, ``--polylines`` map polylines of ``--points`` points, 11 past / 80 future steps) is
built once; then ``--warmup`` + ``--steps`` training steps (forward, loss, backward, AdamW step) and as
many eval forwards (``torch.no_grad``) are timed. Printed: median and min seconds per step, and peak
memory:

- CPU: peak resident set size of the process during the timed steps minus the RSS just before them
  (``resource.getrusage(RUSAGE_SELF).ru_maxrss`` after the steps, minus ``/proc/self/statm`` before),
  i.e. the extra memory a step needs on top of the model, optimizer state and batch; also the absolute
  peak RSS. No tracemalloc (it does not see PyTorch's allocator).
- CUDA: ``torch.cuda.max_memory_allocated`` during the steps (after ``reset_peak_memory_stats``), and
  the memory allocated before them.

Examples::

    python benchmarks/bench_backbone.py                       # CPU, 2M config, 4 scenes x 8 centres
    python benchmarks/bench_backbone.py --device cuda --steps 10
    python benchmarks/bench_backbone.py --config cfgs/waymo/mtr_base_100pct.yaml --threads 2
"""
from __future__ import annotations

import argparse
import copy
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mtr_kinematic.backbone import MotionTransformer  # noqa: E402
from mtr_kinematic.config import load_config, resolve_path  # noqa: E402
from mtr_kinematic.testing import make_random_batch, write_random_intention_points  # noqa: E402


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _maxrss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux reports KiB


def _intention_points(path_in_cfg: str, object_types) -> tuple[str, str]:
    """The config's intention-point file, or a synthetic one (same structure) when it is absent."""
    path = resolve_path(path_in_cfg)
    if path.is_file():
        return str(path), f"{path}"
    tmp = write_random_intention_points(Path(tempfile.mkdtemp()) / "synthetic_intention_points.pkl",
                                        object_types=object_types, x_range=(-10, 120), y_range=(-40, 40))
    return str(tmp), f"synthetic (config's {path} is absent)"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(REPO / "cfgs/waymo/_base_/mtr_2m.yaml"), help="YAML with a MODEL section")
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--centers", type=int, default=8, help="centre agents per scene")
    ap.add_argument("--objects", type=int, default=128)
    ap.add_argument("--polylines", type=int, default=768)
    ap.add_argument("--points", type=int, default=20)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--no-eval", action="store_true", help="skip the eval-forward timing")
    args = ap.parse_args()

    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit("--device cuda requested but CUDA is not available")
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = copy.deepcopy(load_config(args.config).MODEL)
    dec = cfg.MOTION_DECODER
    dec.INTENTION_POINTS_FILE, points_note = _intention_points(dec.INTENTION_POINTS_FILE, dec.OBJECT_TYPE)

    t0 = time.perf_counter()
    batch = make_random_batch(
        num_scenes=args.scenes, centers_per_scene=args.centers, num_objects=args.objects,
        num_polylines=args.polylines, num_points=args.points, pad_scenes=False, seed=0,
    )
    t_batch = time.perf_counter() - t0
    torch.manual_seed(0)
    model = MotionTransformer(cfg).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.01)
    n_params = sum(p.numel() for p in model.parameters())
    n_center = len(batch["input_dict"]["center_objects_type"])

    print(f"config       {args.config}  ({n_params:,} parameters)")
    print(f"intention    {points_note}")
    print(f"device       {device}" + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else
                                      f" ({torch.get_num_threads()} threads, {os.cpu_count()} cores visible)"))
    print(f"batch        {args.scenes} scenes x {args.centers} centres = {n_center} rows, {args.objects} agents, "
          f"{args.polylines} polylines x {args.points} points (built in {t_batch:.1f} s)")
    print(f"torch        {torch.__version__}")

    def train_step() -> float:
        opt.zero_grad(set_to_none=True)
        loss, _, _ = model(copy.copy(batch))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1000.0)
        opt.step()
        return loss.item()

    model.train()
    for _ in range(args.warmup):
        train_step()
    _sync(device)
    rss_before = _rss_bytes()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        alloc_before = torch.cuda.memory_allocated(device)
    times = []
    for _ in range(args.steps):
        t = time.perf_counter()
        train_step()
        _sync(device)
        times.append(time.perf_counter() - t)
    print(f"train step   median {statistics.median(times):.3f} s, min {min(times):.3f} s over {len(times)} steps "
          f"(+{args.warmup} warm-up); {n_center / statistics.median(times):.1f} centre agents / s")
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated(device)
        print(f"cuda memory  peak allocated {peak / 2**20:.0f} MiB during the steps "
              f"(of which {alloc_before / 2**20:.0f} MiB model + optimizer + batch before them)")
    else:
        peak = _maxrss_bytes()
        print(f"cpu memory   peak RSS {peak / 2**20:.0f} MiB; {max(0, peak - rss_before) / 2**20:.0f} MiB above the "
              f"{rss_before / 2**20:.0f} MiB resident before the timed steps (getrusage ru_maxrss - /proc statm)")

    if not args.no_eval:
        model.eval()
        eval_times = []
        with torch.no_grad():
            for i in range(args.warmup + args.steps):
                t = time.perf_counter()
                out = model(copy.copy(batch))
                _sync(device)
                if i >= args.warmup:
                    eval_times.append(time.perf_counter() - t)
        print(f"eval forward median {statistics.median(eval_times):.3f} s; pred_trajs {tuple(out['pred_trajs'].shape)}")


if __name__ == "__main__":
    main()

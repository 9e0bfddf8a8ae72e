"""Where one training step (or eval forward) of the portable MTR spends its CPU time and memory.

Same batch and config as ``bench_backbone.py`` (4 scenes x 8 centre agents, 128 agents, 768 polylines x
20 points, 2M config). Prints the ``torch.profiler`` ops by self CPU time (``--rows``; ``--shapes`` groups
them by input shape), then, with ``--memory``, the peak of the live tensors during one step from the
profiler's memory timeline and the process's resident set before the step. Numbers are for one step
after one warm-up step.

Examples::

    python benchmarks/profile_step.py --threads 2                  # training step, top 30 ops
    python benchmarks/profile_step.py --threads 2 --eval --shapes  # eval forward, by input shape
    python benchmarks/profile_step.py --threads 2 --memory         # + live-tensor peak
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mtr_kinematic.backbone import MotionTransformer  # noqa: E402
from mtr_kinematic.config import load_config  # noqa: E402
from mtr_kinematic.testing import make_random_batch, write_random_intention_points  # noqa: E402


def _rss_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    return 0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(REPO / "cfgs/waymo/_base_/mtr_2m.yaml"))
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--eval", action="store_true", help="profile the eval forward instead of a training step")
    ap.add_argument("--rows", type=int, default=30)
    ap.add_argument("--shapes", action="store_true", help="group ops by input shape")
    ap.add_argument("--memory", action="store_true", help="also the live-tensor peak of one step")
    ap.add_argument(
        "--tune-allocator",
        dest="tune_allocator",
        action="store_true",
        default=True,
        help="acceleration.tune_cpu_allocator() first, as the CPU tools do (the default)",
    )
    ap.add_argument(
        "--no-tune-allocator", dest="tune_allocator", action="store_false", help="leave glibc's allocator as it is"
    )
    args = ap.parse_args()
    if args.tune_allocator:
        from mtr_kinematic.backbone.acceleration import tune_cpu_allocator

        tune_cpu_allocator()
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = copy.deepcopy(load_config(args.config).MODEL)
    dec = cfg.MOTION_DECODER
    tmp = Path(tempfile.mkdtemp(prefix="profile_step_"))
    dec.INTENTION_POINTS_FILE = str(
        write_random_intention_points(
            tmp / "intention_points.pkl", object_types=dec.OBJECT_TYPE, x_range=(-10, 120), y_range=(-40, 40)
        )
    )
    batch = make_random_batch(
        num_scenes=4, centers_per_scene=8, num_objects=128, num_polylines=768, num_points=20, pad_scenes=False, seed=0
    )
    torch.manual_seed(0)
    model = MotionTransformer(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def train_step() -> None:
        model.train()
        opt.zero_grad(set_to_none=True)
        loss, _, _ = model(copy.copy(batch))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1000.0)
        opt.step()

    def eval_forward() -> None:
        model.eval()
        with torch.no_grad():
            model(copy.copy(batch))

    fn = eval_forward if args.eval else train_step
    fn()  # warm-up
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], record_shapes=args.shapes) as prof:
        fn()
    events = sorted(prof.key_averages(group_by_input_shape=args.shapes), key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in events) / 1e6
    print(
        f"{'eval forward' if args.eval else 'training step'}: {total:.3f} s of self CPU time over "
        f"{torch.get_num_threads()} threads"
    )
    for e in events[: args.rows]:
        shapes = f"  {str(e.input_shapes)[:100]}" if args.shapes else ""
        print(f"{e.self_cpu_time_total / 1e3:9.1f} ms {e.count:6d}  {e.key[:48]:48s}{shapes}")
    if args.memory:
        rss = _rss_bytes()
        with profile(
            activities=[ProfilerActivity.CPU], profile_memory=True, record_shapes=True, with_stack=True
        ) as mem:
            fn()
        path = tmp / "memory.json"
        mem.export_memory_timeline(str(path), device="cpu")
        times, sizes = json.load(open(path))
        live = [sum(s) for s in sizes]
        peak = max(range(len(live)), key=live.__getitem__)
        print(
            f"memory: live tensors peak at {live[peak] / 2**30:.2f} GiB ({(times[peak] - times[0]) / 1e6:.1f} s "
            f"into the profiled step); resident set before the step {rss / 2**30:.2f} GiB"
        )
        from torch.profiler._memory_profiler import _CATEGORY_TO_INDEX  # the timeline's columns

        names = [getattr(c, "name", "unknown").lower() for c in sorted(_CATEGORY_TO_INDEX, key=_CATEGORY_TO_INDEX.get)]
        parts = ", ".join(f"{n} {b / 2**30:.2f}" for n, b in zip(names, sizes[peak]) if b >= 2**24)
        print(f"        at the peak (GiB): {parts}")


if __name__ == "__main__":
    main()

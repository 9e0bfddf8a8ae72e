"""Training-step time of every kinematic head against the MTR baseline (2M config, CPU by default).

    python benchmarks/bench_heads.py [--device cpu|cuda] [--scenes 4] [--repeats 5] [--threads N]

Builds each of the seven paper methods from cfgs/waymo/*_100pct.yaml (random intention points, random
but well-formed batches of realistic size from mtr_kinematic.testing), times forward + backward +
optimizer step with the methods interleaved round by round, and prints the median time and the ratio to
mtr_base. Figures only, no assertions.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from mtr_kinematic.backbone import MotionTransformer
from mtr_kinematic.config import load_config
from mtr_kinematic.testing import make_random_batch, write_random_intention_points

REPO = Path(__file__).resolve().parents[1]
METHODS = ("base", "dkm_uniform", "dkm_learnable", "f1", "f2", "f3", "f4")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def build(method: str, ip_file: Path, device: torch.device):
    cfg = load_config(REPO / "cfgs" / "waymo" / f"mtr_{method}_100pct.yaml")
    cfg.MODEL.MOTION_DECODER.INTENTION_POINTS_FILE = str(ip_file)
    torch.manual_seed(0)
    model = MotionTransformer(cfg.MODEL).to(device).train()
    return model, torch.optim.AdamW(model.parameters(), lr=1e-4)


def step_time(model, opt, batch: dict, device: torch.device) -> float:
    """One training step (zero_grad, forward, backward, AdamW step), seconds."""
    _sync(device)
    t0 = time.perf_counter()
    opt.zero_grad(set_to_none=True)
    loss, _, _ = model(batch)
    loss.backward()
    opt.step()
    _sync(device)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--centers", type=int, default=8, help="centre agents per scene")
    ap.add_argument("--objects", type=int, default=128)
    ap.add_argument("--polylines", type=int, default=768)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    batch = make_random_batch(
        num_scenes=args.scenes,
        centers_per_scene=(args.centers,) * args.scenes,
        num_objects=args.objects,
        num_polylines=args.polylines,
        seed=0,
    )
    with tempfile.TemporaryDirectory() as tmp:
        ip = write_random_intention_points(Path(tmp) / "cluster_64_center_dict.pkl")
        models = {m: build(m, ip, device) for m in METHODS}
        times: dict[str, list[float]] = {m: [] for m in METHODS}
        # interleave the methods in every round, so drifting machine load hits all of them alike
        for r in range(args.warmup + args.repeats):
            for m in METHODS:
                t = step_time(*models[m], batch, device)
                if r >= args.warmup:
                    times[m].append(t)
        results = {m: statistics.median(v) for m, v in times.items()}
    base = results["base"]
    print(
        f"training step, 2M config, {args.scenes} scenes x {args.centers} centres, {args.objects} agents, "
        f"{args.polylines} polylines, device={device}, threads={torch.get_num_threads()}, median of {args.repeats}"
    )
    print("| method | step time (s) | ratio to mtr_base |")
    print("|---|---|---|")
    for m, t in results.items():
        print(f"| mtr_{m} | {t:.3f} | {t / base:.3f} |")


if __name__ == "__main__":
    main()

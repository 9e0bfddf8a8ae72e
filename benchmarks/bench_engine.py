"""Engine throughput: tools/train.py's loop on a synthetic set against bare model steps on the same batches.

    python benchmarks/bench_engine.py [--scenes 24] [--batch 4] [--iters 6] [--preset womd] [--threads 2]

Prints, for ``--workers 0`` and ``--workers 2``: iterations per second of ``train_main`` (the whole
engine: loader, LR schedule, per-iteration seeding, clipping, tensorboard, progress bar), the time each
iteration waited for its batch, and the engine's overhead over a bare loop (``zero_grad``, forward,
backward, clip, ``step``) on the same model and the same pre-collated batches. The first iteration of
each run (warm-up) is left out. Targets: no data wait with 2 workers; engine overhead under 5 %.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenes", type=int, default=24, help="training scenes (default 24)")
    p.add_argument("--batch", type=int, default=4, help="batch (scenes, default 4)")
    p.add_argument("--iters", type=int, default=6, help="iterations per measurement (default 6, the first is warm-up)")
    p.add_argument("--preset", default=None, help="synthetic preset (default: the generator's)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--cfg", default="cfgs/waymo/mtr_f3_100pct.yaml")
    return p.parse_args()


def bare_steps(cfg_file: str, sets: list, batches: list, threads: int) -> list:
    """Seconds per iteration of a bare training loop on pre-collated batches."""
    import torch

    from mtr_kinematic.backbone import MotionTransformer
    from mtr_kinematic.config import load_config

    torch.set_num_threads(threads)
    cfg = load_config(cfg_file, sets)
    torch.manual_seed(0)
    model = MotionTransformer(cfg.MODEL).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.01)
    times = []
    for batch in batches:
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss, _, _ = model(batch)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1000.0)
        opt.step()
        times.append(time.perf_counter() - t0)
    return times


def main() -> int:
    args = parse_args()
    import torch

    from mtr_kinematic.config import load_config
    from mtr_kinematic.engine.commands.train import train_main
    from mtr_kinematic.engine.data import build_train_loader
    from mtr_kinematic.engine.distributed import DistInfo
    from mtr_kinematic.synthetic.workspace import build_synthetic_workspace, workspace_overrides

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        ws = build_synthetic_workspace(
            Path(tmp) / "ws", num_train=args.scenes, num_val=0, preset=args.preset, workers=2, progress=False
        )
        sets = workspace_overrides(ws)
        rows = []
        for workers in (0, 2):
            log = []
            t0 = time.perf_counter()
            with contextlib.redirect_stderr(io.StringIO()):  # the run's log; the figures are printed below
                code = train_main(
                    [
                        "--cfg_file",
                        args.cfg,
                        "--batch_size",
                        str(args.batch),
                        "--workers",
                        str(workers),
                        "--epochs",
                        "1000",
                        "--max_iters",
                        str(args.iters),
                        "--not_eval_with_train",
                        "--seed",
                        "0",
                        "--output_root",
                        str(Path(tmp) / f"out{workers}"),
                        "--logger_iter_interval",
                        "1000",
                        "--set",
                        *sets,
                    ],
                    hook=lambda s: log.append((s.last_data_time, s.last_step_time, time.perf_counter())),
                )
            if code != 0:
                raise SystemExit(f"train_main failed with exit code {code}")
            steady = log[1:]
            wall = (steady[-1][2] - log[0][2]) / max(len(steady), 1)
            rows.append(
                (
                    workers,
                    1.0 / wall,
                    statistics.mean(d for d, _, _ in steady),
                    statistics.mean(s for _, s, _ in steady),
                    wall,
                    time.perf_counter() - t0,
                )
            )

        cfg = load_config(args.cfg, sets)
        _, loader, sampler = build_train_loader(cfg.DATA_CONFIG, args.batch, DistInfo(), 0, seed=0)
        sampler.set_epoch(0)
        batches = [b for _, b in zip(range(args.iters), loader)]
        t_collate = []
        for _ in range(3):
            items = [loader.dataset[i] for i in range(args.batch)]
            t1 = time.perf_counter()
            loader.dataset.collate_batch(items)
            t_collate.append(time.perf_counter() - t1)
        t_get = []
        for i in range(min(args.scenes, 8)):
            t1 = time.perf_counter()
            loader.dataset[i]
            t_get.append(time.perf_counter() - t1)
        bare = bare_steps(args.cfg, sets, batches, args.threads)[1:]
        bare_mean = statistics.mean(bare)

    print(
        f"\nengine benchmark: {args.scenes} scenes, batch {args.batch}, {args.iters} iterations (first left out), "
        f"{args.threads} torch threads, preset {args.preset or 'default'}"
    )
    print(
        f"dataset __getitem__: {1000 * statistics.mean(t_get):.0f} ms per scene; collate of {args.batch}: "
        f"{1000 * min(t_collate):.0f} ms"
    )
    print(f"bare model step (forward + backward + clip + AdamW, pre-collated batches): {bare_mean:.3f} s")
    print("| --workers | it/s | data wait per it (s) | engine step (s) | wall per it (s) | overhead vs bare |")
    print("|---:|---:|---:|---:|---:|---:|")
    for workers, ips, wait, step, wall, _ in rows:
        print(
            f"| {workers} | {ips:.3f} | {wait:.3f} | {step:.3f} | {wall:.3f} | {100 * (wall / bare_mean - 1):+.1f} % |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

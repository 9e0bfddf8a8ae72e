"""Training step, eval forward and peak memory of the portable MTR in several checkouts of this repository, alternating.

    git worktree add /tmp/before <commit>
    python benchmarks/dev/bench_checkouts.py /tmp/before . [--rounds 3] [--steps 3] [--threads 2] [--tune-allocator]

Each round runs every checkout once, in order, each in a fresh process that imports ``mtr_kinematic`` from that
checkout: the ``bench_backbone.py`` batch (4 scenes x 8 centre agents, 128 agents, 768 polylines x 20 points,
the checkout's own 2M config, seed 0), one warm-up then ``--steps`` training steps (forward + loss + backward +
AdamW) and as many eval forwards (``torch.no_grad``). Printed per run: the median step and eval times and
the process's peak resident set (``ru_maxrss``: set-up, warm-up and steps); then per checkout the mean of the
rounds' medians and its ratio to the first checkout. Alternating runs is what makes the figures comparable
on a noisy machine: run-to-run drift hits every checkout alike.

The child uses only interfaces every checkout since the portable backbone has (``MotionTransformer``,
``load_config``, ``testing.make_random_batch``, ``testing.write_random_intention_points``), so old commits
can be measured against new ones. ``--tune-allocator``: each child calls
``acceleration.tune_cpu_allocator()`` before its warm-up (as ``tools/train.py`` and ``test.py`` do on CPU), which takes the page faults
of fresh large blocks, and much of the run-to-run spread, out of the comparison.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

#: The child's set-up, shared with compare_checkouts.py: ``root`` from ``sys.argv[1]``, the package imported from
#: there (refused otherwise), the 2M config with synthetic intention points, the bench batch, ``model`` (seed 0).
CHILD_SETUP = r"""
import copy, json, resource, statistics, sys, tempfile, time
from pathlib import Path
root = Path(sys.argv[1]).resolve()
sys.path.insert(0, str(root))
import torch
import mtr_kinematic
if Path(mtr_kinematic.__file__).resolve().parents[1] != root:
    raise SystemExit(f"imported mtr_kinematic from {mtr_kinematic.__file__}, not from {root}")
from mtr_kinematic.backbone import MotionTransformer
from mtr_kinematic.config import load_config
from mtr_kinematic.testing import make_random_batch, write_random_intention_points
cfg = copy.deepcopy(load_config(str(root / "cfgs/waymo/_base_/mtr_2m.yaml")).MODEL)
dec = cfg.MOTION_DECODER
dec.INTENTION_POINTS_FILE = str(write_random_intention_points(
    Path(tempfile.mkdtemp()) / "intention_points.pkl", object_types=dec.OBJECT_TYPE, x_range=(-10, 120),
    y_range=(-40, 40)))
batch = make_random_batch(num_scenes=4, centers_per_scene=8, num_objects=128, num_polylines=768, num_points=20,
                          pad_scenes=False, seed=0)
torch.manual_seed(0)
model = MotionTransformer(cfg)
"""

_CHILD = (
    CHILD_SETUP
    + r"""
steps, threads = int(sys.argv[2]), int(sys.argv[3])
torch.set_num_threads(threads)
if sys.argv[4] == "1":
    from mtr_kinematic.backbone.acceleration import tune_cpu_allocator
    tune_cpu_allocator()
opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

def train():
    model.train()
    opt.zero_grad(set_to_none=True)
    model(copy.copy(batch))[0].backward()
    opt.step()

def evaluate():
    model.eval()
    with torch.no_grad():
        model(copy.copy(batch))

out = {}
for name, fn in (("train", train), ("eval", evaluate)):
    fn()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    out[name] = statistics.median(times)
out["maxrss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print("RESULT " + json.dumps(out))
"""
)


def require_checkouts(roots: list[Path], tool: str) -> None:
    """Refuse a folder that is not a checkout of this repository, saying how to make one."""
    for root in roots:
        if (
            not (root / "mtr_kinematic" / "__init__.py").is_file()
            or not (root / "cfgs/waymo/_base_/mtr_2m.yaml").is_file()
        ):
            raise SystemExit(
                f"{tool}: {root} is not a checkout of this repository (no mtr_kinematic/ "
                "or cfgs/waymo/_base_/mtr_2m.yaml); make one with `git worktree add PATH COMMIT`"
            )


def run_child(tool: str, child: str, root: Path, *args) -> dict:
    """``child`` (Python source) in a fresh process with argv ``root, *args``; the JSON of its last ``RESULT`` line,
    or a SystemExit naming ``tool``, the checkout and the child's error."""
    proc = subprocess.run([sys.executable, "-c", child, str(root), *map(str, args)], capture_output=True, text=True)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode or not lines:
        raise SystemExit(f"{tool}: the run on {root} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT ") :])


def parse_checkout_args(
    tool: str,
    description: str,
    argv: list[str] | None,
    count_flag: str,
    count_help: str,
    count_default: int,
    allocator_flag: bool = False,
) -> argparse.Namespace:
    """The command line both checkout benchmarks share: checkout roots, ``--rounds``, ``--threads`` and one count
    (``count_flag``), all counts at least 1 and every root a checkout (else a SystemExit naming ``tool``); with
    ``allocator_flag`` also ``--tune-allocator``."""
    ap = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkouts", nargs="+", type=Path, help="roots of checkouts of this repository (worktrees)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds (default 3)")
    ap.add_argument(count_flag, type=int, default=count_default, help=count_help)
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    if allocator_flag:
        ap.add_argument(
            "--tune-allocator",
            action="store_true",
            help="each child calls acceleration.tune_cpu_allocator() before its warm-up, as the CPU tools do",
        )
    args = ap.parse_args(argv)
    require_checkouts(args.checkouts, tool)
    count = getattr(args, count_flag.lstrip("-"))
    if args.rounds < 1 or count < 1 or args.threads < 1:
        raise SystemExit(f"{tool}: --rounds, {count_flag} and --threads must be at least 1")
    return args


def alternate(roots: list[Path], rounds: int, run, describe) -> dict[Path, list[dict]]:
    """Every checkout once per round, in order: ``run(root)`` each time, printed as ``round r  root  describe(res)``;
    the results per checkout, in round order."""
    results: dict[Path, list[dict]] = {root: [] for root in roots}
    for r in range(rounds):
        for root in roots:
            res = run(root)
            results[root].append(res)
            print(f"round {r + 1}  {str(root):40s} {describe(res)}", flush=True)
    return results


def run_checkout(root: Path, steps: int, threads: int, tune_allocator: bool = False) -> dict:
    """One child process on ``root``; its medians and peak RSS."""
    return run_child("bench_checkouts", _CHILD, root, steps, threads, int(tune_allocator))


def main(argv: list[str] | None = None) -> None:
    args = parse_checkout_args(
        "bench_checkouts",
        __doc__,
        argv,
        "--steps",
        "timed steps per run after one warm-up (default 3)",
        3,
        allocator_flag=True,
    )
    print(
        f"{args.rounds} rounds x {len(args.checkouts)} checkouts, {args.steps} timed steps each, "
        f"{args.threads} threads" + (", allocator tuned" if args.tune_allocator else ""),
        flush=True,
    )
    results = alternate(
        args.checkouts,
        args.rounds,
        lambda root: run_checkout(root, args.steps, args.threads, args.tune_allocator),
        lambda res: f"train {res['train']:7.3f} s  eval {res['eval']:7.3f} s  peak RSS {res['maxrss_mib']:6.0f} MiB",
    )
    print(f"\n{'checkout':40s} {'train (s)':>10s} {'eval (s)':>10s} {'peak RSS (MiB)':>15s}   vs first")
    first = None
    for root, runs in results.items():
        means = [statistics.fmean(run[k] for run in runs) for k in ("train", "eval", "maxrss_mib")]
        first = first or means
        ratio = "  ".join(f"{f / m:.2f}x" for f, m in zip(first[:2], means[:2]))
        print(
            f"{str(root):40s} {means[0]:10.3f} {means[1]:10.3f} {means[2]:15.0f}   {ratio}  "
            f"RSS {means[2] / first[2] - 1:+.0%}"
        )
    print("(mean of the rounds' medians; 'vs first' = the first checkout's time over this one's: >1 is faster)")


if __name__ == "__main__":
    main()

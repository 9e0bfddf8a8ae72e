"""Whether several checkouts of this repository compute the same numbers, tensor by tensor.

    git worktree add /tmp/before <commit>
    python benchmarks/dev/compare_checkouts.py /tmp/before . [--threads 2]

Each checkout runs in a fresh process that imports ``mtr_kinematic`` from it, on the ``bench_checkouts.py`` set-up
(the ``bench_backbone.py`` batch: 4 scenes x 8 centre agents, 128 agents, 768 polylines x 20 points, the
checkout's own 2M config, initial weights from seed 0): the eval forward's ``pred_scores`` and ``pred_trajs``,
then one training forward and backward from seed 1 (dropout on): the loss and every parameter's gradient. Each
later checkout is compared with the first: how many tensors are bit-identical, and the largest difference
relative to the first checkout's largest magnitude, per group (eval, loss, gradients) and for the worst tensor.
A speed change that should leave the numbers alone can be checked against the commit before it this way.
Dropout masks come from the global generator, so a change in how they are drawn shows up in the loss and the
gradients (and not in eval); ``--no-dropout`` sets every dropout probability of the model to 0 for the training
pass, so that such a change does not hide whether the rest of the computation is the same.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_checkouts import CHILD_SETUP, require_checkouts  # noqa: E402

_CHILD = (
    CHILD_SETUP
    + r"""
threads, out_path, no_dropout = int(sys.argv[2]), sys.argv[3], sys.argv[4] == "1"
torch.set_num_threads(threads)
if no_dropout:  # nn.Dropout modules and the attention modules' float probabilities
    for m in model.modules():
        if isinstance(m, torch.nn.Dropout):
            m.p = 0.0
        elif isinstance(getattr(m, "dropout", None), float):
            m.dropout = 0.0
model.eval()
with torch.no_grad():
    ev = model(copy.copy(batch))
tensors = {"eval/pred_scores": ev["pred_scores"], "eval/pred_trajs": ev["pred_trajs"]}
model.train()
torch.manual_seed(1)
loss = model(copy.copy(batch))[0]
loss.backward()
tensors["loss"] = loss.detach()
for name, p in model.named_parameters():
    if p.grad is not None:
        tensors["grad/" + name] = p.grad
torch.save(tensors, out_path)
print("SAVED")
"""
)


def run_checkout(root: Path, threads: int, out_path: Path, no_dropout: bool = False) -> dict[str, torch.Tensor]:
    """One child process on ``root``; the tensors it computed."""
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD, str(root), str(threads), str(out_path), str(int(no_dropout))],
        capture_output=True,
        text=True,
    )
    if proc.returncode or "SAVED" not in proc.stdout:
        raise SystemExit(
            f"compare_checkouts: the run on {root} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}"
        )
    return torch.load(out_path)


def _relative(a: torch.Tensor, ref: torch.Tensor) -> float:
    scale = ref.detach().abs().max().item() if ref.numel() else 0.0
    diff = (a.detach().double() - ref.detach().double()).abs().max().item() if ref.numel() else 0.0
    return diff / scale if scale > 0 else diff


def compare(ref: dict[str, torch.Tensor], other: dict[str, torch.Tensor]) -> list[str]:
    """Lines describing ``other`` against ``ref``: per group, identical tensors and the largest relative difference."""
    lines = []
    missing = sorted(set(ref) ^ set(other))
    if missing:
        lines.append(f"  tensors in only one of the two: {', '.join(missing[:8])}{' ...' if len(missing) > 8 else ''}")
    common = [k for k in ref if k in other]
    for group in ("eval", "loss", "grad"):
        names = [k for k in common if k.split("/")[0] == group]
        if not names:
            continue
        shapes_differ = [k for k in names if ref[k].shape != other[k].shape]
        same = [k for k in names if k not in shapes_differ and torch.equal(ref[k], other[k])]
        diffs = {k: _relative(other[k], ref[k]) for k in names if k not in shapes_differ}
        worst = max(diffs, key=diffs.get) if diffs else None
        text = f"  {group:5s} {len(same)}/{len(names)} bit-identical"
        if worst is not None and diffs[worst] > 0:
            text += f", largest relative difference {diffs[worst]:.1e} ({worst})"
        if shapes_differ:
            text += f", shapes differ: {', '.join(shapes_differ[:4])}"
        lines.append(text)
    return lines


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "checkouts",
        nargs="+",
        type=Path,
        help="roots of checkouts of this repository (worktrees); the first is the reference",
    )
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    ap.add_argument("--no-dropout", action="store_true", help="every dropout probability 0 in the training pass")
    args = ap.parse_args(argv)
    require_checkouts(args.checkouts, "compare_checkouts")
    if len(args.checkouts) < 2:
        raise SystemExit("compare_checkouts: give at least two checkouts (the first is the reference)")
    if args.threads < 1:
        raise SystemExit("compare_checkouts: --threads must be at least 1")
    with tempfile.TemporaryDirectory(prefix="compare_checkouts_") as tmp:
        results = [
            run_checkout(root, args.threads, Path(tmp) / f"{i}.pt", args.no_dropout)
            for i, root in enumerate(args.checkouts)
        ]
    print(
        f"reference: {args.checkouts[0]} ({len(results[0])} tensors: eval outputs, loss, parameter gradients; "
        f"{args.threads} threads{'; training without dropout' if args.no_dropout else ''})"
    )
    for root, res in zip(args.checkouts[1:], results[1:]):
        print(f"{root}:")
        for line in compare(results[0], res):
            print(line)


if __name__ == "__main__":
    main()

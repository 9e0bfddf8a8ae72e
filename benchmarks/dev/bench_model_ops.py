"""Time of the portable MTR's neighbour searches and local-attention products, as the model calls them, in
several checkouts of this repository, alternating.

    git worktree add /tmp/before <commit>
    python benchmarks/dev/bench_model_ops.py /tmp/before . [--rounds 3] [--repeats 5] [--threads 2]

Each round runs every checkout once, in order, each in a fresh process that imports ``mtr_kinematic`` from that
checkout (``bench_checkouts.py``'s set-up: the bench batch, 4 scenes x 8 centre agents, 128 agents, 768
polylines x 20 points, the checkout's 2M config, seed 0). The child runs one training forward with these calls
recorded (their arguments detached and kept):

- ``knn``: the encoder's kNN (``context_encoder.knn_dense``);
- ``map_collection``: the decoder's dynamic map collection (``MTRDecoder.apply_dynamic_map_collection``, once a
  decoder layer);
- ``attn_weights`` / ``attn_values``: the local-attention products (``layers.attention.local_attention_weights``
  / ``local_attention_values``: the encoder's self-attention and the decoder's map cross-attention).

It then replays every recorded call ``--repeats`` times and prints, per op, the median over the repeats of the
time of all its calls of one forward: without autograd (``fwd``) and, for the attention products, forward and
backward with a random output gradient (``fwd+bwd``, the training step's share). Then per checkout the mean of the
rounds and its ratio to the first checkout. Interfaces used exist in every checkout since the portable backbone
(the names above), so old commits can be measured against new ones; an op a checkout does not call is left out.
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_checkouts import CHILD_SETUP, alternate, parse_checkout_args, run_child  # noqa: E402

#: Ops timed with a backward pass too.
BACKWARD_OPS = ("attn_weights", "attn_values")

_CHILD = (
    CHILD_SETUP
    + r"""
repeats, threads = int(sys.argv[2]), int(sys.argv[3])
torch.set_num_threads(threads)
import importlib
calls = {}

def detached(value):
    if isinstance(value, torch.Tensor):
        return value.detach().clone()
    if isinstance(value, (list, tuple)):
        return type(value)(detached(v) for v in value)
    return value

def recorder(name, fn):
    def wrapped(*args, **kwargs):
        calls.setdefault(name, []).append((fn, detached(args), detached(kwargs)))
        return fn(*args, **kwargs)
    return wrapped

targets = [("knn", "mtr_kinematic.backbone.context_encoder", "knn_dense"),
           ("attn_weights", "mtr_kinematic.backbone.layers.attention", "local_attention_weights"),
           ("attn_values", "mtr_kinematic.backbone.layers.attention", "local_attention_values")]
for name, module_name, attr in targets:
    module = importlib.import_module(module_name)
    if hasattr(module, attr):
        setattr(module, attr, recorder(name, getattr(module, attr)))
decoder_cls = type(model.motion_decoder)
collect = decoder_cls.apply_dynamic_map_collection
def collect_recorded(self, *args, **kwargs):
    calls.setdefault("map_collection", []).append(
        (lambda *a, **k: collect(self, *a, **k), detached(args), detached(kwargs)))
    return collect(self, *args, **kwargs)
decoder_cls.apply_dynamic_map_collection = collect_recorded
model.train()
model(copy.copy(batch))
generator = torch.Generator().manual_seed(0)

def run_forward(entries):
    with torch.no_grad():
        for fn, args, kwargs in entries:
            fn(*args, **kwargs)

def with_grad(entries):
    prepared = []
    for fn, args, kwargs in entries:
        args = [a.clone().requires_grad_() if isinstance(a, torch.Tensor) and a.is_floating_point() else a
                for a in args]
        out = fn(*args, **kwargs)
        prepared.append((fn, args, kwargs, torch.randn(out.shape, generator=generator, dtype=out.dtype)))
    def step():
        for fn, args, kwargs, grad in prepared:
            leaves = [a for a in args if isinstance(a, torch.Tensor) and a.requires_grad]
            torch.autograd.grad(fn(*args, **kwargs), leaves, grad)
    return step

def median_time(fn):
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)

out = {}
for name, entries in calls.items():
    out[name] = {"calls": len(entries), "fwd": median_time(lambda: run_forward(entries))}
    if name in ("""
    + ", ".join(repr(n) for n in BACKWARD_OPS)
    + r"""):
        out[name]["fwd+bwd"] = median_time(with_grad(entries))
print("RESULT " + json.dumps(out))
"""
)


def run_checkout(root: Path, repeats: int, threads: int) -> dict:
    """One child process on ``root``: per op, its calls in one forward and their median times (s)."""
    return run_child("bench_model_ops", _CHILD, root, repeats, threads)


def _columns(res: dict) -> list[tuple[str, str]]:
    """``(op, 'fwd' | 'fwd+bwd')`` in a fixed order."""
    cols = []
    for op in ("knn", "map_collection", "attn_weights", "attn_values"):
        if op in res:
            cols += [(op, kind) for kind in ("fwd", "fwd+bwd") if kind in res[op]]
    return cols


def main(argv: list[str] | None = None) -> None:
    args = parse_checkout_args(
        "bench_model_ops", __doc__, argv, "--repeats", "timed replays of each op per run (default 5)", 5
    )
    print(
        f"{args.rounds} rounds x {len(args.checkouts)} checkouts, {args.repeats} replays each, "
        f"{args.threads} threads; ms for all of an op's calls in one forward",
        flush=True,
    )
    results = alternate(
        args.checkouts,
        args.rounds,
        lambda root: run_checkout(root, args.repeats, args.threads),
        lambda res: "  ".join(f"{op} {kind} {res[op][kind] * 1e3:6.1f}" for op, kind in _columns(res)),
    )
    print()
    first = None
    for root, runs in results.items():
        cols = _columns(runs[0])
        means = {col: statistics.fmean(run[col[0]][col[1]] for run in runs) for col in cols}
        first = first or means
        cells = []
        for (op, kind), value in means.items():
            ratio = f" ({first[(op, kind)] / value:.2f}x)" if (op, kind) in first else ""
            cells.append(f"{op} {kind} {value * 1e3:6.1f} ms{ratio}")
        calls = ", ".join(f"{op} x{runs[0][op]['calls']}" for op in runs[0])
        print(f"{str(root):32s} " + "  ".join(cells) + f"   [calls per forward: {calls}]")
    print("(mean of the rounds' medians; (Nx) = the first checkout's time over this one's: >1 is faster)")


if __name__ == "__main__":
    main()

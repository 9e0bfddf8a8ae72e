"""Dropout on CPU: the package's byte-mask dropout against ``F.dropout``, and the random-bit sources behind it.

    python benchmarks/bench_dropout.py [--threads 2] [--rows 28672] [--cols 512] [--repeats 10] [--no-tune-allocator]

Prints, for an ``(rows, cols)`` float32 tensor (default: the 2M config's encoder FFN hidden layer at the
``bench_backbone.py`` batch), the median time of ``kernels.cpu.dropout.draw_drop_mask``, of applying the mask
(``kernels.cpu.masked_scale``), of ``kernels.cpu.dropout.dropout`` forward + backward, and of ``F.dropout`` forward + backward;
then the cost of 2**20 64-bit random words from torch's ``random_`` on one generator and from NumPy's ``PCG64``
``random_raw`` (the part streams of large masks). Like the CPU tools, it first calls
``acceleration.tune_cpu_allocator()`` (``--no-tune-allocator``: glibc as it is, where fresh pages for every
output and gradient are part of the cost).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from mtr_kinematic.backbone.acceleration import tune_cpu_allocator  # noqa: E402
from mtr_kinematic.backbone.kernels.cpu.dropout import draw_drop_mask, dropout  # noqa: E402
from mtr_kinematic.backbone.kernels.cpu.masked_scale import masked_scale  # noqa: E402


def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rows", type=int, default=28672)
    ap.add_argument("--cols", type=int, default=512)
    ap.add_argument("--p", type=float, default=0.1)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--no-tune-allocator", action="store_true", help="leave glibc's allocator as it is")
    args = ap.parse_args(argv)
    if min(args.threads, args.rows, args.cols, args.repeats) < 1 or not 0.0 < args.p < 1.0:
        raise SystemExit("bench_dropout: --threads, --rows, --cols, --repeats must be at least 1 and 0 < --p < 1")
    if not args.no_tune_allocator:
        tune_cpu_allocator()
    torch.set_num_threads(args.threads)
    x = torch.randn(args.rows, args.cols)
    xg = x.clone().requires_grad_()
    grad = torch.randn_like(x)
    drop = draw_drop_mask(x.shape, args.p)
    out = torch.empty_like(x)

    def ours() -> None:
        dropout(xg, args.p).backward(grad)

    def torchs() -> None:
        F.dropout(xg, args.p, training=True).backward(grad)

    print(
        f"({args.rows}, {args.cols}) float32, p = {args.p}, {torch.get_num_threads()} threads, median of "
        f"{args.repeats}, allocator {'as it is' if args.no_tune_allocator else 'tuned'}"
    )
    print(
        f"  draw_drop_mask                   {median_ms(lambda: draw_drop_mask(x.shape, args.p), args.repeats):8.1f} ms"
    )
    print(
        f"  masked_scale (apply the mask)    {median_ms(lambda: masked_scale(x, drop, 1 / (1 - args.p), out), args.repeats):8.1f} ms"
    )
    print(f"  dropout forward + backward       {median_ms(ours, args.repeats):8.1f} ms")
    print(f"  F.dropout forward + backward     {median_ms(torchs, args.repeats):8.1f} ms")
    words = torch.empty(1 << 20, dtype=torch.int64)
    gen = torch.Generator().manual_seed(0)
    stream = np.random.PCG64(0)
    print("2**20 random 64-bit words, one generator:")
    print(f"  torch random_                    {median_ms(lambda: words.random_(generator=gen), args.repeats):8.1f} ms")
    print(f"  numpy PCG64 random_raw           {median_ms(lambda: stream.random_raw(1 << 20), args.repeats):8.1f} ms")


if __name__ == "__main__":
    main()

"""Gather vs dense kernels of the pure-PyTorch local attention, per MTR call site.

Call sites (shapes of the MTR configs; ``--samples`` centre objects per batch, default 32 = 4 scenes x 8):

* ``encoder``: self-attention of ~900 tokens per sample (128 agents + 768 polylines, some invalid) over
  their k = 16 nearest tokens; full config d = 256 / 8 heads, 2M config d = 128 / 2 heads.
* ``map_decoder``: 64 queries per sample over 384 of the sample's 768 map polylines (some -1); q/k width
  2 * MAP_D_MODEL, value width MAP_D_MODEL; full MAP_D_MODEL = 256 / 8 heads, 2M 64 / 2 heads.

For every case and kernel it times forward + backward of (weights -> masked softmax -> values) and
reports the peak extra memory; ``masked`` is the whole attention as ``masked_dense_attention`` (what the map
decoder's layers run on CPU; n/a where it declines, e.g. the encoder's unequal per-sample counts): ``torch.cuda.max_memory_allocated`` on CUDA; on CPU the growth of the
process's peak RSS, measured in a fresh subprocess per case. Prints a table and the kernel choice.

    python benchmarks/bench_local_attention.py                   # CPU, 32 samples
    python benchmarks/bench_local_attention.py --samples 8 --repeats 2
    python benchmarks/bench_local_attention.py --device cuda
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import torch

from mtr_kinematic.backbone.kernels.cpu.local_attention import masked_dense_attention
from mtr_kinematic.backbone.ops import DENSE_RATIO, choose_kernel, local_attention_values, local_attention_weights

KERNELS = ("gather", "dense", "masked")

CASES = {
    # name: (queries per sample, keys per sample, list length, heads, q/k width, value width)
    "encoder_full": ("encoder", 896, 16, 8, 256, 256),
    "encoder_2M": ("encoder", 896, 16, 2, 128, 128),
    "map_decoder_full": ("map", 768, 384, 8, 512, 256),
    "map_decoder_2M": ("map", 768, 384, 2, 128, 64),
}


def build_case(name: str, samples: int, device: str, seed: int = 0):
    site, keys, list_len, heads, width, vwidth = CASES[name]
    g = torch.Generator().manual_seed(seed)
    if site == "encoder":  # queries == keys == the valid tokens of each sample (75-100 % valid)
        counts = torch.randint(int(0.75 * keys), keys + 1, (samples,), generator=g)
        q_counts = counts
        rows = []
        for c in counts.tolist():
            rows.append(torch.stack([torch.randperm(c, generator=g)[:list_len] for _ in range(c)]))
        index_pair = torch.cat(rows)
    else:  # 64 queries per sample, 384 sorted unique indices out of 768 with ~10 % -1
        counts = torch.full((samples,), keys)
        q_counts = torch.full((samples,), 64)
        idx = torch.rand(samples * 64, keys, generator=g).argsort(dim=1)[:, :list_len].sort(dim=1).values
        index_pair = torch.where(torch.rand(idx.shape, generator=g) < 0.1, torch.full_like(idx, -1), idx)
    qbatch = torch.repeat_interleave(torch.arange(samples), q_counts)
    nq, nk = int(q_counts.sum()), int(counts.sum())
    hd, vd = width // heads, vwidth // heads
    q = torch.randn(nq, heads, hd, generator=g)
    k = torch.randn(nk, heads, hd, generator=g)
    v = torch.randn(nk, heads, vd, generator=g)
    to = dict(device=device)
    return (
        q.to(**to).requires_grad_(),
        k.to(**to).requires_grad_(),
        v.to(**to).requires_grad_(),
        index_pair.int().to(**to),
        qbatch.int().to(**to),
        counts.int().to(**to),
    )


def step(q, k, v, ip, qb, kc, kernel):
    if kernel == "masked":
        out = masked_dense_attention(q, k, v, ip, qb, kc)
        if out is None:
            raise NotImplementedError("masked_dense_attention declines this layout")
        out.square().sum().backward()
        return
    logits = local_attention_weights(q, k, ip, qb, kc, kernel=kernel)
    blocked = (ip < 0)[:, :, None].expand_as(logits)
    probs = torch.softmax(logits.masked_fill(blocked, float("-inf")), dim=1).masked_fill(blocked, 0.0)
    out = local_attention_values(probs, v, ip, qb, kc, kernel=kernel)
    out.square().sum().backward()


def _sync(device):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def measure(name, kernel, samples, device, repeats):
    tensors = build_case(name, samples, device)
    _sync(device)
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
        base_cuda = torch.cuda.memory_allocated()
    try:
        step(*tensors, kernel)  # warm-up (also the memory measurement)
    except NotImplementedError:
        return {
            "case": name,
            "kernel": kernel,
            "ms": float("nan"),
            "peak_mb": float("nan"),
            "queries": tensors[0].shape[0],
            "auto": choose_kernel("auto", tensors[3].shape[1], tensors[5]),
        }
    _sync(device)
    if device.startswith("cuda"):
        peak_mb = (torch.cuda.max_memory_allocated() - base_cuda) / 2**20
    else:
        peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base_rss) / 1024
    times = []
    for _ in range(repeats):
        for t in tensors[:3]:
            t.grad = None
        _sync(device)
        t0 = time.perf_counter()
        step(*tensors, kernel)
        _sync(device)
        times.append(time.perf_counter() - t0)
    return {
        "case": name,
        "kernel": kernel,
        "ms": 1000 * min(times),
        "peak_mb": peak_mb,
        "queries": tensors[0].shape[0],
        "auto": choose_kernel("auto", tensors[3].shape[1], tensors[5]),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--samples", type=int, default=32, help="centre objects per batch (default 32)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: leave default)")
    ap.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    ap.add_argument("--one", nargs=2, metavar=("CASE", "KERNEL"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.one:
        print(json.dumps(measure(args.one[0], args.one[1], args.samples, args.device, args.repeats)))
        return
    rows = []
    for name in args.cases:
        for kernel in KERNELS:
            if args.device == "cpu":  # fresh process: peak RSS growth belongs to this case alone
                cmd = [
                    sys.executable,
                    __file__,
                    "--samples",
                    str(args.samples),
                    "--repeats",
                    str(args.repeats),
                    "--device",
                    "cpu",
                    "--threads",
                    str(args.threads),
                    "--one",
                    name,
                    kernel,
                ]
                res = subprocess.run(cmd, capture_output=True, text=True, check=True)
                rows.append(json.loads(res.stdout.strip().splitlines()[-1]))
            else:
                rows.append(measure(name, kernel, args.samples, args.device, args.repeats))
            r = rows[-1]
            print(
                f"{r['case']:>18} {r['kernel']:>7}: {r['ms']:9.1f} ms fwd+bwd, peak +{r['peak_mb']:8.1f} MiB "
                f"({r['queries']} queries)",
                flush=True,
            )
    print(
        f"\ndevice={args.device} samples={args.samples} threads={torch.get_num_threads()} "
        f"torch={torch.__version__}; 'auto' = dense when keys/sample <= {DENSE_RATIO} x list length"
    )
    print(
        f"{'case':>18} | {'gather ms':>10} {'MiB':>8} | {'dense ms':>10} {'MiB':>8} | {'masked ms':>10} {'MiB':>8} "
        f"| faster of gather/dense | auto picks"
    )
    for name in args.cases:
        g, d, m = (next(r for r in rows if r["case"] == name and r["kernel"] == kn) for kn in KERNELS)
        faster = "gather" if g["ms"] < d["ms"] else "dense"
        print(
            f"{name:>18} | {g['ms']:10.1f} {g['peak_mb']:8.1f} | {d['ms']:10.1f} {d['peak_mb']:8.1f} | "
            f"{m['ms']:10.1f} {m['peak_mb']:8.1f} | {faster:>6} | {g['auto']}"
        )


if __name__ == "__main__":
    main()

"""Training-step and eval-forward time and peak memory of the portable MTR, against upstream, with opt-ins.

One process, one batch (``make_random_batch``: ``--scenes`` scenes x ``--centers`` centre agents,
``--objects`` agents, ``--polylines`` polylines of ``--points`` points, 11 past / 80 future steps), the
same initial weights for every variant. Variants (``--variants``, comma separated):

- ``portable``: :class:`mtr_kinematic.backbone.MotionTransformer`, float32 eager (the reference);
- ``bf16`` / ``fp16``: the same under ``acceleration.autocast`` (fp16 with a GradScaler);
- ``compile``: ``acceleration.compile_model`` (``--compile-backend``, default inductor; the first steps
  compile and are reported separately);
- ``upstream``: upstream MTR's model (``MTR_ROOT`` set) with the pure-torch reference stand-ins of its
  CUDA ops from ``mtr_kinematic/testing/upstream.py`` (CPU only), weights copied from ``portable``.

Timing alternates between the variants (variant A step, variant B step, ... repeated ``--steps``
times) so that load from other processes hits all of them alike; best and median are printed. Each
training step is forward + loss + backward + clip + AdamW. Memory:

- CPU: the peak resident set size (``VmHWM``) of one training step of the variant, measured in a fresh
  child process (this script with ``--peak-of``) after one warm-up step and a reset of the high-water
  mark (``/proc/self/clear_refs``); absolute, i.e. including the Python process, torch, model,
  optimizer state and batch;
- CUDA: ``torch.cuda.max_memory_allocated`` during one training step.

Also printed: the model FLOPs of a training step (``torch.utils.flop_counter``), the achieved FLOP/s as a
fraction of this machine's measured float32 matrix-product FLOP/s, the numerical difference of each
variant's first loss from ``portable``'s, and the data side: ``WaymoDataset.__getitem__`` + collate time
per batch of ``--scenes`` scenes on a small synthetic preprocessed set written to a temporary folder,
and the batch interval of a ``DataLoader`` with ``--workers`` workers.

On CPU the process first calls ``acceleration.tune_cpu_allocator()``, as ``tools/train.py`` and
``tools/test.py`` do by default (glibc keeps freed blocks for reuse instead of faulting fresh pages in every
step); ``--no-tune-allocator`` measures what a process that only imports the package gets.

Examples::

    python benchmarks/bench_backbone.py --threads 2                          # CPU, 2M config
    MTR_ROOT=/path/to/MTR python benchmarks/bench_backbone.py --threads 2    # + upstream
    python benchmarks/bench_backbone.py --device cuda --steps 10 --variants portable,bf16,fp16,compile
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Optional

import torch
from torch.utils.flop_counter import FlopCounterMode

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mtr_kinematic.backbone import MotionTransformer  # noqa: E402
from mtr_kinematic.backbone import acceleration as acc  # noqa: E402
from mtr_kinematic.config import load_config, resolve_path  # noqa: E402
from mtr_kinematic.testing import make_random_batch, write_random_intention_points  # noqa: E402

VARIANTS = ("portable", "bf16", "fp16", "compile", "upstream")


# ----------------------------------------------------------------------------- measurement helpers
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        return
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # resets VmHWM, the peak RSS
    except OSError:
        pass


def _peak_bytes(device: torch.device) -> int:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device)
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return 0


def _intention_points(path_in_cfg: str, object_types) -> tuple[str, str]:
    """The config's intention-point file, or a synthetic one (same structure) when it is absent."""
    path = resolve_path(path_in_cfg)
    if path.is_file():
        return str(path), f"{path}"
    tmp = write_random_intention_points(
        Path(tempfile.mkdtemp()) / "synthetic_intention_points.pkl",
        object_types=object_types,
        x_range=(-10, 120),
        y_range=(-40, 40),
    )
    return str(tmp), f"synthetic (config's {path} is absent)"


def matmul_flops_per_s(device: torch.device, n: int = 2048, repeats: int = 3) -> float:
    """Best-of-``repeats`` float32 FLOP/s of an ``n x n`` by ``n x n`` matrix product on ``device``."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        _sync(device)
        t = time.perf_counter()
        a @ b
        _sync(device)
        best = min(best, time.perf_counter() - t)
    return 2.0 * n**3 / best


class Variant:
    """One model + optimizer + precision setting, with train-step and eval-forward callables."""

    def __init__(
        self,
        name: str,
        model: torch.nn.Module,
        device: torch.device,
        amp: str = "off",
        net: Optional[torch.nn.Module] = None,
        key: Optional[str] = None,
    ) -> None:
        self.name, self.model, self.device, self.amp = name, model, device, amp
        self.key = key or name
        self.net = model if net is None else net
        self.opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.01)
        self.scaler = acc.make_grad_scaler(amp, device)
        self.train_times: list[float] = []
        self.eval_times: list[float] = []
        self.first_times: list[float] = []
        self.peak: Optional[int] = None
        self.first_loss: Optional[float] = None
        self.eval_diff: Optional[float] = None

    def train_step(self, batch: dict) -> float:
        self.model.train()
        self.opt.zero_grad(set_to_none=True)
        with acc.autocast(self.amp, self.device):
            loss, _, _ = self.net(copy.copy(batch))
        if self.scaler is not None:
            self.scaler.scale(loss).backward()
            self.scaler.unscale_(self.opt)
        else:
            loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 1000.0)
        if self.scaler is not None:
            self.scaler.step(self.opt)
            self.scaler.update()
        else:
            self.opt.step()
        return float(loss.detach())

    def eval_forward(self, batch: dict) -> dict:
        self.model.eval()
        with torch.no_grad(), acc.autocast(self.amp, self.device):
            return self.net(copy.copy(batch))


def _timed(fn: Callable[[], Any], device: torch.device) -> float:
    _sync(device)
    t = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - t


def _peak_in_child(variant: str) -> Optional[int]:
    """Run this script again with ``--peak-of variant`` (same arguments) and read the peak it prints."""
    import subprocess

    argv = [a for a in sys.argv[1:]]
    cmd = [sys.executable, str(Path(__file__).resolve()), *argv, "--peak-of", variant, "--no-data", "--no-eval"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    for line in res.stdout.splitlines():
        if line.startswith("PEAK "):
            return int(line.split()[1])
    print(f"peak memory  {variant}: child failed ({res.stderr.strip().splitlines()[-1:] or res.returncode})")
    return None


# ----------------------------------------------------------------------------- data side
def data_side(data_cfg: Any, scenes_per_batch: int, num_scenarios: int, workers: int) -> list[str]:
    """``__getitem__`` and collate time per batch on a synthetic preprocessed set, and a DataLoader's interval."""
    from mtr_kinematic.data.collate import collate_batch
    from mtr_kinematic.data.dataset import WaymoDataset
    from mtr_kinematic.data.preprocess import preprocess_dataset
    from mtr_kinematic.synthetic import write_synthetic_shards

    lines = []
    with tempfile.TemporaryDirectory(prefix="bench_backbone_data_") as tmp:
        root = Path(tmp)
        t = time.perf_counter()
        write_synthetic_shards(root / "raw" / "training", num_scenarios=num_scenarios, num_shards=1, seed=0)
        preprocess_dataset(root / "raw", root / "processed", splits=["training"], progress=False)
        lines.append(
            f"data         synthetic set of {num_scenarios} scenarios written and preprocessed in "
            f"{time.perf_counter() - t:.1f} s"
        )
        cfg = copy.deepcopy(data_cfg)
        cfg.DATA_ROOT = str(root / "processed")
        dataset = WaymoDataset(cfg, training=True)
        n = len(dataset)
        getitem, collate, rows = [], [], []
        for start in range(0, n - scenes_per_batch + 1, scenes_per_batch):
            t = time.perf_counter()
            items = [dataset[i] for i in range(start, start + scenes_per_batch)]
            t1 = time.perf_counter()
            batch = collate_batch(items)
            t2 = time.perf_counter()
            getitem.append(t1 - t)
            collate.append(t2 - t1)
            rows.append(len(batch["input_dict"]["center_objects_type"]))
        if getitem:
            lines.append(
                f"data         per batch of {scenes_per_batch} scenes ({statistics.mean(rows):.0f} centre agents "
                f"on average): __getitem__ {statistics.median(getitem):.3f} s, collate "
                f"{statistics.median(collate):.3f} s (median of {len(getitem)} batches, one process)"
            )
        if workers > 0 and n >= 2 * scenes_per_batch:
            loader = torch.utils.data.DataLoader(
                dataset,
                batch_size=scenes_per_batch,
                shuffle=True,
                num_workers=workers,
                collate_fn=collate_batch,
                persistent_workers=False,
            )
            stamps = []
            for _ in range(2):  # two epochs: the second one runs with warm workers
                it = iter(loader)
                next(it)
                t = time.perf_counter()
                count = 0
                for _ in it:
                    count += 1
                if count:
                    stamps.append((time.perf_counter() - t) / count)
            if stamps:
                lines.append(
                    f"data         DataLoader with {workers} workers: {min(stamps):.3f} s between batches "
                    f"(an idle consumer; the loader keeps up when this is below the train step)"
                )
    return lines


# ----------------------------------------------------------------------------- main
def _build_upstream(stack: contextlib.ExitStack, cfg: Any, portable: MotionTransformer, points: str):
    root = os.environ.get("MTR_ROOT")
    if not root:
        return None, "MTR_ROOT is not set"
    try:
        from mtr_kinematic.testing.upstream import import_upstream_mtr
    except ImportError as err:
        return None, f"mtr_kinematic/testing/upstream.py not importable ({err})"
    up = stack.enter_context(import_upstream_mtr(root, points))
    model = up.MotionTransformer(config=copy.deepcopy(cfg))
    model.load_state_dict(portable.state_dict(), strict=True)
    return model, f"upstream MTR at {root}, reference stand-ins for its CUDA ops"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(REPO / "cfgs/waymo/_base_/mtr_2m.yaml"), help="YAML with a MODEL section")
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--centers", type=int, default=8, help="centre agents per scene")
    ap.add_argument("--objects", type=int, default=128)
    ap.add_argument("--polylines", type=int, default=768)
    ap.add_argument("--points", type=int, default=20)
    ap.add_argument("--steps", type=int, default=3, help="timed rounds (each variant once per round)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument(
        "--variants",
        default="portable,upstream,bf16",
        help=f"comma-separated subset of {','.join(VARIANTS)} (upstream needs MTR_ROOT)",
    )
    ap.add_argument("--compile-backend", default="inductor", help="torch.compile backend of the compile variant")
    ap.add_argument(
        "--tune-allocator",
        dest="tune_allocator",
        action="store_true",
        default=True,
        help="acceleration.tune_cpu_allocator() first, as tools/train.py and test.py do on CPU (the default)",
    )
    ap.add_argument(
        "--no-tune-allocator",
        dest="tune_allocator",
        action="store_false",
        help="leave glibc's allocator as it is (what a process that imports the package gets)",
    )
    ap.add_argument("--no-eval", action="store_true", help="skip the eval-forward timing")
    ap.add_argument("--no-data", action="store_true", help="skip the data-side figures")
    ap.add_argument("--data-scenarios", type=int, default=16, help="scenarios of the synthetic set")
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers of the data-side figure")
    ap.add_argument("--peak-of", default=None, help=argparse.SUPPRESS)  # internal: one variant's peak, in a child
    args = ap.parse_args()

    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit("--device cuda requested but CUDA is not available")
    wanted = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = [v for v in wanted if v not in VARIANTS]
    if bad or not wanted or wanted[0] != "portable":
        sys.exit(f"--variants must start with portable and use only {list(VARIANTS)}; got {wanted}")
    if args.peak_of:
        wanted = ["portable"] if args.peak_of == "portable" else ["portable", args.peak_of]
    if args.threads:
        torch.set_num_threads(args.threads)
    allocator = acc.tune_cpu_allocator() if args.tune_allocator else False
    full_cfg = load_config(args.config)
    cfg = copy.deepcopy(full_cfg.MODEL)
    dec = cfg.MOTION_DECODER
    dec.INTENTION_POINTS_FILE, points_note = _intention_points(dec.INTENTION_POINTS_FILE, dec.OBJECT_TYPE)

    t0 = time.perf_counter()
    batch = make_random_batch(
        num_scenes=args.scenes,
        centers_per_scene=args.centers,
        num_objects=args.objects,
        num_polylines=args.polylines,
        num_points=args.points,
        pad_scenes=False,
        seed=0,
    )
    t_batch = time.perf_counter() - t0
    n_center = len(batch["input_dict"]["center_objects_type"])
    torch.manual_seed(0)
    portable = MotionTransformer(cfg).to(device)
    n_params = sum(p.numel() for p in portable.parameters())
    print(f"config       {args.config}  ({n_params:,} parameters)")
    print(f"intention    {points_note}")
    print(
        f"device       {device}"
        + (
            f" ({torch.cuda.get_device_name(device)})"
            if device.type == "cuda"
            else f" ({torch.get_num_threads()} threads, {os.cpu_count()} cores visible)"
        )
        + ("; glibc allocator tuned (tune_cpu_allocator)" if allocator else "; glibc allocator as it is")
    )
    print(
        f"batch        {args.scenes} scenes x {args.centers} centres = {n_center} rows, {args.objects} agents, "
        f"{args.polylines} polylines x {args.points} points (built in {t_batch:.1f} s)"
    )
    print(f"torch        {torch.__version__}")

    with contextlib.ExitStack() as stack:
        variants: list[Variant] = []
        for name in wanted:
            if name == "portable":
                variants.append(Variant(name, portable, device))
                continue
            model = MotionTransformer(cfg).to(device)
            model.load_state_dict(portable.state_dict())
            if name in ("bf16", "fp16"):
                variants.append(Variant(name, model, device, amp=name))
            elif name == "compile":
                net = acc.compile_model(model, enabled=True, backend=args.compile_backend)
                variants.append(Variant(f"compile ({args.compile_backend})", model, device, net=net, key="compile"))
            elif name == "upstream":
                if device.type != "cpu":
                    print("upstream     skipped: the reference stand-ins of upstream's ops run on the CPU only")
                    continue
                up_model, note = _build_upstream(stack, cfg, portable, dec.INTENTION_POINTS_FILE)
                print(f"upstream     {note}")
                if up_model is not None:
                    variants.append(Variant("upstream", up_model, device))

        if args.peak_of:  # child process: one warm-up step, then the peak of one step of that variant
            v = variants[-1]
            v.train_step(batch)
            _sync(device)
            _reset_peak(device)
            v.train_step(batch)
            _sync(device)
            print(f"PEAK {_peak_bytes(device)}")
            return
        # numerics on the identical initial weights: eval outputs (deterministic) and the first training loss
        # (same RNG seed, so the same dropout masks where the variants draw them in the same order)
        ref_out = variants[0].eval_forward(batch)["pred_trajs"].float()
        for v in variants:
            out = v.eval_forward(batch)["pred_trajs"].float()
            v.eval_diff = ((out - ref_out).abs().max() / ref_out.abs().max().clamp_min(1e-12)).item()
        # first steps (compile happens here), then peak memory of one step per variant
        for v in variants:
            for i in range(max(1, args.warmup)):
                torch.manual_seed(1)
                t = time.perf_counter()
                loss = v.train_step(batch)
                _sync(device)
                v.first_times.append(time.perf_counter() - t)
                if i == 0:
                    v.first_loss = loss
        for v in variants:  # each in a fresh child process: freed memory stays in this one's heap
            v.peak = _peak_in_child(v.key)
        for _ in range(args.steps):  # alternating rounds
            for v in variants:
                v.train_times.append(_timed(lambda v=v: v.train_step(batch), device))
        if not args.no_eval:
            for v in variants:
                v.eval_forward(batch)
            for _ in range(args.steps):
                for v in variants:
                    v.eval_times.append(_timed(lambda v=v: v.eval_forward(batch), device))

        flop_counter = FlopCounterMode(display=False)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # the counter is a per-thread mode: the blocked loops must run on this thread
        try:
            with flop_counter:
                variants[0].train_step(batch)
        finally:
            torch.set_num_threads(threads)
        step_flops = flop_counter.get_total_flops()
        peak_flops = matmul_flops_per_s(device)

        ref = variants[0]
        print(
            f"flops        {step_flops / 1e9:.1f} GFLOP per training step (matrix products, FlopCounterMode); "
            f"this machine's float32 matmul: {peak_flops / 1e9:.0f} GFLOP/s (2048^3, best of 3)"
        )
        print(
            f"{'variant':22s} {'train best':>10s} {'median':>8s} {'eval best':>9s} {'median':>8s} {'peak mem':>9s} "
            f"{'of matmul':>9s} {'eval diff':>9s} {'loss diff':>9s} {'first steps':>12s}"
        )
        for v in variants:
            tb, tm = min(v.train_times), statistics.median(v.train_times)
            eb = f"{min(v.eval_times):9.3f}" if v.eval_times else f"{'-':>9s}"
            em = f"{statistics.median(v.eval_times):8.3f}" if v.eval_times else f"{'-':>8s}"
            diff = abs(v.first_loss - ref.first_loss) / max(abs(ref.first_loss), 1e-12)
            frac = step_flops / tb / peak_flops
            peak = f"{v.peak / 2**20:7.0f}Mi" if v.peak else f"{'-':>9s}"
            print(
                f"{v.name:22s} {tb:9.3f}s {tm:7.3f}s {eb}s {em}s {peak} {frac:8.1%} "
                f"{v.eval_diff:9.1e} {diff:9.1e} {' '.join(f'{t:.1f}' for t in v.first_times):>11s}s"
            )
        print(
            f"(alternating rounds: {args.steps}; train = forward + loss + backward + clip + AdamW; peak mem = "
            f"{'max_memory_allocated' if device.type == 'cuda' else 'peak RSS of the process during one step'}; "
            f"'of matmul' = step FLOPs / best train time / matmul FLOP/s; eval diff = max |pred_trajs - portable's| / "
            f"max |portable's| on the initial weights; loss diff = relative difference of the first training loss, "
            f"same seed)"
        )
        print(f"throughput   portable: {n_center / min(ref.train_times):.1f} centre agents / s training")

    if not args.no_data:
        for line in data_side(full_cfg.DATA_CONFIG, args.scenes, args.data_scenarios, args.workers):
            print(line)


if __name__ == "__main__":
    main()

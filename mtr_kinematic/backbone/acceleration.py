"""Speed-ups around the model: ``torch.compile`` and mixed precision (opt-in), CPU allocator tuning (on by default).

Compiling and autocast are off unless asked for (``--compile``, ``--amp {off,bf16,fp16}``); the float32 eager model
is what the tests compare against. :func:`tune_cpu_allocator` is called on CPU by ``tools/train.py`` and
``tools/test.py`` unless ``--no_tune_cpu_allocator`` is given. What the engine calls::

    from mtr_kinematic.backbone import acceleration as acc

    if acc.compile_requested(cfg, args.compile):            # --compile or OPTIMIZATION.COMPILE: True
        net = acc.compile_model(model, enabled=True)         # same parameters, same state_dict keys
    scaler = acc.make_grad_scaler(args.amp, device)          # GradScaler for fp16, else None
    with acc.autocast(args.amp, device):                     # nullcontext for 'off'
        loss, tb_dict, disp_dict = net(batch)
    (scaler.scale(loss) if scaler else loss).backward()      # then scaler.unscale_/step/update

Numerics (``tests/test_acceleration.py``): compiling changes float summation order only; ``bf16`` / ``fp16``
autocast run the matrix products in 16-bit floats (figures: ``benchmarks/bench_backbone.py``, docs/performance.md).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import math
import sys
from typing import Any, Iterator, Mapping, Optional

import torch
from torch import nn

__all__ = [
    "AMP_MODES",
    "autocast",
    "make_grad_scaler",
    "amp_dtype",
    "compile_requested",
    "compile_model",
    "pad_batch_to_buckets",
    "tune_cpu_allocator",
]

#: Accepted values of ``--amp``.
AMP_MODES = ("off", "bf16", "fp16")
_AMP_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def _check_amp(amp: str) -> str:
    if amp not in AMP_MODES:
        raise ValueError(f"--amp / amp must be one of {list(AMP_MODES)}, got {amp!r}")
    return amp


def amp_dtype(amp: str) -> Optional[torch.dtype]:
    """``'bf16'`` -> ``torch.bfloat16``, ``'fp16'`` -> ``torch.float16``, ``'off'`` -> ``None``."""
    return _AMP_DTYPES.get(_check_amp(amp))


@contextlib.contextmanager
def autocast(amp: str, device: torch.device | str) -> Iterator[None]:
    """Mixed-precision region for the forward pass (and the loss).

    Args:
        amp: ``'off'`` (no-op), ``'bf16'`` or ``'fp16'``.
        device: the model's device (``torch.device`` or string); its type picks the autocast backend
            (``'cpu'`` or ``'cuda'``).

    Inside, matrix products and convolutions run in the 16-bit dtype; PyTorch keeps reductions, norms
    and losses it lists as precision-sensitive in float32. The backward pass needs no context.
    """
    dtype = amp_dtype(amp)
    if dtype is None:
        yield
        return
    device_type = torch.device(device).type
    with torch.autocast(device_type=device_type, dtype=dtype):
        yield


def make_grad_scaler(amp: str, device: torch.device | str) -> Optional["torch.amp.GradScaler"]:
    """A ``torch.amp.GradScaler`` for ``amp='fp16'`` (float16 gradients underflow without loss scaling);
    ``None`` for ``'off'`` and ``'bf16'`` (bfloat16 has float32's exponent range)."""
    if _check_amp(amp) != "fp16":
        return None
    return torch.amp.GradScaler(torch.device(device).type)


def compile_requested(cfg: Mapping[str, Any], flag: Optional[bool] = None) -> bool:
    """Whether to compile: the command-line ``--compile`` flag (when True) or ``OPTIMIZATION.COMPILE``.

    Args:
        cfg: the full config (with an optional ``OPTIMIZATION`` section) or ``None``.
        flag: the ``--compile`` flag; ``None``/``False`` defers to the config.

    Raises:
        TypeError: ``OPTIMIZATION.COMPILE`` is present but not a boolean.
    """
    if flag:
        return True
    optimization = (cfg or {}).get("OPTIMIZATION", None) if isinstance(cfg, Mapping) else None
    value = optimization.get("COMPILE", False) if isinstance(optimization, Mapping) else False
    if not isinstance(value, bool):
        raise TypeError(f"OPTIMIZATION.COMPILE must be true or false, got {value!r}")
    return value


def _round_up(n: int, bucket: int) -> int:
    return int(math.ceil(max(n, 1) / bucket) * bucket)


def pad_batch_to_buckets(batch_dict: dict, agent_bucket: int = 32, polyline_bucket: int = 64) -> dict:
    """Pad the agent and polyline dims of a collated batch up to multiples of the buckets.

    The padding is what ``collate_batch`` already does for scenes with fewer agents or polylines: zeros
    and all-False masks. Padded agents and polylines are invalid tokens, which every part of the model
    excludes (kNN, attention, BatchNorm statistics, map collection, losses), so outputs and loss are
    unchanged; only the agent/polyline dims of the per-token outputs (``obj_feature``, ``map_feature``...)
    grow. Under ``torch.compile`` this keeps the number of distinct input shapes, hence recompiles, small.

    Args:
        batch_dict: ``{'input_dict': {...}, ...}`` as ``collate_batch`` returns it; tensors whose key
            starts with ``obj_`` (``map_``) and whose dim 1 is the agent (polyline) count are padded.
        agent_bucket, polyline_bucket: positive bucket sizes.

    Returns:
        A shallow copy of ``batch_dict`` with a new ``input_dict`` (the input is not modified).
    """
    if agent_bucket <= 0 or polyline_bucket <= 0:
        raise ValueError(f"pad_batch_to_buckets: buckets must be positive, got {agent_bucket}, {polyline_bucket}")
    input_dict = batch_dict["input_dict"]
    for key in ("obj_trajs", "map_polylines"):
        if key not in input_dict:
            raise KeyError(f"pad_batch_to_buckets: batch_dict['input_dict'] lacks {key!r}")
    sizes = {"obj_": int(input_dict["obj_trajs"].shape[1]), "map_": int(input_dict["map_polylines"].shape[1])}
    targets = {"obj_": _round_up(sizes["obj_"], agent_bucket), "map_": _round_up(sizes["map_"], polyline_bucket)}
    padded = dict(input_dict)
    for key, value in input_dict.items():
        prefix = key[:4]
        if prefix not in sizes or not isinstance(value, torch.Tensor) or value.dim() < 2:
            continue
        if value.shape[1] != sizes[prefix] or targets[prefix] == sizes[prefix]:
            continue
        extra = value.new_zeros(value.shape[0], targets[prefix] - sizes[prefix], *value.shape[2:])
        padded[key] = torch.cat([value, extra], dim=1)
    out = dict(batch_dict)
    out["input_dict"] = padded
    return out


def _pad_hook(agent_bucket: int, polyline_bucket: int):
    def hook(module: nn.Module, args: tuple, kwargs: dict):
        if args and isinstance(args[0], dict) and "input_dict" in args[0]:
            return (pad_batch_to_buckets(args[0], agent_bucket, polyline_bucket),) + tuple(args[1:]), kwargs
        return None

    return hook


def compile_model(
    model: nn.Module,
    enabled: bool = True,
    *,
    pad_to_buckets: bool = True,
    agent_bucket: int = 32,
    polyline_bucket: int = 64,
    **compile_kwargs: Any,
) -> nn.Module:
    """``torch.compile`` a model (or return it unchanged when ``enabled`` is False).

    The data-dependent parts (kNN, map collection, the blocked local-attention products, the compaction
    of valid tokens) run eagerly: they are marked ``torch.compiler.disable`` and form graph breaks; the
    dense parts in between (projections, MLPs, norms, dense attention, heads, losses) are compiled.

    Args:
        model: e.g. a ``MotionTransformer``; its parameters are shared with the returned module, whose
            ``_orig_mod`` is ``model`` (checkpoints keep upstream's keys when written from ``model``).
        enabled: False returns ``model`` itself.
        pad_to_buckets: pad every batch with :func:`pad_batch_to_buckets` (a forward pre-hook on
            ``model``) so that shapes repeat and recompiles stay rare.
        agent_bucket, polyline_bucket: the bucket sizes.
        **compile_kwargs: passed to ``torch.compile`` (default ``dynamic=True``; e.g. ``backend='aot_eager'``,
            ``mode='max-autotune'``).

    Returns:
        The compiled module (``torch._dynamo.eval_frame.OptimizedModule``) or ``model``.
    """
    if not enabled:
        return model
    if pad_to_buckets and not getattr(model, "_mtr_bucket_hook", None):
        model._mtr_bucket_hook = model.register_forward_pre_hook(
            _pad_hook(agent_bucket, polyline_bucket), with_kwargs=True
        )
    compile_kwargs.setdefault("dynamic", True)
    return torch.compile(model, **compile_kwargs)


_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4


def tune_cpu_allocator() -> bool:
    """Keep freed memory in the process heap instead of returning it to the OS (glibc ``mallopt``).

    PyTorch's CPU tensors come from ``malloc``; glibc serves large blocks with fresh ``mmap`` pages and
    unmaps them on free, so every large temporary of every step pays page faults again (measured on the
    2-core box: about a fifth of a training step's CPU time is in the kernel). With ``M_MMAP_MAX = 0`` and
    an unbounded trim threshold the blocks are reused. Process-wide and irreversible: call it once,
    early, in a training or benchmark process (the engine may do so on CPU). The peak RSS stays at its
    high-water mark instead of shrinking between steps. Numbers are unaffected.

    Returns:
        True when both settings were applied (glibc Linux), False elsewhere (nothing changed).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1))

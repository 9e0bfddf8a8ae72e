"""Run upstream MTR (sshaoshuai/MTR) on the CPU inside tests, without building its CUDA extensions.

:func:`import_upstream_mtr` is a context manager that, for its duration,

1. puts the upstream work tree first on ``sys.path`` (``mtr`` is an implicit namespace package);
2. installs stand-in modules for the two compiled extensions ``mtr.ops.knn.knn_cuda`` and
   ``mtr.ops.attention.attention_cuda`` in ``sys.modules`` before anything imports them (calling one of
   their functions raises, so a missed code path cannot silently run);
3. replaces the Python wrappers the model calls, ``knn_utils.knn_batch_mlogk``,
   ``attention_utils_v2.attention_weight_computation`` and ``attention_value_computation``, by pure-torch
   functions with the kernels' semantics (written below as plain gathers, independent of
   ``mtr_kinematic.backbone.ops``; ``ops="portable"`` uses the portable package's ops instead);
4. makes ``torch.Tensor.cuda`` and ``torch.nn.Module.cuda`` return their argument unchanged (upstream
   hard-codes ``.cuda()``), so upstream runs on the CPU;
5. points upstream's global ``mtr.config.cfg.ROOT_DIR`` at a temporary folder in which
   ``data/waymo/cluster_64_center_dict.pkl`` links to the intention-points file you pass, so the stock
   ``INTENTION_POINTS_FILE`` works unchanged.

Everything is undone on exit (patched attributes, ``sys.path``, every ``mtr`` / ``mtr.*`` module), so
upstream objects must be used inside the ``with`` block.

Kernel semantics reproduced (``mtr/ops/*/src/*_v2.cu``, ``knn_gpu.cu``):

- kNN: for each point, the ``k`` candidates of its own sample with the smallest squared 3-D distance,
  indices local to the sample, ``-1`` where the sample has fewer than ``k`` candidates (int32). The CUDA
  heap returns them in heap order; the attention that consumes them is order-invariant.
- attention weights ``(Q, L, H)``: ``sum_d q[i, h, d] * k[start(b_i) + idx[i, l], h, d]``; 0 where idx = -1.
- attention values ``(Q, H, D)``: ``sum_l w[i, l, h] * v[start(b_i) + idx[i, l], h, :]`` over idx != -1,
  with ``start(b)`` the sum of ``key_batch_cnt`` of the samples before ``b``.
"""

from __future__ import annotations

import contextlib
import copy
import os
import sys
import tempfile
import types
from pathlib import Path
from typing import Any, Iterator, Mapping

import torch

STOCK_INTENTION_POINTS = "data/waymo/cluster_64_center_dict.pkl"
UPSTREAM_100PCT_YAML = Path("tools") / "cfgs" / "waymo" / "mtr+100_percent_data.yaml"

#: The project's ~2M configuration (``cfgs/waymo/_base_/mtr_2m.yaml``; overrides of upstream's 100% yaml MODEL section).
TWO_M_OVERRIDES: dict[str, dict[str, Any]] = {
    "CONTEXT_ENCODER": {
        "D_MODEL": 128,
        "NUM_ATTN_LAYERS": 2,
        "NUM_ATTN_HEAD": 2,
        "USE_LOCAL_ATTN": True,
        "NUM_CHANNEL_IN_MLP_AGENT": 128,
    },
    "MOTION_DECODER": {"D_MODEL": 128, "NUM_DECODER_LAYERS": 2, "NUM_ATTN_HEAD": 2, "MAP_D_MODEL": 64},
}


# ------------------------------------------------------------------------------- reference ops
def reference_knn_batch_mlogk(xyz, query_xyz, batch_idxs, query_batch_offsets, k):
    """Pure-torch ``knn_batch_mlogk``: ``(n, 3)``, ``(m, 3)``, ``(n,)``, ``(B + 1,)``, k -> ``(n, k)`` int32."""
    n = xyz.shape[0]
    out = torch.full((n, k), -1, dtype=torch.int32, device=xyz.device)
    offsets = [int(o) for o in query_batch_offsets.tolist()]
    for b in range(len(offsets) - 1):
        rows = torch.nonzero(batch_idxs.long() == b).flatten()
        cand = query_xyz[offsets[b] : offsets[b + 1]]
        if rows.numel() == 0 or cand.shape[0] == 0:
            continue
        diff = xyz[rows][:, None, :] - cand[None, :, :]
        d2 = diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1] + diff[..., 2] * diff[..., 2]
        kk = min(k, cand.shape[0])
        idx = d2.topk(kk, dim=1, largest=False, sorted=True).indices
        out[rows, :kk] = idx.to(torch.int32)
    return out


def _absolute_keys(key_batch_cnt, index_pair_batch, index_pair):
    starts = torch.cumsum(key_batch_cnt.long(), 0) - key_batch_cnt.long()
    valid = index_pair.long() >= 0
    absolute = starts[index_pair_batch.long()][:, None] + index_pair.long()
    return torch.where(valid, absolute, torch.zeros_like(absolute)), valid


def reference_attention_weight_computation(
    query_batch_cnt, key_batch_cnt, index_pair_batch, index_pair, query_features, key_features
):
    """Pure-torch local attention logits: ``(Q, H, D)`` queries, ``(K, H, D)`` keys -> ``(Q, L, H)``."""
    absolute, valid = _absolute_keys(key_batch_cnt, index_pair_batch, index_pair)
    keys = key_features[absolute]  # (Q, L, H, D)
    logits = (keys * query_features[:, None, :, :]).sum(dim=-1)
    return logits * valid[..., None].to(logits.dtype)


def reference_attention_value_computation(
    query_batch_cnt, key_batch_cnt, index_pair_batch, index_pair, attn_weight, value_features
):
    """Pure-torch local attention output: ``(Q, L, H)`` weights, ``(K, H, D)`` values -> ``(Q, H, D)``."""
    absolute, valid = _absolute_keys(key_batch_cnt, index_pair_batch, index_pair)
    values = value_features[absolute]  # (Q, L, H, D)
    w = attn_weight * valid[..., None].to(attn_weight.dtype)
    return (w[..., None] * values).sum(dim=1)


def _stub_extension(name: str) -> types.ModuleType:
    module = types.ModuleType(name)
    module.__doc__ = "stand-in for an unbuilt MTR CUDA extension (mtr_kinematic/testing/upstream.py)"

    def __getattr__(attr: str):
        if attr.startswith("__"):
            raise AttributeError(attr)

        def _refuse(*args, **kwargs):
            raise RuntimeError(
                f"{name}.{attr} is a stand-in: the CUDA extension was not built; "
                "mtr_kinematic.testing.upstream should have replaced the Python wrapper calling it"
            )

        return _refuse

    module.__getattr__ = __getattr__  # type: ignore[attr-defined]
    return module


# ------------------------------------------------------------------------------- the context
@contextlib.contextmanager
def import_upstream_mtr(
    mtr_root: str | os.PathLike, intention_points_file: str | os.PathLike | None = None, ops: str = "reference"
) -> Iterator[types.SimpleNamespace]:
    """Make upstream MTR importable and runnable on the CPU for the ``with`` block.

    Args:
        mtr_root: an upstream work tree (holds ``mtr/models/model.py``); never modified.
        intention_points_file: the ``cluster_64_center_dict.pkl`` to serve as upstream's stock
            ``data/waymo/cluster_64_center_dict.pkl`` (needed to build a decoder).
        ops: ``"reference"`` (the gathers above), ``"portable"`` (``mtr_kinematic.backbone.ops``) or
            ``"compiled"``: upstream's own CUDA extensions, built in the work tree (``python setup.py build_ext
            --inplace``); nothing is stubbed or patched then but the intention-point root (a CUDA machine only).

    Yields:
        A namespace with ``mtr_root``, ``MotionTransformer`` (upstream's class), ``model_module``,
        ``config_module`` (``mtr.config``), ``cfg_from_yaml_file`` and ``load_cfg(path)`` (a fresh
        EasyDict loaded by upstream's own loader).
    """
    root = Path(mtr_root).expanduser().resolve()
    if not (root / "mtr" / "models" / "model.py").is_file():
        raise FileNotFoundError(f"{root} is not an upstream MTR work tree (mtr/models/model.py missing)")
    if ops == "reference":
        knn_fn = reference_knn_batch_mlogk
        weight_fn, value_fn = reference_attention_weight_computation, reference_attention_value_computation
    elif ops == "portable":
        from mtr_kinematic.backbone import ops as portable_ops

        knn_fn = portable_ops.knn_batch_mlogk
        weight_fn = portable_ops.attention_weight_computation
        value_fn = portable_ops.attention_value_computation
    elif ops != "compiled":
        raise ValueError(f"ops={ops!r}; allowed values: 'reference', 'portable', 'compiled'")

    def _is_mtr(name: str) -> bool:
        return name == "mtr" or name.startswith("mtr.")

    # another test may have imported parts of upstream without the stand-ins: set them aside for the
    # duration (a fresh import is needed so that the stand-ins and patches take effect), restore on exit
    saved_modules = {n: sys.modules.pop(n) for n in [n for n in sys.modules if _is_mtr(n)]}
    saved_path = list(sys.path)
    saved_tensor_cuda, saved_module_cuda = torch.Tensor.cuda, torch.nn.Module.cuda
    restores: list[tuple[Any, str, Any]] = []
    tmp = tempfile.TemporaryDirectory(prefix="mtr_root_")
    try:
        sys.path.insert(0, str(root))
        import importlib

        if ops != "compiled":
            for ext in ("mtr.ops.knn.knn_cuda", "mtr.ops.attention.attention_cuda"):
                sys.modules[ext] = _stub_extension(ext)
            torch.Tensor.cuda = lambda self, *args, **kwargs: self  # type: ignore[method-assign]
            torch.nn.Module.cuda = lambda self, *args, **kwargs: self  # type: ignore[method-assign]
            knn_utils = importlib.import_module("mtr.ops.knn.knn_utils")
            attention_v2 = importlib.import_module("mtr.ops.attention.attention_utils_v2")
            for module, attr, fn in (
                (knn_utils, "knn_batch_mlogk", knn_fn),
                (attention_v2, "attention_weight_computation", weight_fn),
                (attention_v2, "attention_value_computation", value_fn),
            ):
                restores.append((module, attr, getattr(module, attr)))
                setattr(module, attr, fn)

        config_module = importlib.import_module("mtr.config")
        restores.append((config_module.cfg, "ROOT_DIR", config_module.cfg.ROOT_DIR))
        fake_root = Path(tmp.name)
        if intention_points_file is not None:
            target = fake_root / STOCK_INTENTION_POINTS
            target.parent.mkdir(parents=True)
            target.symlink_to(Path(intention_points_file).expanduser().resolve())
        config_module.cfg.ROOT_DIR = fake_root
        model_module = importlib.import_module("mtr.models.model")

        def load_cfg(path: str | os.PathLike):
            from easydict import EasyDict

            return config_module.cfg_from_yaml_file(str(path), EasyDict())

        yield types.SimpleNamespace(
            mtr_root=root,
            MotionTransformer=model_module.MotionTransformer,
            model_module=model_module,
            config_module=config_module,
            cfg_from_yaml_file=config_module.cfg_from_yaml_file,
            load_cfg=load_cfg,
        )
    finally:
        for obj, attr, old in reversed(restores):
            if isinstance(obj, dict):
                obj[attr] = old
            setattr(obj, attr, old)
        torch.Tensor.cuda, torch.nn.Module.cuda = saved_tensor_cuda, saved_module_cuda  # type: ignore[method-assign]
        sys.path[:] = saved_path
        for name in [n for n in sys.modules if _is_mtr(n)]:
            del sys.modules[name]
        sys.modules.update(saved_modules)
        tmp.cleanup()


# ------------------------------------------------------------------------------- configs
def apply_overrides(section: Mapping, overrides: Mapping) -> Any:
    """A deep copy of ``section`` with ``overrides`` merged in (nested mappings recurse)."""
    out = copy.deepcopy(section)
    for key, val in overrides.items():
        if isinstance(val, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = apply_overrides(out[key], val)
        else:
            out[key] = val
    return out


def two_m_model_config(model_cfg: Mapping) -> Any:
    """The MODEL section of the project's ~2M configuration, from the 100% yaml's MODEL section."""
    return apply_overrides(model_cfg, TWO_M_OVERRIDES)


def without_dropout(model_cfg: Mapping) -> Any:
    """The MODEL section with ``DROPOUT_OF_ATTN = 0.0`` in encoder and decoder (for exact comparisons)."""
    return apply_overrides(
        model_cfg, {"CONTEXT_ENCODER": {"DROPOUT_OF_ATTN": 0.0}, "MOTION_DECODER": {"DROPOUT_OF_ATTN": 0.0}}
    )


def count_parameters(module: torch.nn.Module) -> int:
    """Number of parameter elements (buffers excluded)."""
    return sum(p.numel() for p in module.parameters())

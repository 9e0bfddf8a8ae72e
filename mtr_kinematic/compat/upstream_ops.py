"""Upstream MTR's compiled-op wrappers in pure PyTorch, for a checkout whose CUDA ops were not built.

Patch ``0001-optional-compiled-ops.patch`` makes ``mtr/ops/knn/knn_utils.py`` and
``mtr/ops/attention/attention_utils{,_v2}.py`` import these names when ``knn_cuda`` /
``attention_cuda`` are missing; built ops are used as before. They run on whatever device their inputs
are on (CPU or CUDA) and are differentiable through plain tensor ops (the kNN has no gradient, as
upstream's). The computations are :mod:`mtr_kinematic.backbone.ops` (imported on first call, so
importing this module stays cheap); this module only fixes the calling convention.

Layout (upstream's): the points / queries / keys of all samples of a batch are stacked along dim 0.

- kNN: ``xyz (n, 3)`` points, ``query_xyz (m, 3)`` candidates, ``batch_idxs (n,)`` int sample of each
  point, ``query_batch_offsets (B + 1,)`` int offsets of each sample's candidates; returns ``(n, k)``
  int32 indices local to the sample, ``-1`` where a sample has fewer than ``k`` candidates.
- local attention: ``index_pair (Q, L)`` key indices local to the query's sample
  ``index_pair_batch[i]`` (``-1`` = none), ``key_batch_cnt (B,)`` keys per sample;
  weights ``(Q, L, H)`` = <q_i, k_j> (0 at -1 entries), values ``(Q, H, D)`` = sum_j w_ij v_j.
"""

from __future__ import annotations

import torch

__all__ = ["attention_value_computation", "attention_weight_computation", "knn_batch", "knn_batch_mlogk"]

#: upstream's ``knn_batch_mlogk`` refuses k above this (its CUDA heap size); kept for the same contract
MAX_K = 128


def _ops():
    from mtr_kinematic.backbone import ops

    return ops


def _check_2d(name: str, x: torch.Tensor, width: int | None = None) -> None:
    if x.dim() != 2 or (width is not None and x.shape[1] != width):
        want = f"(N, {width})" if width is not None else "2-D"
        raise ValueError(f"{name} must be {want}, got shape {tuple(x.shape)}")


def knn_batch_mlogk(
    xyz: torch.Tensor, query_xyz: torch.Tensor, batch_idxs: torch.Tensor, query_batch_offsets: torch.Tensor, k: int
) -> torch.Tensor:
    """``knn_utils.knn_batch_mlogk``: the ``k`` nearest candidates (3-D distance) of every point.

    Args:
        xyz: ``(n, 3)`` float points.
        query_xyz: ``(m, 3)`` float candidates, stacked by sample.
        batch_idxs: ``(n,)`` int sample index of each point.
        query_batch_offsets: ``(B + 1,)`` int, ``offsets[-1] == m``.
        k: neighbours per point, at most :data:`MAX_K`.

    Returns:
        ``(n, k)`` int32 candidate indices local to each point's sample, -1 padded.
    """
    _check_2d("xyz", xyz, 3)
    _check_2d("query_xyz", query_xyz, 3)
    if not 0 < int(k) <= MAX_K:
        raise ValueError(f"knn_batch_mlogk: k={k} must be in 1..{MAX_K} (upstream's limit)")
    return _ops().knn_batch_mlogk(xyz, query_xyz, batch_idxs, query_batch_offsets, int(k)).to(torch.int32).contiguous()


def knn_batch(
    xyz: torch.Tensor, query_xyz: torch.Tensor, batch_idxs: torch.Tensor, query_batch_offsets: torch.Tensor, k: int
) -> torch.Tensor:
    """``knn_utils.knn_batch`` (unused by MTR's models): as :func:`knn_batch_mlogk` without the k limit,
    but, like upstream, ``k`` must not exceed the number of candidates ``m``."""
    _check_2d("xyz", xyz, 3)
    _check_2d("query_xyz", query_xyz, 3)
    if not 0 < int(k) <= query_xyz.shape[0]:
        raise ValueError(f"knn_batch: k={k} must be in 1..m={query_xyz.shape[0]} (the number of candidates)")
    return _ops().knn_batch_mlogk(xyz, query_xyz, batch_idxs, query_batch_offsets, int(k)).to(torch.int32).contiguous()


def attention_weight_computation(
    query_batch_cnt: torch.Tensor,
    key_batch_cnt: torch.Tensor,
    index_pair_batch: torch.Tensor,
    index_pair: torch.Tensor,
    query_features: torch.Tensor,
    key_features: torch.Tensor,
) -> torch.Tensor:
    """``attention_utils_v2.attention_weight_computation``: ``(Q, H, D)`` queries and ``(K, H, D)`` keys
    -> ``(Q, L, H)`` dot products over ``index_pair``; ``query_batch_cnt (B,)`` is accepted and unused."""
    _check_2d("index_pair", index_pair)
    if query_features.shape[0] != index_pair.shape[0]:
        raise ValueError(f"query_features has {query_features.shape[0]} rows, index_pair {index_pair.shape[0]}")
    out = _ops().attention_weight_computation(
        query_batch_cnt, key_batch_cnt, index_pair_batch, index_pair, query_features, key_features
    )
    return out.contiguous()  # like the kernel's fresh buffer: upstream calls .view() on it


def attention_value_computation(
    query_batch_cnt: torch.Tensor,
    key_batch_cnt: torch.Tensor,
    index_pair_batch: torch.Tensor,
    index_pair: torch.Tensor,
    attn_weight: torch.Tensor,
    value_features: torch.Tensor,
) -> torch.Tensor:
    """``attention_utils_v2.attention_value_computation``: ``(Q, L, H)`` weights and ``(K, H, D)`` values
    -> ``(Q, H, D)`` weighted sums over ``index_pair``; ``query_batch_cnt (B,)`` is accepted and unused."""
    _check_2d("index_pair", index_pair)
    if attn_weight.shape[:2] != index_pair.shape:
        raise ValueError(f"attn_weight {tuple(attn_weight.shape)} does not match index_pair {tuple(index_pair.shape)}")
    out = _ops().attention_value_computation(
        query_batch_cnt, key_batch_cnt, index_pair_batch, index_pair, attn_weight, value_features
    )
    return out.contiguous()  # like the kernel's fresh buffer: upstream calls .view() on it

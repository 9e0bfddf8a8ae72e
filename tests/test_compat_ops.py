"""mtr_kinematic.compat.upstream_ops: upstream's op-wrapper contract (what patch 0001 substitutes).

Checked against the plain-gather reference semantics in mtr_kinematic/testing/upstream.py (written from the CUDA
kernels' documented behaviour), on several samples of different sizes, with -1 padding.
"""

from __future__ import annotations

import pytest
import torch

from mtr_kinematic.compat import upstream_ops
from mtr_kinematic.testing.upstream import (
    reference_attention_value_computation,
    reference_attention_weight_computation,
    reference_knn_batch_mlogk,
)


def _stacked(seed: int = 0, counts=(7, 3, 12)):
    g = torch.Generator().manual_seed(seed)
    counts_t = torch.tensor(counts, dtype=torch.int32)
    n = int(counts_t.sum())
    xyz = torch.randn(n, 3, generator=g)
    batch = torch.repeat_interleave(torch.arange(len(counts)), counts_t.long()).int()
    offsets = torch.zeros(len(counts) + 1, dtype=torch.int32)
    offsets[1:] = torch.cumsum(counts_t, 0)
    return xyz, batch, offsets, counts_t


def test_knn_matches_reference_and_contract():
    xyz, batch, offsets, _ = _stacked()
    got = upstream_ops.knn_batch_mlogk(xyz, xyz, batch, offsets, 5)
    want = reference_knn_batch_mlogk(xyz, xyz, batch, offsets, 5)
    assert got.dtype == torch.int32 and got.shape == (xyz.shape[0], 5) and got.is_contiguous()
    # the CUDA heap returns neighbours in heap order: compare the sets (sorted rows); -1 pads short samples
    torch.testing.assert_close(got.sort(dim=1).values, want.sort(dim=1).values)
    assert (got[batch == 1] == -1).sum(dim=1).eq(2).all()  # 3 candidates for k = 5
    with pytest.raises(ValueError, match=r"k=129 must be in 1\.\.128"):
        upstream_ops.knn_batch_mlogk(xyz, xyz, batch, offsets, 129)
    with pytest.raises(ValueError, match=r"xyz must be \(N, 3\)"):
        upstream_ops.knn_batch_mlogk(xyz[:, :2], xyz, batch, offsets, 3)


def test_local_attention_matches_reference_and_is_differentiable():
    _, batch, _, counts = _stacked(seed=1)
    g = torch.Generator().manual_seed(2)
    total, heads, dim, local = int(counts.sum()), 2, 4, 6
    index_pair = torch.stack([torch.randint(0, int(counts[b]), (local,), generator=g) for b in batch.long()]).int()
    index_pair[::3, -2:] = -1
    q = torch.randn(total, heads, dim, generator=g, requires_grad=True)
    k = torch.randn(total, heads, dim, generator=g, requires_grad=True)
    v = torch.randn(total, heads, dim, generator=g, requires_grad=True)
    args = (counts, counts, batch, index_pair)
    w = upstream_ops.attention_weight_computation(*args, q, k)
    torch.testing.assert_close(w, reference_attention_weight_computation(*args, q, k))
    out = upstream_ops.attention_value_computation(*args, w.softmax(dim=1), v)
    torch.testing.assert_close(out, reference_attention_value_computation(*args, w.softmax(dim=1), v))
    assert w.is_contiguous() and out.is_contiguous() and out.shape == (total, heads, dim)
    out.sum().backward()
    assert all(t.grad is not None and torch.isfinite(t.grad).all() for t in (q, k, v))
    with pytest.raises(ValueError, match="does not match index_pair"):
        upstream_ops.attention_value_computation(*args, w[:, :-1], v)

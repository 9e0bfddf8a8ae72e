"""k-nearest-neighbour search within each sample of a batch, in pure PyTorch.

Semantics follow MTR's ``knn_batch_mlogk`` CUDA op: distances are squared 3-D Euclidean distances
(x, y, z), neighbours are searched only among the tokens of the query's own sample, the returned
indices are *local to that sample* (0 = the sample's first token), and rows are padded with ``-1``
when the sample has fewer than ``k`` tokens. The CUDA op returns neighbours in heap order; here they
come sorted by increasing distance. Neighbours at exactly equal distance may be picked differently
(the attention that consumes them is invariant to order, not to ties at the k-th place).

Ties: two candidates at exactly the same squared distance are ordered by ``torch.topk``, which does
not promise an order between equal values (neither does the CUDA op's heap); when such a tie sits at
the k-th place, which of the two is returned is unspecified.

The forms (:mod:`..kernels`): the ``reference`` one here, one ``(B, Nq, Nb)`` distance tensor and one ``topk``;
``cpu`` (:mod:`..kernels.cpu.knn`) cache-sized blocks spread over the threads with a two-stage selection;
``device`` (:mod:`..kernels.device.knn`) the reference in blocks of whole samples when the batch's temporaries
exceed the device's share.
"""

from __future__ import annotations

import torch

from ..kernels import form, register_form, requested_kernels, resolve_path
from ._compat import eager_only, stable_argsort

__all__ = ["knn_dense", "knn_stacked", "knn_batch_mlogk", "batch_offsets_from_counts", "knn_padded"]


def batch_offsets_from_counts(counts: torch.Tensor) -> torch.Tensor:
    """``(B,)`` counts -> ``(B + 1,)`` exclusive offsets ``[0, c0, c0 + c1, ...]`` (same dtype/device)."""
    return torch.cat([counts.new_zeros(1), counts.cumsum(0).to(counts.dtype)])


@register_form("knn", "reference")
def knn_padded(query: torch.Tensor, base: torch.Tensor, base_mask: torch.Tensor, k: int) -> torch.Tensor:
    """Nearest valid ``base`` columns for every query row, per sample (the ``reference`` form of the op ``knn``).

    Args:
        query: ``(B, Nq, 3)`` finite float.
        base: ``(B, Nb, 3)`` float.
        base_mask: ``(B, Nb)`` bool, which base columns exist.
        k: neighbours per query.

    Returns:
        ``(B, Nq, k)`` int64 column indices into ``base`` (sorted by distance), -1 where the sample has
        fewer than ``k`` valid columns.

    The ``(B, Nq, Nb)`` squared distances of the whole batch (``dx*dx + dy*dy + dz*dz``, the arithmetic of every
    form), missing columns at ``+inf``, one ``topk`` per row.
    """
    num_samples, nq, _ = query.shape
    nb = base.shape[1]
    kk = min(k, nb)
    if kk == 0 or nq == 0:
        return torch.full((num_samples, nq, k), -1, dtype=torch.long, device=query.device)
    dist = (query[:, :, None, 0] - base[:, None, :, 0]).square()
    dist += (query[:, :, None, 1] - base[:, None, :, 1]).square()
    dist += (query[:, :, None, 2] - base[:, None, :, 2]).square()
    dist.masked_fill_(~base_mask[:, None, :], float("inf"))
    vals, cols = dist.topk(kk, dim=-1, largest=False, sorted=True)
    cols = cols.masked_fill_(torch.isinf(vals), -1)
    return cols if kk == k else torch.nn.functional.pad(cols, (0, k - kk), value=-1)


@eager_only  # data-dependent shapes and Python loops: always eager (a graph break)
def knn_dense(pos: torch.Tensor, mask: torch.Tensor, k: int, kernels: str = "auto") -> torch.Tensor:
    """kNN among the valid tokens of each sample of a padded batch.

    Args:
        pos: ``(B, N, 3)`` float token positions (x, y, z), e.g. agent frame, metres.
        mask: ``(B, N)`` bool, valid tokens.
        k: neighbours per token (a token is its own nearest neighbour).
        kernels: the requested kernel path (one of :data:`..kernels.KERNELS`).

    Returns:
        ``(B, N, k)`` int64. For a valid token, the indices of its ``k`` nearest valid tokens *in the
        compacted order of its sample* (the j-th valid token of the sample has index j), i.e. the
        indices MTR's op returns for ``pos[mask]``; -1 pads rows of samples with fewer than ``k`` valid
        tokens. Rows of invalid tokens are all -1.
    """
    if pos.dim() != 3 or pos.shape[-1] != 3:
        raise ValueError(f"knn_dense: pos must be (B, N, 3), got {tuple(pos.shape)}")
    if mask.shape != pos.shape[:2] or mask.dtype != torch.bool:
        raise ValueError(
            f"knn_dense: mask must be a bool (B, N) = {tuple(pos.shape[:2])} tensor, "
            f"got {mask.dtype} {tuple(mask.shape)}"
        )
    if k <= 0:
        raise ValueError(f"knn_dense: k must be positive, got {k}")
    cols = form("knn", resolve_path(kernels, pos))(pos, pos, mask, k)  # (B, N, k), columns of the padded layout
    compact_rank = mask.long().cumsum(dim=1) - 1  # (B, N)
    found = cols >= 0
    local = compact_rank.gather(1, cols.clamp_min(0).flatten(1)).view_as(cols)
    local = torch.where(found & mask[:, :, None], local, torch.full_like(local, -1))
    return local


def _rank_within_group(group: torch.Tensor, num_groups: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Position of every row inside its group and the group sizes (rows keep their relative order)."""
    counts = torch.bincount(group, minlength=num_groups)
    starts = counts.cumsum(0) - counts
    order = stable_argsort(group)
    rank = torch.empty_like(group)
    rank[order] = torch.arange(group.numel(), device=group.device) - starts[group[order]]
    return rank, counts


@eager_only  # data-dependent shapes and Python loops: always eager (a graph break)
def knn_stacked(
    query_xyz: torch.Tensor,
    query_batch: torch.Tensor,
    base_xyz: torch.Tensor,
    base_offsets: torch.Tensor,
    k: int,
    kernels: str = "auto",
) -> torch.Tensor:
    """kNN for stacked points (the layout of MTR's op).

    Args:
        query_xyz: ``(n, 3)`` float, points whose neighbours are wanted.
        query_batch: ``(n,)`` int, sample of each query point.
        base_xyz: ``(m, 3)`` float, candidate neighbours stacked by sample.
        base_offsets: ``(B + 1,)`` int, sample ``b`` owns ``base_xyz[base_offsets[b]:base_offsets[b + 1]]``.
        k: neighbours per query.
        kernels: the requested kernel path (one of :data:`..kernels.KERNELS`).

    Returns:
        ``(n, k)`` int64 indices local to the query's sample (``base_offsets[b] + idx`` is the stacked
        row), sorted by distance, -1 padded.
    """
    if query_xyz.dim() != 2 or query_xyz.shape[-1] != 3 or base_xyz.dim() != 2 or base_xyz.shape[-1] != 3:
        raise ValueError(
            f"knn_stacked: query_xyz and base_xyz must be (n, 3) and (m, 3), got "
            f"{tuple(query_xyz.shape)} and {tuple(base_xyz.shape)}"
        )
    if k <= 0:
        raise ValueError(f"knn_stacked: k must be positive, got {k}")
    device = query_xyz.device
    base_offsets = base_offsets.to(device=device, dtype=torch.long)
    query_batch = query_batch.to(device=device, dtype=torch.long)
    num_samples = base_offsets.numel() - 1
    if int(base_offsets[-1]) != base_xyz.shape[0]:
        raise ValueError(
            f"knn_stacked: base_offsets[-1]={int(base_offsets[-1])} must equal the number of "
            f"base points {base_xyz.shape[0]}"
        )
    base_counts = base_offsets[1:] - base_offsets[:-1]
    base_batch = torch.repeat_interleave(torch.arange(num_samples, device=device), base_counts)
    base_rank = torch.arange(base_xyz.shape[0], device=device) - base_offsets[base_batch]
    q_rank, q_counts = _rank_within_group(query_batch, num_samples)
    nb = int(base_counts.max()) if num_samples else 0
    nq = int(q_counts.max()) if query_batch.numel() else 0
    base_pad = base_xyz.new_zeros(num_samples, nb, 3)
    base_mask = torch.zeros(num_samples, nb, dtype=torch.bool, device=device)
    base_pad[base_batch, base_rank] = base_xyz
    base_mask[base_batch, base_rank] = True
    query_pad = query_xyz.new_zeros(num_samples, nq, 3)
    query_pad[query_batch, q_rank] = query_xyz
    cols = form("knn", resolve_path(kernels, query_xyz))(query_pad, base_pad, base_mask, k)
    return cols[query_batch, q_rank]


def knn_batch_mlogk(
    xyz: torch.Tensor, query_xyz: torch.Tensor, batch_idxs: torch.Tensor, query_batch_offsets: torch.Tensor, k: int
) -> torch.Tensor:
    """Drop-in for upstream's ``knn_utils.knn_batch_mlogk`` (same argument order and names).

    Args:
        xyz: ``(n, 3)`` points whose neighbours are wanted.
        query_xyz: ``(m, 3)`` candidate neighbours, stacked by sample (upstream's naming).
        batch_idxs: ``(n,)`` int sample of every ``xyz`` row.
        query_batch_offsets: ``(B + 1,)`` int offsets of the samples in ``query_xyz``.
        k: neighbours per point.

    Returns:
        ``(n, k)`` int32 local indices, -1 padded (upstream returns int32 too).
    """
    path = requested_kernels("auto", where="the kernels of knn_batch_mlogk")  # upstream's caller passes none
    return knn_stacked(xyz, batch_idxs, query_xyz, query_batch_offsets, k, kernels=path).to(torch.int32)

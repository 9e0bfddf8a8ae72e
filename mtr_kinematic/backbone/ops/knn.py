"""k-nearest-neighbour search within each sample of a batch, in pure PyTorch.

Semantics follow MTR's ``knn_batch_mlogk`` CUDA op: distances are squared 3-D Euclidean distances
(x, y, z), neighbours are searched only among the tokens of the query's own sample, the returned
indices are *local to that sample* (0 = the sample's first token), and rows are padded with ``-1``
when the sample has fewer than ``k`` tokens. The CUDA op returns neighbours in heap order; here they
come sorted by increasing distance. Neighbours at exactly equal distance may be picked differently
(the attention that consumes them is invariant to order, not to ties at the k-th place).

Memory and speed: distances are computed on padded per-sample blocks, a few samples (or a few
query rows of one sample) at a time, so that one block holds at most about ``_BLOCK_ELEMS`` floats
(about 2 MiB: the block stays in cache and the temporaries are reused in place instead of being freshly
allocated, which on Linux means page faults). On CPU the blocks are spread over the intra-op threads
(:func:`._threads.spread_blocks`). The arithmetic is the same in every block layout:
``dx*dx + dy*dy + dz*dz`` in the input dtype, so the result does not depend on the blocking.

Selection (:func:`_smallest_k_two_stage`): with many candidates per row (the encoder: 16 of ~900), the
``k`` smallest are not ranked over the whole row. The row's columns are split into groups of
:data:`_GROUP` (columns ``b, b + m, b + 2m, ...``) and each group's minimum taken (one vectorised pass);
the ``k`` groups with the smallest minima hold the ``k`` smallest entries of the row (below), so
``topk`` runs on the ``m`` group minima and then on the ``k * _GROUP`` entries of the chosen groups instead
of on the whole row (16 of 896: 240 entries a row instead of 896). Why it is exact: let ``U`` be the k-th
smallest group minimum and ``T`` the row's k-th smallest entry. The k chosen minima are k entries ``<= U``,
so ``T <= U``; an entry ``< T`` (or ``<= T`` when ``T < U``) lies in a group whose minimum is below ``U``,
and every such group is chosen. So the chosen groups hold every entry below ``T`` and at least k entries
``<= T``: their k smallest are the row's k smallest, up to which of several entries equal to ``T`` is
returned (a tie at the k-th place, unspecified anyway, see below).

Ties: two candidates at exactly the same squared distance are ordered by ``torch.topk``, which does
not promise an order between equal values (neither does the CUDA op's heap); when such a tie sits at
the k-th place, which of the two is returned is unspecified.
"""

from __future__ import annotations

import torch

from .. import kernels
from ._compat import eager_only, smallest_k, stable_argsort
from ._threads import spread_blocks

__all__ = ["knn_dense", "knn_stacked", "knn_batch_mlogk", "batch_offsets_from_counts"]

#: Floats per distance block (2 MiB: two blocks of the encoder's 896 columns per sample).
_BLOCK_ELEMS = 1 << 19

#: Columns per group of the two-stage selection.
_GROUP = 8


def batch_offsets_from_counts(counts: torch.Tensor) -> torch.Tensor:
    """``(B,)`` counts -> ``(B + 1,)`` exclusive offsets ``[0, c0, c0 + c1, ...]`` (same dtype/device)."""
    return torch.cat([counts.new_zeros(1), counts.cumsum(0).to(counts.dtype)])


def _squared_distances(a: torch.Tensor, b: torch.Tensor, buf: torch.Tensor | None = None) -> torch.Tensor:
    """``(S, 3, Na)``, ``(S, 3, Nb)`` channel-major points -> ``(S, Na, Nb)`` summed as dx*dx + dy*dy + dz*dz
    (float32 order of the kernel). Channel-major so that every broadcast difference reads contiguous rows (with
    the xyz rows interleaved, the differences were not vectorised: twice the time). ``buf``: flat storage of at
    least ``2 * S * Na * Nb`` elements for the result and a temporary (reused from block to block: fresh
    MiB-sized tensors cost page faults)."""
    shape = (a.shape[0], a.shape[2], b.shape[2])
    size = shape[0] * shape[1] * shape[2]
    if buf is None:
        buf = a.new_empty(2 * size)
    out, diff = buf[:size].view(shape), buf[size : 2 * size].view(shape)
    torch.sub(a[:, 0, :, None], b[:, 0, None, :], out=out)
    out.mul_(out)
    for c in range(1, a.shape[1]):
        torch.sub(a[:, c, :, None], b[:, c, None, :], out=diff)
        out.add_(diff.mul_(diff))  # the same two roundings as ``out + diff * diff`` (addcmul_ rounds once)
    return out


def _smallest_k_two_stage(dist: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``smallest_k(dist, k, dim=-1, sorted=True)`` of ``dist (R, C)`` (``>= 0``, ``+inf`` allowed), through the
    group minima (module docstring) where a row has at least ``2 * k`` groups; the values are ``dist``'s own."""
    rows, cols = dist.shape
    groups = cols // _GROUP
    if groups < 2 * k or cols % _GROUP:
        return smallest_k(dist, k, dim=-1, sorted=True)
    minima = dist.view(rows, _GROUP, groups).amin(dim=1)  # group b: columns b, b + groups, ...
    _, chosen = smallest_k(minima, k, dim=-1, sorted=False)  # (R, k)
    offsets = torch.arange(0, cols, groups, device=dist.device)  # (_GROUP,)
    candidates = (chosen[:, :, None] + offsets).view(rows, k * _GROUP)
    values, picked = smallest_k(dist.gather(1, candidates), k, dim=-1, sorted=True)
    return values, candidates.gather(1, picked)


def _knn_padded(query: torch.Tensor, base: torch.Tensor, base_mask: torch.Tensor, k: int) -> torch.Tensor:
    """Nearest valid ``base`` columns for every query row, per sample.

    Args:
        query: ``(B, Nq, 3)`` finite float.
        base: ``(B, Nb, 3)`` float.
        base_mask: ``(B, Nb)`` bool, which base columns exist.
        k: neighbours per query.

    Returns:
        ``(B, Nq, k)`` int64 column indices into ``base`` (sorted by distance), -1 where the sample has
        fewer than ``k`` valid columns.
    """
    num_samples, nq, _ = query.shape
    nb = base.shape[1]
    out = torch.full((num_samples, nq, k), -1, dtype=torch.long, device=query.device)
    kk = min(k, nb)
    if kk == 0 or nq == 0:
        return out
    # missing columns at infinity: their squared distance to any finite query is inf, as a masked fill would
    # make it (a bool masked_fill over the (Nq, Nb) block is a scalar loop); also the columns that pad the
    # row to whole groups of the two-stage selection, where it applies
    base = base.masked_fill(~base_mask[:, :, None], float("inf"))
    padded = -(-nb // _GROUP) * _GROUP
    if padded != nb and padded // _GROUP >= 2 * kk:
        base = torch.cat([base, base.new_full((num_samples, padded - nb, base.shape[2]), float("inf"))], dim=1)
    per_row = base.shape[1]
    query_t, base_t = query.transpose(1, 2).contiguous(), base.transpose(1, 2).contiguous()  # (B, 3, N)
    per_block = max(1, _BLOCK_ELEMS // max(1, nq * per_row))  # whole samples per block
    if per_block > 1:
        blocks = [(s0, min(num_samples, s0 + per_block), 0, nq) for s0 in range(0, num_samples, per_block)]
    else:  # query rows of one sample per block, the blocks of a sample of about equal size
        parts = -(-nq * per_row // _BLOCK_ELEMS)
        bounds = [nq * i // parts for i in range(parts + 1)]
        blocks = [(s, s + 1, bounds[i], bounds[i + 1]) for s in range(num_samples) for i in range(parts)]

    def run(part):
        buf = query.new_empty(2 * max((s1 - s0) * (r1 - r0) for s0, s1, r0, r1 in part) * per_row)
        for s0, s1, r0, r1 in part:
            dist = _squared_distances(query_t[s0:s1, :, r0:r1], base_t[s0:s1], buf)
            vals, cols = _smallest_k_two_stage(dist.view(-1, per_row), kk)  # squared distances: >= 0
            cols = cols.masked_fill_(torch.isinf(vals), -1)  # missing (or padding) columns: -1
            out[s0:s1, r0:r1, :kk] = cols.view(s1 - s0, r1 - r0, kk)

    spread_blocks(run, blocks, enabled=query.device.type == "cpu")
    return out


def _knn_padded_whole(
    query: torch.Tensor, base: torch.Tensor, base_mask: torch.Tensor, k: int, blocked: bool = False
) -> torch.Tensor:
    """The ``reference`` / ``device`` form of :func:`_knn_padded` (same arguments and result): the ``(B, Nq, Nb)``
    squared distances of the whole batch (``dx*dx + dy*dy + dz*dz``, the cpu form's arithmetic), missing columns
    at ``+inf``, one ``topk`` per row. ``blocked``: cut the batch into blocks of whole samples sized by
    :func:`..kernels.sample_blocks` (the device form; one block unless the batch's temporaries exceed the
    device's share)."""
    num_samples, nq, _ = query.shape
    nb = base.shape[1]
    kk = min(k, nb)
    if kk == 0 or nq == 0:
        return torch.full((num_samples, nq, k), -1, dtype=torch.long, device=query.device)
    ranges = (
        kernels.sample_blocks(num_samples, 3 * nq * nb * query.element_size(), query.device)
        if blocked
        else [(0, num_samples)]
    )
    parts = []
    for s0, s1 in ranges:
        q, b = query[s0:s1], base[s0:s1]
        dist = (q[:, :, None, 0] - b[:, None, :, 0]).square()
        dist += (q[:, :, None, 1] - b[:, None, :, 1]).square()
        dist += (q[:, :, None, 2] - b[:, None, :, 2]).square()
        dist.masked_fill_(~base_mask[s0:s1, None, :], float("inf"))
        vals, cols = dist.topk(kk, dim=-1, largest=False, sorted=True)
        parts.append(cols.masked_fill_(torch.isinf(vals), -1))
    cols = parts[0] if len(parts) == 1 else torch.cat(parts, dim=0)
    return cols if kk == k else torch.nn.functional.pad(cols, (0, k - kk), value=-1)


@eager_only  # data-dependent shapes and Python loops: always eager (a graph break)
def knn_dense(pos: torch.Tensor, mask: torch.Tensor, k: int) -> torch.Tensor:
    """kNN among the valid tokens of each sample of a padded batch.

    Args:
        pos: ``(B, N, 3)`` float token positions (x, y, z), e.g. agent frame, metres.
        mask: ``(B, N)`` bool, valid tokens.
        k: neighbours per token (a token is its own nearest neighbour).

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
    path = kernels.kernel_path(pos)
    if path == "cpu":
        cols = _knn_padded(pos, pos, mask, k)  # (B, N, k), columns of the padded layout
    else:
        cols = _knn_padded_whole(pos, pos, mask, k, blocked=path == "device")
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
    query_xyz: torch.Tensor, query_batch: torch.Tensor, base_xyz: torch.Tensor, base_offsets: torch.Tensor, k: int
) -> torch.Tensor:
    """kNN for stacked points (the layout of MTR's op).

    Args:
        query_xyz: ``(n, 3)`` float, points whose neighbours are wanted.
        query_batch: ``(n,)`` int, sample of each query point.
        base_xyz: ``(m, 3)`` float, candidate neighbours stacked by sample.
        base_offsets: ``(B + 1,)`` int, sample ``b`` owns ``base_xyz[base_offsets[b]:base_offsets[b + 1]]``.
        k: neighbours per query.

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
    path = kernels.kernel_path(query_xyz)
    if path == "cpu":
        cols = _knn_padded(query_pad, base_pad, base_mask, k)
    else:
        cols = _knn_padded_whole(query_pad, base_pad, base_mask, k, blocked=path == "device")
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
    return knn_stacked(xyz, batch_idxs, query_xyz, query_batch_offsets, k).to(torch.int32)

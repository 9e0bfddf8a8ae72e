"""The ``cpu`` form of the kNN (:func:`mtr_kinematic.backbone.ops.knn.knn_dense` / ``knn_stacked``).

Memory and speed: distances are computed on padded per-sample blocks, a few samples (or a few
query rows of one sample) at a time, so that one block holds at most about ``_BLOCK_ELEMS`` floats
(about 2 MiB: the block stays in cache and the temporaries are reused in place instead of being freshly
allocated, which on Linux means page faults). On CPU the blocks are spread over the intra-op threads
(:func:`.threads.spread_blocks`). The arithmetic is the same in every block layout:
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
"""

from __future__ import annotations

import torch

from ...ops._compat import smallest_k
from .. import register_form
from .threads import spread_blocks

__all__ = ["knn_padded"]

#: Floats per distance block (2 MiB: two blocks of the encoder's 896 columns per sample).
_BLOCK_ELEMS = 1 << 19

#: Columns per group of the two-stage selection.
_GROUP = 8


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


@register_form("knn", "cpu")
def knn_padded(query: torch.Tensor, base: torch.Tensor, base_mask: torch.Tensor, k: int) -> torch.Tensor:
    """:func:`...ops.knn.knn_padded` (same arguments and result) in cache-sized blocks over the threads."""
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

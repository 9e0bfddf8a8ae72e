"""The ``cpu`` forms of the waypoint distances (:mod:`...ops.point_distance`).

Here the pairs are visited in blocks of a few queries of one sample (or a few whole samples when
trajectories are short), each block through ``torch.cdist`` in its exact (non matrix-product) mode,
which computes ``sqrt(dx*dx + dy*dy)`` without temporaries; a block holds about ``_BLOCK_ELEMS`` floats
and stays in cache. The values are bit-identical to ``torch.linalg.vector_norm(diff, dim=-1)`` of the
broadcast difference (tested), so the polylines a query collects are exactly upstream's, ties included.

:func:`nearest_to_waypoints` (what the decoder calls) is faster still. It ranks all pairs by
``min_t (|w_t|^2 - 2 w_t . p) + |p|^2``, a few waypoints at a time as one small matrix product per sample
(in cache), whose rounding error is at most about ``8 u (max_t |w_t| + |p|)^2`` (``u`` the unit roundoff;
the bound used is 32 u, which also covers the few ulps between the elementwise and the exact values);
takes the ``k`` best; computes their distances elementwise (``dx*dx + dy*dy``, then the minimum); and
proves the set: wherever some other point's lower bound (value minus error bound) is not above every
chosen point's exact value, the query's row is recomputed with :func:`waypoint_distance`. So the
*set* of returned indices is always the one exact distances give, and the distances are those of the
elementwise path (a few ulps from :func:`waypoint_distance`); only the order of exactly equal
distances at the k-th place is up to ``torch.topk`` (as upstream). With fewer than 8 waypoints, or where
matrix products may run in reduced precision (CUDA, or ``torch.set_float32_matmul_precision`` other than
``"highest"``), the ranking uses the elementwise running minimum instead, with a relative bound of 64 ulps.

:func:`nearest_set_to_waypoints` is the decoder's variant: the same ranking and the same proven set, in no
order and without the chosen points' distances (the decoder sorts the indices itself). A set stands where
every chosen point's upper bound (value plus bound) is below every other point's lower bound; elsewhere the
row is recomputed exactly. Its ``max_distance`` (the decoder's test for polylines pushed far away) is
decided from the same bounds, the distance computed elementwise only where they do not decide.
"""

from __future__ import annotations

import torch

from ...ops._compat import smallest_k
from .. import register_form
from .threads import spread_blocks

__all__ = ["nearest_set_to_waypoints", "nearest_to_waypoints", "waypoint_distance"]

#: Floats in one (rows x points) distance block.
_BLOCK_ELEMS = 1 << 18


@register_form("waypoint_distance", "cpu")
def waypoint_distance(waypoints: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``(N, Q, T, 2)``, ``(N, P, 2)`` -> ``(N, Q, P)`` in blocks of a few queries of one sample (or a few whole
    samples) through ``torch.cdist`` in its exact mode; bit-identical to the reference's norms."""
    n, q, t, _ = waypoints.shape
    p = points.shape[1]
    out = waypoints.new_empty(n, q, p)
    per_sample = q * t * p
    if per_sample <= _BLOCK_ELEMS:  # short trajectories: several whole samples per block
        step = max(1, _BLOCK_ELEMS // per_sample)
        for s0 in range(0, n, step):
            s1 = min(n, s0 + step)
            d = torch.cdist(
                waypoints[s0:s1].view(s1 - s0, q * t, 2), points[s0:s1], compute_mode="donot_use_mm_for_euclid_dist"
            )
            torch.amin(d.view(s1 - s0, q, t, p), dim=2, out=out[s0:s1])
        return out
    rows = max(1, _BLOCK_ELEMS // (t * p))  # queries per block
    for s in range(n):
        for r0 in range(0, q, rows):
            r1 = min(q, r0 + rows)
            d = torch.cdist(
                waypoints[s, r0:r1].reshape((r1 - r0) * t, 2),
                points[s],
                compute_mode="donot_use_mm_for_euclid_dist",
            )
            torch.amin(d.view(r1 - r0, t, p), dim=1, out=out[s, r0:r1])
    return out


def _min_squared_blocked(waypoints: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Running ``min_t (dx*dx + dy*dy)`` on cache-sized blocks, spread over the intra-op threads
    (:func:`.threads.spread_blocks`; each block writes its own rows).

    Args:
        waypoints: ``(N, Q, T, 2)``.
        points: ``(N, P, 2)`` (shared by the queries of a sample) or ``(N, Q, P, 2)`` (per query).

    Returns:
        ``(N, Q, P)``, the same float operations as the exact path (``dx*dx + dy*dy``, then the minimum).
    """
    n, q, t, _ = waypoints.shape
    per_query = points.dim() == 4
    p = points.shape[-2]
    out = waypoints.new_empty(n, q, p)
    px, py = (points[..., 0], points[..., 1]) if per_query else (points[:, None, :, 0], points[:, None, :, 1])
    per_sample = q * p
    if per_sample <= _BLOCK_ELEMS:  # whole samples per block; at least 4 blocks to spread when there are 4 samples
        step_n = max(1, min(_BLOCK_ELEMS // per_sample, -(-n // 4)))
        blocks = [(s0, min(n, s0 + step_n), 0, q) for s0 in range(0, n, step_n)]
    else:
        rows = max(1, _BLOCK_ELEMS // p)
        blocks = [(s, s + 1, r0, min(q, r0 + rows)) for s in range(n) for r0 in range(0, q, rows)]

    def run(part):
        for s0, s1, r0, r1 in part:
            w = waypoints[s0:s1, r0:r1]  # (n, r, T, 2)
            bx, by = (px[s0:s1, r0:r1], py[s0:s1, r0:r1]) if per_query else (px[s0:s1], py[s0:s1])
            bx, by = bx[:, :, None, :], by[:, :, None, :]  # (n, 1 or r, 1, P)
            best = out[s0:s1, r0:r1]
            steps = max(1, min(t, _BLOCK_ELEMS // best.numel()))  # waypoints per op, the block in cache
            dx = best.new_empty(*best.shape[:2], steps, p)
            dy = torch.empty_like(dx)
            for t0 in range(0, t, steps):
                t1 = min(t, t0 + steps)
                ddx, ddy = dx[:, :, : t1 - t0], dy[:, :, : t1 - t0]
                torch.sub(w[:, :, t0:t1, 0:1], bx, out=ddx).mul_(ddx)
                torch.sub(w[:, :, t0:t1, 1:2], by, out=ddy).mul_(ddy)
                ddx.add_(ddy)
                step_min = ddx[:, :, 0] if t1 - t0 == 1 else ddx.amin(dim=2)
                if t0 == 0:
                    best.copy_(step_min)
                else:
                    torch.minimum(best, step_min, out=best)

    spread_blocks(run, blocks, enabled=waypoints.device.type == "cpu")
    return out


#: Relative separation (in units of the dtype's epsilon) that covers the elementwise ranking's rounding.
_SEPARATION_EPS = 64.0


def _expansion_is_float_exact(x: torch.Tensor) -> bool:
    """Whether matrix products of ``x``'s dtype and device run in full precision (the expanded ranking's
    error bound assumes it): CPU with the default ``float32_matmul_precision``, or float64."""
    if x.dtype == torch.float64:
        return x.device.type == "cpu"
    return x.device.type == "cpu" and torch.get_float32_matmul_precision() == "highest"


#: Waypoints per matrix product of the expanded ranking (a block of Q * _STEPS_PER_PRODUCT x P stays in cache).
_STEPS_PER_PRODUCT = 8
#: Factor on ``u * (|w| + |p|)**2`` that bounds the rounding error of the expanded squared distance.
_EXPANSION_ERROR = 32.0


def _min_squared_expanded(waypoints: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``min_t |w_t - p|^2`` as ``min_t (|w_t|^2 - 2 w_t . p) + |p|^2``: the first term of a few waypoints at a
    time as one small matrix product (``[|w|^2, -2w] @ [1, p]``), in cache, per sample.

    Args:
        waypoints: ``(N, Q, T, 2)``; points: ``(N, P, 2)``.

    Returns:
        ``(approx (N, Q, P), bound (N, Q, P))``: ``|approx - min_t |w_t - p|^2| <= bound`` with
        ``bound = 32 u (max_t |w_t| + |p|)^2`` (``u`` the unit roundoff; the expansion's error is at most
        about ``8 u (|w| + |p|)^2`` whatever the summation order of the 3-term products).
    """
    n, q, t, _ = waypoints.shape
    p = points.shape[1]
    approx = waypoints.new_empty(n, q, p)
    w_aug = torch.cat([(waypoints * waypoints).sum(-1, keepdim=True), -2.0 * waypoints], dim=-1)  # (N, Q, T, 3)
    p_aug = torch.cat([torch.ones_like(points[..., :1]), points], dim=-1).transpose(1, 2).contiguous()  # (N, 3, P)
    p_sq = (points * points).sum(-1)  # (N, P)
    steps = min(t, _STEPS_PER_PRODUCT)

    def run(part):
        buf = waypoints.new_empty(q * steps, p)
        for s in part:
            best = approx[s]
            for t0 in range(0, t, steps):
                t1 = min(t, t0 + steps)
                e = torch.mm(w_aug[s, :, t0:t1].reshape(-1, 3), p_aug[s], out=buf[: q * (t1 - t0)])
                m = e.view(q, t1 - t0, p).amin(dim=1)
                if t0 == 0:
                    best.copy_(m)
                else:
                    torch.minimum(best, m, out=best)
            best.add_(p_sq[s])

    spread_blocks(run, list(range(n)), enabled=waypoints.device.type == "cpu")
    radius = torch.linalg.vector_norm(waypoints, dim=-1).amax(dim=-1)  # (N, Q)
    bound = (radius[:, :, None] + torch.linalg.vector_norm(points, dim=-1)[:, None, :]).square_()
    bound.mul_(_EXPANSION_ERROR * torch.finfo(waypoints.dtype).eps / 2)
    return approx, bound


def _ranked(
    waypoints: torch.Tensor, points: torch.Tensor, k: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, bool]:
    """The fast ranking shared by :func:`nearest_to_waypoints` and :func:`nearest_set_to_waypoints`.

    Args:
        waypoints: ``(N, Q, T, 2)``, points: ``(N, P, 2)``, both in their common precision (contiguous).

    Returns:
        ``(approx (N, Q, P), bound (N, Q, P), lower (N, Q), idx (N, Q, k), expanded)``: squared distances
        within ``bound`` of the exact ones (clamped at 0), the smallest lower bound of the points *not* chosen
        (``+inf`` when ``k == P``), the ``k`` points of smallest ``approx`` (unordered) and which ranking ran.
    """
    q, t = waypoints.shape[1:3]
    expanded = t >= _STEPS_PER_PRODUCT and _expansion_is_float_exact(waypoints)
    if expanded:
        approx, bound = _min_squared_expanded(waypoints, points)
    else:  # few waypoints, or reduced-precision matmuls: the elementwise running minimum
        approx = _min_squared_blocked(waypoints, points)
        bound = approx * (_SEPARATION_EPS * torch.finfo(approx.dtype).eps)
    # clamped at 0: still within the bound of the (non-negative) exact value; smallest_k needs >= 0
    idx = smallest_k(approx.clamp_min_(0.0), k, sorted=False)[1]  # (N, Q, k), approximately the nearest
    if k < points.shape[1]:  # the smallest lower bound among the points left out
        lower = (approx - bound).scatter_(-1, idx, float("inf")).amin(dim=-1)
    else:
        lower = approx.new_full(approx.shape[:2], float("inf"))
    return approx, bound, lower, idx, expanded


def _recheck_(
    waypoints: torch.Tensor,
    points: torch.Tensor,
    k: int,
    unsure: torch.Tensor,
    idx: torch.Tensor,
    vals: torch.Tensor | None = None,
) -> None:
    """Replace the rows of ``idx`` (and ``vals``) where ``unsure (N, Q)`` by the exact top-k of
    :func:`waypoint_distance` (in place)."""
    rows = unsure.nonzero()  # (R, 2): (sample, query)
    for s in rows[:, 0].unique().tolist():
        qs = rows[rows[:, 0] == s, 1]
        full = waypoint_distance(waypoints[s : s + 1, qs], points[s : s + 1])  # (1, R_s, P)
        v, i = smallest_k(full, k, sorted=False)
        idx[s, qs] = i[0]
        if vals is not None:
            vals[s, qs] = v[0]


@register_form("nearest_to_waypoints", "cpu")
def nearest_to_waypoints(waypoints: torch.Tensor, points: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ranking, the chosen points' distances elementwise and the set proven (rows rechecked exactly)."""
    q = waypoints.shape[1]
    approx, _, lower, idx, expanded = _ranked(waypoints, points, k)
    if expanded:  # the chosen points' distances, elementwise (the values of the exact path up to ulps)
        chosen = points[:, None].expand(-1, q, -1, -1).gather(2, idx[..., None].expand(-1, -1, -1, 2))
        exact_sq = _min_squared_blocked(waypoints, chosen)  # (N, Q, k)
    else:
        exact_sq = approx.gather(-1, idx)
    # the set is exact where every other point is provably farther than every chosen one
    unsure = exact_sq.amax(dim=-1) >= lower
    vals = exact_sq.sqrt_()
    if bool(unsure.any()):
        _recheck_(waypoints, points, k, unsure, idx, vals)
    vals, order = vals.sort(dim=-1)
    return vals, idx.gather(-1, order)


@register_form("nearest_set_to_waypoints", "cpu")
def nearest_set_to_waypoints(
    waypoints: torch.Tensor, points: torch.Tensor, k: int, max_distance: float | None
) -> torch.Tensor:
    """The set from the ranking's bounds alone (rows rechecked exactly), ``max_distance`` decided from them too."""
    approx, bound, lower, idx, _ = _ranked(waypoints, points, k)
    chosen_approx, chosen_bound = approx.gather(-1, idx), bound.gather(-1, idx)
    unsure = (chosen_approx + chosen_bound).amax(dim=-1) >= lower
    if bool(unsure.any()):
        _recheck_(waypoints, points, k, unsure, idx)
    if max_distance is None:
        return idx
    limit = float(max_distance) ** 2
    far = chosen_approx - chosen_bound > limit  # surely beyond max_distance (rechecked rows: see below)
    undecided = (chosen_approx + chosen_bound >= limit) & ~far
    if bool(unsure.any()):  # rows replaced by the exact path: decide them exactly
        undecided |= unsure[..., None]
    if bool(undecided.any()):
        n, q, _ = idx.shape
        rows = undecided.any(dim=-1)  # (N, Q)
        chosen = points[:, None].expand(-1, q, -1, -1).gather(2, idx[..., None].expand(-1, -1, -1, 2))
        sq = _min_squared_blocked(waypoints[rows][None], chosen[rows][None])[0]  # (R, k), elementwise
        far[rows] = sq.sqrt_() > max_distance
    return idx.masked_fill_(far, -1)

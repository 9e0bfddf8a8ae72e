"""Polyline geometry of the synthetic scenes: all in a layout's local frame, metres and rad; polylines are
``(P, 2)`` float arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence, Tuple, Union

import numpy as np

from .constants import POINT_SPACING


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Wrap angles (rad) to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def arclength(pts: np.ndarray) -> np.ndarray:
    """Cumulative arc length (P,) of a polyline (P, 2)."""
    if len(pts) < 2:
        return np.zeros(len(pts))
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])


def resample(pts: np.ndarray, step: float = POINT_SPACING) -> np.ndarray:
    """Resample a polyline (P, 2) uniformly in arc length with spacing <= ``step``; keeps both ends."""
    s = arclength(pts)
    total = s[-1]
    n = max(2, int(math.ceil(total / step - 1e-9)) + 1)
    t = np.linspace(0.0, total, n)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def headings(pts: np.ndarray) -> np.ndarray:
    """Tangent heading (P,) of a polyline (P, 2), rad."""
    d = np.gradient(pts, axis=0) if len(pts) > 2 else np.repeat(np.diff(pts, axis=0), len(pts), axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def offset(pts: np.ndarray, dist: Union[float, np.ndarray]) -> np.ndarray:
    """Offset a polyline (P, 2) by ``dist`` metres to its left (negative: right)."""
    h = headings(pts)
    normal = np.stack([-np.sin(h), np.cos(h)], axis=1)
    return pts + normal * np.asarray(dist, dtype=float).reshape(-1, 1)


def integrate_reference(
    start: np.ndarray, heading: float, segments: Sequence[Tuple[float, float]], step: float = 0.25
) -> np.ndarray:
    """Reference line from ``start`` with ``heading``; segments of (length m, curvature 1/m)."""
    pts = [np.asarray(start, dtype=float)]
    x, y, h = float(start[0]), float(start[1]), float(heading)
    for length, kappa in segments:
        n = max(1, int(math.ceil(length / step)))
        ds = length / n
        for _ in range(n):
            if abs(kappa) < 1e-9:
                x += ds * math.cos(h)
                y += ds * math.sin(h)
            else:
                h2 = h + kappa * ds
                x += (math.sin(h2) - math.sin(h)) / kappa
                y += (math.cos(h) - math.cos(h2)) / kappa
                h = h2
            pts.append(np.array([x, y]))
    return np.asarray(pts)


def hermite(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float, tangent_scale: float = 1.0) -> np.ndarray:
    """Cubic Hermite curve from (p0, heading h0) to (p1, heading h1), densely sampled (N, 2)."""
    dist = float(np.linalg.norm(p1 - p0))
    m0 = tangent_scale * dist * np.array([math.cos(h0), math.sin(h0)])
    m1 = tangent_scale * dist * np.array([math.cos(h1), math.sin(h1)])
    n = max(8, int(dist / 0.1))
    t = np.linspace(0.0, 1.0, n)[:, None]
    h00 = 2 * t**3 - 3 * t**2 + 1
    h10 = t**3 - 2 * t**2 + t
    h01 = -2 * t**3 + 3 * t**2
    h11 = t**3 - t**2
    return h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1


def concat(parts: Sequence[np.ndarray]) -> np.ndarray:
    """Concatenate polylines, dropping points that duplicate the previous part's last point."""
    out = [parts[0]]
    for p in parts[1:]:
        if np.linalg.norm(p[0] - out[-1][-1]) < 1e-6:
            p = p[1:]
        out.append(p)
    return np.concatenate(out, axis=0)


def smoothstep(u: np.ndarray) -> np.ndarray:
    """``3 u^2 - 2 u^3`` of ``u`` clipped to [0, 1]: 0 -> 1 with zero slope at both ends."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def extend_forward(pts: np.ndarray, extra: float = 200.0) -> np.ndarray:
    """Extend a path straight beyond its end (agents may drive off the mapped area)."""
    d = pts[-1] - pts[-2]
    d = d / max(np.linalg.norm(d), 1e-9)
    n = int(extra / POINT_SPACING)
    tail = pts[-1] + d * (np.arange(1, n + 1)[:, None] * POINT_SPACING)
    return np.concatenate([pts, tail], axis=0)


def extend_back(pts: np.ndarray, extra: float) -> np.ndarray:
    """Extend a path straight before its start by ``extra`` m (points every 0.5 m)."""
    d = pts[0] - pts[1]
    d = d / max(np.linalg.norm(d), 1e-9)
    n = int(extra / 0.5)
    head = pts[0] + d * (np.arange(n, 0, -1)[:, None] * 0.5)
    return np.concatenate([head, pts], axis=0)


def stack_paths(paths: Sequence[np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:
    """N paths (P_i, 2) padded to the longest by repeating their last point: (N, P, 2) and their lengths (N,) int64."""
    p_max = max(len(p) for p in paths)
    out = np.zeros((len(paths), p_max, 2))
    for i, p in enumerate(paths):
        out[i, : len(p)] = p
        out[i, len(p) :] = p[-1]
    return out, np.array([len(p) for p in paths], dtype=np.int64)


@dataclass
class PathTable:
    """Agents' paths padded to a common length P (:func:`stack_paths`) with what a path-following controller reads.

    Attributes: ``paths`` (N, P, 2); ``plen`` (N,) true lengths; ``s_path`` (N, P) arc length (m); ``hdg`` (N, P)
    tangent headings (rad); ``spacing`` (N,) point spacing (m; the paths are uniformly resampled); ``v_allow``
    (N, P) the speed (m/s) from which the agent can still brake comfortably to every curve speed ahead.
    """

    paths: np.ndarray
    plen: np.ndarray
    s_path: np.ndarray
    hdg: np.ndarray
    spacing: np.ndarray
    v_allow: np.ndarray

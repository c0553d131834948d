"""Polyline simplification for taught paths: Ramer-Douglas-Peucker, iterative.

Given recorded positions ``p_0 .. p_{n-1}`` and a tolerance ``ε`` [m], keep ``p_0`` and ``p_{n-1}``;
find the point farthest from the chord (the *segment* ``p_0 p_{n-1}``, not the infinite line, so a
route that doubles back is kept); if that distance exceeds ``ε`` keep it and recurse on both halves.
Every dropped point is then within ``ε`` of the simplified polyline (the Hausdorff distance from the
recording to the result is <= ε). An explicit stack replaces recursion (long recordings).

:func:`poses_from_polyline` gives each kept vertex the heading of the segment that leaves it (the last
one keeps the heading of arrival), the convention of the shipped path files.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["douglas_peucker", "poses_from_polyline", "drop_close_points", "hausdorff_m"]


def _seg_dist(pts: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances [m] of ``pts`` (k, 2) to the segment ``a b``."""
    ab = b - a
    L2 = float(ab @ ab)
    if L2 == 0.0:
        return np.hypot(pts[:, 0] - a[0], pts[:, 1] - a[1])
    s = np.clip(((pts - a) @ ab) / L2, 0.0, 1.0)
    proj = a + s[:, None] * ab
    return np.hypot(pts[:, 0] - proj[:, 0], pts[:, 1] - proj[:, 1])


def douglas_peucker(points: Sequence[Sequence[float]], tolerance_m: float) -> list[int]:
    """Indices of the kept points (sorted, first and last included) for ``tolerance_m`` > 0."""
    if not (math.isfinite(tolerance_m) and tolerance_m > 0.0):
        raise ValueError(f"tolerance_m = {tolerance_m!r}: a finite number > 0 [m]")
    pts = np.asarray(points, dtype=float)[:, :2]
    n = len(pts)
    if n <= 2:
        return list(range(n))
    keep = np.zeros(n, dtype=bool)
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        d = _seg_dist(pts[i + 1:j], pts[i], pts[j])
        k = int(np.argmax(d))
        if d[k] > tolerance_m:
            m = i + 1 + k
            keep[m] = True
            stack.append((i, m))
            stack.append((m, j))
    return [int(i) for i in np.flatnonzero(keep)]


def drop_close_points(points: Sequence[Sequence[float]], min_step_m: float) -> list[int]:
    """Indices of points at least ``min_step_m`` [m] from the previous kept one (the platform
    standing still records the same position many times); the last point is always kept."""
    pts = np.asarray(points, dtype=float)[:, :2]
    if len(pts) == 0:
        return []
    keep = [0]
    for k in range(1, len(pts)):
        if math.hypot(*(pts[k] - pts[keep[-1]])) >= min_step_m:
            keep.append(k)
    if keep[-1] != len(pts) - 1:
        if len(keep) > 1 and math.hypot(*(pts[-1] - pts[keep[-1]])) < min_step_m:
            keep[-1] = len(pts) - 1
        else:
            keep.append(len(pts) - 1)
    return keep


def poses_from_polyline(xy: Sequence[Sequence[float]]) -> list[tuple[float, float, float]]:
    """``(x, y, yaw)`` per vertex, yaw [rad] the heading of the outgoing segment (last: incoming)."""
    pts = [(float(p[0]), float(p[1])) for p in xy]
    out = []
    for k, (x, y) in enumerate(pts):
        a, b = (pts[k], pts[k + 1]) if k + 1 < len(pts) else (pts[k - 1], pts[k])
        out.append((x, y, math.atan2(b[1] - a[1], b[0] - a[0])))
    return out


def hausdorff_m(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]]) -> float:
    """Hausdorff distance [m] between two polylines, measured from the vertices of each to the segments
    of the other (exact when the vertices are dense, e.g. a recording; between two sparse polylines it
    can miss a segment's interior, so it is a lower bound there)."""
    A = np.asarray(a, dtype=float)[:, :2]
    B = np.asarray(b, dtype=float)[:, :2]

    def directed(P: np.ndarray, Q: np.ndarray) -> float:
        if len(Q) == 1:
            return float(np.max(np.hypot(*(P - Q[0]).T)))
        d = np.full(len(P), np.inf)
        for k in range(len(Q) - 1):
            d = np.minimum(d, _seg_dist(P, Q[k], Q[k + 1]))
        return float(d.max())

    return max(directed(A, B), directed(B, A))

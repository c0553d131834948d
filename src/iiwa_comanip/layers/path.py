"""Path management layer (paper eq. 12-27): keep the platform inside a lane around a taught path.

The path ``P = {map_H_path_1, ..., map_H_path_M}`` (eq. 12) is a polyline of ``M >= 2`` planar poses
``(x [m], y [m], yaw [rad])`` in the map frame. The *lane* of half-width ``d`` is the set of points
within distance ``d`` of the polyline, i.e. the union of the capsules around its segments::

    lane = { p : dist(p, P) <= d },   dist(p, P) = min_k dist(p, [T_k, T_k+1])

(``docs/design.md``, "The lane"). Each cycle :meth:`Lane.step` takes the platform pose
``map_H_base`` (eq. 13), the filtered twist ``V_f = (vx, vy, wz)`` in the base frame (eq. 11) and the
period ``dt``, and returns the corrected twist ``V_p`` (eq. 27):

1. *Braking margins* (optional, :class:`Braking`):

   - toward the nearest wall: the velocity component along the outward normal
     ``n = (p - c) / |p - c|`` (``c`` the nearest point of the path) is limited to the largest speed
     whose stopping distance fits in the margin to the wall ``d - dist(p, P)``;
   - toward the destination (*end braking*): on the final approach (the rest of the route, from the
     progress, is shorter than the tracking window plus the stopping distance, and than the window plus
     the straight distance to the last pose ``F``: a route that passes near its end before reaching
     it is not braked there), the velocity component along the
     path's final direction ``t`` is limited so that it stops at the line through the last pose ``F``
     across ``t``: ``v·t <= v_max((F - p)·t)`` (0 past the line), a virtual wall at the destination
     along which the platform can still slide to ``F`` (if the excess removed along ``t`` pushed the
     velocity toward the nearest wall beyond that margin again, it is scaled down until both hold);
     and the speed is scaled down to ``|v| <= v_max(|F - p|)``, so a platform that cut the last bend
     and comes at ``F`` from the side (along the line) stops there too. The operator feels the
     platform slow down as the destination nears, and it cannot coast past it.

2. *Prediction* (eq. 21, in map coordinates): ``p' = p + map_R_base (vx, vy) dt``.
3. *Correction* (eq. 22-25), two modes:

   - ``"projection"`` (default): if ``p'`` is outside the lane it is replaced by its projection ``p*``
     onto the lane, the nearest point of the union of capsules, ``p* = c' + d (p' - c') / |p' - c'|``
     with ``c'`` the nearest point of the path to ``p'``: the platform slides along the virtual wall.
     The lane is not convex (bends), so if ``|p* - p| > |p' - p|`` the projection onto the (convex)
     capsule of the segment nearest to ``p`` is used instead, which never lengthens the step.
   - ``"paper"``: the literal per-axis rule of eq. 23-24 in the frame L of the tracked segment
     (eq. 14-20): a coordinate of ``L_T_base^{t+1}`` whose magnitude would exceed ``d`` keeps its
     current value. Read literally this bounds the L-frame ``x`` (along the segment) by ``d`` too,
     so the platform cannot get further than ``d`` from the segment's first pose and progress stops on
     every segment longer than ``d``; the per-axis box ``|x|, |y| <= d`` also pokes out of the lane at
     its corners and lets the platform sit up to ``d`` *behind* the segment start. To stay safe, a
     corrected position that would still be outside the lane is replaced by holding the position
     (zero linear velocity). Kept for comparison only.

4. *Twist* (eq. 26-27): ``V_p = (map_R_base^T (p* - p) / dt, wz)``. ``wz`` passes unchanged.
5. *Walls ahead* (``Braking.ahead_tolerance_m = eps`` set): the normal at the closest point does not
   see the outer wall of a bend or the end cap until the platform is past the vertex. The step
   ``p -> p*`` is therefore also limited along its own direction ``u``: the ray from ``p`` along ``u``
   is cast against the union of the capsules of radius ``R = d + eps`` (each capsule is convex, so
   the ray meets it in one interval; the intervals are merged from ``t = 0``; the end of the run is
   the exit distance ``L``), and the speed is limited so that the stopping distance fits:
   ``v*t_l + v*a/(2j) + v^2/(2a) <= L``. Only the capsules within ``L_needed + R`` of ``p`` in the
   plane can matter; they come from the spatial index, so the cost does not grow with the path.
   Nothing is cast when ``L_needed <= R - dist(p, P)`` (the disk of that radius is inside the
   inflated lane). ``eps`` is what lets the platform slide along a curved wall (a ray tangent to an
   arc of radius ``d`` leaves the inflated arc after ``sqrt(2 d eps)``, so sliding is slow but not
   blocked); a stop may end up to ``eps`` past the wall. ``R`` is ``d + eps``, not relative to the
   current deviation, so lag cannot ratchet the margin outward; a platform already past ``d + eps``
   may only move inward (or along a straight wall).

:meth:`Lane.guard` applies the same correction (1-5) to any twist with a given braking, without
touching the tracking: the controller runs it on the motion limiter's output with the drives'
deceleration (the limiter lags behind ``V_p``, so the twist actually sent, not only ``V_p``, must
satisfy the lane).

Invariants (tested with hypothesis): ``dist(p + map_R_base V_p dt, P) <= max(d, dist(p, P))``, at bends
too; ``|V_p| <= |V_f|`` (the layer never adds motion the operator did not ask for); ``wz`` unchanged; a
platform that follows the guarded command with a finite deceleration and a lag known to the braking
model stays within ``d + eps`` (tests/unit/test_path_ahead.py). A platform already outside the lane
(e.g. after a localisation jump) may only move so that its distance to the path does not grow.

*The polyline, not its sampling.* Everything the lane computes is a property of the polyline as a
curve: tracking, progress, arrival and the arrow work on :attr:`Path.simplified`, the polyline with
every pose dropped that lies within :data:`SIMPLIFY_TOLERANCE_M` (1 um) of the chord of the kept poses
around it (one pass, the sector method); the walls (nearest points, projection, ray casts) on
:attr:`Path.walls`, that polyline simplified again to :data:`LANE_TOLERANCE_M` (1 mm: a curve taught
with a pose every 2 cm keeps a vertex every ~10 cm, so the cost follows the curvature, not the
sampling). Inserting collinear poses, or resampling a straight stretch, gives the same two polylines,
so the same lane, tracking, arrival and arrow. The enforced half-width is ``d - delta`` with
``delta <= 1 mm`` the walls' largest deviation from the given poses, so the lane is never wider than
``d`` around them.

*Tracking* (the path frame L of eq. 14-20 and the progress): the tracked position is the arc length
``s`` of the platform's projection on the path, searched among the points of the path whose arc length
is within ``W = 2 d`` of the previous ``s``. The candidates are the local minima of the distance
along the path in that window (the foot of the perpendicular inside a segment, a vertex at an
outer corner, an end of the path); the projection is the most advanced of them whose capsule holds
the platform (distance <= d); if there is none, the window's far end when it is inside the lane and
the distance still falls beyond it (the platform ran ahead of the window: catch up), else the nearest
point of the window. So it follows the platform continuously along the
path, moves back when the operator pulls back, and moves on at the inside of a bend as soon as the
platform is in the lane of the next part (the operator takes the shortcut); where the path doubles
back on itself within the lane (a hairpin narrower than 2 d), the platform that has come round is
on the way out, not back on the way in. It never jumps to a part of the path that is merely close
in the plane: a hairpin's return strand, or a route that comes back by itself, is only reached
where it is within ``2 d`` along the path (where the two capsules meet through the path anyway). A
very short segment at a sharp bend cannot strand it (the window is in metres of path, not in
segments). *Progress* is
the largest tracked arc length so far (monotone during a run), as a fraction of the length, at most
99.9 % until arrived and exactly 100 % once arrived (latched).

*Arrival* (:attr:`PathStep.arrived`, latched): the platform is within ``arrival_radius_m`` of the last
pose, the end of the path is within the tracking window of the progress (a route that ends where it
began does not arrive at its start) and its speed is at most ``arrival_speed_m_s`` (the caller passes
the platform's speed; by default the speed of this cycle's ``V_p``). With the end braking, a platform
pushed to the destination stops there.

*Cost* (independent of the number of poses): the tracking visits the segments within the window
(``O(W / segment length)``, found by bisection of the arc lengths); the nearest-point queries and the
ray cast use a uniform grid of :data:`GRID_CELL_M` cells over the walls' segments (each segment listed in
every cell it passes through; the candidate lists of the cell blocks around the platform are memoized,
so a query is one dictionary look-up and the distance computations to the few segments there). The
index is built once per path (:meth:`Path.prepare`, done for every configured path and its reverse
when the controller is built: about 0.5 s per 10 000 poses), never during a cycle. ``bench`` reports
``lane_step_us`` at 10, 1 000 and 100 000 poses.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from iiwa_comanip.errors import PathError, StartRefused
from iiwa_comanip.limiter import max_speed_for_distance, stopping_distance_m

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "GRID_CELL_M",
    "LANE_TOLERANCE_M",
    "MIN_SEGMENT_M",
    "SIMPLIFY_TOLERANCE_M",
    "Braking",
    "Lane",
    "LaneMode",
    "OutsideLaneError",
    "Path",
    "PathStep",
    "Simplified",
]

#: Two consecutive path positions closer than this are a duplicate [m].
MIN_SEGMENT_M = 1e-6
#: A pose within this distance of the chord of its neighbours is dropped from the tracked polyline [m].
SIMPLIFY_TOLERANCE_M = 1e-6
#: ... and within this distance from the polyline of the lane's walls [m] (the enforced half-width is
#: reduced by the actual deviation, so the lane is never wider than d around the poses).
LANE_TOLERANCE_M = 1e-3
#: Side of the cells of the spatial index [m].
GRID_CELL_M = 0.75
#: The projection aims this fraction of the radius inside the wall, so rounding never lands outside.
_INSIDE = 1.0 - 1e-12
#: Up to this many segments a nearest-point query looks at all of them (no index).
_BRUTE_MAX = 12
#: Memoized candidate lists per index (cleared when full).
_MEMO_MAX = 4096
#: The progress shown before arrival is at most this (100 % is arrived).
_BEFORE_ARRIVAL = 0.999

LaneMode = Literal["projection", "paper"]


def _wrap(angle_rad: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


class OutsideLaneError(StartRefused):
    """:meth:`Lane.reset` refused a start pose that is not inside the lane (a :class:`StartRefused`)."""

    def __init__(self, deviation_m: float, half_width_m: float, enforced_half_width_m: float | None = None) -> None:
        self.deviation_m = deviation_m
        self.half_width_m = half_width_m
        #: the radius actually enforced around the walls' polyline (``half_width_m`` minus the walls'
        #: deviation from the poses, <= 1 mm; module docstring) [m]
        self.enforced_half_width_m = half_width_m if enforced_half_width_m is None else enforced_half_width_m
        r = self.enforced_half_width_m
        excess = deviation_m - r
        if not math.isfinite(excess):
            where = "at a non-finite position, outside the lane"
        else:   # the excess in mm when small: 0.5363 m against a 0.537 m lane must not read as inside
            how = f"{excess:.3f} m" if excess >= 0.01 else f"{1000.0 * excess:.2f} mm"
            where = f"{deviation_m:.4f} m from the path, {how} outside the lane"
        enforced = (f" ({r:.4f} m enforced: the walls follow the poses to {1000.0 * (half_width_m - r):.2f} mm)"
                    if r < half_width_m else "")
        super().__init__(f"the platform is {where} of half-width {half_width_m:.3f} m{enforced}: "
                         "bring it into the lane first")


# -------------------------------------------------------------------------------------- the index


class _Grid:
    """Uniform grid of square cells of side ``h`` over the segments of a polyline.

    Each segment is listed in every cell it passes through (exact supercover, per row of cells, with
    a 1 nm margin against rounding), so every segment with a point in a set of cells is found by
    reading those cells. :meth:`segments` returns the sorted, deduplicated segment indices of a
    rectangle of cells, memoized by the rectangle.
    """

    __slots__ = ("h", "inv", "x0", "y0", "cells", "i_lo", "i_hi", "j_lo", "j_hi", "n", "_memo", "_blocks")

    def __init__(self, ax: Sequence[float], ay: Sequence[float], bx: Sequence[float], by: Sequence[float],
                 h: float) -> None:
        self.h = h
        self.inv = inv = 1.0 / h
        self.n = n = len(ax)
        self.x0 = x0 = min(min(ax), min(bx))
        self.y0 = y0 = min(min(ay), min(by))
        floor = math.floor
        e = 1e-9
        cells: dict[tuple[int, int], list[int]] = {}
        for k in range(n):
            xa, ya, xb, yb = ax[k], ay[k], bx[k], by[k]
            if ya > yb:
                xa, ya, xb, yb = xb, yb, xa, ya
            r0 = floor((ya - e - y0) * inv)
            r1 = floor((yb + e - y0) * inv)
            dy = yb - ya
            for r in range(r0, r1 + 1):
                if r0 == r1 or dy <= 1e-12:
                    xl, xr = (xa, xb) if xa <= xb else (xb, xa)
                else:   # the part of the segment inside the row's band of y
                    y_lo = min(max(ya, y0 + r * h), yb)
                    y_hi = max(min(yb, y0 + (r + 1) * h), ya)
                    x1 = xa + (xb - xa) * (y_lo - ya) / dy
                    x2 = xa + (xb - xa) * (y_hi - ya) / dy
                    xl, xr = (x1, x2) if x1 <= x2 else (x2, x1)
                for c in range(floor((xl - e - x0) * inv), floor((xr + e - x0) * inv) + 1):
                    lst = cells.get((c, r))
                    if lst is None:
                        cells[(c, r)] = [k]
                    elif lst[-1] != k:
                        lst.append(k)
        self.cells = cells
        self.i_lo = min(c for c, _ in cells)
        self.i_hi = max(c for c, _ in cells)
        self.j_lo = min(r for _, r in cells)
        self.j_hi = max(r for _, r in cells)
        self._memo: dict[tuple[int, int, int, int], list[int]] = {}
        self._blocks: dict[tuple[int, int], list[int]] = {}

    def block(self, i: int, j: int) -> list[int]:
        """Sorted segments of the 3 x 3 cells around cell ``(i, j)``: every segment that comes within
        ``h`` of a point of that cell (memoized per cell: one look-up while the platform stays in it)."""
        out = self._blocks.get((i, j))
        if out is None:
            out = self.segments(i - 1, i + 1, j - 1, j + 1)
            if len(self._blocks) >= _MEMO_MAX:
                self._blocks.clear()
            self._blocks[(i, j)] = out
        return out

    def covers_all(self, i0: int, i1: int, j0: int, j1: int) -> bool:
        return i0 <= self.i_lo and i1 >= self.i_hi and j0 <= self.j_lo and j1 >= self.j_hi

    def segments(self, i0: int, i1: int, j0: int, j1: int) -> list[int]:
        """Sorted segment indices listed in the cells ``[i0, i1] x [j0, j1]``."""
        i0 = max(i0, self.i_lo)
        i1 = min(i1, self.i_hi)
        j0 = max(j0, self.j_lo)
        j1 = min(j1, self.j_hi)
        key = (i0, i1, j0, j1)
        out = self._memo.get(key)
        if out is not None:
            return out
        if i0 > i1 or j0 > j1:
            out = []
        elif (i1 - i0 + 1) * (j1 - j0 + 1) > 4 * self.n + 64:
            out = list(range(self.n))     # more cells than segments: all of them is cheaper
        else:
            cells = self.cells
            found: set[int] = set()
            for i in range(i0, i1 + 1):
                for j in range(j0, j1 + 1):
                    lst = cells.get((i, j))
                    if lst is not None:
                        found.update(lst)
            out = sorted(found)
        if len(self._memo) >= _MEMO_MAX:
            self._memo.clear()
        self._memo[key] = out
        return out



# --------------------------------------------------------------------------------------------- path


class Path:
    """Immutable polyline of ``M >= 2`` poses ``(x [m], y [m], yaw [rad])`` in the map frame (eq. 12).

    Build with :meth:`from_poses` (validates). Segment ``k`` goes from pose ``k`` to pose ``k + 1``;
    its unit vector is ``A`` of eq. 14, its left normal ``B`` of eq. 17. :meth:`closest` uses a spatial
    index (built on first use, or by :meth:`prepare`), so its cost does not grow with ``M``.
    """

    __slots__ = ("_poses", "_ax", "_ay", "_bx", "_by", "_ux", "_uy", "_len", "_s0", "_length", "_grid",
                 "_simplified", "_walls", "_reversed", "heading_band_deg")

    def __init__(self, poses: tuple[tuple[float, float, float], ...]) -> None:
        # Private: use Path.from_poses, which validates.
        self._poses = poses
        n = len(poses) - 1
        self._ax = [p[0] for p in poses[:-1]]
        self._ay = [p[1] for p in poses[:-1]]
        self._bx = [p[0] for p in poses[1:]]
        self._by = [p[1] for p in poses[1:]]
        self._ux: list[float] = []
        self._uy: list[float] = []
        self._len: list[float] = []
        self._s0: list[float] = []
        s = 0.0
        for k in range(n):
            dx = self._bx[k] - self._ax[k]
            dy = self._by[k] - self._ay[k]
            length = math.hypot(dx, dy)
            self._ux.append(dx / length)
            self._uy.append(dy / length)
            self._len.append(length)
            self._s0.append(s)
            s += length
        self._length = s
        self._grid: _Grid | None = None
        self._simplified: Simplified | None = None
        self._walls: Simplified | None = None
        self._reversed: Path | None = None
        #: the path file's heading band half-width [deg] (0: off; None: not set, the config's default;
        #: ``layers/heading.py``); the reverse route shares it. Not part of equality.
        self.heading_band_deg: float | None = None

    @classmethod
    def from_poses(cls, poses: Iterable[Sequence[float]]) -> Path:
        """Validate and build. Raises :class:`PathError` naming the pose index.

        Refused: fewer than 2 poses, a pose that is not 3 numbers, NaN/inf, two consecutive
        positions closer than :data:`MIN_SEGMENT_M`.
        """
        out: list[tuple[float, float, float]] = []
        for i, pose in enumerate(poses):
            try:
                values = tuple(float(v) for v in pose)
            except (TypeError, ValueError) as exc:
                raise PathError(f"expected (x [m], y [m], yaw [rad]) numbers, got {pose!r}",
                                pose_index=i) from exc
            if len(values) != 3:
                raise PathError(f"expected 3 values (x [m], y [m], yaw [rad]), got {len(values)}",
                                pose_index=i)
            for name, v in zip(("x", "y", "yaw"), values):
                if not math.isfinite(v):
                    raise PathError(f"{name} = {v!r} is not a finite number", pose_index=i)
            if out and math.hypot(values[0] - out[-1][0], values[1] - out[-1][1]) < MIN_SEGMENT_M:
                raise PathError(f"same position as pose {i - 1} ({values[0]!r}, {values[1]!r}): "
                                f"consecutive poses must be at least {MIN_SEGMENT_M} m apart",
                                pose_index=i)
            out.append((values[0], values[1], values[2]))
        if len(out) < 2:
            raise PathError(f"a path needs at least 2 poses, got {len(out)}")
        return cls(tuple(out))

    # -- geometry -------------------------------------------------------------------------------

    @property
    def poses(self) -> tuple[tuple[float, float, float], ...]:
        """The ``M`` poses ``(x, y, yaw)``; ``poses[i][:2]`` is ``map_T_path_i``."""
        return self._poses

    @property
    def num_poses(self) -> int:
        return len(self._poses)

    @property
    def num_segments(self) -> int:
        return len(self._poses) - 1

    @property
    def length_m(self) -> float:
        """Total arc length [m]."""
        return self._length

    def segment_length_m(self, k: int) -> float:
        return self._len[k]

    def segment_start_m(self, k: int) -> float:
        """Arc length of pose ``k`` (start of segment ``k``) [m]."""
        return self._s0[k]

    def pose_arc_m(self, i: int) -> float:
        """Arc length of pose ``i`` [m] (``length_m`` for the last pose)."""
        return self._length if i >= len(self._s0) else self._s0[i]

    def segment_direction(self, k: int) -> tuple[float, float]:
        """Unit vector ``A`` of segment ``k`` (eq. 14) in the map frame."""
        return self._ux[k], self._uy[k]

    def turn_angles_rad(self) -> tuple[float, ...]:
        """Signed heading change at each interior pose ``1 .. M-2`` [rad], counter-clockwise positive."""
        return tuple(_wrap(math.atan2(self._uy[k + 1], self._ux[k + 1]) - math.atan2(self._uy[k], self._ux[k]))
                     for k in range(self.num_segments - 1))

    def point_at(self, s_m: float) -> tuple[float, float]:
        """Point at arc length ``s_m`` (clamped to ``[0, length_m]``) [m]."""
        k, t = self.locate(s_m)
        return self._ax[k] + self._ux[k] * t, self._ay[k] + self._uy[k] * t

    def locate(self, s_m: float) -> tuple[int, float]:
        """Segment index and distance along it [m] for arc length ``s_m`` (clamped; bisection)."""
        s = min(max(s_m, 0.0), self._length)
        k = bisect_right(self._s0, s) - 1
        k = min(max(k, 0), self.num_segments - 1)
        return k, min(max(s - self._s0[k], 0.0), self._len[k])

    def closest(self, x: float, y: float) -> tuple[int, float, float, float]:
        """Nearest point of the polyline: ``(segment, cx, cy, distance [m])``; ties go to the lower index.

        Exact. Reads the index cells around ``(x, y)``, doubling the block until the nearest point
        found is closer than the block's border (a point far from the path costs a few more look-ups).
        """
        n = len(self._len)
        if n <= _BRUTE_MAX:
            return self._closest_among(range(n), x, y)
        g = self._grid if self._grid is not None else self._index()
        i = math.floor((x - g.x0) * g.inv)
        j = math.floor((y - g.y0) * g.inv)
        h = g.h
        cand = g.block(i, j)
        if cand:
            best = self._closest_among(cand, x, y)
            bx0 = g.x0 + (i - 1) * h
            by0 = g.y0 + (j - 1) * h
            if best[3] < min(x - bx0, bx0 + 3 * h - x, y - by0, by0 + 3 * h - y):
                return best
        r = 2
        while True:
            cand = g.segments(i - r, i + r, j - r, j + r)
            if cand:
                best = self._closest_among(cand, x, y)
                # distance from (x, y) to the border of the block of cells that was read
                bx0 = g.x0 + (i - r) * h
                by0 = g.y0 + (j - r) * h
                span = (2 * r + 1) * h
                border = min(x - bx0, bx0 + span - x, y - by0, by0 + span - y)
                if best[3] < border or g.covers_all(i - r, i + r, j - r, j + r):
                    return best
            elif g.covers_all(i - r, i + r, j - r, j + r):
                return self._closest_among(range(n), x, y)
            r *= 2

    def _closest_among(self, ks: Iterable[int], x: float, y: float) -> tuple[int, float, float, float]:
        ax, ay, ux, uy, ln = self._ax, self._ay, self._ux, self._uy, self._len
        best_k = -1
        best_d2 = math.inf
        bx = by = 0.0
        for k in ks:
            dx = x - ax[k]
            dy = y - ay[k]
            t = dx * ux[k] + dy * uy[k]
            if t < 0.0:
                t = 0.0
            elif t > ln[k]:
                t = ln[k]
            ex = dx - ux[k] * t
            ey = dy - uy[k] * t
            d2 = ex * ex + ey * ey
            if d2 < best_d2:
                best_d2, best_k, bx, by = d2, k, ax[k] + ux[k] * t, ay[k] + uy[k] * t
        return best_k, bx, by, math.sqrt(best_d2)

    def distance_to(self, x: float, y: float) -> float:
        """Distance from ``(x, y)`` to the polyline [m] (the deviation of the paper's Figure 7)."""
        return self.closest(x, y)[3]

    def _index(self) -> _Grid:
        if self._grid is None:
            self._grid = _Grid(self._ax, self._ay, self._bx, self._by, GRID_CELL_M)
        return self._grid

    def _around(self, x: float, y: float, radius: float) -> Sequence[int]:
        """Sorted segments that may come within ``radius`` of ``(x, y)`` (a superset; all of them for a
        short path or an infinite radius)."""
        n = len(self._len)
        if n <= _BRUTE_MAX or not radius < 1e9:
            return range(n)
        g = self._grid if self._grid is not None else self._index()
        i = math.floor((x - g.x0) * g.inv)
        j = math.floor((y - g.y0) * g.inv)
        if radius <= g.h:
            return g.block(i, j)
        r = math.ceil(radius * g.inv)
        return g.segments(i - r, i + r, j - r, j + r)

    @property
    def simplified(self) -> Simplified:
        """The polyline the lane works on (module docstring, "The polyline, not its sampling"); cached."""
        if self._simplified is None:
            self._simplified = Simplified.of(self)
        return self._simplified

    @property
    def walls(self) -> Simplified:
        """The polyline of the lane's walls: :attr:`simplified` further simplified to
        :data:`LANE_TOLERANCE_M` (module docstring); ``deviation_m`` is against this path's poses. Cached."""
        if self._walls is None:
            self._walls = Simplified.walls_of(self)
        return self._walls

    def prepare(self) -> Path:
        """Build now what the lane needs (the simplified polylines and the walls' index), for this path
        and its reverse, so that a Start never waits for it. Returns ``self``."""
        for p in (self, self.reversed()):
            g = p.walls.path
            if g.num_segments > _BRUTE_MAX:
                g._index()
        return self

    def reversed(self) -> Path:
        """The reverse route: poses in reverse order, yaws turned by pi (wrapped to (-pi, pi]); cached."""
        if self._reversed is None:
            rev = Path(tuple((x, y, _wrap(yaw + math.pi)) for x, y, yaw in reversed(self._poses)))
            rev._reversed = self
            self._reversed = rev
        self._reversed.heading_band_deg = self.heading_band_deg
        return self._reversed

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Path) and other._poses == self._poses

    def __hash__(self) -> int:
        return hash(self._poses)

    def __repr__(self) -> str:
        return f"Path({self.num_poses} poses, {self._length:.3f} m)"


@dataclass(frozen=True, eq=False)
class Simplified:
    """A :class:`Path` without its redundant poses, and how it maps back (:attr:`Path.simplified`).

    ``path``: the polyline ``Q`` whose vertices are the poses ``pose_index`` of the original ``P``
    (the first and the last always), every dropped pose within ``deviation_m`` of ``Q`` (<=
    :data:`SIMPLIFY_TOLERANCE_M` for :attr:`Path.simplified`, <= :data:`LANE_TOLERANCE_M` for
    :attr:`Path.walls`), so the Hausdorff distance between the two is at most ``deviation_m``.
    ``arc_m[j]``: arc length along ``P`` of vertex ``j`` [m]; ``heading_rad[j]``: heading of segment
    ``j`` of ``Q``, unwrapped (``heading_rad[j] - heading_rad[i]`` is the turn
    from segment ``i`` to segment ``j``, counter-clockwise positive) [rad].
    """

    path: Path
    pose_index: tuple[int, ...]
    arc_m: tuple[float, ...]
    heading_rad: tuple[float, ...]
    deviation_m: float

    @classmethod
    def of(cls, p: Path) -> Simplified:
        n = p.num_poses
        keep = list(range(n))
        deviation = 0.0
        other = p._reversed._simplified if p._reversed is not None else None
        if other is not None:           # the reverse route's, read backwards (the same polyline)
            keep = [n - 1 - i for i in reversed(other.pose_index)]
            deviation = other.deviation_m
        elif n > 2:
            kept = _collinear_runs(p, SIMPLIFY_TOLERANCE_M)
            if len(kept) < n:
                keep = kept
                deviation = _max_deviation(p, kept)
        if len(keep) == n:
            q = p
        elif other is not None:
            q = other.path.reversed()
        else:
            q = Path(tuple(p.poses[i] for i in keep))
        return cls._make(p, q, keep, deviation)

    @classmethod
    def walls_of(cls, p: Path) -> Simplified:
        """:attr:`Path.walls`: the sector method at :data:`LANE_TOLERANCE_M` on ``p.simplified`` (so
        collinear poses inserted into ``p`` change nothing here either), mapped back to ``p``'s poses."""
        base = p.simplified
        other = p._reversed._walls if p._reversed is not None else None
        n = p.num_poses
        if other is not None:
            keep = [n - 1 - i for i in reversed(other.pose_index)]
            deviation = other.deviation_m
            q = base.path if len(keep) == len(base.pose_index) else other.path.reversed()
        else:
            kept = _collinear_runs(base.path, LANE_TOLERANCE_M) if base.path.num_poses > 2 else [0, 1]
            if len(kept) == base.path.num_poses:
                return base
            keep = [base.pose_index[j] for j in kept]
            deviation = _max_deviation(p, keep)
            q = Path(tuple(p.poses[i] for i in keep))
        return cls._make(p, q, keep, deviation)

    @classmethod
    def _make(cls, p: Path, q: Path, keep: Sequence[int], deviation: float) -> Simplified:
        arc = tuple(p.pose_arc_m(i) for i in keep)
        headings: list[float] = []
        for k in range(q.num_segments):
            a = math.atan2(q._uy[k], q._ux[k])
            headings.append(a if not headings else headings[-1] + _wrap(a - headings[-1]))
        return cls(q, tuple(keep), arc, tuple(headings), deviation)


def _collinear_runs(p: Path, tol: float) -> list[int]:
    """Indices of the poses to keep so that every dropped one is within ``tol`` of the chord of the
    kept poses around it (one pass, O(M): the sector method).

    From an anchor ``a`` the run grows while the next pose ``i`` lies in the *cone* of directions
    from ``a`` that keeps every pose of the run within ``tol`` of the ray (pose ``k`` at distance
    ``r_k`` and bearing ``b_k`` allows ``|theta - b_k| <= asin(tol / r_k)``), and farther from ``a``
    than the previous one (so each dropped pose projects inside the chord, and a path that turns
    back is never merged). When pose ``i`` does not fit, the previous pose is kept and becomes the
    anchor. Collinear poses inserted into a segment fit, so they never change the result.
    """
    poses = p.poses
    n = len(poses)
    keep = [0]
    a = 0
    ax, ay = poses[0][0], poses[0][1]
    lo, hi = -math.inf, math.inf
    base = 0.0
    last_r = 0.0
    i = 1
    while i < n:
        dx = poses[i][0] - ax
        dy = poses[i][1] - ay
        r = math.hypot(dx, dy)
        bearing = math.atan2(dy, dx)
        if i == a + 1:
            base = bearing
        rel = _wrap(bearing - base)
        if i == a + 1 or (lo <= rel <= hi and r >= last_r):
            half = math.asin(min(1.0, tol / r)) if r > 0.0 else math.pi
            if rel - half > lo:
                lo = rel - half
            if rel + half < hi:
                hi = rel + half
            last_r = r
            i += 1
            continue
        a = i - 1                       # pose i does not fit: the run ends at the previous pose
        keep.append(a)
        ax, ay = poses[a][0], poses[a][1]
        lo, hi = -math.inf, math.inf
        last_r = 0.0
    if keep[-1] != n - 1:
        keep.append(n - 1)
    return keep


def _max_deviation(p: Path, kept: Sequence[int]) -> float:
    """Largest distance [m] of a dropped pose of ``p`` to the chord of the kept poses around it."""
    import numpy as np

    xy = np.asarray([q[:2] for q in p.poses], dtype=float)
    idx = np.arange(len(xy))
    kept_a = np.asarray(kept)
    dropped = np.setdiff1d(idx, kept_a)
    if dropped.size == 0:
        return 0.0
    hi = np.searchsorted(kept_a, dropped)
    a = xy[kept_a[hi - 1]]
    b = xy[kept_a[hi]]
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    w = xy[dropped] - a
    t = np.clip(np.einsum("ij,ij->i", w, ab) / L2, 0.0, 1.0)
    e = w - t[:, None] * ab
    return float(np.sqrt(np.einsum("ij,ij->i", e, e)).max())


# ------------------------------------------------------------------------------------------ braking


@dataclass(frozen=True, slots=True)
class Braking:
    """Finite braking of the drives, used for the lane's wall margin (``docs/design.md``, "Finite braking").

    ``decel_m_s2`` [m/s^2] > 0, ``jerk_m_s3`` [m/s^3] > 0 (``inf`` = no ramp), ``latency_s`` [s] >= 0
    between a command and the wheels following it. The stopping-distance model is the motion
    limiter's (:func:`iiwa_comanip.limiter.stopping_distance_m`): ``v*latency + v*a/(2j) + v^2/(2a)``.
    """

    decel_m_s2: float
    jerk_m_s3: float = math.inf
    latency_s: float = 0.0
    #: ``None``: the margin limits only the velocity toward the nearest wall (normal at the closest
    #: path point). A number ``eps`` [m] >= 0 adds the look-ahead margin: the speed along the motion
    #: is limited so that a stop fits in the exit distance of the ray along the motion out of the
    #: lane inflated by ``eps`` (walls ahead: the outer wall of a bend, the end cap).
    ahead_tolerance_m: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.decel_m_s2) and self.decel_m_s2 > 0.0):
            raise ValueError(f"Braking.decel_m_s2 = {self.decel_m_s2!r}: must be a finite number > 0")
        if not (self.jerk_m_s3 > 0.0):  # inf allowed, NaN refused
            raise ValueError(f"Braking.jerk_m_s3 = {self.jerk_m_s3!r}: must be > 0 (inf = no jerk limit)")
        if not (math.isfinite(self.latency_s) and self.latency_s >= 0.0):
            raise ValueError(f"Braking.latency_s = {self.latency_s!r}: must be a finite number >= 0")
        eps = self.ahead_tolerance_m
        if eps is not None and not (isinstance(eps, (int, float)) and math.isfinite(eps) and eps >= 0.0):
            raise ValueError(f"Braking.ahead_tolerance_m = {eps!r}: must be None or a finite number >= 0 [m]")

    def stopping_distance_m(self, speed_m_s: float) -> float:
        """Stopping distance [m] from ``speed_m_s`` (:func:`iiwa_comanip.limiter.stopping_distance_m`)."""
        return stopping_distance_m(speed_m_s, self.decel_m_s2, self.jerk_m_s3, self.latency_s)

    def max_speed_m_s(self, distance_m: float) -> float:
        """Largest speed [m/s] that can still stop within ``distance_m`` (limiter's inverse model)."""
        return max_speed_for_distance(distance_m, self.decel_m_s2, self.jerk_m_s3, self.latency_s)


# --------------------------------------------------------------------------------------------- lane


@dataclass(frozen=True, slots=True)
class PathStep:
    """Result of one :meth:`Lane.step` (or :meth:`Lane.observe`)."""

    twist: tuple[float, float, float]   #: V_p = (vx [m/s], vy [m/s], wz [rad/s]) in the base frame (eq. 27)
    segment: int                        #: segment of the path (its poses' indices) holding the tracked projection
    next_index: int                     #: segment + 1: the pose ending that segment
    progress: float                     #: fraction of the path's arc length covered, in [0, 1]; 1 once arrived
    progress_m: float                   #: largest tracked arc length so far [m] (monotone; the length once arrived)
    deviation_m: float                  #: distance of the measured position to the path [m] (Figure 7)
    arrived: bool                       #: destination reached and stopped there (latched, module docstring)
    limited: bool                       #: the lane (or a braking margin) changed the linear command
    tracked_m: float = 0.0              #: arc length of the platform's projection this cycle [m] (may go back)


class Lane:
    """The virtual walls: points within ``half_width_m`` of ``path``; corrects ``V_f`` into ``V_p``.

    ``mode``: ``"projection"`` (default, slide along the wall) or ``"paper"`` (literal eq. 23-24, see
    the module docstring). ``arrival_radius_m`` [m] and ``arrival_speed_m_s`` [m/s]: the destination is
    reached within this distance of the last pose, at most this fast (module docstring, "Arrival").
    ``braking``: optional :class:`Braking` wall and end margins.

    State: the tracked arc length, the progress and the arrival; :meth:`reset` initialises them from
    a start pose. All geometry is that of ``path.simplified`` (module docstring).
    """

    __slots__ = ("path", "half_width_m", "mode", "arrival_radius_m", "arrival_speed_m_s", "braking", "_simp",
                 "_q", "_g", "_r", "_window", "_paper", "_s", "_k", "_s_max", "_k_max", "_arrived", "_last",
                 "_near_xy", "_near")

    def __init__(self, path: Path, half_width_m: float, mode: LaneMode = "projection",
                 arrival_radius_m: float = 0.15, braking: Braking | None = None,
                 arrival_speed_m_s: float = 0.05) -> None:
        if not isinstance(path, Path):
            raise TypeError(f"path must be a Path, got {type(path).__name__}")
        d = float(half_width_m)
        if not (math.isfinite(d) and d > 0.0):
            raise PathError(f"half_width_m = {half_width_m!r}: must be a finite number > 0 [m]",
                            key="half_width_m")
        if mode not in ("projection", "paper"):
            raise PathError(f"mode = {mode!r}: allowed 'projection' or 'paper'", key="mode")
        r = float(arrival_radius_m)
        if not (math.isfinite(r) and r > 0.0):
            raise PathError(f"arrival_radius_m = {arrival_radius_m!r}: must be a finite number > 0 [m]",
                            key="arrival_radius_m")
        v = float(arrival_speed_m_s)
        if not (math.isfinite(v) and v > 0.0):
            raise PathError(f"arrival_speed_m_s = {arrival_speed_m_s!r}: must be a finite number > 0 [m/s]",
                            key="arrival_speed_m_s")
        if braking is not None and not isinstance(braking, Braking):
            raise TypeError(f"braking must be a Braking or None, got {type(braking).__name__}")
        self.path = path
        self.half_width_m = d
        self.mode: LaneMode = mode
        self.arrival_radius_m = r
        self.arrival_speed_m_s = v
        self.braking = braking
        self._simp = path.simplified
        self._q = self._simp.path          # tracking, progress, arrival (exact to 1 um)
        walls = path.walls
        self._g = walls.path               # the walls: nearest points, projection, ray casts
        #: the enforced radius around the walls' polyline: never wider than d around the poses
        self._r = d - walls.deviation_m
        self._window = 2.0 * d
        self._paper = mode == "paper"
        self._s = self._s_max = 0.0
        self._k = self._k_max = 0
        self._arrived = False
        self._last = PathStep((0.0, 0.0, 0.0), 0, 1, 0.0, 0.0, 0.0, False, False)
        self._near_xy: tuple[float, float] | None = None
        self._near: tuple[int, float, float, float] = (0, 0.0, 0.0, 0.0)

    # -- queries --------------------------------------------------------------------------------

    def _nearest(self, x: float, y: float) -> tuple[int, float, float, float]:
        """Nearest point of the lane's polyline, remembered for the same position (step, then guard)."""
        if self._near_xy != (x, y):
            self._near = self._g.closest(x, y)
            self._near_xy = (x, y)
        return self._near

    def distance_to_path(self, x: float, y: float) -> float:
        """Deviation from the centre line [m]: distance to the polyline (Figure 7)."""
        return self._nearest(x, y)[3]

    def contains(self, x: float, y: float) -> bool:
        """True if ``(x, y)`` is inside the lane (distance to the path <= half-width)."""
        return self._nearest(x, y)[3] <= self._r

    @property
    def segment(self) -> int:
        """Segment (of ``path``) holding the tracked projection."""
        return self._p_segment(self._k, self._p_arc(self._k, self._s))

    @property
    def arrived(self) -> bool:
        return self._arrived

    @property
    def enforced_half_width_m(self) -> float:
        """The radius enforced around the walls' polyline [m]: ``half_width_m`` less the walls' deviation
        from the poses (<= :data:`LANE_TOLERANCE_M`), so the lane is never wider than ``d`` around them."""
        return self._r

    def set_braking(self, braking: Braking | None) -> None:
        """Change the braking margin (e.g. after a profile change)."""
        if braking is not None and not isinstance(braking, Braking):
            raise TypeError(f"braking must be a Braking or None, got {type(braking).__name__}")
        self.braking = braking

    # -- tracking -------------------------------------------------------------------------------

    def reset(self, pose: Sequence[float], segment: int | None = None) -> int:
        """Initialise tracking, progress and arrival from a start pose; returns the tracked segment.

        Raises :class:`OutsideLaneError` (a :class:`ComanipError`) if the position is not inside the
        lane or not finite. The start is on ``segment`` (of ``path``, clamped) if given, else on the
        lowest-index segment whose capsule contains the position (a closed route starts at its
        beginning, not at its end), then refined by the tracking rule.
        """
        x, y = float(pose[0]), float(pose[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise OutsideLaneError(math.nan, self.half_width_m, self._r)
        dev = self.distance_to_path(x, y)
        if dev > self._r:
            raise OutsideLaneError(dev, self.half_width_m, self._r)
        q = self._q
        if segment is not None:
            kp = min(max(int(segment), 0), self.path.num_segments - 1)
            k = min(max(bisect_right(self._simp.pose_index, kp) - 1, 0), q.num_segments - 1)
            t = min(max(self._proj(q, k, x, y)[0], 0.0), q._len[k])
            s = q._s0[k] + t
        else:   # on the walls' polyline, then the same arc length on the tracked one
            g, r = self._g, self._r
            r2 = r * r
            j = next((j for j in g._around(x, y, r) if self._proj(g, j, x, y)[1] <= r2), self._nearest(x, y)[0])
            t = min(max(self._proj(g, j, x, y)[0], 0.0), g._len[j])
            walls = self.path.walls
            a0, a1 = walls.arc_m[j], walls.arc_m[j + 1]
            k, s = self._q_arc(a0 + t * (a1 - a0) / g._len[j])
        self._k = self._k_max = k
        self._s = self._s_max = s
        self._arrived = False
        self._track(x, y)
        self._s_max, self._k_max = self._s, self._k
        self._report(x, y, (0.0, 0.0, 0.0), False, dev)
        return self.segment

    def _q_arc(self, s_p: float) -> tuple[int, float]:
        """Segment and arc length on the tracked polyline of the point at arc length ``s_p`` of ``path``."""
        simp, q = self._simp, self._q
        k = min(max(bisect_right(simp.arc_m, s_p) - 1, 0), q.num_segments - 1)
        a0, a1 = simp.arc_m[k], simp.arc_m[k + 1]
        t = min(max((s_p - a0) * q._len[k] / (a1 - a0), 0.0), q._len[k])
        return k, q._s0[k] + t

    @staticmethod
    def _proj(q: Path, k: int, x: float, y: float) -> tuple[float, float]:
        """Unclamped parameter ``t`` [m] of ``(x, y)`` along segment ``k`` of ``q`` and squared distance
        to the segment."""
        dx = x - q._ax[k]
        dy = y - q._ay[k]
        t = dx * q._ux[k] + dy * q._uy[k]
        tc = 0.0 if t < 0.0 else (q._len[k] if t > q._len[k] else t)
        ex = dx - q._ux[k] * tc
        ey = dy - q._uy[k] * tc
        return t, ex * ex + ey * ey

    def _track(self, x: float, y: float) -> None:
        """The projection among the points within the window ``[s - W, s + W]`` of arc length (module
        docstring, "Tracking"): the most advanced local minimum of the distance that lies inside the
        lane, else the window's far end if it lies inside the lane and the distance still falls there,
        else the nearest point of the window."""
        q = self._q
        s0, ln, ax, ay, ux, uy = q._s0, q._len, q._ax, q._ay, q._ux, q._uy
        s = self._s
        lo = s - self._window
        hi = s + self._window
        k = bisect_right(s0, lo) - 1
        if k < 0:
            k = 0
        last = len(ln) - 1
        r2 = self._r * self._r
        inf = math.inf
        any_d2, any_s, any_k = inf, s, self._k          # nearest point of the window
        fwd_s, fwd_k = -inf, -1                         # most advanced local minimum inside the lane
        catch_s, catch_k = -inf, -1                     # the window's far end, inside the lane
        prev_end = False
        while k <= last and s0[k] <= hi:
            a = s0[k]
            length = ln[k]
            t_lo = lo - a if lo > a else 0.0
            t_hi = hi - a
            if t_hi > length:
                t_hi = length
            if t_lo <= t_hi:
                dx = x - ax[k]
                dy = y - ay[k]
                t_raw = dx * ux[k] + dy * uy[k]
                t = t_lo if t_raw < t_lo else (t_hi if t_raw > t_hi else t_raw)
                ex = dx - ux[k] * t
                ey = dy - uy[k] * t
                d2 = ex * ex + ey * ey
                if d2 < any_d2:
                    any_d2, any_s, any_k = d2, a + t, k
                at_end = t_raw >= length and t_hi == length
                if d2 <= r2:
                    # a local minimum: the foot inside the segment, a vertex both neighbours clamp to
                    # (an outer corner), an end of the path
                    if (t_lo < t_raw < t_hi or (t_raw <= 0.0 and t_lo == 0.0 and (k == 0 or prev_end))
                            or (at_end and k == last)):
                        fwd_s, fwd_k = a + t, k
                    elif t_raw > t_hi and t_hi < length:      # the window's far end, still falling beyond
                        catch_s, catch_k = a + t, k
                prev_end = at_end
            else:
                prev_end = False
            k += 1
        if fwd_k >= 0:
            bs, bk = fwd_s, fwd_k
        elif catch_k >= 0:      # in no capsule of the window's local minima: the platform ran ahead of it
            bs, bk = catch_s, catch_k
        else:
            bs, bk = any_s, any_k
        self._s, self._k = bs, bk
        if bs > self._s_max:
            self._s_max, self._k_max = bs, bk

    def _p_arc(self, k: int, s: float) -> float:
        """Arc length along ``path`` [m] of the point at arc length ``s`` on segment ``k`` of the lane's polyline."""
        simp = self._simp
        if simp.path is self.path:
            return s
        q = self._q
        a0, a1 = simp.arc_m[k], simp.arc_m[k + 1]
        return a0 + (s - q._s0[k]) * (a1 - a0) / q._len[k]

    def _p_segment(self, k: int, s_p: float) -> int:
        """Segment of ``path`` holding arc length ``s_p`` (within the poses of segment ``k`` of the polyline)."""
        simp = self._simp
        if simp.path is self.path:
            return k
        lo, hi = simp.pose_index[k], simp.pose_index[k + 1]
        return min(max(bisect_right(self.path._s0, s_p, lo, hi) - 1, lo), hi - 1)

    def _report(self, x: float, y: float, twist: tuple[float, float, float], limited: bool,
                dev: float) -> PathStep:
        p = self.path
        s_track = self._p_arc(self._k, self._s)
        seg = self._p_segment(self._k, s_track)
        if self._arrived:
            s, progress = p._length, 1.0
        else:   # 100 % means arrived: at most 99.9 % before
            s = min(max(self._p_arc(self._k_max, self._s_max), 0.0), p._length)
            progress = min(s / p._length, _BEFORE_ARRIVAL)
        out = PathStep(twist, seg, seg + 1, progress, s, dev, self._arrived, limited, s_track)
        self._last = out
        return out

    def _check_arrival(self, x: float, y: float, speed_m_s: float) -> None:
        if self._arrived:
            return
        q = self._q
        fx, fy = q._bx[-1], q._by[-1]
        if (math.hypot(x - fx, y - fy) <= self.arrival_radius_m
                and q._length - self._s_max <= self._window
                and speed_m_s <= self.arrival_speed_m_s):
            self._arrived = True

    def observe(self, pose: Sequence[float]) -> PathStep:
        """Track and report progress/deviation without commanding (twist = 0); never declares arrival."""
        x, y = float(pose[0]), float(pose[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            return self._last
        self._track(x, y)
        return self._report(x, y, (0.0, 0.0, 0.0), False, self._nearest(x, y)[3])

    # -- the cycle ------------------------------------------------------------------------------

    def step(self, map_pose: Sequence[float], V_f: Sequence[float] | np.ndarray, dt_s: float,
             speed_m_s: float | None = None) -> PathStep:
        """One cycle: ``V_p`` (eq. 27) from the pose ``(x, y, yaw)`` in the map frame, ``V_f = (vx, vy, wz)``
        in the base frame and the period ``dt_s`` [s].

        ``speed_m_s``: the platform's linear speed [m/s] for the arrival test (``None``: the speed of
        the ``V_p`` returned). Non-finite pose or twist: zero twist (bad input never moves the robot),
        ``limited = True``; with a non-finite pose, progress and deviation are those of the last valid cycle.
        """
        x, y, yaw = float(map_pose[0]), float(map_pose[1]), float(map_pose[2])
        vx, vy, wz = float(V_f[0]), float(V_f[1]), float(V_f[2])
        if not dt_s > 0.0 or not math.isfinite(dt_s):
            raise ValueError(f"dt_s = {dt_s!r}: must be a finite number > 0 [s]")
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(yaw)):
            last = self._last
            return PathStep((0.0, 0.0, 0.0), last.segment, last.next_index, last.progress, last.progress_m,
                            last.deviation_m, last.arrived, True, last.tracked_m)
        self._track(x, y)
        near = self._nearest(x, y)
        dev = near[3]
        if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(wz)):
            self._check_arrival(x, y, 0.0 if speed_m_s is None else speed_m_s)
            return self._report(x, y, (0.0, 0.0, 0.0), True, dev)
        ox, oy, limited = self._correct(x, y, yaw, vx, vy, dt_s, near, self.braking)
        twist = (ox, oy, wz) if limited else (vx, vy, wz)
        self._check_arrival(x, y, math.hypot(twist[0], twist[1]) if speed_m_s is None else speed_m_s)
        return self._report(x, y, twist, limited, dev)

    def guard(self, map_pose: Sequence[float], twist: Sequence[float], dt_s: float,
              braking: Braking | None = None) -> tuple[tuple[float, float, float], bool]:
        """The lane applied to an arbitrary twist, e.g. the motion limiter's output (post-limiter guard).

        Same correction as :meth:`step` (braking margins, eq. 21-27 projection) on ``twist`` =
        ``(vx, vy, wz)`` in the base frame, with ``braking`` instead of the lane's own margin
        (``None``: projection only). No tracking: the end braking uses the progress of the last
        :meth:`step` / :meth:`observe`. Returns ``(twist, limited)``; ``wz`` passes unchanged,
        ``|v_out| <= |v_in|``. A non-finite pose or twist gives zero.
        """
        x, y, yaw = float(map_pose[0]), float(map_pose[1]), float(map_pose[2])
        vx, vy, wz = float(twist[0]), float(twist[1]), float(twist[2])
        if not dt_s > 0.0 or not math.isfinite(dt_s):
            raise ValueError(f"dt_s = {dt_s!r}: must be a finite number > 0 [s]")
        if not all(math.isfinite(v) for v in (x, y, yaw, vx, vy, wz)):
            return (0.0, 0.0, 0.0), True
        ox, oy, limited = self._correct(x, y, yaw, vx, vy, dt_s, self._nearest(x, y), braking)
        return ((ox, oy, wz) if limited else (vx, vy, wz)), limited

    def _correct(self, x: float, y: float, yaw: float, vx: float, vy: float, dt_s: float,
                 near: tuple[int, float, float, float], braking: Braking | None) -> tuple[float, float, bool]:
        """Steps 1-5 of the module docstring on the base-frame linear velocity; ``(vx', vy', limited)``."""
        q, walls = self._q, self._g
        k0, cx, cy, dev = near
        r = dev if dev > self._r else self._r   # outside: distance must not grow

        # base -> map (eq. 13/21): v_map = map_R_base (vx, vy)
        c, s = math.cos(yaw), math.sin(yaw)
        mx = c * vx - s * vy
        my = s * vx + c * vy
        limited = False

        if braking is not None:
            # outward normal at p: gradient of dist(p, P); on the centre line, the segment's normal
            vmax = braking.max_speed_m_s(r - dev)
            if dev > 1e-9:
                nx, ny = (x - cx) / dev, (y - cy) / dev
                vn = mx * nx + my * ny
                excess = vn - vmax if vn > vmax else 0.0
            else:  # on the centre line both walls are d away: limit |v . B|
                nx, ny = -walls._uy[k0], walls._ux[k0]
                vn = mx * nx + my * ny
                excess = vn - vmax if vn > vmax else (vn + vmax if vn < -vmax else 0.0)
            if excess != 0.0:
                mx -= excess * nx
                my -= excess * ny
                limited = True
            # end braking: a wall through the last pose, across the path's final direction (on the
            # final approach only: the rest of the route is short, and not much longer than the way to F)
            remaining = q._length - self._s_max
            if (remaining <= self._window + braking.stopping_distance_m(math.hypot(mx, my))
                    and remaining <= self._window + math.hypot(q._bx[-1] - x, q._by[-1] - y)):
                tx, ty = q._ux[-1], q._uy[-1]
                v_t = mx * tx + my * ty
                v_ok = braking.max_speed_m_s((q._bx[-1] - x) * tx + (q._by[-1] - y) * ty)
                if v_t > v_ok:
                    mx -= (v_t - v_ok) * tx
                    my -= (v_t - v_ok) * ty
                    limited = True
                    # the wall margin again (the two directions need not be orthogonal): scale down
                    vn = mx * nx + my * ny
                    if abs(vn) > vmax * (1.0 + 1e-12) and (vn > 0.0 or dev <= 1e-9):
                        g = vmax / abs(vn)
                        mx *= g
                        my *= g
                # and slow in any direction near the last pose (an approach from the side, across t)
                speed = math.hypot(mx, my)
                v_ok = braking.max_speed_m_s(math.hypot(q._bx[-1] - x, q._by[-1] - y))
                if speed > v_ok:
                    mx *= v_ok / speed
                    my *= v_ok / speed
                    limited = True

        # eq. 21 in map coordinates: predicted next position
        px = x + mx * dt_s
        py = y + my * dt_s
        if self._paper:
            qx, qy, held = self._paper_rule(x, y, px, py, r)
            limited = limited or held
        elif dev + math.hypot(mx, my) * dt_s <= r:     # cannot have left: |p' - p| + dist(p) <= r
            qx, qy = px, py
        else:
            _, c1x, c1y, dist1 = walls.closest(px, py)
            if dist1 <= r:
                qx, qy = px, py
            else:
                limited = True
                # nearest point of the union of capsules: nearest path point + r outward
                f = r * _INSIDE / dist1
                qx = c1x + (px - c1x) * f
                qy = c1y + (py - c1y) * f
                step2 = (px - x) * (px - x) + (py - y) * (py - y)
                if (qx - x) * (qx - x) + (qy - y) * (qy - y) > step2:
                    # non-convex corner: project onto the convex capsule of p's segment instead
                    qx, qy = self._project_capsule(k0, px, py, r)
        if braking is not None and braking.ahead_tolerance_m is not None:
            qx, qy, slowed = self._brake_ahead(x, y, qx, qy, dt_s, r, dev,
                                               self._ahead_radius(dev, braking.ahead_tolerance_m), braking)
            limited = limited or slowed
        if not limited:
            return vx, vy, False
        # eq. 26: back to the base frame
        ex = (qx - x) / dt_s
        ey = (qy - y) / dt_s
        ox = c * ex + s * ey
        oy = -s * ex + c * ey
        # never add motion: |V_p| <= |V_f| (guards rounding)
        n_out = math.hypot(ox, oy)
        n_in = math.hypot(vx, vy)
        if n_out > n_in:
            g = n_in / n_out if n_out > 0.0 else 0.0
            ox *= g
            oy *= g
        return ox, oy, True

    # -- braking ahead ----------------------------------------------------------------------------

    def _ahead_radius(self, dev: float, eps: float) -> float:
        """Radius of the lane the look-ahead ray is cast against: ``d + eps``, not relative to the
        current deviation (so a platform that drifted past ``d`` cannot ratchet the margin outward);
        for a point outside it, its own distance (it may only move inward, or along a straight wall)."""
        R = self._r + eps
        grown = dev * (1.0 + 1e-12) + 1e-12
        return grown if grown > R else R

    def _brake_ahead(self, x: float, y: float, qx: float, qy: float, dt_s: float, r: float, dev: float, R: float,
                     braking: Braking) -> tuple[float, float, bool]:
        """Slow the step ``p -> q`` so that a stop along its direction ends inside the lane (+ tolerance).

        The exit distance ``L`` of the ray from ``p`` along ``u = (q - p)/|q - p|`` out of the lane
        of radius ``R`` (``d + eps``, ``eps = braking.ahead_tolerance_m``, see :meth:`_ahead_radius`;
        :meth:`exit_distance_m`), and the speed ``v = |q - p|/dt`` is limited to ``v_max(L)`` (the
        limiter's inverse stopping model), so the stopping distance ``v·t_l + v·a/(2j) + v²/(2a)``
        fits in ``L``. Returns the new ``q`` and whether it moved. If the shortened step would land
        outside the radius ``r`` (a reflex corner of the lane), the position is held.
        """
        ex = qx - x
        ey = qy - y
        step = math.hypot(ex, ey)
        if step <= 1e-12:
            return qx, qy, False
        v = step / dt_s
        need = braking.stopping_distance_m(v)
        if need <= R - dev:          # the disk of radius R - dev around p is inside: free way >= need
            return qx, qy, False
        ux, uy = ex / step, ey / step
        free = self._exit_distance(x, y, ux, uy, R, need)
        if free >= need:
            return qx, qy, False
        v_ok = braking.max_speed_m_s(free)
        new_step = v_ok * dt_s
        if new_step > free:
            new_step = free
        if new_step >= step:
            return qx, qy, False
        nx = x + ux * new_step
        ny = y + uy * new_step
        if new_step > 0.0 and dev + new_step > r and self._g.closest(nx, ny)[3] > r:
            return x, y, True
        return nx, ny, True

    def exit_distance_m(self, x: float, y: float, ux: float, uy: float, tolerance_m: float = 0.0,
                        horizon_m: float = math.inf) -> float:
        """Distance [m] from ``(x, y)`` along the unit direction ``(ux, uy)`` to the first exit from the
        lane inflated by ``tolerance_m``, looked for up to ``horizon_m`` (returns ``horizon_m`` or more
        if there is none before); exact up to the horizon (every capsule that the ray can meet before
        it counts). 0 if the point is outside the inflated lane. (:meth:`step` casts against
        ``max(d + tolerance, deviation)``, so a platform outside the inflated lane may still move inward.)
        """
        n = math.hypot(ux, uy)
        if not n > 0.0:
            raise ValueError(f"direction ({ux!r}, {uy!r}) must be non-zero")
        return self._exit_distance(x, y, ux / n, uy / n, self._r + tolerance_m, horizon_m)

    def _exit_distance(self, x: float, y: float, ux: float, uy: float, R: float, horizon: float) -> float:
        """Ray cast against the union of the capsules (radius ``R``) of the segments near the ray.

        Each capsule is convex, so the ray meets it in one interval ``[t_in, t_out]``: the hull of
        the intervals of its rectangle (slab clipping) and its two end disks. The intervals are
        merged from ``t = 0`` in order of ``t_in``; the end of the merged run is the first exit.
        """
        q = self._g
        ax, ay, bx_, by_, sx, sy, ln = q._ax, q._ay, q._bx, q._by, q._ux, q._uy, q._len
        reach_max = horizon if horizon < 1e9 else 1e9
        ex = x + ux * reach_max
        ey = y + uy * reach_max
        x_lo = (x if x < ex else ex) - R
        x_hi = (ex if x < ex else x) + R
        y_lo = (y if y < ey else ey) - R
        y_hi = (ey if y < ey else y) + R
        half = 0.5 * reach_max
        ks = q._around(x + ux * half, y + uy * half, half + R)      # around the middle of the ray
        R2 = R * R
        inf = math.inf
        spans: list[tuple[float, float]] = []
        for k in ks:
            xa, xb = ax[k], bx_[k]
            if (xa if xa > xb else xb) < x_lo or (xa if xa < xb else xb) > x_hi:
                continue
            ya, yb = ay[k], by_[k]
            if (ya if ya > yb else yb) < y_lo or (ya if ya < yb else yb) > y_hi:
                continue
            wx = x - xa
            wy = y - ya
            dirx, diry = sx[k], sy[k]
            length = ln[k]
            a_in, a_out = inf, -inf
            # disk at the start pose
            beta = ux * wx + uy * wy
            disc = beta * beta - (wx * wx + wy * wy - R2)
            if disc >= 0.0:
                sq = math.sqrt(disc)
                a_in, a_out = -beta - sq, -beta + sq
            # disk at the end pose
            ex2 = wx - dirx * length
            ey2 = wy - diry * length
            beta = ux * ex2 + uy * ey2
            disc = beta * beta - (ex2 * ex2 + ey2 * ey2 - R2)
            if disc >= 0.0:
                sq = math.sqrt(disc)
                if -beta - sq < a_in:
                    a_in = -beta - sq
                if -beta + sq > a_out:
                    a_out = -beta + sq
            # rectangle 0 <= along <= length, |across| <= R (Liang-Barsky)
            al = wx * dirx + wy * diry
            ac = -wx * diry + wy * dirx
            du = ux * dirx + uy * diry
            dn = -ux * diry + uy * dirx
            lo, hi = -inf, inf
            if abs(du) > 1e-12:
                t1 = -al / du
                t2 = (length - al) / du
                if t1 > t2:
                    t1, t2 = t2, t1
                lo, hi = t1, t2
            elif not 0.0 <= al <= length:
                lo, hi = inf, -inf
            if lo <= hi:
                if abs(dn) > 1e-12:
                    t1 = (-R - ac) / dn
                    t2 = (R - ac) / dn
                    if t1 > t2:
                        t1, t2 = t2, t1
                    if t1 > lo:
                        lo = t1
                    if t2 < hi:
                        hi = t2
                elif not -R <= ac <= R:
                    lo, hi = inf, -inf
            if lo <= hi:
                if lo < a_in:
                    a_in = lo
                if hi > a_out:
                    a_out = hi
            if a_in <= a_out and a_out > 0.0:
                spans.append((a_in, a_out))
        spans.sort()
        reach = 0.0
        for t_in, t_out in spans:
            if t_in > reach:
                break
            if t_out > reach:
                reach = t_out
                if reach >= horizon:
                    break
        return reach

    def _project_capsule(self, k: int, px: float, py: float, r: float) -> tuple[float, float]:
        """Projection of ``(px, py)`` onto the capsule of radius ``r`` around segment ``k`` of the walls' polyline."""
        q = self._g
        dx = px - q._ax[k]
        dy = py - q._ay[k]
        t = dx * q._ux[k] + dy * q._uy[k]
        t = 0.0 if t < 0.0 else (q._len[k] if t > q._len[k] else t)
        cx = q._ax[k] + q._ux[k] * t
        cy = q._ay[k] + q._uy[k] * t
        dist = math.hypot(px - cx, py - cy)
        if dist <= r:
            return px, py
        f = r * _INSIDE / dist
        return cx + (px - cx) * f, cy + (py - cy) * f

    def _paper_rule(self, x: float, y: float, px: float, py: float, r: float) -> tuple[float, float, bool]:
        """Literal eq. 14-25 in the frame L of the tracked segment; returns the corrected position.

        ``L`` has its origin at ``map_T_path_i``, x along ``A`` (eq. 14), y along ``B`` (eq. 17).
        A coordinate of the predicted ``L_T_base^{t+1}`` with magnitude > d keeps its current value
        (eq. 23-24). Safety beyond the paper: a result outside the lane holds the position.
        """
        q = self._q
        i = self._k
        ox, oy, ax, ay = q._ax[i], q._ay[i], q._ux[i], q._uy[i]
        d = self._r
        # eq. 19 and 21: current and predicted position in L
        lx = (x - ox) * ax + (y - oy) * ay
        ly = -(x - ox) * ay + (y - oy) * ax
        nx = (px - ox) * ax + (py - oy) * ay
        ny = -(px - ox) * ay + (py - oy) * ax
        held = False
        if abs(nx) > d:       # eq. 23
            nx = lx
            held = True
        if abs(ny) > d:       # eq. 24
            ny = ly
            held = True
        qx = ox + nx * ax - ny * ay
        qy = oy + nx * ay + ny * ax
        if self._g.closest(qx, qy)[3] > r:
            return x, y, True
        return qx, qy, held

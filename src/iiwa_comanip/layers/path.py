"""Path management layer (paper eq. 12-27): keep the platform inside a lane around a taught path.

The path ``P = {map_H_path_1, ..., map_H_path_M}`` (eq. 12) is a polyline of ``M >= 2`` planar poses
``(x [m], y [m], yaw [rad])`` in the map frame. The *lane* of half-width ``d`` is the set of points
within distance ``d`` of the polyline, i.e. the union of the capsules around its segments::

    lane = { p : dist(p, P) <= d },   dist(p, P) = min_k dist(p, [T_k, T_k+1])

(DESIGN.md, "Where the paper is ambiguous"). Each cycle :meth:`Lane.step` takes the platform pose
``map_H_base`` (eq. 13), the filtered twist ``V_f = (vx, vy, wz)`` in the base frame (eq. 11) and the
period ``dt``, and returns the corrected twist ``V_p`` (eq. 27):

1. *Braking margin* (optional, :class:`Braking`): the velocity component along the outward normal
   ``n = (p - c) / |p - c|`` (``c`` the nearest point of the path) is limited to the largest speed whose
   stopping distance fits in the margin to the wall ``d - dist(p, P)``.
2. *Prediction* (eq. 21, in map coordinates): ``p' = p + map_R_base (vx, vy) dt``.
3. *Correction* (eq. 22-25), two modes:

   - ``"projection"`` (default): if ``p'`` is outside the lane it is replaced by its projection ``p*``
     onto the lane, the nearest point of the union of capsules, ``p* = c' + d (p' - c') / |p' - c'|``
     with ``c'`` the nearest point of the path to ``p'``: the platform slides along the virtual wall.
     The lane is not convex (bends), so if ``|p* - p| > |p' - p|`` the projection onto the (convex)
     capsule of the segment nearest to ``p`` is used instead, which never lengthens the step.
   - ``"paper"``: the literal per-axis rule of eq. 23-24 in the frame L of the active segment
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
   ``v*t_l + v*a/(2j) + v^2/(2a) <= L``. Only the segments within an arc-length window of
   ``L_needed + R`` around the active and the nearest segment are cast against (fewer capsules
   can only shorten ``L``: conservative, and the cost does not grow with the path). ``eps`` is what
   lets the platform slide along a curved wall (a ray tangent to an arc of radius ``d`` leaves the
   inflated arc after ``sqrt(2 d eps)``, so sliding is slow but not blocked); a stop may end up
   to ``eps`` past the wall. ``R`` is ``d + eps``, not relative to the current deviation, so lag
   cannot ratchet the margin outward; a platform already past ``d + eps`` may only move inward
   (or along a straight wall).

:meth:`Lane.guard` applies the same correction (1-5) to any twist with a given braking, without
touching the segment tracking: the controller runs it on the motion limiter's output with the
drives' deceleration (the limiter lags behind ``V_p``, so the twist actually sent, not only
``V_p``, must satisfy the lane).

Invariants (tested with hypothesis): ``dist(p + map_R_base V_p dt, P) <= max(d, dist(p, P))``, at bends
too; ``|V_p| <= |V_f|``; a platform that follows the guarded command with a finite deceleration
and a lag known to the braking model stays within ``d + eps`` (tests/unit/test_path_ahead.py) (the
layer never adds motion the operator did not ask for); ``wz`` unchanged.
A platform already outside the lane (e.g. after a localisation jump) may only move so that its
distance to the path does not grow.

*Segment tracking*: the active segment ``i`` (the paper's path frame L, and ``i + 1`` the next path
pose of eq. 28) only advances, one neighbour at a time: from ``a = i`` to ``b = i + 1`` when the platform
has passed the end of ``a`` (its projection parameter ``t_a >= len_a``) or is closer to ``b`` than to
``a`` (repeated, so very short segments are passed in one cycle). It never goes back (an operator
pulling back keeps the next pose ahead, and progress cannot fall below the start of the active
segment) and never jumps across a hairpin to a segment that is merely closer: to reach the return
strand the platform must first be nearer the bottom of the U than its own strand. Progress is the
arc length of the projection on the active segment, clamped to the segment: it is monotonic when
the platform is pushed along the path, and jumps forward when the segment advances at the inside
of a bend (the operator took the shortcut).

Cost: two passes over the segments per cycle in pure Python floats (no array allocation), plus
the ray cast over the windowed segments (scratch lists allocated once): on the paper route
(7 poses) about 11.5 us per :meth:`Lane.step` without the look-ahead, 15 us with it, 9 us per
:meth:`Lane.guard` (2-core shared machine, along the route at 0.9 m/s).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

from iiwa_comanip.errors import PathError, StartRefused
from iiwa_comanip.limiter import max_speed_for_distance, stopping_distance_m

if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "MIN_SEGMENT_M",
    "Braking",
    "Lane",
    "LaneMode",
    "OutsideLaneError",
    "Path",
    "PathStep",
]

#: Two consecutive path positions closer than this are a duplicate [m].
MIN_SEGMENT_M = 1e-6
#: The projection aims this fraction of the radius inside the wall, so rounding never lands outside.
_INSIDE = 1.0 - 1e-12

LaneMode = Literal["projection", "paper"]


def _wrap(angle_rad: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


class OutsideLaneError(StartRefused):
    """:meth:`Lane.reset` refused a start pose that is not inside the lane (a :class:`StartRefused`)."""

    def __init__(self, deviation_m: float, half_width_m: float) -> None:
        self.deviation_m = deviation_m
        self.half_width_m = half_width_m
        super().__init__(f"the platform is {deviation_m:.3f} m from the path, outside the lane of "
                         f"half-width {half_width_m:.3f} m: bring it into the lane first")


# --------------------------------------------------------------------------------------------- path


class Path:
    """Immutable polyline of ``M >= 2`` poses ``(x [m], y [m], yaw [rad])`` in the map frame (eq. 12).

    Build with :meth:`from_poses` (validates). Segment ``k`` goes from pose ``k`` to pose ``k + 1``;
    its unit vector is ``A`` of eq. 14, its left normal ``B`` of eq. 17.
    """

    __slots__ = ("_poses", "_ax", "_ay", "_ux", "_uy", "_len", "_s0", "_length")

    def __init__(self, poses: tuple[tuple[float, float, float], ...]) -> None:
        # Private: use Path.from_poses, which validates.
        self._poses = poses
        n = len(poses) - 1
        self._ax = [p[0] for p in poses[:-1]]
        self._ay = [p[1] for p in poses[:-1]]
        self._ux: list[float] = []
        self._uy: list[float] = []
        self._len: list[float] = []
        self._s0: list[float] = []
        s = 0.0
        for k in range(n):
            dx = poses[k + 1][0] - poses[k][0]
            dy = poses[k + 1][1] - poses[k][1]
            length = math.hypot(dx, dy)
            self._ux.append(dx / length)
            self._uy.append(dy / length)
            self._len.append(length)
            self._s0.append(s)
            s += length
        self._length = s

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
        """Segment index and distance along it [m] for arc length ``s_m`` (clamped)."""
        s = min(max(s_m, 0.0), self._length)
        k = 0
        last = self.num_segments - 1
        while k < last and s > self._s0[k] + self._len[k]:
            k += 1
        return k, min(s - self._s0[k], self._len[k])

    def closest(self, x: float, y: float) -> tuple[int, float, float, float]:
        """Nearest point of the polyline: ``(segment, cx, cy, distance [m])``; ties go to the lower index."""
        ax, ay, ux, uy, ln = self._ax, self._ay, self._ux, self._uy, self._len
        best_k = 0
        best_d2 = math.inf
        bx = by = 0.0
        for k in range(len(ln)):
            dx = x - ax[k]
            dy = y - ay[k]
            t = dx * ux[k] + dy * uy[k]
            if t < 0.0:
                t = 0.0
            elif t > ln[k]:
                t = ln[k]
            cx = ax[k] + ux[k] * t
            cy = ay[k] + uy[k] * t
            d2 = (x - cx) * (x - cx) + (y - cy) * (y - cy)
            if d2 < best_d2:
                best_d2, best_k, bx, by = d2, k, cx, cy
        return best_k, bx, by, math.sqrt(best_d2)

    def distance_to(self, x: float, y: float) -> float:
        """Distance from ``(x, y)`` to the polyline [m] (the deviation of the paper's Figure 7)."""
        return self.closest(x, y)[3]

    def reversed(self) -> Path:
        """The reverse route: poses in reverse order, yaws turned by pi (wrapped to (-pi, pi])."""
        return Path(tuple((x, y, _wrap(yaw + math.pi)) for x, y, yaw in reversed(self._poses)))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Path) and other._poses == self._poses

    def __hash__(self) -> int:
        return hash(self._poses)

    def __repr__(self) -> str:
        return f"Path({self.num_poses} poses, {self._length:.3f} m)"


# ------------------------------------------------------------------------------------------ braking


@dataclass(frozen=True, slots=True)
class Braking:
    """Finite braking of the drives, used for the lane's wall margin (DESIGN.md, last ambiguity).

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
    segment: int                        #: active segment i (path frame L, eq. 14-18)
    next_index: int                     #: i + 1: index of the next path pose (eq. 28)
    progress: float                     #: fraction of the path's arc length covered, in [0, 1]
    progress_m: float                   #: arc length of the platform's projection on segment i [m]
    deviation_m: float                  #: distance of the measured position to the path [m] (Figure 7)
    arrived: bool                       #: on the last segment and within the arrival radius of the last pose
    limited: bool                       #: the lane (or braking margin) changed the linear command


class Lane:
    """The virtual walls: points within ``half_width_m`` of ``path``; corrects ``V_f`` into ``V_p``.

    ``mode``: ``"projection"`` (default, slide along the wall) or ``"paper"`` (literal eq. 23-24, see
    the module docstring). ``arrival_radius_m``: destination reached within this distance of the last
    pose, on the last segment. ``braking``: optional :class:`Braking` wall margin.

    State: the active segment and progress; :meth:`reset` initialises them from a start pose.
    """

    __slots__ = ("path", "half_width_m", "mode", "arrival_radius_m", "braking", "_seg", "_paper", "_last",
                 "_tin", "_tout")

    def __init__(self, path: Path, half_width_m: float, mode: LaneMode = "projection",
                 arrival_radius_m: float = 0.15, braking: Braking | None = None) -> None:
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
        if braking is not None and not isinstance(braking, Braking):
            raise TypeError(f"braking must be a Braking or None, got {type(braking).__name__}")
        self.path = path
        self.half_width_m = d
        self.mode: LaneMode = mode
        self.arrival_radius_m = r
        self.braking = braking
        self._paper = mode == "paper"
        self._seg = 0
        self._last = PathStep((0.0, 0.0, 0.0), 0, 1, 0.0, 0.0, 0.0, False, False)
        # ray-cast scratch (one interval per segment), allocated once
        self._tin = [0.0] * path.num_segments
        self._tout = [0.0] * path.num_segments

    # -- queries --------------------------------------------------------------------------------

    def distance_to_path(self, x: float, y: float) -> float:
        """Deviation from the centre line [m]: distance to the polyline (Figure 7)."""
        return self.path.closest(x, y)[3]

    def contains(self, x: float, y: float) -> bool:
        """True if ``(x, y)`` is inside the lane (distance to the path <= half-width)."""
        return self.path.closest(x, y)[3] <= self.half_width_m

    @property
    def segment(self) -> int:
        """Active segment index."""
        return self._seg

    def set_braking(self, braking: Braking | None) -> None:
        """Change the braking margin (e.g. after a profile change)."""
        if braking is not None and not isinstance(braking, Braking):
            raise TypeError(f"braking must be a Braking or None, got {type(braking).__name__}")
        self.braking = braking

    # -- tracking -------------------------------------------------------------------------------

    def reset(self, pose: Sequence[float], segment: int | None = None) -> int:
        """Initialise segment tracking from a start pose; returns the active segment.

        Raises :class:`OutsideLaneError` (a :class:`ComanipError`) if the position is not inside the
        lane or not finite. The start segment is ``segment`` if given (clamped), else the lowest-index
        segment whose capsule contains the position (a closed route starts at its beginning, not at
        its end), then refined by the tracking rule.
        """
        x, y = float(pose[0]), float(pose[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise OutsideLaneError(math.nan, self.half_width_m)
        dev = self.distance_to_path(x, y)
        if dev > self.half_width_m:
            raise OutsideLaneError(dev, self.half_width_m)
        n = self.path.num_segments
        if segment is not None:
            self._seg = min(max(int(segment), 0), n - 1)
        else:
            d2max = self.half_width_m * self.half_width_m
            self._seg = next((k for k in range(n) if self._proj(k, x, y)[1] <= d2max),
                             self.path.closest(x, y)[0])
        self._track(x, y)
        return self._seg

    def _proj(self, k: int, x: float, y: float) -> tuple[float, float]:
        """Unclamped parameter ``t`` [m] of ``(x, y)`` along segment ``k`` and squared distance to it."""
        p = self.path
        dx = x - p._ax[k]
        dy = y - p._ay[k]
        t = dx * p._ux[k] + dy * p._uy[k]
        tc = 0.0 if t < 0.0 else (p._len[k] if t > p._len[k] else t)
        ex = dx - p._ux[k] * tc
        ey = dy - p._uy[k] * tc
        return t, ex * ex + ey * ey

    def _track(self, x: float, y: float) -> float:
        """Update the active segment from the position; returns the unclamped ``t`` on it [m]."""
        p = self.path
        last = p.num_segments - 1
        i = self._seg
        t_i, d2_i = self._proj(i, x, y)
        while i < last:
            t_n, d2_n = self._proj(i + 1, x, y)
            if t_i >= p._len[i] or d2_n < d2_i:
                i, t_i, d2_i = i + 1, t_n, d2_n
            else:
                break
        self._seg = i
        return t_i

    def _report(self, x: float, y: float, twist: tuple[float, float, float], limited: bool,
                t_i: float, dev: float) -> PathStep:
        p = self.path
        i = self._seg
        ln = p._len[i]
        s = p._s0[i] + (0.0 if t_i < 0.0 else (ln if t_i > ln else t_i))
        last = p._poses[-1]
        arrived = (i == p.num_segments - 1
                   and math.hypot(x - last[0], y - last[1]) <= self.arrival_radius_m)
        out = PathStep(twist, i, i + 1, s / p._length, s, dev, arrived, limited)
        self._last = out
        return out

    def observe(self, pose: Sequence[float]) -> PathStep:
        """Track the segment and report progress/deviation without commanding (twist = 0)."""
        x, y = float(pose[0]), float(pose[1])
        t_i = self._track(x, y)
        return self._report(x, y, (0.0, 0.0, 0.0), False, t_i, self.path.closest(x, y)[3])

    # -- the cycle ------------------------------------------------------------------------------

    def step(self, map_pose: Sequence[float], V_f: Sequence[float] | np.ndarray, dt_s: float) -> PathStep:
        """One cycle: ``V_p`` (eq. 27) from the pose ``(x, y, yaw)`` in the map frame, ``V_f = (vx, vy, wz)``
        in the base frame and the period ``dt_s`` [s].

        Non-finite pose or twist: zero twist (bad input never moves the robot), ``limited = True``;
        with a non-finite pose, progress and deviation are those of the last valid cycle.
        """
        x, y, yaw = float(map_pose[0]), float(map_pose[1]), float(map_pose[2])
        vx, vy, wz = float(V_f[0]), float(V_f[1]), float(V_f[2])
        if not dt_s > 0.0 or not math.isfinite(dt_s):
            raise ValueError(f"dt_s = {dt_s!r}: must be a finite number > 0 [s]")
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(yaw)):
            last = self._last
            return PathStep((0.0, 0.0, 0.0), last.segment, last.next_index, last.progress, last.progress_m,
                            last.deviation_m, False, True)
        t_i = self._track(x, y)
        path = self.path
        k0, cx, cy, dev = path.closest(x, y)
        if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(wz)):
            return self._report(x, y, (0.0, 0.0, 0.0), True, t_i, dev)
        ox, oy, limited = self._correct(x, y, yaw, vx, vy, dt_s, k0, cx, cy, dev, self.braking)
        if not limited:
            return self._report(x, y, (vx, vy, wz), False, t_i, dev)
        return self._report(x, y, (ox, oy, wz), True, t_i, dev)

    def guard(self, map_pose: Sequence[float], twist: Sequence[float], dt_s: float,
              braking: Braking | None = None) -> tuple[tuple[float, float, float], bool]:
        """The lane applied to an arbitrary twist, e.g. the motion limiter's output (post-limiter guard).

        Same correction as :meth:`step` (braking margins, eq. 21-27 projection) on ``twist`` =
        ``(vx, vy, wz)`` in the base frame, with ``braking`` instead of the lane's own margin
        (``None``: projection only). No segment tracking: the window of the look-ahead uses the
        active segment of the last :meth:`step` / :meth:`observe`. Returns ``(twist, limited)``;
        ``wz`` passes unchanged, ``|v_out| <= |v_in|``. A non-finite pose or twist gives zero.
        """
        x, y, yaw = float(map_pose[0]), float(map_pose[1]), float(map_pose[2])
        vx, vy, wz = float(twist[0]), float(twist[1]), float(twist[2])
        if not dt_s > 0.0 or not math.isfinite(dt_s):
            raise ValueError(f"dt_s = {dt_s!r}: must be a finite number > 0 [s]")
        if not all(math.isfinite(v) for v in (x, y, yaw, vx, vy, wz)):
            return (0.0, 0.0, 0.0), True
        k0, cx, cy, dev = self.path.closest(x, y)
        ox, oy, limited = self._correct(x, y, yaw, vx, vy, dt_s, k0, cx, cy, dev, braking)
        return ((ox, oy, wz) if limited else (vx, vy, wz)), limited

    def _correct(self, x: float, y: float, yaw: float, vx: float, vy: float, dt_s: float, k0: int,
                 cx: float, cy: float, dev: float, braking: Braking | None) -> tuple[float, float, bool]:
        """Steps 1-4 of the module docstring on the base-frame linear velocity; ``(vx', vy', limited)``."""
        path = self.path
        r = dev if dev > self.half_width_m else self.half_width_m   # outside: distance must not grow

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
                nx, ny = -path._uy[k0], path._ux[k0]
                vn = mx * nx + my * ny
                excess = vn - vmax if vn > vmax else (vn + vmax if vn < -vmax else 0.0)
            if excess != 0.0:
                mx -= excess * nx
                my -= excess * ny
                limited = True

        # eq. 21 in map coordinates: predicted next position
        px = x + mx * dt_s
        py = y + my * dt_s
        if self._paper:
            qx, qy, held = self._paper_rule(x, y, px, py, r)
            limited = limited or held
        else:
            _, c1x, c1y, dist1 = path.closest(px, py)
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
            qx, qy, slowed = self._brake_ahead(x, y, qx, qy, dt_s, r,
                                               self._ahead_radius(dev, braking.ahead_tolerance_m), k0, braking)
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
        R = self.half_width_m + eps
        grown = dev * (1.0 + 1e-12) + 1e-12
        return grown if grown > R else R

    def _brake_ahead(self, x: float, y: float, qx: float, qy: float, dt_s: float, r: float, R: float, k0: int,
                     braking: Braking) -> tuple[float, float, bool]:
        """Slow the step ``p -> q`` so that a stop along its direction ends inside the lane (+ tolerance).

        The exit distance ``L`` of the ray from ``p`` along ``u = (q - p)/|q - p|`` out of the lane
        of radius ``R`` (``d + eps``, ``eps = braking.ahead_tolerance_m``, see :meth:`_ahead_radius`;
        :meth:`exit_distance_m`), and the speed
        ``v = |q - p|/dt`` is limited to ``v_max(L)`` (the limiter's inverse stopping model), so the
        stopping distance ``v·t_l + v·a/(2j) + v²/(2a)`` fits in ``L``. Returns the new ``q`` and
        whether it moved. If the shortened step would land outside the radius ``r`` (a reflex
        corner of the lane), the position is held.
        """
        ex = qx - x
        ey = qy - y
        step = math.hypot(ex, ey)
        if step <= 1e-12:
            return qx, qy, False
        v = step / dt_s
        need = braking.stopping_distance_m(v)
        ux, uy = ex / step, ey / step
        free = self._exit_distance(x, y, ux, uy, R, need, k0)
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
        if new_step > 0.0 and self.path.closest(nx, ny)[3] > r:
            return x, y, True
        return nx, ny, True

    def exit_distance_m(self, x: float, y: float, ux: float, uy: float, tolerance_m: float = 0.0,
                        horizon_m: float = math.inf) -> float:
        """Distance [m] from ``(x, y)`` along the unit direction ``(ux, uy)`` to the first exit from the
        lane inflated by ``tolerance_m``, looked for up to ``horizon_m`` (returns ``horizon_m`` or more
        if there is none before). Only the capsules of the segments within an arc-length window of
        ``horizon_m + d + tolerance`` around the active and the nearest segment count, which can only
        shorten the answer (conservative). 0 if the point is outside the inflated lane.
        (:meth:`step` casts against ``max(d + tolerance, deviation)``, so a platform outside the
        inflated lane may still move inward.)
        """
        n = math.hypot(ux, uy)
        if not n > 0.0:
            raise ValueError(f"direction ({ux!r}, {uy!r}) must be non-zero")
        k0, _, _, dev = self.path.closest(x, y)
        return self._exit_distance(x, y, ux / n, uy / n, self.half_width_m + tolerance_m, horizon_m, k0)

    def _exit_distance(self, x: float, y: float, ux: float, uy: float, R: float, horizon: float,
                       k0: int) -> float:
        """Ray cast against the union of the capsules (radius ``R``) of the windowed segments.

        Each capsule is convex, so the ray meets it in one interval ``[t_in, t_out]``: the hull of
        the intervals of its rectangle (slab clipping) and its two end disks. The intervals are
        merged from ``t = 0``; the end of the merged run is the first exit. Stops as soon as the
        run reaches ``horizon``.
        """
        p = self.path
        ax, ay, sx, sy, ln, s0 = p._ax, p._ay, p._ux, p._uy, p._len, p._s0
        i = self._seg
        lo_k, hi_k = (i, k0) if i <= k0 else (k0, i)
        window = horizon + R
        s_lo = s0[lo_k] - window
        s_hi = s0[hi_k] + ln[hi_k] + window
        last = len(ln) - 1
        while lo_k > 0 and s0[lo_k - 1] + ln[lo_k - 1] >= s_lo:
            lo_k -= 1
        while hi_k < last and s0[hi_k + 1] <= s_hi:
            hi_k += 1
        tin = self._tin
        tout = self._tout
        m = 0
        R2 = R * R
        inf = math.inf
        for k in range(lo_k, hi_k + 1):
            wx = x - ax[k]
            wy = y - ay[k]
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
            bx = wx - dirx * length
            by = wy - diry * length
            beta = ux * bx + uy * by
            disc = beta * beta - (bx * bx + by * by - R2)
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
                tin[m] = a_in
                tout[m] = a_out
                m += 1
        reach = 0.0
        grown = True
        while grown and reach < horizon:
            grown = False
            for j in range(m):
                if tin[j] <= reach < tout[j]:
                    reach = tout[j]
                    grown = True
        return reach

    def _project_capsule(self, k: int, px: float, py: float, r: float) -> tuple[float, float]:
        """Projection of ``(px, py)`` onto the capsule of radius ``r`` around segment ``k`` (convex)."""
        path = self.path
        dx = px - path._ax[k]
        dy = py - path._ay[k]
        t = dx * path._ux[k] + dy * path._uy[k]
        t = 0.0 if t < 0.0 else (path._len[k] if t > path._len[k] else t)
        cx = path._ax[k] + path._ux[k] * t
        cy = path._ay[k] + path._uy[k] * t
        dist = math.hypot(px - cx, py - cy)
        if dist <= r:
            return px, py
        f = r * _INSIDE / dist
        return cx + (px - cx) * f, cy + (py - cy) * f

    def _paper_rule(self, x: float, y: float, px: float, py: float, r: float) -> tuple[float, float, bool]:
        """Literal eq. 14-25 in the frame L of the active segment; returns the corrected position.

        ``L`` has its origin at ``map_T_path_i``, x along ``A`` (eq. 14), y along ``B`` (eq. 17).
        A coordinate of the predicted ``L_T_base^{t+1}`` with magnitude > d keeps its current value
        (eq. 23-24). Safety beyond the paper: a result outside the lane holds the position.
        """
        path = self.path
        i = self._seg
        ox, oy, ax, ay = path._ax[i], path._ay[i], path._ux[i], path._uy[i]
        d = self.half_width_m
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
        if path.closest(qx, qy)[3] > r:
            return x, y, True
        return qx, qy, held

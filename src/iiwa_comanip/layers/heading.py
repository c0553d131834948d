"""Heading band: the platform's yaw stays within ``±θ`` of the path's tangent (issue #12 item 7).

A long part carried across the robot must not swing across the aisle: with the band on, the yaw
``ψ`` of the platform relative to the path's tangent at the tracked position stays in ``[-θ, θ]``.
The band is to the yaw what the lane is to the position; it is optional (per path file, or at
Start) and off by default.

**The reference** ``ψ_ref(s)``: the heading of the path's polyline (``Path.simplified``, unwrapped)
at arc length ``s``, blended linearly across each vertex over ``min(blend_m, half the segment)``
on either side (:class:`HeadingReference`). It is continuous and piecewise linear in ``s``, so the
band turns with the path instead of jumping at every vertex (a path taught densely along a curve
gives a reference that follows the curve's tangent).

**The band's position** ``s_b``: the lane's tracked arc length, followed at most as fast as the
platform moves (``|Δs_b| <= |Δp|`` per cycle), and only in a direction (forward or backward along
the path) the last :meth:`HeadingBand.limit` looked in (step 1 below). The tracking may jump ahead
by up to ``2 d`` at the inside of a bend, or back to an earlier pass of a path that comes back near
itself; the band's reference never jumps, it catches up as the platform moves, so the reference's
rate is bounded by ``|ψ_ref'| · |v|``, and it moves only over arc the limits have checked (a jump
back the last limit did not foresee is followed from the next cycle on, once a limit has looked
back).

**The limits** (:meth:`HeadingBand.limit`), the lane's braking awareness applied to the yaw, never
adding motion the operator did not ask for (``|ω_out| <= |ω_in|``, ``|v_out| <= |v_in|``, the
linear direction kept):

1. With the linear stopping distance ``D = stop(|v|)`` (the lane's braking model), let ``R`` be the
   arc range the band's position can cover before the platform stops (``[s_b, s_b + D]`` moving
   forward, ``[s_b - D, s_b]`` backward; both across the tracked segment or toward the tracked
   position, and, with the tracked position at a vertex, backward if the motion runs back along the
   segment before it, forward if along the one after it), and ``[ψ_lo, ψ_hi]`` the range of ``ψ_ref`` over it.
2. ``ω_z`` is limited so that the yaw where a stop of the rotation ends,
   ``ψ_stop = ψ + sign(ω)·stop_ω(|ω|)`` (the angular stopping model: the limiter's angular
   deceleration and jerk and the latency, :func:`iiwa_comanip.limiter.stopping_distance_m`), stays
   within ``θ`` of every reference in ``R``: ``ψ_hi - θ <= ψ_stop <= ψ_lo + θ``, i.e.
   ``ω <= ω_max(ψ_lo + θ - ψ)`` toward the upper edge (``ω_max`` the inverse model,
   :func:`~iiwa_comanip.limiter.max_speed_for_distance`), and symmetrically.
3. The linear speed is limited so that the platform stops before the band's position reaches an arc
   length whose reference is more than ``θ`` from the yaw (and from ``ψ_stop``):
   ``|v| <= v_max(room)``, ``room`` the arc from ``s_b`` to the first such point in the direction of
   motion. At a bend the platform therefore waits until the operator has turned the part far enough;
   it never turns the part by itself.

During the stop the yaw moves monotonically from ``ψ`` to ``ψ_stop`` and the reference stays within
``[ψ_lo, ψ_hi]``, and the band holds at both ends of the yaw interval for every reference in it, so
it holds throughout. A platform already outside the band (a localization jump of the yaw) may only
move so that ``|e|`` does not grow (``θ`` is replaced by ``|e|``). The same limits are applied to the
motion limiter's output with the drives' braking (:meth:`HeadingBand.guard`), as the lane's guard.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence

from iiwa_comanip.errors import PathError, StartRefused
from iiwa_comanip.layers.path import Braking, Path
from iiwa_comanip.limiter import max_speed_for_distance, stopping_distance_m

__all__ = ["HeadingReference", "AngularBraking", "HeadingBand", "OutsideHeadingBandError", "wrap"]

#: default half-length of the blend of the tangent across a vertex [m]
DEFAULT_BLEND_M = 1.0
#: a tracked position this close to a vertex [m] may move onto either adjacent segment
_AT_VERTEX_M = 1e-9


def wrap(angle_rad: float) -> float:
    """``angle_rad`` wrapped to ``[-π, π)``."""
    return math.remainder(angle_rad, math.tau)


class OutsideHeadingBandError(StartRefused):
    """Start refused: the platform's yaw is not within the heading band."""

    def __init__(self, error_rad: float, half_width_rad: float) -> None:
        self.error_rad = float(error_rad)
        self.half_width_rad = float(half_width_rad)
        super().__init__(f"the platform's yaw is {math.degrees(error_rad):+.1f} deg from the path's tangent, "
                         f"outside the heading band of ±{math.degrees(half_width_rad):.1f} deg: "
                         "turn it toward the path first")


class HeadingReference:
    """``ψ_ref(s)`` [rad] at arc length ``s`` [m]: continuous, piecewise linear (module docstring).

    ``vertex_arc_m``: arc length of each vertex of the polyline (``M >= 2``, increasing);
    ``segment_heading_rad``: unwrapped heading of each of its ``M - 1`` segments
    (``layers.path.Simplified.arc_m`` and ``.heading_rad``); ``blend_m`` [m] > 0.
    """

    __slots__ = ("blend_m", "_s", "_h")

    def __init__(self, vertex_arc_m: Sequence[float], segment_heading_rad: Sequence[float],
                 blend_m: float = DEFAULT_BLEND_M) -> None:
        arc = [float(a) for a in vertex_arc_m]
        head = [float(h) for h in segment_heading_rad]
        if len(arc) < 2 or len(head) != len(arc) - 1:
            raise ValueError(f"{len(arc)} vertices and {len(head)} headings: need M >= 2 and M - 1 headings")
        if not (math.isfinite(blend_m) and blend_m > 0.0):
            raise ValueError(f"blend_m = {blend_m!r}: a finite number > 0 [m]")
        self.blend_m = float(blend_m)
        s: list[float] = [arc[0]]
        h: list[float] = [head[0]]
        for j in range(1, len(arc) - 1):
            before = min(self.blend_m, 0.5 * (arc[j] - arc[j - 1]))
            after = min(self.blend_m, 0.5 * (arc[j + 1] - arc[j]))
            s.append(arc[j] - before)
            h.append(head[j - 1])
            s.append(arc[j] + after)
            h.append(head[j])
        s.append(arc[-1])
        h.append(head[-1])
        self._s = s
        self._h = h

    @property
    def knots(self) -> tuple[tuple[float, float], ...]:
        """The breakpoints ``(s [m], ψ [rad])`` of the piecewise-linear reference."""
        return tuple(zip(self._s, self._h))

    def _piece(self, s_m: float) -> int:
        return min(max(bisect_right(self._s, s_m) - 1, 0), len(self._s) - 2)

    def at(self, s_m: float) -> float:
        """``ψ_ref(s_m)`` [rad] (clamped to the ends of the path)."""
        ks, kh = self._s, self._h
        if s_m <= ks[0]:
            return kh[0]
        if s_m >= ks[-1]:
            return kh[-1]
        i = self._piece(s_m)
        ds = ks[i + 1] - ks[i]
        if ds <= 0.0:
            return kh[i + 1]
        return kh[i] + (kh[i + 1] - kh[i]) * (s_m - ks[i]) / ds

    def range_over(self, s_m: float, length_m: float, forward: bool) -> tuple[float, float]:
        """``(min, max)`` of ``ψ_ref`` over ``[s, s + length]`` (``forward``) or ``[s - length, s]``."""
        a = self.at(s_m)
        b = self.at(s_m + length_m if forward else s_m - length_m)
        lo, hi = min(a, b), max(a, b)
        ks, kh = self._s, self._h
        end = s_m + length_m if forward else s_m - length_m
        i = bisect_right(ks, s_m) if forward else bisect_right(ks, s_m) - 1
        step = 1 if forward else -1
        while 0 <= i < len(ks) and ((ks[i] < end) if forward else (ks[i] > end)):
            v = kh[i]
            lo = v if v < lo else lo
            hi = v if v > hi else hi
            i += step
        return lo, hi

    def room(self, s_m: float, lo_rad: float, hi_rad: float, forward: bool, horizon_m: float) -> float:
        """Arc length [m] from ``s_m`` (in the direction ``forward``) to the first point where ``ψ_ref``
        leaves ``[lo_rad, hi_rad]`` (0 if it is outside at ``s_m``); ``horizon_m`` if none within it."""
        v0 = self.at(s_m)
        if not lo_rad <= v0 <= hi_rad:
            return 0.0
        ks, kh = self._s, self._h
        end = s_m + horizon_m if forward else s_m - horizon_m
        i = bisect_right(ks, s_m) if forward else bisect_right(ks, s_m) - 1
        step = 1 if forward else -1
        pa, va = s_m, v0
        while True:
            if 0 <= i < len(ks) and ((ks[i] < end) if forward else (ks[i] > end)):
                pb, vb = ks[i], kh[i]
            else:
                pb, vb = end, self.at(end)
            if not lo_rad <= vb <= hi_rad:
                bound = hi_rad if vb > hi_rad else lo_rad
                frac = (bound - va) / (vb - va) if vb != va else 0.0
                cross = pa + (pb - pa) * min(max(frac, 0.0), 1.0)
                return abs(cross - s_m)
            if pb == end:
                return horizon_m
            pa, va = pb, vb
            i += step


class AngularBraking:
    """The stopping model of the yaw rate: ``ω·t_l + ω·a/(2j) + ω²/(2a)`` [rad] (the limiter's).

    ``decel_rad_s2`` > 0, ``jerk_rad_s3`` > 0 (``inf``: no ramp), ``latency_s`` >= 0.
    """

    __slots__ = ("decel_rad_s2", "jerk_rad_s3", "latency_s")

    def __init__(self, decel_rad_s2: float, jerk_rad_s3: float = math.inf, latency_s: float = 0.0) -> None:
        stopping_distance_m(0.0, decel_rad_s2, jerk_rad_s3, latency_s)   # validates
        self.decel_rad_s2 = float(decel_rad_s2)
        self.jerk_rad_s3 = float(jerk_rad_s3)
        self.latency_s = float(latency_s)

    def stopping_angle_rad(self, rate_rad_s: float) -> float:
        return stopping_distance_m(rate_rad_s, self.decel_rad_s2, self.jerk_rad_s3, self.latency_s)

    def max_rate_rad_s(self, angle_rad: float) -> float:
        return max_speed_for_distance(angle_rad, self.decel_rad_s2, self.jerk_rad_s3, self.latency_s)


class HeadingBand:
    """Keeps the yaw within ``±half_width_rad`` of the path's tangent (module docstring).

    ``path``: the route driven (its tangent is the reference); ``half_width_rad`` θ in ``(0, π)``;
    ``angular``: the yaw-rate stopping model; ``linear``: the linear one (the lane's :class:`Braking`,
    ``None``: no braking margin on the linear speed, only its stop when the yaw is at the edge).

    State: the band's position ``s_b`` [m] and the last position; :meth:`reset` at Start.
    """

    __slots__ = ("path", "half_width_rad", "angular", "linear", "reference", "_s", "_xy", "_error", "_turn",
                 "_held", "_dirs")

    def __init__(self, path: Path, half_width_rad: float, angular: AngularBraking, linear: Braking | None = None,
                 blend_m: float = DEFAULT_BLEND_M) -> None:
        th = float(half_width_rad)
        if not (math.isfinite(th) and 0.0 < th < math.pi):
            raise PathError(f"heading band half-width {half_width_rad!r} rad: must be in (0, pi)",
                            key="heading_band_deg")
        self.path = path
        self.half_width_rad = th
        self.angular = angular
        self.linear = linear
        simp = path.simplified
        self.reference = HeadingReference(simp.arc_m, simp.heading_rad, blend_m)
        self._s = 0.0
        self._xy = (0.0, 0.0)
        self._error = 0.0
        self._turn = 0
        self._held = 0.0
        self._dirs = (True, True)

    @property
    def turn_needed(self) -> tuple[int, float]:
        """``(direction, held)`` of the last :meth:`limit` with ``update``: the band held the linear speed
        back by the fraction ``held`` in ``[0, 1]`` (1: stopped) because the path ahead turns away from the
        yaw; ``direction`` +1 if the operator must turn the part counter-clockwise (left) for it to go on,
        -1 clockwise (right), 0 if the band did not hold the linear speed back (the "turn the part" cue)."""
        return self._turn, self._held

    @property
    def position_m(self) -> float:
        """The band's position ``s_b`` along the path [m]."""
        return self._s

    @property
    def error_rad(self) -> float:
        """The yaw relative to the reference at the last :meth:`reset` / :meth:`limit` [rad]."""
        return self._error

    def error_at(self, yaw_rad: float, s_m: float | None = None) -> float:
        """``wrap(yaw - ψ_ref(s))`` [rad] (``s`` defaults to the band's position)."""
        return wrap(yaw_rad - self.reference.at(self._s if s_m is None else s_m))

    def reset(self, pose: Sequence[float], tracked_m: float) -> float:
        """Start at the tracked arc length; returns the relative yaw. Raises
        :class:`OutsideHeadingBandError` if it is outside the band (or the pose is not finite)."""
        x, y, yaw = float(pose[0]), float(pose[1]), float(pose[2])
        if not all(math.isfinite(c) for c in (x, y, yaw, tracked_m)):
            raise OutsideHeadingBandError(math.nan, self.half_width_rad)
        self._s = float(tracked_m)
        self._xy = (x, y)
        self._dirs = (True, True)
        e = self.error_at(yaw)
        if abs(e) > self.half_width_rad:
            raise OutsideHeadingBandError(e, self.half_width_rad)
        self._error = e
        return e

    def follow(self, pose: Sequence[float], tracked_m: float) -> None:
        """Move the band's position toward ``tracked_m`` by at most the distance the platform moved, and
        only in a direction the last :meth:`limit` looked in (both after :meth:`reset`)."""
        x, y = float(pose[0]), float(pose[1])
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(tracked_m)):
            return
        moved = math.hypot(x - self._xy[0], y - self._xy[1])
        self._xy = (x, y)
        ds = tracked_m - self._s
        if not self._dirs[0 if ds > 0.0 else 1]:
            return               # only where the last limit looked (the tracking may jump back, e.g. at a
            #                      vertex of a path that comes back near itself): the next limit looks there
        self._s += ds if abs(ds) <= moved else math.copysign(moved, ds)

    def limit(self, pose: Sequence[float], twist: Sequence[float], tracked_m: float,
              linear: Braking | None = None, angular: AngularBraking | None = None,
              update: bool = True) -> tuple[tuple[float, float, float], bool]:
        """The band's limits (module docstring) on ``twist = (vx, vy, wz)`` (base frame) at ``pose``;
        ``tracked_m`` the lane's tracked arc length. With ``update`` the band's position follows first
        (once per cycle, :meth:`follow`); ``linear`` / ``angular`` replace the band's own models (the
        post-limiter guard). Returns ``(twist, limited)``; a non-finite input gives zero."""
        x, y, yaw = float(pose[0]), float(pose[1]), float(pose[2])
        vx, vy, wz = float(twist[0]), float(twist[1]), float(twist[2])
        if not all(math.isfinite(c) for c in (x, y, yaw, vx, vy, wz)):
            return (0.0, 0.0, 0.0), True
        if update:
            self.follow(pose, tracked_m)
        lin = self.linear if linear is None else linear
        ang = self.angular if angular is None else angular
        ref = self.reference
        s = self._s
        psi0 = ref.at(s)
        e = wrap(yaw - psi0)
        if update:
            self._error = e
            self._turn, self._held = 0, 0.0
        yaw_u = psi0 + e                                   # the yaw unwrapped next to the reference
        th = max(self.half_width_rad, abs(e))             # outside: |e| must not grow
        speed = math.hypot(vx, vy)
        # directions the band's position may move in while the platform stops (module docstring)
        c, sn = math.cos(yaw), math.sin(yaw)
        mx, my = c * vx - sn * vy, sn * vx + c * vy
        # the tracked projection moves along the tracked segment (not along the blended reference); at a
        # vertex (the projection clamped there, e.g. outside a hairpin) it may move onto either segment:
        # backward along the one before it, forward along the one after it
        path = self.path
        k, t = path.locate(min(max(tracked_m, 0.0), path.length_m))
        ks = [k]
        if t <= _AT_VERTEX_M and k > 0:
            ks.append(k - 1)
        if t >= path.segment_length_m(k) - _AT_VERTEX_M and k < path.num_segments - 1:
            ks.append(k + 1)
        alongs = [mx * tx + my * ty for tx, ty in (path.segment_direction(j) for j in ks)]
        lead = tracked_m - s
        sideways = any(abs(a) <= 0.01 * speed for a in alongs)     # across a segment: either way
        fwd = any(a > 0.0 for a in alongs) or lead > 1e-9 or sideways
        back = any(a < 0.0 for a in alongs) or lead < -1e-9 or sideways
        self._dirs = (fwd, back)
        stop = lin.stopping_distance_m(speed) if lin is not None else 0.0
        lo, hi = psi0, psi0
        for forward, on in ((True, fwd), (False, back)):
            if on:
                a, b = ref.range_over(s, stop, forward)
                lo, hi = min(lo, a), max(hi, b)
        limited = False
        # 2. the yaw rate: the stop of the rotation ends within the band of every reference in R
        if wz > 0.0:
            w_ok = ang.max_rate_rad_s(lo + th - yaw_u)
            if wz > w_ok:
                wz, limited = w_ok, True
        elif wz < 0.0:
            w_ok = ang.max_rate_rad_s(yaw_u - (hi - th))
            if -wz > w_ok:
                wz, limited = -w_ok, True
        # 3. the linear speed: stop before the reference leaves the band of the yaw and of its stop
        if speed > 0.0:
            y_stop = yaw_u + math.copysign(ang.stopping_angle_rad(wz), wz)
            band_lo = max(yaw_u, y_stop) - th
            band_hi = min(yaw_u, y_stop) + th
            v_ok = math.inf
            horizon = stop + 1e-3
            probe = psi0
            for forward, on in ((True, fwd), (False, back)):
                if on:
                    room = ref.room(s, band_lo, band_hi, forward, horizon)
                    if room < horizon:
                        v = lin.max_speed_m_s(room) if lin is not None else (0.0 if room <= 0.0 else math.inf)
                        if v < v_ok:
                            v_ok = v
                            probe = ref.at(s + room + 1e-6 if forward else s - room - 1e-6)
            if speed > v_ok:
                g = v_ok / speed
                vx, vy, limited = vx * g, vy * g, True
                if update:     # where the reference leaves the band: above it, the part must turn left
                    self._turn = 1 if probe >= 0.5 * (band_lo + band_hi) else -1
                    self._held = 1.0 - g
        return (vx, vy, wz), limited

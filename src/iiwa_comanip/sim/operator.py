"""Simulated operators: the person pushing and pulling the part (paper sec. 5 stand-in).

Three models: the **nominal** operator here knows the path and the lane (path-aware: it steers along
the polyline and its speed, bend radius, lookahead and wander scale with d, so it cannot test a claim
about lane width -- ``experiment`` uses the cue-following operator of :mod:`iiwa_comanip.sim.guided`
for that); the **adversarial** operator pushes at random; the **guided** operator
(:mod:`iiwa_comanip.sim.guided`) knows only the robot's cues.

An operator turns what a person sees -- the *true* platform pose and twist, and the path --
into the wrench they apply on the part at their grip point, in the robot **base** frame:
``(fx [N], fy [N], tz [N·m])``. Both models are seeded (``numpy.random.Generator``) and
deterministic for a seed and a sequence of call times.

Nominal operator
----------------
A :class:`Subject` is one person's parameter set (drawn by :func:`draw_subjects`). Each call:

1. **Reaction delay.** The person acts on the pose and twist seen ``reaction_delay_s`` ago
   (a short history buffer).
2. **Progress.** The seen position is projected on the path polyline near the last progress
   (a window, so a hairpin is never short-cut by projection).
3. **Desired speed** ``v_d = min(v_start, v_bend, v_stop)`` with

   * start: ``v_cruise · s(τ)``, ``τ = (t − delay)/start_duration_s``, minimum jerk
     ``s(τ) = 10τ³ − 15τ⁴ + 6τ⁵``;
   * bends: a bend of deflection φ can be cut along an arc of radius
     ``R = κ·d·c/(1 − c)``, ``c = cos(φ/2)`` (the arc tangent to both segments that leaves the
     centre line by ``κ·d`` at the vertex; κ = ``cut_fraction`` · 2, so a bold subject uses the whole
     lane width), taken at a comfortable lateral acceleration: ``v_bend = √(a_lat·R)``, approached
     with ``v ≤ √(v_bend² + 2·a_brake·distance_to_bend)``. A wider lane allows a larger R, so the
     subject is faster -- the paper's finding (Table 2);
   * stop: the speed of a minimum-jerk stop as a function of the remaining distance
     (``D = v_cruise·stop_duration_s/2``), floored at a creep speed until ``release_radius_m``.

   ``v_cruise = preferred_speed_m_s · max(0.2, 1 − caution_m/d)``: the narrower the lane, the more
   carefully the person walks (with ``caution_m`` ≈ 0.06 m, 25 % slower at d = 0.25 m, 12 % at 0.5 m).
4. **Direction** toward a carrot on the path ``lookahead_m`` ahead (pure pursuit; the lookahead
   grows with the lane, so sharp bends are cut into the lane border, as the paper's users did),
   shifted sideways by a slow random wander (Ornstein-Uhlenbeck, std ``wander_fraction·d``).
5. **Force**: the person pushes like a PI controller on the velocity error in the map frame,
   ``F = F_ff + Kp·e + I``, ``İ = Ki·e``, ``F_ff = v_d / admittance`` (the person has learnt how
   hard the robot needs pushing, within ``admittance_error``), clipped to ``max_force_n``.
6. **Twist**: a couple ``Mz = −yaw_damping · ω`` against any rotation of the part -- or, with
   ``twist=True`` (the simulator's default), the couple that turns the part toward the carrot's
   direction at bends (:class:`~iiwa_comanip.sim.turning.PartTurner`, habit drawn from the subject's
   seed) -- plus (if the grip point is off the part's centre) the couple that cancels the lever moment
   of F, clipped to ``max_couple_nm``: ``tz = Mz − (r_grip × F)_z``.
7. **Release** at the destination (within ``release_radius_m`` of the last pose): zero wrench
   from then on.

Adversarial operator
--------------------
Piecewise-constant wrenches with random durations: a random direction in the plane (toward the
wall, backward, anything), a magnitude up to ``max_force_n`` (often exactly the maximum), a random
twist up to ``max_torque_nm``, and random releases. A pure function of time for a seed.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from iiwa_comanip.errors import ConfigError
from iiwa_comanip.sim.turning import PartTurner, TurnHabit

__all__ = [
    "Operator",
    "Subject",
    "draw_subjects",
    "NominalOperator",
    "AdversarialOperator",
    "PathGeometry",
    "min_jerk",
    "turn_habit",
]

Pose = tuple[float, float, float]
Wrench = tuple[float, float, float]


class Operator(Protocol):
    """A simulated person holding the part: the wrench they apply at time ``t_s`` [s] given the TRUE
    platform pose ``(x, y, yaw)`` and twist ``(vx, vy, wz)`` (base frame), as ``(fx [N], fy [N], tz [Nm])``."""

    def wrench(self, t_s: float, true_pose: Pose, true_twist: tuple[float, float, float]) -> Wrench: ...


def min_jerk(tau: float) -> float:
    """Minimum-jerk blend ``10τ³ − 15τ⁴ + 6τ⁵`` on [0, 1], clamped outside."""
    if tau <= 0.0:
        return 0.0
    if tau >= 1.0:
        return 1.0
    return tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))


# --------------------------------------------------------------------------- path geometry
def _poses_of(path: Any) -> np.ndarray:
    """(N, 3) poses from a ``layers.path.Path`` (``.poses``) or any (N, 2|3) array-like."""
    for attr in ("poses", "xy", "points"):
        if hasattr(path, attr):
            path = getattr(path, attr)
            break
    arr = np.array([[float(v) for v in p] for p in path], dtype=float)
    if arr.ndim != 2 or arr.shape[0] < 2 or arr.shape[1] < 2:
        raise ConfigError("<path>", "poses", arr.shape, "at least two poses (x, y[, yaw])")
    return arr


class PathGeometry:
    """The path polyline as the simulated person sees it: arc length, projection, bends.

    Independent of the controller's ``layers.path`` on purpose (the person does not run our code).
    """

    def __init__(self, path: Any) -> None:
        poses = _poses_of(path)
        xy = poses[:, :2]
        keep = [0]
        for k in range(1, len(xy)):
            if np.hypot(*(xy[k] - xy[keep[-1]])) > 1e-9:
                keep.append(k)
        self.xy = xy[keep]
        if len(self.xy) < 2:
            raise ConfigError("<path>", "poses", len(poses), "at least two distinct positions")
        seg = np.diff(self.xy, axis=0)
        self.seg_len = np.hypot(seg[:, 0], seg[:, 1])
        self.seg_dir = seg / self.seg_len[:, None]
        self.cum_s = np.concatenate(([0.0], np.cumsum(self.seg_len)))
        self.length_m = float(self.cum_s[-1])
        # interior vertices: (s [m], deflection angle [rad])
        bends = []
        for k in range(1, len(self.xy) - 1):
            a, b = self.seg_dir[k - 1], self.seg_dir[k]
            phi = math.atan2(a[0] * b[1] - a[1] * b[0], float(a @ b))
            if abs(phi) > 1e-3:
                bends.append((float(self.cum_s[k]), abs(phi)))
        self.bends: list[tuple[float, float]] = bends

    def project(self, x: float, y: float, s_hint: float, back_m: float = 0.5,
                ahead_m: float = 2.0) -> tuple[float, float]:
        """Nearest point on the path with arc length in ``[s_hint − back_m, s_hint + ahead_m]``.

        Returns ``(s [m], distance [m])``.
        """
        lo, hi = s_hint - back_m, s_hint + ahead_m
        best_s, best_d = s_hint, math.inf
        for k in range(len(self.seg_len)):
            s0, s1 = self.cum_s[k], self.cum_s[k + 1]
            if s1 < lo or s0 > hi:
                continue
            px, py = x - self.xy[k, 0], y - self.xy[k, 1]
            u = px * self.seg_dir[k, 0] + py * self.seg_dir[k, 1]
            u = min(max(u, max(0.0, lo - s0)), min(self.seg_len[k], hi - s0))
            dx, dy = px - u * self.seg_dir[k, 0], py - u * self.seg_dir[k, 1]
            d = math.hypot(dx, dy)
            if d < best_d:
                best_d, best_s = d, s0 + u
        return float(best_s), float(best_d)

    def point_at(self, s: float) -> tuple[float, float, float, float]:
        """``(x, y, tx, ty)``: position and unit tangent at arc length ``s`` (clamped to the path)."""
        s = min(max(s, 0.0), self.length_m)
        k = int(np.searchsorted(self.cum_s, s, side="right")) - 1
        k = min(max(k, 0), len(self.seg_len) - 1)
        u = s - self.cum_s[k]
        tx, ty = self.seg_dir[k]
        return (float(self.xy[k, 0] + u * tx), float(self.xy[k, 1] + u * ty), float(tx), float(ty))

    def distance_to_path(self, x: float, y: float) -> float:
        """Distance [m] to the whole polyline (for scoring)."""
        return self.project(x, y, 0.0, back_m=0.0, ahead_m=self.length_m)[1]


# --------------------------------------------------------------------------- subjects
@dataclass(frozen=True)
class Subject:
    """One simulated person (all fields SI; ranges are those :func:`draw_subjects` uses).

    ``preferred_speed_m_s`` 0.5-1.0; ``reaction_delay_s`` 0.2-0.5; ``start_duration_s`` and
    ``stop_duration_s`` of the minimum-jerk start and stop; ``lateral_accel_m_s2`` comfort at bends;
    ``brake_accel_m_s2`` slowing before bends; ``cut_fraction`` (0-1] of the lane used at bends;
    ``lookahead_base_m`` + ``lookahead_per_d`` · d the pure-pursuit lookahead; ``wander_fraction``
    lateral wander std over d; ``wander_time_s`` its correlation time; ``kp_n_per_m_s``,
    ``ki_n_per_m`` the velocity-error gains; ``admittance_error`` the relative error of the person's
    idea of how hard to push; ``max_force_n`` the most this person pushes; ``caution_m`` how much
    a narrow lane slows the person (``v_cruise = v_pref·(1 − caution_m/d)``); ``seed`` for the wander noise.
    """

    name: str = "S0"
    preferred_speed_m_s: float = 0.75
    reaction_delay_s: float = 0.3
    start_duration_s: float = 1.5
    stop_duration_s: float = 2.0
    lateral_accel_m_s2: float = 0.5
    brake_accel_m_s2: float = 0.5
    cut_fraction: float = 0.8
    lookahead_base_m: float = 0.5
    lookahead_per_d: float = 2.0
    wander_fraction: float = 0.4
    wander_time_s: float = 3.0
    kp_n_per_m_s: float = 40.0
    ki_n_per_m: float = 60.0
    admittance_error: float = 0.0
    max_force_n: float = 90.0
    caution_m: float = 0.06
    seed: int = 0

    def __post_init__(self) -> None:
        positive = ("preferred_speed_m_s", "start_duration_s", "stop_duration_s", "lateral_accel_m_s2",
                    "brake_accel_m_s2", "cut_fraction", "wander_time_s", "max_force_n")
        for key in positive:
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError(f"<Subject {self.name}>", key, v, "a finite value > 0")
        for key in ("reaction_delay_s", "lookahead_base_m", "lookahead_per_d", "wander_fraction",
                    "kp_n_per_m_s", "ki_n_per_m", "caution_m"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"<Subject {self.name}>", key, v, "a finite value >= 0")
        if not -0.9 < self.admittance_error < 0.9:
            raise ConfigError(f"<Subject {self.name}>", "admittance_error", self.admittance_error,
                              "in (-0.9, 0.9)")


def draw_subjects(seed: int, n: int = 5) -> list[Subject]:
    """``n`` subjects with person-to-person variability, drawn from ``seed`` (deterministic)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        out.append(Subject(
            name=f"S{i + 1}",
            preferred_speed_m_s=float(rng.uniform(0.5, 1.0)),
            reaction_delay_s=float(rng.uniform(0.2, 0.5)),
            start_duration_s=float(rng.uniform(1.5, 3.0)),
            stop_duration_s=float(rng.uniform(2.5, 4.0)),
            lateral_accel_m_s2=float(rng.uniform(0.1, 0.2)),
            brake_accel_m_s2=float(rng.uniform(0.25, 0.45)),
            cut_fraction=float(rng.uniform(0.6, 1.0)),
            lookahead_base_m=float(rng.uniform(0.3, 0.7)),
            lookahead_per_d=float(rng.uniform(1.5, 3.0)),
            wander_fraction=float(rng.uniform(0.4, 0.7)),
            wander_time_s=float(rng.uniform(2.0, 4.0)),
            kp_n_per_m_s=float(rng.uniform(30.0, 50.0)),
            ki_n_per_m=float(rng.uniform(40.0, 80.0)),
            admittance_error=float(rng.uniform(-0.2, 0.2)),
            max_force_n=float(rng.uniform(80.0, 110.0)),
            caution_m=float(rng.uniform(0.05, 0.10)),
            seed=int(rng.integers(0, 2**31 - 1)),
        ))
    return out


def turn_habit(seed: int, max_couple_nm: float = 30.0) -> TurnHabit:
    """A nominal subject's way of turning the part, drawn from its ``seed`` on a stream of its own (the
    subjects' other draws are unchanged); the couple at most ``min(max_couple_nm, U(10, 22))`` N·m."""
    rng = np.random.default_rng([int(seed), 7])
    u = rng.uniform
    return TurnHabit(gain_1_s=float(u(0.6, 1.5)), max_rate_rad_s=float(u(0.2, 0.4)), kp_nm_s=float(u(30.0, 60.0)),
                     ki_nm=float(u(20.0, 60.0)), max_couple_nm=min(float(max_couple_nm), float(u(10.0, 22.0))),
                     patience_s=float(u(2.0, 4.0)))


# --------------------------------------------------------------------------- nominal
#: speed fraction of a minimum-jerk stop as a function of the remaining-distance fraction
_TAU = np.linspace(0.0, 1.0, 201)
_REM_FRAC = 1.0 - 2.0 * (_TAU - (2.5 * _TAU**4 - 3.0 * _TAU**5 + _TAU**6))   # 1 -> 0
_SPEED_FRAC = 1.0 - np.array([min_jerk(t) for t in _TAU])                     # 1 -> 0


def min_jerk_stop_speed(remaining_m: float, stop_distance_m: float) -> float:
    """Speed fraction (0-1) of a minimum-jerk stop over ``stop_distance_m`` with ``remaining_m`` left."""
    if remaining_m >= stop_distance_m:
        return 1.0
    if remaining_m <= 0.0:
        return 0.0
    return float(np.interp(remaining_m / stop_distance_m, _REM_FRAC[::-1], _SPEED_FRAC[::-1]))


@dataclass
class _Seen:
    t: float
    pose: Pose
    v_map: tuple[float, float]
    wz: float


class NominalOperator:
    """A subject walking the path to the destination (see the module docstring).

    Args:
        subject: the person.
        path: the taught path (``layers.path.Path`` or (N, 2|3) poses).
        lane_half_width_m: d, which the person knows from the projected arrows and the floor marks.
        admittance_m_s_per_n: how the robot answers a push on the part: platform speed per newton
            of total force on the part. Default ``max_speed/(2·max_force)`` of the paper mapping
            (eq. 8-9 on the mean of the two arms, eq. 5, each taking half), e.g. transit 1.0/(2·50).
        grip_offset_m: grip point minus part centre (x, y) in the base frame [m]; (0, 0) = hands on the
            middle of the part.
        max_couple_nm: the largest twisting couple the person applies with two hands [N·m].
        yaw_damping_nm_s: couple per rad/s of seen platform rotation.
        release_radius_m: the person lets go within this distance of the last pose.
        creep_speed_m_s: the slowest the person walks before the destination.
        twist: turn the part toward the walking direction at bends (step 6) instead of only damping
            its rotation.
    """

    def __init__(self, subject: Subject, path: Any, lane_half_width_m: float, *,
                 admittance_m_s_per_n: float = 1.0 / 100.0,
                 grip_offset_m: tuple[float, float] = (0.0, 0.0),
                 max_couple_nm: float = 30.0, yaw_damping_nm_s: float = 20.0,
                 release_radius_m: float = 0.08, creep_speed_m_s: float = 0.2, twist: bool = False) -> None:
        if not (math.isfinite(lane_half_width_m) and lane_half_width_m > 0.0):
            raise ConfigError("<NominalOperator>", "lane_half_width_m", lane_half_width_m, "> 0 [m]")
        if not admittance_m_s_per_n > 0.0:
            raise ConfigError("<NominalOperator>", "admittance_m_s_per_n", admittance_m_s_per_n, "> 0")
        self.subject = subject
        self.geometry = PathGeometry(path)
        self.d = float(lane_half_width_m)
        s = subject
        self.cruise_m_s = s.preferred_speed_m_s * max(0.2, 1.0 - s.caution_m / self.d)
        self.lookahead_m = s.lookahead_base_m + s.lookahead_per_d * self.d
        self._ff = 1.0 / (admittance_m_s_per_n * (1.0 + s.admittance_error))
        self.grip = (float(grip_offset_m[0]), float(grip_offset_m[1]))
        self.max_couple_nm = float(max_couple_nm)
        self.yaw_damping = float(yaw_damping_nm_s)
        self.release_radius_m = float(release_radius_m)
        self.creep_m_s = float(creep_speed_m_s)
        self.stop_distance_m = 0.5 * self.cruise_m_s * s.stop_duration_s
        kappa = 2.0 * s.cut_fraction
        self._bend_v = [(sb, math.sqrt(s.lateral_accel_m_s2 * self._bend_radius(phi, kappa)))
                        for sb, phi in self.geometry.bends]
        self._rng = np.random.default_rng(s.seed)
        self.turner = PartTurner(turn_habit(s.seed, max_couple_nm), enabled=twist)
        self._hist: deque[_Seen] = deque()
        self._progress_m = 0.0
        self._integral = np.zeros(2)
        self._wander_m = 0.0
        self._last_t: float | None = None
        self.released = False
        self.last_desired_speed_m_s = 0.0

    def _bend_radius(self, phi: float, kappa: float) -> float:
        c = math.cos(0.5 * phi)
        return max(0.05, kappa * self.d * c / max(1.0 - c, 1e-9))

    # -------------------------------------------------------------------------------
    def reset(self) -> None:
        self._rng = np.random.default_rng(self.subject.seed)
        self.turner.reset()
        self._hist.clear()
        self._progress_m = 0.0
        self._integral[:] = 0.0
        self._wander_m = 0.0
        self._last_t = None
        self.released = False

    @property
    def progress_m(self) -> float:
        """The arc length [m] the person believes the platform has covered."""
        return self._progress_m

    def desired_speed(self, t_s: float, s_m: float, remaining_m: float) -> float:
        """Step 3 of the module docstring [m/s]."""
        sub = self.subject
        v = self.cruise_m_s * min_jerk((t_s - sub.reaction_delay_s) / sub.start_duration_s)
        for sb, vb in self._bend_v:
            if sb + 0.3 < s_m:
                continue
            v = min(v, math.sqrt(vb * vb + 2.0 * sub.brake_accel_m_s2 * max(0.0, sb - s_m)))
        v_stop = self.cruise_m_s * min_jerk_stop_speed(remaining_m - self.release_radius_m,
                                                        self.stop_distance_m)
        v = min(v, max(v_stop, self.creep_m_s if t_s > sub.reaction_delay_s else 0.0))
        return v

    def wrench(self, t_s: float, true_pose: Pose, true_twist: tuple[float, float, float]) -> Wrench:
        """Wrench the person applies on the part at the grip point, base frame: ``(fx, fy, tz)``.

        Call at increasing ``t_s`` [s] (time since Start), once per cycle.
        """
        dt = 0.0 if self._last_t is None else max(0.0, t_s - self._last_t)
        self._last_t = t_s
        x, y, yaw = true_pose
        c, s = math.cos(yaw), math.sin(yaw)
        vx_b, vy_b, wz = true_twist
        self._hist.append(_Seen(t_s, (x, y, yaw), (c * vx_b - s * vy_b, s * vx_b + c * vy_b), wz))
        horizon = t_s - self.subject.reaction_delay_s
        while len(self._hist) > 1 and self._hist[1].t <= horizon:
            self._hist.popleft()
        seen = self._hist[0]
        sub = self.subject
        # wander: Ornstein-Uhlenbeck on the lateral aim point
        if dt > 0.0:
            a = math.exp(-dt / sub.wander_time_s)
            sigma = sub.wander_fraction * self.d
            self._wander_m = a * self._wander_m + sigma * math.sqrt(1.0 - a * a) * float(self._rng.normal())
        if self.released:
            return (0.0, 0.0, 0.0)
        geo = self.geometry
        sx, sy, syaw = seen.pose
        s_m, _ = geo.project(sx, sy, self._progress_m)
        self._progress_m = max(self._progress_m, s_m)
        ex, ey = geo.xy[-1]
        to_end = math.hypot(ex - sx, ey - sy)
        remaining = max(geo.length_m - self._progress_m, 0.0)
        if geo.length_m - self._progress_m < self.lookahead_m:
            remaining = to_end
        # release at the destination (what the person sees now, not delayed: they feel it stop)
        if math.hypot(ex - x, ey - y) <= self.release_radius_m:
            self.released = True
            return (0.0, 0.0, 0.0)
        v_d = self.desired_speed(t_s, self._progress_m, remaining)
        self.last_desired_speed_m_s = v_d
        # direction toward the carrot (with the wander shifted sideways, fading near the end)
        cs = self._progress_m + self.lookahead_m
        px, py, tx, ty = geo.point_at(cs)
        if cs < geo.length_m:
            fade = min(1.0, (geo.length_m - cs) / max(self.lookahead_m, 1e-6))
            px -= ty * self._wander_m * fade
            py += tx * self._wander_m * fade
        dx, dy = px - sx, py - sy
        n = math.hypot(dx, dy)
        ux, uy = (dx / n, dy / n) if n > 1e-9 else (tx, ty)
        vdx, vdy = v_d * ux, v_d * uy
        evx, evy = vdx - seen.v_map[0], vdy - seen.v_map[1]
        if dt > 0.0:
            self._integral += sub.ki_n_per_m * dt * np.array((evx, evy))
            lim = 0.5 * sub.max_force_n
            n_i = math.hypot(*self._integral)
            if n_i > lim:
                self._integral *= lim / n_i
        fx_m = self._ff * vdx + sub.kp_n_per_m_s * evx + self._integral[0]
        fy_m = self._ff * vdy + sub.kp_n_per_m_s * evy + self._integral[1]
        f = math.hypot(fx_m, fy_m)
        if f > sub.max_force_n:
            fx_m *= sub.max_force_n / f
            fy_m *= sub.max_force_n / f
        # into the base frame of the true (current) pose: the hands are on the part
        fx = c * fx_m + s * fy_m
        fy = -s * fx_m + c * fy_m
        if self.turner.enabled:
            mz = self.turner.couple(dt, math.atan2(uy, ux), syaw, seen.wz)
        else:
            mz = -self.yaw_damping * seen.wz
        tz = mz - (self.grip[0] * fy - self.grip[1] * fx)
        tz = min(max(tz, -self.max_couple_nm), self.max_couple_nm)
        return (fx, fy, tz)


# --------------------------------------------------------------------------- adversarial
@dataclass(frozen=True)
class _Piece:
    t_end: float
    wrench: Wrench


class AdversarialOperator:
    """Random wrenches up to the safety maxima, in any direction, with random releases.

    Pieces last ``U(min_piece_s, max_piece_s)``; each is a release with probability
    ``release_probability``, otherwise a force of magnitude ``max_force_n`` (half the pieces) or
    ``U(0, max_force_n)``, at a uniform angle, and a torque ``U(−max, max)`` (half the pieces) or 0.
    ``wrench(t)`` depends only on ``t`` and the seed.
    """

    def __init__(self, seed: int, max_force_n: float, max_torque_nm: float, *,
                 min_piece_s: float = 0.2, max_piece_s: float = 2.0,
                 release_probability: float = 0.2) -> None:
        if not (max_force_n >= 0.0 and max_torque_nm >= 0.0):
            raise ConfigError("<AdversarialOperator>", "max_force_n/max_torque_nm",
                              (max_force_n, max_torque_nm), ">= 0")
        if not 0.0 < min_piece_s <= max_piece_s:
            raise ConfigError("<AdversarialOperator>", "min_piece_s", min_piece_s, "0 < min <= max_piece_s")
        self.max_force_n = float(max_force_n)
        self.max_torque_nm = float(max_torque_nm)
        self._piece_range = (float(min_piece_s), float(max_piece_s))
        self._p_release = float(release_probability)
        self._rng = np.random.default_rng(seed)
        self._pieces: list[_Piece] = []
        self._t_end = 0.0
        self._k = 0

    def _extend(self) -> None:
        rng = self._rng
        self._t_end += float(rng.uniform(*self._piece_range))
        if rng.uniform() < self._p_release:
            w: Wrench = (0.0, 0.0, 0.0)
        else:
            mag = self.max_force_n if rng.uniform() < 0.5 else float(rng.uniform(0.0, self.max_force_n))
            ang = float(rng.uniform(-math.pi, math.pi))
            tz = float(rng.uniform(-self.max_torque_nm, self.max_torque_nm)) if rng.uniform() < 0.5 else 0.0
            w = (mag * math.cos(ang), mag * math.sin(ang), tz)
        self._pieces.append(_Piece(self._t_end, w))

    def wrench(self, t_s: float, true_pose: Pose | None = None,
               true_twist: tuple[float, float, float] | None = None) -> Wrench:
        """The wrench at time ``t_s`` [s]: ``(fx, fy, tz)`` at the grip point, base frame."""
        while self._t_end <= t_s:
            self._extend()
        if self._k >= len(self._pieces) or (self._k > 0 and self._pieces[self._k - 1].t_end > t_s):
            self._k = 0                    # time went back: search from the start
        while self._pieces[self._k].t_end <= t_s:
            self._k += 1
        return self._pieces[self._k].wrench

"""Motion limiter: jerk-limited twist commands with ruckig, and braking-distance helpers.

:class:`MotionLimiter` runs ruckig's *velocity* control interface over three DoF ``(v_x, v_y, ω_z)``
with ``Synchronization.Phase``: all axes reach their target at the same time along a straight
line in velocity space, so starting from rest (or from any state whose acceleration is collinear
with the change asked for) the commanded twist stays parallel to the target and the direction of
motion never bends. When phase synchronization is impossible (e.g. a new target while
accelerating in another direction), ruckig falls back to time synchronization.

*Direction keeping.* Phase synchronization scales the profile of the slowest axis onto the others,
which is only possible when the scaled profile respects every axis's own limits. With per-axis
limits ``a_i``, ``j_i`` and the change ``Δv`` that is not always so: for ``Δv = (0, 0.5, 0.65625)``
(``a = (0.8, 0.8, 1.0)``, ``j = (3, 3, 4)``) ω_z is the slowest axis, but its profile scaled onto
v_y needs a jerk of ``4·0.5/0.65625 = 3.05 > 3``; ruckig then falls back to time synchronization
and the direction bends (1 %). So from rest, and for every emergency stop when the current
acceleration is collinear with ``Δv`` (a steady twist, for instance), the limits handed to ruckig are
made proportional to ``|Δv_i|``: with the straight
line ``v(λ) = v_0 + λ·Δv``, ``λ`` from 0 to 1, its largest common acceleration and jerk are
``A = min_i a_i/|Δv_i|``, ``J = min_i j_i/|Δv_i|`` (over the axes that move), and axis ``i`` gets
``A·|Δv_i| <= a_i`` and ``J·|Δv_i| <= j_i``. Every axis then has the same normalized profile (the
one-dimensional jerk-limited profile of ``λ`` under ``A``, ``J``), phase synchronization always
succeeds, and the trajectory is the straight line for any combination of limiting axes. Axes that
do not move keep their own limits. The scaled limits are recomputed only when the target (or the
set of limits) changes, so a constant target is one plan. From rest the operator's push starts the
platform in the pushed direction; an emergency stop stops it along its direction of motion. While
moving, ruckig's own phase synchronization decides (falling back to time
synchronization where the phase is impossible): the lane's wall margins assume the limiter brakes the
component toward a wall at the axis's own limit, and a straight line would slow the minor component
of a change (cutting the speed along a wall while turning away from it: in the simulated experiment
the true platform then left the lane by 10.2 mm at an inner corner, against 0.006 mm).

Limits per axis (from the active :class:`~iiwa_comanip.layers.force.ForceProfile`): acceleration
``a`` and jerk ``j`` for v_x and v_y (the same), angular ones for ω_z. ``step(..., emergency=True)``
targets zero with the emergency-stop limits (higher deceleration and jerk). If the current
acceleration exceeds the limits just switched to (e.g. leaving an e-stop), ruckig first brings it
back inside them at the new jerk limit.

Braking distance (used by the path layer's wall margin, docs/architecture.md): a jerk-limited stop from speed
``v`` at constant speed (zero acceleration), with deceleration ``a``, jerk ``j`` and a command
latency ``t_l`` before braking starts, covers at most::

    d(v) = v·t_l + v·a/(2j) + v²/(2a)                                   (stopping_distance_m)

exact when ``v ≥ a²/j`` (the deceleration reaches ``a``), an over-estimate otherwise (the exact
distance is then ``v·√(v/j)``, and ``v²/(2a) + v·a/(2j) ≥ v·√(v/j)`` by AM-GM). Its inverse, the
largest speed that can still stop within ``d``::

    v(d) = a·(√(b² + 2d/a) − b),  b = t_l + a/(2j)                      (max_speed_for_distance)

With ``j = ∞`` and ``t_l = 0`` this is the design's ``√(2·a·d)``. If braking may start while the
platform still accelerates toward the wall, add that margin to the latency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any
from collections.abc import Sequence

from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig, RuckigError, Synchronization

from iiwa_comanip.errors import FieldError, LimiterError

if TYPE_CHECKING:
    import numpy as np

Twist = tuple[float, float, float]

_LIMIT_FIELDS = ("max_accel_m_s2", "max_jerk_m_s3", "max_angular_accel_rad_s2", "max_angular_jerk_rad_s3",
                 "estop_decel_m_s2", "estop_jerk_m_s3", "estop_angular_decel_rad_s2", "estop_angular_jerk_rad_s3")


@dataclass(frozen=True, slots=True)
class MotionLimits:
    """Per-axis acceleration [m/s², rad/s²] and jerk [m/s³, rad/s³] limits, normal and emergency stop.

    Field names match :class:`~iiwa_comanip.layers.force.ForceProfile`, which holds them in the
    profile file; :meth:`from_profile` copies them. All must be finite and ``> 0``.
    """

    max_accel_m_s2: float
    max_jerk_m_s3: float
    max_angular_accel_rad_s2: float
    max_angular_jerk_rad_s3: float
    estop_decel_m_s2: float
    estop_jerk_m_s3: float
    estop_angular_decel_rad_s2: float
    estop_angular_jerk_rad_s3: float

    def __post_init__(self) -> None:
        for key in _LIMIT_FIELDS:
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0.0:
                raise FieldError(key, v, "a finite number > 0")
            object.__setattr__(self, key, float(v))

    @classmethod
    def from_profile(cls, profile: Any) -> MotionLimits:
        """The limits of a ``ForceProfile`` (or anything with the same attribute names)."""
        return cls(**{key: getattr(profile, key) for key in _LIMIT_FIELDS})


class MotionLimiter:
    """Jerk-limited twist ``(v_x, v_y, ω_z)`` toward a target, one ruckig update per control cycle.

    The ruckig input/output objects are created once and reused; the state (velocity and
    acceleration) is carried from one call to the next with ``OutputParameter.pass_to_input``.
    """

    def __init__(self, dt_s: float, limits: MotionLimits) -> None:
        if not (isinstance(dt_s, (int, float)) and math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"MotionLimiter dt_s = {dt_s!r}: a finite number > 0 [s]")
        self.dt_s = float(dt_s)
        self._otg = Ruckig(3, self.dt_s)
        self._inp = InputParameter(3)
        self._out = OutputParameter(3)
        self._inp.control_interface = ControlInterface.Velocity
        self._inp.synchronization = Synchronization.Phase
        self._target = [0.0, 0.0, 0.0]        # reused for every update
        self._emergency: bool | None = None   # which limits are loaded in _inp (None: none yet)
        self._planned: tuple[float, float, float] | None = None   # target the loaded limits were scaled for
        self.last_result: Result = Result.Finished
        self.set_limits(limits)
        self.reset()

    @property
    def limits(self) -> MotionLimits:
        return self._limits

    @property
    def twist(self) -> Twist:
        """The last commanded twist (the current state) [m/s, m/s, rad/s]."""
        v = self._inp.current_velocity
        return (v[0], v[1], v[2])

    @property
    def acceleration(self) -> Twist:
        """The current acceleration [m/s², m/s², rad/s²]."""
        a = self._inp.current_acceleration
        return (a[0], a[1], a[2])

    def set_limits(self, limits: MotionLimits) -> None:
        """New limits (e.g. a profile change); they apply from the next :meth:`step`, state kept."""
        self._limits = limits
        self._normal_acc = [limits.max_accel_m_s2, limits.max_accel_m_s2, limits.max_angular_accel_rad_s2]
        self._normal_jerk = [limits.max_jerk_m_s3, limits.max_jerk_m_s3, limits.max_angular_jerk_rad_s3]
        self._estop_acc = [limits.estop_decel_m_s2, limits.estop_decel_m_s2, limits.estop_angular_decel_rad_s2]
        self._estop_jerk = [limits.estop_jerk_m_s3, limits.estop_jerk_m_s3, limits.estop_angular_jerk_rad_s3]
        self._emergency = None
        self._planned = None

    def reset(self, current_twist: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Restart from ``current_twist`` at zero acceleration (e.g. the measured twist after a fault)."""
        v = [float(c) for c in current_twist]
        if len(v) != 3 or not all(math.isfinite(c) for c in v):
            raise ValueError(f"MotionLimiter.reset current_twist = {current_twist!r}: three finite numbers")
        self._otg.reset()
        self._inp.current_position = [0.0, 0.0, 0.0]
        self._inp.current_velocity = v
        self._inp.current_acceleration = [0.0, 0.0, 0.0]
        self._planned = None
        self.last_result = Result.Finished

    def step(self, target_twist: Sequence[float] | np.ndarray, emergency: bool = False) -> Twist:
        """One cycle: the next twist toward ``target_twist`` (toward zero with e-stop limits if ``emergency``).

        Raises :class:`~iiwa_comanip.errors.LimiterError` for a non-finite target (the state is
        left unchanged, so an emergency step still works afterwards) or if ruckig refuses the input.
        """
        t = self._target
        if emergency:
            t[0] = t[1] = t[2] = 0.0
        else:
            tx, ty, tz = target_twist
            if not (math.isfinite(tx) and math.isfinite(ty) and math.isfinite(tz)):
                raise LimiterError(f"non-finite target twist {tuple(target_twist)!r}")
            t[0], t[1], t[2] = tx, ty, tz
        inp = self._inp
        emergency = bool(emergency)
        planned = (t[0], t[1], t[2])
        if emergency is not self._emergency or planned != self._planned:
            self._emergency = emergency
            self._planned = planned
            acc = self._estop_acc if emergency else self._normal_acc
            jerk = self._estop_jerk if emergency else self._normal_jerk
            v0 = inp.current_velocity
            if emergency or (v0[0] == 0.0 and v0[1] == 0.0 and v0[2] == 0.0):
                # from rest, and every stop: a straight line whichever axes limit (module docstring)
                acc, jerk = _line_limits(v0, inp.current_acceleration, t, acc, jerk)
            inp.max_acceleration = acc
            inp.max_jerk = jerk
        inp.target_velocity = t
        try:
            result = self._otg.update(inp, self._out)
        except RuckigError as exc:
            raise LimiterError(str(exc).strip(), "RuckigError") from None
        if result != Result.Working and result != Result.Finished:
            raise LimiterError("ruckig could not compute a trajectory", result.name)
        self.last_result = result
        self._out.pass_to_input(inp)
        v = self._out.new_velocity
        return (v[0], v[1], v[2])


def _line_limits(v0: Sequence[float], a0: Sequence[float], target: Sequence[float], acc: list[float],
                 jerk: list[float]) -> tuple[list[float], list[float]]:
    """Per-axis limits for a straight line from ``v0`` to ``target`` (module docstring, "Direction keeping").

    ``(acc, jerk)`` unchanged when the current acceleration ``a0`` is not collinear with
    ``Δv = target - v0`` (no straight line exists; ruckig's time synchronization then decides).
    """
    dv = [target[i] - v0[i] for i in range(3)]
    n2 = dv[0] * dv[0] + dv[1] * dv[1] + dv[2] * dv[2]
    if not n2 > 0.0:
        return acc, jerk
    a2 = a0[0] * a0[0] + a0[1] * a0[1] + a0[2] * a0[2]
    if a2 > 0.0:
        # collinear iff |a0 x dv| <= tiny |a0| |dv| (any sign: braking along the line is fine)
        cx = a0[1] * dv[2] - a0[2] * dv[1]
        cy = a0[2] * dv[0] - a0[0] * dv[2]
        cz = a0[0] * dv[1] - a0[1] * dv[0]
        if cx * cx + cy * cy + cz * cz > 1e-18 * a2 * n2:
            return acc, jerk
    floor = 1e-9 * math.sqrt(n2)             # axes that barely move keep their own limits
    moving = [i for i in range(3) if abs(dv[i]) > floor]
    A = min(acc[i] / abs(dv[i]) for i in moving)
    J = min(jerk[i] / abs(dv[i]) for i in moving)
    out_a = list(acc)
    out_j = list(jerk)
    for i in moving:
        out_a[i] = min(acc[i], A * abs(dv[i]))
        out_j[i] = min(jerk[i], J * abs(dv[i]))
    return out_a, out_j


# --------------------------------------------------------------------------- braking distance
def _check_brake(decel_m_s2: float, jerk_m_s3: float, latency_s: float) -> None:
    if not (decel_m_s2 > 0.0 and math.isfinite(decel_m_s2)):
        raise ValueError(f"decel_m_s2 = {decel_m_s2!r}: a finite number > 0")
    if not jerk_m_s3 > 0.0:
        raise ValueError(f"jerk_m_s3 = {jerk_m_s3!r}: a number > 0 (math.inf: no jerk limit)")
    if not (latency_s >= 0.0 and math.isfinite(latency_s)):
        raise ValueError(f"latency_s = {latency_s!r}: a finite number >= 0")


def stopping_distance_m(speed_m_s: float, decel_m_s2: float, jerk_m_s3: float, latency_s: float = 0.0) -> float:
    """Conservative stopping distance [m] from ``|speed_m_s|``: ``v·t_l + v·a/(2j) + v²/(2a)`` (module docstring)."""
    _check_brake(decel_m_s2, jerk_m_s3, latency_s)
    v = abs(speed_m_s)
    return v * latency_s + v * decel_m_s2 / (2.0 * jerk_m_s3) + v * v / (2.0 * decel_m_s2)


def max_speed_for_distance(distance_m: float, decel_m_s2: float, jerk_m_s3: float, latency_s: float = 0.0) -> float:
    """Largest speed [m/s] whose :func:`stopping_distance_m` is ``<= distance_m``
    (0 for ``distance_m <= 0``, inf for inf)."""
    _check_brake(decel_m_s2, jerk_m_s3, latency_s)
    if not distance_m > 0.0:
        return 0.0
    if distance_m == math.inf:
        return math.inf
    a = decel_m_s2
    b = latency_s + a / (2.0 * jerk_m_s3)
    # v = a(√(b² + 2d/a) − b), written as 2d/(√(b² + 2d/a) + b) to avoid cancellation for small d
    return 2.0 * distance_m / (math.sqrt(b * b + 2.0 * distance_m / a) + b)

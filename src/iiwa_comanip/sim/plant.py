"""Simulated Mecanum platform: ground truth kept apart from what the controller sees.

The plant holds the *true* state (pose in the map, wheel velocities) and offers two
views of it:

* ground truth, for scoring and for the simulated operator (a person sees where the part
  really is): :attr:`PlatformPlant.true_pose`, :attr:`PlatformPlant.true_twist`,
  :attr:`PlatformPlant.true_wheel_rad_s`;
* what the controller's sensors give: :meth:`PlatformPlant.odometry_pose` (wheel
  odometry, drifts with slip) and :meth:`PlatformPlant.measured_pose` (localization:
  the true pose seen through a latency and Gaussian noise).

Drive dynamics
--------------
Two ways to get the true wheel velocities:

1. ``step(dt, wheel_rad_s)``: the caller gives them, e.g. read from the mock CiA 402
   drives on a CAN bus; their ramps *are* the drive dynamics then.
2. ``command(wheel_rad_s)`` then ``step(dt)``: the plant's own :class:`DriveRamp`
   model moves each wheel toward its target, the same model as CiA 402 profile
   velocity mode -- the velocity changes at most at ``accel_rad_s2`` while its
   magnitude grows and at most at ``decel_rad_s2`` while it shrinks (through zero on a
   sign change: decelerate to 0, then accelerate) -- optionally followed by a
   first-order lag ``tau_s`` (the drive's velocity loop). ``tau_s = 0`` and infinite
   limits give ideal drives.

Kinematics
----------
Forward kinematics of the Mecanum base (wheel order FL, FR, RR, RL, ``L = lx + ly``),
the pseudo-inverse of the DESIGN.md IK::

    vx = r/4   ( FL + FR + RR + RL)
    vy = r/4   (-FL + FR - RR + RL)
    wz = r/(4L)(-FL + FR + RR - RL)

Wheel slip scales the twist the ground really sees: ``true = (1 - slip) * fk(wheels)``
per axis, while odometry integrates ``fk(wheels)`` unscaled, so odometry drifts.

The pose is integrated exactly for a twist constant over the step (SE(2) exponential),
so straight lines and rotations in place are exact.

The plant carries its own kinematics on purpose: it stands for the real robot, which
does not run our code.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from iiwa_comanip.errors import ConfigError

__all__ = [
    "PlatformParams",
    "DriveRamp",
    "LocalizationParams",
    "PlatformPlant",
    "se2_integrate",
    "wheels_to_twist",
]


@dataclass(frozen=True)
class PlatformParams:
    """Geometry of the simulated Mecanum base.

    ``wheel_radius_m`` r; ``lx_m`` half the wheelbase (front-rear), ``ly_m`` half the track
    (left-right); ``L = lx + ly``.
    """

    wheel_radius_m: float = 0.1
    lx_m: float = 0.4
    ly_m: float = 0.3

    def __post_init__(self) -> None:
        for key in ("wheel_radius_m", "lx_m", "ly_m"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError("<PlatformParams>", key, v, "a finite value > 0")

    @classmethod
    def from_geometry(cls, geometry: object) -> PlatformParams:
        """Copy r, lx, ly from a ``kinematics.mecanum.MecanumGeometry`` (duck-typed)."""
        def pick(*names: str) -> float:
            for n in names:
                if hasattr(geometry, n):
                    return float(getattr(geometry, n))
            raise ConfigError("<MecanumGeometry>", names[0], None, "attribute present")
        return cls(wheel_radius_m=pick("wheel_radius_m", "r_m", "r"),
                   lx_m=pick("lx_m", "lx"), ly_m=pick("ly_m", "ly"))


def wheels_to_twist(params: PlatformParams, wheel_rad_s: np.ndarray) -> tuple[float, float, float]:
    """Forward kinematics: wheel speeds [rad/s] (FL, FR, RR, RL) -> base twist (vx, vy, wz)."""
    fl, fr, rr, rl = (float(w) for w in wheel_rad_s)
    r = params.wheel_radius_m
    big_l = params.lx_m + params.ly_m
    return (r / 4.0 * (fl + fr + rr + rl),
            r / 4.0 * (-fl + fr - rr + rl),
            r / (4.0 * big_l) * (-fl + fr + rr - rl))


def twist_to_wheels(params: PlatformParams, vx: float, vy: float, wz: float) -> np.ndarray:
    """Inverse kinematics (DESIGN.md), for tests and the ramp-only harness: twist -> (4,) [rad/s]."""
    r = params.wheel_radius_m
    big_l = params.lx_m + params.ly_m
    return np.array([(vx - vy - big_l * wz) / r, (vx + vy + big_l * wz) / r,
                     (vx - vy + big_l * wz) / r, (vx + vy - big_l * wz) / r])


def se2_integrate(pose: tuple[float, float, float], twist: tuple[float, float, float],
                  dt: float) -> tuple[float, float, float]:
    """Exact pose after ``dt`` [s] under a base-frame twist (vx, vy, wz) held constant.

    ``map_H_base(t+dt) = map_H_base(t) * exp(dt * [v, w]^)``; for ``w dt -> 0`` the
    series limit is used.
    """
    x, y, th = pose
    vx, vy, wz = twist
    dth = wz * dt
    if abs(dth) < 1e-9:
        a = 1.0 - dth * dth / 6.0   # sin(dth)/dth
        b = dth / 2.0               # (1 - cos(dth))/dth
    else:
        a = math.sin(dth) / dth
        b = (1.0 - math.cos(dth)) / dth
    # displacement in the start base frame
    dx_b = (a * vx - b * vy) * dt
    dy_b = (b * vx + a * vy) * dt
    c, s = math.cos(th), math.sin(th)
    yaw = th + dth
    yaw = math.atan2(math.sin(yaw), math.cos(yaw))
    return (x + c * dx_b - s * dy_b, y + s * dx_b + c * dy_b, yaw)


@dataclass
class DriveRamp:
    """CiA 402 profile-velocity ramp for the four wheels, plus an optional first-order lag.

    ``accel_rad_s2`` limits the rate while |v| grows, ``decel_rad_s2`` while it shrinks;
    ``tau_s`` is the time constant of the velocity loop after the ramp (0 = none).
    State: ``ramp_rad_s`` (the profile generator's output), ``velocity_rad_s`` (the wheel).
    """

    accel_rad_s2: float = 20.0
    decel_rad_s2: float = 30.0
    tau_s: float = 0.0

    def __post_init__(self) -> None:
        for key in ("accel_rad_s2", "decel_rad_s2"):
            v = getattr(self, key)
            if not v > 0.0:
                raise ConfigError("<DriveRamp>", key, v, "> 0 (math.inf for no limit)")
        if not (math.isfinite(self.tau_s) and self.tau_s >= 0.0):
            raise ConfigError("<DriveRamp>", "tau_s", self.tau_s, "a finite value >= 0")
        self.ramp_rad_s = np.zeros(4)
        self.velocity_rad_s = np.zeros(4)

    def reset(self) -> None:
        self.ramp_rad_s[:] = 0.0
        self.velocity_rad_s[:] = 0.0

    def step(self, target_rad_s: np.ndarray, dt: float) -> np.ndarray:
        """Advance ``dt`` [s] toward ``target_rad_s`` (4,); returns the wheel velocities [rad/s]."""
        for k in range(4):
            v = float(self.ramp_rad_s[k])
            tgt = float(target_rad_s[k])
            budget = dt
            # shrinking magnitude (including through zero): decelerate first
            if v != 0.0 and (tgt * v < 0.0 or abs(tgt) < abs(v)):
                stop_at = 0.0 if tgt * v < 0.0 else tgt
                need = abs(v - stop_at) / self.decel_rad_s2
                if need >= budget:
                    v -= math.copysign(self.decel_rad_s2 * budget, v)
                    budget = 0.0
                else:
                    v = stop_at
                    budget -= need
            if budget > 0.0 and v != tgt:
                # growing magnitude (same sign or from zero)
                step = self.accel_rad_s2 * budget
                v = tgt if abs(tgt - v) <= step else v + math.copysign(step, tgt - v)
            self.ramp_rad_s[k] = v
        if self.tau_s > 0.0:
            alpha = 1.0 - math.exp(-dt / self.tau_s)
            self.velocity_rad_s += alpha * (self.ramp_rad_s - self.velocity_rad_s)
        else:
            self.velocity_rad_s[:] = self.ramp_rad_s
        return self.velocity_rad_s


@dataclass(frozen=True)
class LocalizationParams:
    """Localization as the controller gets it: the true pose ``latency_s`` ago + noise.

    ``sigma_xy_m``, ``sigma_yaw_rad``: standard deviation of white Gaussian noise, drawn once per
    plant step (so the noise does not depend on how often it is read).
    """

    latency_s: float = 0.0
    sigma_xy_m: float = 0.0
    sigma_yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        for key in ("latency_s", "sigma_xy_m", "sigma_yaw_rad"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError("<LocalizationParams>", key, v, "a finite value >= 0")


class PlatformPlant:
    """The true Mecanum platform in the map frame (see the module docstring).

    Args:
        params: wheel radius and half-dimensions.
        pose: initial true pose ``(x, y, yaw)`` [m, m, rad] in the map.
        ramp: drive model used by ``step(dt)`` without wheel velocities; ``None`` = ideal drives
            (the wheels take the commanded velocity at once).
        slip: fraction of each base-frame twist component (vx, vy, wz) lost to slip, in [0, 1);
            a single float applies to all three.
        localization: latency and noise of :meth:`measured_pose`.
        rng: seeded generator for the localization noise (required if any sigma > 0).
    """

    def __init__(self, params: PlatformParams | None = None,
                 pose: tuple[float, float, float] = (0.0, 0.0, 0.0), *,
                 ramp: DriveRamp | None = None,
                 slip: float | tuple[float, float, float] = 0.0,
                 localization: LocalizationParams | None = None,
                 rng: np.random.Generator | None = None) -> None:
        self.params = params or PlatformParams()
        self.ramp = ramp
        s = (slip, slip, slip) if isinstance(slip, (int, float)) else tuple(slip)
        if len(s) != 3 or not all(0.0 <= float(v) < 1.0 for v in s):
            raise ConfigError("<PlatformPlant>", "slip", slip, "fractions in [0, 1), one or three")
        self._keep = (1.0 - float(s[0]), 1.0 - float(s[1]), 1.0 - float(s[2]))
        self.localization = localization or LocalizationParams()
        if (self.localization.sigma_xy_m > 0 or self.localization.sigma_yaw_rad > 0) and rng is None:
            raise ConfigError("<PlatformPlant>", "rng", None, "a numpy Generator when localization noise > 0")
        self._rng = rng
        self.time_s = 0.0
        self._true_pose = (float(pose[0]), float(pose[1]), float(pose[2]))
        self._odom_pose = self._true_pose
        self._true_twist = (0.0, 0.0, 0.0)
        self._wheels = np.zeros(4)
        self._target = np.zeros(4)
        # (time, noisy pose) history for the latency; bounded by the latency at any rate
        self._loc: deque[tuple[float, tuple[float, float, float]]] = deque()
        self._loc.append((0.0, self._noisy(self._true_pose)))

    # ---- ground truth -------------------------------------------------------------
    @property
    def true_pose(self) -> tuple[float, float, float]:
        """True ``(x, y, yaw)`` in the map [m, m, rad]. Not for the controller."""
        return self._true_pose

    @property
    def true_twist(self) -> tuple[float, float, float]:
        """True base-frame twist (vx, vy, wz) [m/s, m/s, rad/s] over the last step."""
        return self._true_twist

    @property
    def true_wheel_rad_s(self) -> np.ndarray:
        """Wheel velocities (FL, FR, RR, RL) [rad/s] at the end of the last step (copy)."""
        return self._wheels.copy()

    # ---- what the controller sees ---------------------------------------------------
    def odometry_pose(self) -> tuple[float, float, float]:
        """Wheel odometry: ``fk(wheels)`` integrated from the start pose, blind to slip."""
        return self._odom_pose

    def measured_pose(self) -> tuple[float, float, float]:
        """Localization: the noisy true pose from ``latency_s`` ago (the oldest kept before that)."""
        return self._loc[0][1]

    # ---- driving --------------------------------------------------------------------
    def command(self, wheel_rad_s: np.ndarray) -> None:
        """Target wheel velocities [rad/s] for the internal ramp model (used by ``step(dt)``)."""
        self._target[:] = wheel_rad_s

    def step(self, dt: float, wheel_rad_s: Sequence[float] | np.ndarray | None = None) -> tuple[float, float, float]:
        """Advance ``dt`` [s]; returns the new true pose.

        With ``wheel_rad_s`` (true velocities, e.g. from mock drives) the wheels take those for the
        whole step; without, the internal ramp (or ideal drives) moves them toward the command and
        the mean of the start and end velocities is integrated (exact for a linear ramp).
        """
        if not dt > 0.0:
            raise ValueError(f"PlatformPlant.step: dt = {dt!r} s, must be > 0")
        if wheel_rad_s is not None:
            w_mean = np.asarray(wheel_rad_s, dtype=float)
            self._wheels[:] = w_mean
        else:
            w0 = self._wheels.copy()
            if self.ramp is None:
                self._wheels[:] = self._target
                w_mean = self._wheels
            else:
                self._wheels[:] = self.ramp.step(self._target, dt)
                w_mean = 0.5 * (w0 + self._wheels)
        vx, vy, wz = wheels_to_twist(self.params, w_mean)
        self._odom_pose = se2_integrate(self._odom_pose, (vx, vy, wz), dt)
        kx, ky, kw = self._keep
        self._true_twist = (kx * vx, ky * vy, kw * wz)
        self._true_pose = se2_integrate(self._true_pose, self._true_twist, dt)
        self.time_s += dt
        self._loc.append((self.time_s, self._noisy(self._true_pose)))
        horizon = self.time_s - self.localization.latency_s
        while len(self._loc) > 1 and self._loc[1][0] <= horizon + 1e-12:
            self._loc.popleft()
        return self._true_pose

    def _noisy(self, pose: tuple[float, float, float]) -> tuple[float, float, float]:
        loc = self.localization
        if self._rng is None or (loc.sigma_xy_m == 0.0 and loc.sigma_yaw_rad == 0.0):
            return pose
        n = self._rng.normal(0.0, 1.0, 3)
        return (pose[0] + loc.sigma_xy_m * n[0], pose[1] + loc.sigma_xy_m * n[1],
                pose[2] + loc.sigma_yaw_rad * n[2])

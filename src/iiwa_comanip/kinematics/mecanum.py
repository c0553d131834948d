"""Mecanum platform kinematics: inverse/forward kinematics, direction-keeping saturation, odometry.

Wheel order FL, FR, RR, RL (ros2_controllers' mecanum_drive_controller); REP-103 base frame
(x forward, y left, yaw counter-clockwise); ``L = lx + ly`` with ``lx`` the half wheelbase and ``ly``
the half track. Inverse kinematics (DESIGN.md), wheel speeds [rad/s]::

    FL = (vx − vy − L ω)/r      FR = (vx + vy + L ω)/r
    RR = (vx − vy + L ω)/r      RL = (vx + vy − L ω)/r

The 4×3 matrix has orthogonal columns, so the least-squares forward kinematics is::

    vx = r (FL + FR + RR + RL)/4
    vy = r (−FL + FR − RR + RL)/4
    ω  = r (−FL + FR + RR − RL)/(4 L)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from collections.abc import Sequence

Wheels = tuple[float, float, float, float]


@dataclass(frozen=True, slots=True)
class MecanumGeometry:
    """Wheel radius [m], half wheelbase ``lx`` [m], half track ``ly`` [m], wheel speed limit [rad/s].

    The defaults fit a 1.2 m × 0.8 m platform: wheel centres 0.9 m apart along x and 0.6 m across.
    """

    wheel_radius_m: float = 0.1
    lx_m: float = 0.45
    ly_m: float = 0.3
    max_wheel_speed_rad_s: float = 20.0

    def __post_init__(self) -> None:
        for key in ("wheel_radius_m", "lx_m", "ly_m", "max_wheel_speed_rad_s"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0.0:
                raise ValueError(f"MecanumGeometry {key} = {v!r}: a finite number > 0")
            object.__setattr__(self, key, float(v))

    @property
    def L_m(self) -> float:
        """``lx + ly`` [m]."""
        return self.lx_m + self.ly_m


def ik(geom: MecanumGeometry, vx: float, vy: float, wz: float) -> Wheels:
    """Base twist (vx [m/s], vy [m/s], wz [rad/s]) -> wheel speeds FL, FR, RR, RL [rad/s]."""
    k = 1.0 / geom.wheel_radius_m
    lw = (geom.lx_m + geom.ly_m) * wz
    return ((vx - vy - lw) * k, (vx + vy + lw) * k, (vx - vy + lw) * k, (vx + vy - lw) * k)


def fk(geom: MecanumGeometry, wheels: Sequence[float]) -> tuple[float, float, float]:
    """Wheel speeds FL, FR, RR, RL [rad/s] -> base twist (vx, vy, wz), least squares (exact inverse of :func:`ik`)."""
    fl, fr, rr, rl = wheels
    q = 0.25 * geom.wheel_radius_m
    return (q * (fl + fr + rr + rl), q * (-fl + fr - rr + rl),
            q * (-fl + fr + rr - rl) / (geom.lx_m + geom.ly_m))


def saturate(geom: MecanumGeometry, wheels: Sequence[float]) -> tuple[Wheels, float]:
    """Scale all four wheels by one factor ``s ∈ (0, 1]`` so none exceeds the limit; returns (wheels, s).

    A common factor scales the whole twist (``fk`` is linear), so the direction of motion and the
    ratio of translation to rotation never change. Non-finite input gives zero wheels and ``s = 0``.
    """
    fl, fr, rr, rl = wheels
    peak = max(abs(fl), abs(fr), abs(rr), abs(rl))
    if not math.isfinite(peak):
        return (0.0, 0.0, 0.0, 0.0), 0.0
    limit = geom.max_wheel_speed_rad_s
    if peak <= limit:
        return (float(fl), float(fr), float(rr), float(rl)), 1.0
    s = limit / peak
    return (fl * s, fr * s, rr * s, rl * s), s


def integrate_odometry(pose: Sequence[float], twist: Sequence[float], dt: float) -> tuple[float, float, float]:
    """Exact SE(2) integration of a body twist held constant for ``dt`` [s].

    ``pose = (x, y, yaw)`` in the map frame, ``twist = (vx, vy, wz)`` in the base frame. With
    ``θ = wz dt``, the body-frame displacement is ``[[s, −c], [c, s]] (vx, vy)`` where
    ``s = sin θ / wz`` and ``c = (1 − cos θ)/wz``, rotated by the initial yaw. For ``|θ| < 1e-4`` the
    Taylor series of ``s`` and ``c`` is used (error below 1e-20 relative), so ω → 0 is a straight line.
    The returned yaw is wrapped to [−π, π].
    """
    x, y, yaw = pose
    vx, vy, wz = twist
    th = wz * dt
    if abs(th) < 1e-4:
        t2 = th * th
        s = dt * (1.0 - t2 / 6.0 + t2 * t2 / 120.0)
        c = dt * th * (0.5 - t2 / 24.0)
    else:
        s = math.sin(th) / wz
        h = math.sin(0.5 * th)
        c = 2.0 * h * h / wz           # = (1 − cos θ)/wz without cancellation
    bx = s * vx - c * vy
    by = c * vx + s * vy
    cy, sy = math.cos(yaw), math.sin(yaw)
    new_yaw = math.remainder(yaw + th, math.tau)
    return (x + cy * bx - sy * by, y + sy * bx + cy * by, new_yaw)

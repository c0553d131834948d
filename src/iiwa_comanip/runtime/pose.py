"""Platform pose sources behind one small interface: odometry, external localization, or both fused.

The lane lives in the workshop (map) frame, so the controller needs ``map_H_base`` reduced to
SE(2), ``(x [m], y [m], yaw [rad])``. Every source offers::

    source.update(t_s, wheel_rad_s | None) -> PoseEstimate(x, y, yaw, faults, external_age_s)
    source.add_measurement(ExternalMeasurement)   # an external pose, stamped on the loop's clock
    source.reset(pose)                            # (re)localize by hand

``update`` is called once per control cycle with the loop time and the drives' measured wheel
speeds (FL, FR, RR, RL) [rad/s]; ``None`` = no feedback this cycle (the last speeds are held).
A source built with a ``receiver`` (:class:`~iiwa_comanip.hw.pose_stream.PoseStreamReceiver`)
polls it in ``update``; the simulator calls :meth:`add_measurement` directly.
``faults`` are readable strings for ``SafetyInputs.pose_faults``, each starting with a code:
``POSE_STALE``, ``POSE_JUMP``, ``POSE_NAN``. A refused measurement is reported in the cycle after
it arrived (the supervisor latches it); staleness is reported for as long as it lasts.

Odometry (:class:`OdometryPose`)
--------------------------------
Mecanum FK of the measured wheel speeds (``kinematics.mecanum.fk``), trapezoidal in the wheel
speeds (the mean of the last two samples, exact for a drive ramp), integrated exactly on SE(2)
(``integrate_odometry``). Blind to slip: drifts by a few % of the distance travelled.

External (:class:`ExternalPose`)
--------------------------------
The newest accepted external pose, unchanged (it is ``latency`` old). A pose farther than the
jump bound from the previous one is refused (``POSE_JUMP``); older than ``max_age_s`` -> ``POSE_STALE``.

Fused (:class:`FusedPose`)
--------------------------
An extended Kalman filter on ``X = (x, y, θ, s_x, s_y, s_ω)``: the pose and the per-axis ratio of
true to odometric twist (wheel slip, wheel radius error). Between external poses, each cycle:

    v = fk(wheels)                                       odometric twist (vx, vy, ω)
    pose ← pose ⊕ exp(dt · (s_x vx, s_y vy, s_ω ω))      exact SE(2), like the plant
    P ← F P Fᵀ + Q,   Q = diag(σ_p²·Δd, σ_p²·Δd, σ_θd²·Δd + σ_θr²·|Δθ|, σ_s²·Δd, σ_s²·Δd, σ_s²·|Δθ|)

with ``Δd = |v| dt`` and ``Δθ = ω dt``: odometry uncertainty grows with the motion only (a platform
standing still does not drift). **Latency**: a ring buffer keeps the pose of every cycle of the last
``history_s``. An external pose ``z`` stamped ``t_m`` is compared with the estimate *at t_m*
(linear interpolation between the two cycles around it), not with the current one:

    e = z − pose(t_m)   (yaw wrapped);  S = P₃ + R;  K = P[:, :3] S⁻¹;  δ = K e;  P ← P − K P[:3, :]

The corrected pose at ``t_m`` is ``pose(t_m) + δ[:3]``, the scales ``s + δ[3:]``; the buffered
odometric twists from ``t_m`` to now are integrated again from it with the new scales (replay), so
the correction lands where it belongs and the motion since ``t_m`` is kept. (Simplification: K uses
the current P, not P at t_m; over a latency of 0.1-0.3 s P barely changes.) ``R`` is the
datagram's covariance (floored at ``min_var_m2`` / ``min_var_rad2``).

**Gating**: ``|e_xy| > max_jump_m`` or ``|e_θ| > max_jump_rad`` refuses the pose (``POSE_JUMP``);
a NaN pose is refused (``POSE_NAN``); a pose stamped before the buffer is dropped and counted.

**No jumps**: the output is ``filter pose + offset``. When an update moves the filter's current
pose by Δ, ``offset -= Δ`` keeps the output where it was; each cycle ``offset`` shrinks toward 0
by at most ``max_correction_m_s · dt`` (norm of x, y) and ``max_correction_rad_s · dt``. So the
output never moves faster than odometry + the correction limit.

**Stale**: no accepted external pose for ``max_age_s`` (measured from its stamp ``t_m``, so the
latency counts) -> ``POSE_STALE`` if ``required``, else the filter runs on (scaled) odometry.
Before any :meth:`reset`, the first accepted external pose initializes the pose (no gating).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from iiwa_comanip.kinematics.mecanum import MecanumGeometry, fk, integrate_odometry

if TYPE_CHECKING:
    from iiwa_comanip.runtime.config import PoseSection
    from iiwa_comanip.runtime.interfaces import PoseReceiver, PoseSampleView

__all__ = [
    "POSE_STALE", "POSE_JUMP", "POSE_NAN",
    "ExternalMeasurement", "PoseEstimate", "PoseSource", "FusionParams",
    "OdometryPose", "ExternalPose", "FusedPose", "make_pose_source",
]

POSE_STALE = "POSE_STALE"
POSE_JUMP = "POSE_JUMP"
POSE_NAN = "POSE_NAN"

Pose = tuple[float, float, float]
_TWO_PI = 2.0 * math.pi


def _wrap(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % _TWO_PI - math.pi


@dataclass(frozen=True, slots=True)
class ExternalMeasurement:
    """An external pose on the loop's clock: measured at ``t_s`` [s], map frame.

    ``cov`` = (var_xx, var_xy, var_yy, var_yaw) [m², m², m², rad²]; ``quality`` in [0, 1] (logged).
    """

    t_s: float
    x: float
    y: float
    yaw: float
    cov: tuple[float, float, float, float] = (4e-4, 0.0, 4e-4, 3e-4)
    quality: float = 1.0

    @classmethod
    def from_sample(cls, sample: PoseSampleView) -> ExternalMeasurement:
        """From a :class:`~iiwa_comanip.hw.pose_stream.PoseSample` (its receiver-clock ``t_s``)."""
        c = sample.cov
        return cls(sample.t_s, sample.x, sample.y, sample.yaw, (c[0], c[1], c[2], c[3]), sample.quality)

    @property
    def finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.t_s, self.x, self.y, self.yaw, *self.cov))


def _poll(receiver: PoseReceiver | None, t_s: float) -> ExternalMeasurement | None:
    """The external pose ``receiver`` accepted in this poll at ``t_s``, if any."""
    if receiver is None or not receiver.poll(t_s) or not receiver.new:
        return None
    sample = receiver.latest()
    return ExternalMeasurement.from_sample(sample) if sample is not None else None


@dataclass(frozen=True, slots=True)
class PoseEstimate:
    """What a pose source gives the controller each cycle.

    ``external_age_s``: loop time since the newest accepted external pose was *measured* [s]
    (inf: none yet, or a source without one); ``correction_m``: the part of a fused correction not
    yet applied (rate limit) [m].
    """

    x: float
    y: float
    yaw: float
    faults: tuple[str, ...] = ()
    external_age_s: float = math.inf
    correction_m: float = 0.0

    @property
    def pose(self) -> Pose:
        """``(x, y, yaw)``, map_H_base on SE(2)."""
        return (self.x, self.y, self.yaw)


class PoseSource(Protocol):
    """The interface the controller and the daemon use (see the module docstring)."""

    def update(self, t_s: float, wheel_rad_s: Sequence[float] | np.ndarray | None) -> PoseEstimate: ...

    def add_measurement(self, m: ExternalMeasurement) -> None: ...

    def reset(self, pose: Sequence[float]) -> None: ...


@dataclass(frozen=True, slots=True)
class FusionParams:
    """Bounds and noise model of the external and fused sources (``[pose]`` of the config).

    Noise densities: ``sigma_pos_m`` [m/√m] position noise per √(metre travelled);
    ``sigma_yaw_per_m`` [rad/√m] and ``sigma_yaw_per_rad`` [rad/√rad] heading noise per √metre and
    per √radian turned; ``sigma_scale`` [1/√m] random walk of the slip scales; ``scale0_sigma``
    prior std of the scales (1 = no slip); scales are kept in ``scale_bounds``.
    """

    max_age_s: float = 0.2
    required: bool = True
    max_jump_m: float = 0.3
    max_jump_rad: float = math.radians(10.0)
    max_correction_m_s: float = 0.1
    max_correction_rad_s: float = math.radians(5.0)
    history_s: float = 2.0
    max_rate_hz: float = 1000.0            #: sizes the ring buffer: history_s * max_rate_hz entries
    sigma_pos_m: float = 0.002
    sigma_yaw_per_m: float = 0.003
    sigma_yaw_per_rad: float = 0.05
    sigma_scale: float = 0.005
    #: 0.03, not 0.1: with a wide prior the first few noisy poses at the onset of motion on an axis
    #: taught the scale the wrong way (s_x = 1.04 with 5 % slip) and the fused error peaked at 3.2 cm
    scale0_sigma: float = 0.03
    scale_bounds: tuple[float, float] = (0.5, 1.5)
    estimate_scale: bool = True
    min_var_m2: float = 1e-6
    min_var_rad2: float = 1e-6

    def __post_init__(self) -> None:
        for name in ("max_age_s", "max_jump_m", "max_jump_rad", "max_correction_m_s", "max_correction_rad_s",
                     "history_s", "max_rate_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"FusionParams.{name} = {v!r}: a finite number > 0")

    @classmethod
    def from_config(cls, section: PoseSection, **overrides: Any) -> FusionParams:
        """From a :class:`~iiwa_comanip.runtime.config.PoseSection`."""
        kw: dict[str, Any] = dict(
            max_age_s=section.external_max_age_s, required=section.external_required,
            max_jump_m=section.max_jump_m, max_jump_rad=math.radians(section.max_jump_deg),
            max_correction_m_s=section.max_correction_m_s,
            max_correction_rad_s=math.radians(section.max_correction_deg_s))
        kw.update(overrides)
        return cls(**kw)


class _Wheels:
    """Trapezoidal odometric twist from successive wheel-speed samples (zero-order hold on None)."""

    __slots__ = ("geom", "last", "fault")

    def __init__(self, geom: MecanumGeometry) -> None:
        self.geom = geom
        self.last: tuple[float, float, float, float] | None = None
        self.fault = ""

    def twist(self, wheel_rad_s: Sequence[float] | np.ndarray | None) -> tuple[float, float, float]:
        """Mean odometric twist over the step that ends with ``wheel_rad_s``."""
        self.fault = ""
        if wheel_rad_s is None:
            w = self.last
            if w is None:
                return (0.0, 0.0, 0.0)
        else:
            fl, fr, rr, rl = wheel_rad_s
            w = (float(fl), float(fr), float(rr), float(rl))
            if not (math.isfinite(w[0]) and math.isfinite(w[1]) and math.isfinite(w[2]) and math.isfinite(w[3])):
                self.fault = f"{POSE_NAN}: wheel speeds not finite: {w}"
                w = self.last if self.last is not None else (0.0, 0.0, 0.0, 0.0)
        prev = self.last if self.last is not None else w
        self.last = w
        return fk(self.geom, ((prev[0] + w[0]) * 0.5, (prev[1] + w[1]) * 0.5,
                              (prev[2] + w[2]) * 0.5, (prev[3] + w[3]) * 0.5))


class OdometryPose:
    """Wheel odometry only (see the module docstring). Never stale, never jumps; drifts with slip."""

    def __init__(self, geom: MecanumGeometry, pose: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        self._wheels = _Wheels(geom)
        self._pose: Pose = (float(pose[0]), float(pose[1]), _wrap(float(pose[2])))
        self._t: float | None = None

    def reset(self, pose: Sequence[float]) -> None:
        self._pose = (float(pose[0]), float(pose[1]), _wrap(float(pose[2])))

    def add_measurement(self, m: ExternalMeasurement) -> None:
        """Ignored: odometry uses no external pose."""

    def update(self, t_s: float, wheel_rad_s: Sequence[float] | np.ndarray | None) -> PoseEstimate:
        twist = self._wheels.twist(wheel_rad_s)
        dt = 0.0 if self._t is None else t_s - self._t
        self._t = t_s
        if dt > 0.0:
            self._pose = integrate_odometry(self._pose, twist, dt)
        x, y, yaw = self._pose
        faults = (self._wheels.fault,) if self._wheels.fault else ()
        return PoseEstimate(x, y, yaw, faults)


class ExternalPose:
    """The external localization alone (see the module docstring)."""

    def __init__(self, params: FusionParams | None = None, receiver: PoseReceiver | None = None) -> None:
        self.params = params or FusionParams()
        self.receiver = receiver
        self._pose: Pose | None = None
        self._t_m = -math.inf
        self._pending_fault = ""
        self.refused = 0

    def reset(self, pose: Sequence[float]) -> None:
        """Accept the next external pose whatever its distance from the last one (relocalization)."""
        self._pose = None

    def add_measurement(self, m: ExternalMeasurement) -> None:
        p = self.params
        if not m.finite:
            self.refused += 1
            self._pending_fault = f"{POSE_NAN}: external pose not finite: ({m.x}, {m.y}, {m.yaw}) at t={m.t_s}"
            return
        if m.t_s <= self._t_m:
            return
        if self._pose is not None:
            d = math.hypot(m.x - self._pose[0], m.y - self._pose[1])
            dyaw = abs(_wrap(m.yaw - self._pose[2]))
            if d > p.max_jump_m or dyaw > p.max_jump_rad:
                self.refused += 1
                self._pending_fault = (f"{POSE_JUMP}: external pose {d:.3f} m / {math.degrees(dyaw):.1f} deg from "
                                       f"the last one (max {p.max_jump_m:.3f} m / "
                                       f"{math.degrees(p.max_jump_rad):.1f} deg)")
                return
        self._pose = (m.x, m.y, _wrap(m.yaw))
        self._t_m = m.t_s

    def update(self, t_s: float, wheel_rad_s: Sequence[float] | np.ndarray | None = None) -> PoseEstimate:
        m = _poll(self.receiver, t_s)
        if m is not None:
            self.add_measurement(m)
        age = t_s - self._t_m
        faults: list[str] = []
        if self._pending_fault:
            faults.append(self._pending_fault)
            self._pending_fault = ""
        if age > self.params.max_age_s:
            faults.append(f"{POSE_STALE}: external pose {age:.3f} s old (max {self.params.max_age_s:.3f} s)")
        x, y, yaw = self._pose if self._pose is not None else (math.nan, math.nan, math.nan)
        return PoseEstimate(x, y, yaw, tuple(faults), age)


class FusedPose:
    """Odometry at loop rate corrected by delayed external poses (EKF, see the module docstring)."""

    def __init__(self, geom: MecanumGeometry, params: FusionParams | None = None,
                 pose: Sequence[float] | None = None, receiver: PoseReceiver | None = None) -> None:
        self.params = p = params or FusionParams()
        self.receiver = receiver
        self._wheels = _Wheels(geom)
        n = max(4, int(math.ceil(p.history_s * p.max_rate_hz)))
        self._n = n
        self._bt = np.full(n, -math.inf)      # cycle times [s]
        self._bpose = np.zeros((n, 3))        # filter pose at the end of each cycle
        self._btw = np.zeros((n, 3))          # odometric twist over the cycle ending there
        self._head = -1                       # index of the newest entry
        self._count = 0
        self.X = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
        self.P = np.zeros((6, 6))
        self._F = np.eye(6)
        self._offset = [0.0, 0.0, 0.0]
        self._t: float | None = None
        self._t_m = -math.inf
        self._initialized = False
        self._pending: list[str] = []
        self.accepted = 0
        self.refused_jump = 0
        self.refused_nan = 0
        self.too_old = 0
        self._init_cov(scales=True)
        if pose is not None:
            self.reset(pose)

    # ---- state -------------------------------------------------------------------------
    @property
    def scales(self) -> tuple[float, float, float]:
        """Estimated ratio of true to odometric twist (s_x, s_y, s_ω); 1 = no slip."""
        return (float(self.X[3]), float(self.X[4]), float(self.X[5]))

    @property
    def filter_pose(self) -> Pose:
        """The filter's current pose (the output is this plus the rate-limited offset)."""
        return (float(self.X[0]), float(self.X[1]), float(self.X[2]))

    def _init_cov(self, scales: bool, std_xy_m: float = 0.05, std_yaw_rad: float = math.radians(2.0)) -> None:
        p = self.params
        self.P[:3, :] = 0.0
        self.P[:, :3] = 0.0
        self.P[0, 0] = self.P[1, 1] = std_xy_m ** 2
        self.P[2, 2] = std_yaw_rad ** 2
        if scales:
            self.P[3:, 3:] = 0.0
            var = p.scale0_sigma ** 2 if p.estimate_scale else 0.0
            self.P[3, 3] = self.P[4, 4] = self.P[5, 5] = var

    def reset(self, pose: Sequence[float], std_xy_m: float = 0.05, std_yaw_rad: float = math.radians(2.0)) -> None:
        """Set the pose, with its uncertainty (std [m], [rad]); the scales and their uncertainty are
        kept; clears the history and the offset."""
        self.X[0], self.X[1], self.X[2] = float(pose[0]), float(pose[1]), _wrap(float(pose[2]))
        self._init_cov(False, std_xy_m, std_yaw_rad)
        self._offset = [0.0, 0.0, 0.0]
        self._count = 0
        self._initialized = True
        if self._t is not None:
            self._push(self._t, (0.0, 0.0, 0.0))

    # ---- buffer ------------------------------------------------------------------------
    def _push(self, t: float, twist: tuple[float, float, float]) -> None:
        self._head = (self._head + 1) % self._n
        h = self._head
        self._bt[h] = t
        self._bpose[h, 0], self._bpose[h, 1], self._bpose[h, 2] = self.X[0], self.X[1], self.X[2]
        self._btw[h, 0], self._btw[h, 1], self._btw[h, 2] = twist
        self._count = min(self._count + 1, self._n)

    # ---- prediction ----------------------------------------------------------------------
    def _predict(self, twist: tuple[float, float, float], dt: float) -> None:
        X, p = self.X, self.params
        vx, vy, wz = twist
        sx, sy, sw = X[3], X[4], X[5]
        x0, y0, th0 = X[0], X[1], X[2]
        x1, y1, th1 = integrate_odometry((x0, y0, th0), (sx * vx, sy * vy, sw * wz), dt)
        X[0], X[1], X[2] = x1, y1, th1
        dd = math.hypot(vx, vy) * dt
        dth = abs(wz * dt)
        if dd == 0.0 and dth == 0.0:
            return
        thm = th0 + 0.5 * sw * wz * dt
        c, s = math.cos(thm), math.sin(thm)
        F = self._F
        F[0, 2], F[1, 2] = -(y1 - y0), x1 - x0
        if p.estimate_scale:
            F[0, 3], F[1, 3] = c * vx * dt, s * vx * dt
            F[0, 4], F[1, 4] = -s * vy * dt, c * vy * dt
            F[2, 5] = wz * dt
        P = F @ self.P @ F.T
        qp = p.sigma_pos_m ** 2 * dd
        P[0, 0] += qp
        P[1, 1] += qp
        P[2, 2] += p.sigma_yaw_per_m ** 2 * dd + p.sigma_yaw_per_rad ** 2 * dth
        if p.estimate_scale:
            qs = p.sigma_scale ** 2
            P[3, 3] += qs * dd
            P[4, 4] += qs * dd
            P[5, 5] += qs * dth
        self.P = P

    # ---- measurement -----------------------------------------------------------------------
    def add_measurement(self, m: ExternalMeasurement) -> None:
        """Fuse an external pose measured at ``m.t_s`` (loop clock) now (see the module docstring)."""
        p = self.params
        if not m.finite:
            self.refused_nan += 1
            self._pending.append(f"{POSE_NAN}: external pose not finite: ({m.x}, {m.y}, {m.yaw}) at t={m.t_s}")
            return
        if not self._initialized:
            self.reset((m.x, m.y, m.yaw))
            self._t_m = m.t_s
            self.accepted += 1
            return
        if self._count == 0 or self._t is None:
            return
        t_m = min(m.t_s, self._t)
        # newest buffered cycle at or before t_m
        n, h = self._n, self._head
        k = h
        steps_back = 0
        while self._bt[k] > t_m:
            steps_back += 1
            if steps_back >= self._count:
                self.too_old += 1
                return
            k = (k - 1) % n
        bp = self._bpose
        if k == h:
            px, py, pth = bp[k, 0], bp[k, 1], bp[k, 2]
        else:
            k1 = (k + 1) % n
            a = (t_m - self._bt[k]) / (self._bt[k1] - self._bt[k])
            px = bp[k, 0] + a * (bp[k1, 0] - bp[k, 0])
            py = bp[k, 1] + a * (bp[k1, 1] - bp[k, 1])
            pth = bp[k, 2] + a * _wrap(bp[k1, 2] - bp[k, 2])
        ex, ey, eth = m.x - px, m.y - py, _wrap(m.yaw - pth)
        exy = math.hypot(ex, ey)
        if exy > p.max_jump_m or abs(eth) > p.max_jump_rad:
            self.refused_jump += 1
            self._pending.append(
                f"{POSE_JUMP}: external pose {exy:.3f} m / {math.degrees(abs(eth)):.1f} deg from the estimate "
                f"(max {p.max_jump_m:.3f} m / {math.degrees(p.max_jump_rad):.1f} deg)")
            return
        vxx, vxy, vyy, vth = m.cov
        R = np.array([[max(vxx, p.min_var_m2), vxy, 0.0], [vxy, max(vyy, p.min_var_m2), 0.0],
                      [0.0, 0.0, max(vth, p.min_var_rad2)]])
        P = self.P
        S = P[:3, :3] + R
        K = np.linalg.solve(S, P[:3, :]).T          # = P[:, :3] S^-1 (P, S symmetric)
        delta = K @ np.array([ex, ey, eth])
        self.P = P - K @ P[:3, :]
        self.P = 0.5 * (self.P + self.P.T)
        if p.estimate_scale:
            lo, hi = p.scale_bounds
            for i in (3, 4, 5):
                self.X[i] = min(hi, max(lo, self.X[i] + delta[i]))
        # replay from t_m with the corrected pose and scales
        old = (self.X[0], self.X[1], self.X[2])
        self.X[0], self.X[1], self.X[2] = px + delta[0], py + delta[1], _wrap(pth + delta[2])
        sx, sy, sw = self.X[3], self.X[4], self.X[5]
        t_prev = t_m
        j = k
        bt, tw = self._bt, self._btw
        while j != h:
            j = (j + 1) % n
            dt = bt[j] - t_prev
            if dt > 0.0:
                pose = integrate_odometry((self.X[0], self.X[1], self.X[2]),
                                          (sx * tw[j, 0], sy * tw[j, 1], sw * tw[j, 2]), dt)
                self.X[0], self.X[1], self.X[2] = pose
            bp[j, 0], bp[j, 1], bp[j, 2] = self.X[0], self.X[1], self.X[2]
            t_prev = bt[j]
        if k == h:   # measurement at (or after) the newest cycle: the corrected pose is the current one
            bp[h, 0], bp[h, 1], bp[h, 2] = self.X[0], self.X[1], self.X[2]
        # keep the output continuous: the offset absorbs the change, the rate limit releases it
        o = self._offset
        o[0] += old[0] - self.X[0]
        o[1] += old[1] - self.X[1]
        o[2] = _wrap(o[2] + _wrap(old[2] - self.X[2]))
        self._t_m = max(self._t_m, m.t_s)
        self.accepted += 1

    # ---- cycle -------------------------------------------------------------------------------
    def update(self, t_s: float, wheel_rad_s: Sequence[float] | np.ndarray | None) -> PoseEstimate:
        p = self.params
        twist = self._wheels.twist(wheel_rad_s)
        faults: list[str] = []
        if self._wheels.fault:
            faults.append(self._wheels.fault)
        dt = 0.0 if self._t is None else t_s - self._t
        if dt > 0.0 or self._t is None:
            if dt > 0.0:
                self._predict(twist, dt)
            self._t = t_s
            self._push(t_s, twist)
        m = _poll(self.receiver, t_s)
        if m is not None:
            self.add_measurement(m)
        # rate-limited release of the correction
        o = self._offset
        if dt > 0.0:
            norm = math.hypot(o[0], o[1])
            step = p.max_correction_m_s * dt
            if norm <= step:
                o[0] = o[1] = 0.0
            else:
                f = (norm - step) / norm
                o[0] *= f
                o[1] *= f
            step = p.max_correction_rad_s * dt
            o[2] = 0.0 if abs(o[2]) <= step else o[2] - math.copysign(step, o[2])
        if self._pending:
            faults.extend(self._pending)
            self._pending.clear()
        age = t_s - self._t_m
        if p.required and age > p.max_age_s:
            faults.append(f"{POSE_STALE}: external pose {age:.3f} s old (max {p.max_age_s:.3f} s)")
        if not self._initialized:
            return PoseEstimate(math.nan, math.nan, math.nan, tuple(faults), age)
        return PoseEstimate(float(self.X[0] + o[0]), float(self.X[1] + o[1]), _wrap(float(self.X[2] + o[2])),
                            tuple(faults), age, math.hypot(o[0], o[1]))


def make_pose_source(section: PoseSection, geom: MecanumGeometry, receiver: PoseReceiver | None = None,
                     **overrides: Any) -> OdometryPose | ExternalPose | FusedPose:
    """The source named by ``[pose] source`` of the config (a ``PoseSection``), at its initial pose.

    ``receiver`` feeds the external and fused sources (the daemon opens a
    :class:`~iiwa_comanip.hw.pose_stream.PoseStreamReceiver` on ``stream_bind_host:stream_port``
    with ``extra_latency_s = external_latency_s``); ``overrides`` go to :class:`FusionParams`.
    """
    pose0 = (section.initial_x_m, section.initial_y_m, math.radians(section.initial_yaw_deg))
    if section.source == "odometry":
        return OdometryPose(geom, pose0)
    params = FusionParams.from_config(section, **overrides)
    if section.source == "external":
        return ExternalPose(params, receiver)
    return FusedPose(geom, params, pose0, receiver)

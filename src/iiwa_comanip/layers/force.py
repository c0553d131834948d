"""Force management layer (paper sec. 3.1, eq. 1-10): TCP wrenches -> platform twist.

Per arm, the wrench the environment applies at the TCP (operator + tool weight), expressed in the
TCP frame, is rotated into the robot base frame and the tool's weight is removed (eq. 1-4)::

    F_e = base_R_tcp F − m G                                   (eq. 1, 2)
    T_e = base_R_tcp (T − m r × (base_R_tcpᵀ G))                (eq. 3, 4)

with ``G = [0, 0, −g]ᵀ`` and ``r`` the tool's centre of mass in the TCP frame. The arms are fused
by their mean (eq. 5, 6) and the fused force/torque is mapped to a twist ``V = [v_x, v_y, ω_z]``
(eq. 7-10). The thresholds act on the magnitude and the sign is kept (DESIGN.md)::

    paper:       v = sign(f)·max_v·min(|f|, max_F)/max_F            if |f| ≥ min_F, else 0
    continuous:  v = sign(f)·max_v·clip((|f| − min_F)/(max_F − min_F), 0, 1)

and the same for ``ω_z`` with ``t_e,z``, ``min_T``, ``max_T``, ``max_ω``. The paper mapping jumps
from 0 to ``max_v·min_F/max_F`` at the threshold; the continuous one starts from 0.

Option beyond the paper (``ForceProfile.torque_about_midpoint``, default off): an operator twisting
a rigid part held by two arms shows up mostly as opposite *forces* on the arms, not as TCP
torques. With the option on, eq. 6 is taken about the centroid ``c`` of the TCPs instead of at each
TCP: ``t_e,z += mean_i ((p_i − c) × F_e,i)_z``. For two arms that is half the moment of the two
forces about their midpoint, the same scale as eq. 6 (the mean, not the sum, of the arm torques).
It needs the TCP positions ``base_p_tcp`` in the base frame.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, fields
from typing import Any
from collections.abc import Mapping

import numpy as np

from iiwa_comanip.errors import FieldError

GRAVITY_M_S2 = 9.81

MAPPINGS = ("paper", "continuous")


# --------------------------------------------------------------------------- value objects
def _finite_float(key: str, value: Any, allowed: str = "a finite number") -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise FieldError(key, value, allowed)
    return float(value)


@dataclass(frozen=True, slots=True)
class ToolParams:
    """A gripper/tool on one arm: mass [kg] and centre of mass in the TCP frame [m]."""

    mass_kg: float
    com_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        m = _finite_float("mass_kg", self.mass_kg, "a finite number >= 0 [kg]")
        if m < 0.0:
            raise FieldError("mass_kg", self.mass_kg, "a finite number >= 0 [kg]")
        try:
            com = tuple(self.com_m)
        except TypeError:
            raise FieldError("com_m", self.com_m, "three finite numbers [m]") from None
        if len(com) != 3:
            raise FieldError("com_m", self.com_m, "three finite numbers [m]")
        com = tuple(_finite_float("com_m", c, "three finite numbers [m]") for c in com)
        object.__setattr__(self, "mass_kg", m)
        object.__setattr__(self, "com_m", com)


_FLOAT_FIELDS = (
    "min_force_n", "max_force_n", "max_speed_m_s",
    "min_torque_nm", "max_torque_nm", "max_angular_speed_rad_s",
    "max_accel_m_s2", "max_jerk_m_s3", "max_angular_accel_rad_s2", "max_angular_jerk_rad_s3",
    "estop_decel_m_s2", "estop_jerk_m_s3", "estop_angular_decel_rad_s2", "estop_angular_jerk_rad_s3",
)


@dataclass(frozen=True, slots=True)
class ForceProfile:
    """One force/velocity profile (paper sec. 3.1: e.g. fast transit, slow precise positioning).

    Force-to-twist mapping (eq. 8-10):

    - ``min_force_n``, ``max_force_n`` [N]: dead band and saturation of ``|f_e,x|``, ``|f_e,y|``;
      ``0 <= min < max``.
    - ``max_speed_m_s`` [m/s]: ``v`` at and above ``max_force_n``.
    - ``min_torque_nm``, ``max_torque_nm`` [N·m], ``max_angular_speed_rad_s`` [rad/s]: same for ``ω_z``.
    - ``mapping``: ``"paper"`` (eq. 8-10, magnitude thresholds, sign kept) or ``"continuous"``.
    - ``filter_size``: K of the moving average (eq. 11), in cycles.
    - ``torque_about_midpoint``: the option beyond the paper described in the module docstring.

    Motion limiter (``iiwa_comanip.limiter.MotionLimits.from_profile``), per axis, all ``> 0``:

    - ``max_accel_m_s2``, ``max_jerk_m_s3``: v_x and v_y; ``max_angular_accel_rad_s2``,
      ``max_angular_jerk_rad_s3``: ω_z.
    - ``estop_decel_m_s2``, ``estop_jerk_m_s3``, ``estop_angular_decel_rad_s2``,
      ``estop_angular_jerk_rad_s3``: the emergency stop (target zero). They live in the profile so
      that every number is in ``config/profiles.toml``; each must be ``>=`` its normal counterpart,
      so an emergency stop is never softer than a normal one.

    Invalid values raise :class:`~iiwa_comanip.errors.FieldError` (a ``ValueError``) naming the field.
    """

    name: str
    min_force_n: float
    max_force_n: float
    max_speed_m_s: float
    min_torque_nm: float
    max_torque_nm: float
    max_angular_speed_rad_s: float
    filter_size: int
    max_accel_m_s2: float
    max_jerk_m_s3: float
    max_angular_accel_rad_s2: float
    max_angular_jerk_rad_s3: float
    estop_decel_m_s2: float
    estop_jerk_m_s3: float
    estop_angular_decel_rad_s2: float
    estop_angular_jerk_rad_s3: float
    mapping: str = "paper"
    torque_about_midpoint: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise FieldError("name", self.name, "a non-empty string")
        for key in _FLOAT_FIELDS:
            object.__setattr__(self, key, _finite_float(key, getattr(self, key)))
        for lo, hi, unit in (("min_force_n", "max_force_n", "N"), ("min_torque_nm", "max_torque_nm", "N·m")):
            if getattr(self, lo) < 0.0:
                raise FieldError(lo, getattr(self, lo), f"a number >= 0 [{unit}]")
            if getattr(self, hi) <= getattr(self, lo):
                raise FieldError(hi, getattr(self, hi), f"a number > {lo} = {getattr(self, lo)} [{unit}]")
        for key in _FLOAT_FIELDS[2:]:
            if key in ("min_torque_nm", "max_torque_nm"):
                continue
            if getattr(self, key) <= 0.0:
                raise FieldError(key, getattr(self, key), "a number > 0")
        for estop, normal in (("estop_decel_m_s2", "max_accel_m_s2"), ("estop_jerk_m_s3", "max_jerk_m_s3"),
                              ("estop_angular_decel_rad_s2", "max_angular_accel_rad_s2"),
                              ("estop_angular_jerk_rad_s3", "max_angular_jerk_rad_s3")):
            if getattr(self, estop) < getattr(self, normal):
                raise FieldError(estop, getattr(self, estop),
                                 f"a number >= {normal} = {getattr(self, normal)} (e-stop never softer)")
        k = self.filter_size
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= 10_000:
            raise FieldError("filter_size", k, "an integer in [1, 10000] [cycles]")
        if self.mapping not in MAPPINGS:
            raise FieldError("mapping", self.mapping, f"one of {', '.join(MAPPINGS)}")
        if not isinstance(self.torque_about_midpoint, bool):
            raise FieldError("torque_about_midpoint", self.torque_about_midpoint, "true or false")

    @classmethod
    def from_mapping(cls, name: str, values: Mapping[str, Any]) -> ForceProfile:
        """Build from a TOML table (``[profile.<name>]``); unknown or missing keys raise FieldError naming them."""
        known = [f.name for f in fields(cls) if f.name != "name"]
        for key in values:
            if key not in known:
                raise FieldError(key, values[key], f"unknown key; allowed: {', '.join(known)}")
        for key in (f.name for f in fields(cls) if f.name != "name" and f.default is MISSING):
            if key not in values:
                raise FieldError(key, None, "missing (required)")
        return cls(name=name, **dict(values))


# --------------------------------------------------------------------------- eq. 1-4
def compensate_tool(base_R_tcp: np.ndarray, tcp_wrench: np.ndarray, tool: ToolParams,
                    gravity_m_s2: float = GRAVITY_M_S2) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 1-4 for one arm: external force [N] and torque [N·m] in the base frame, tool weight removed.

    ``tcp_wrench`` is (6,) ``[F; T]`` in the TCP frame: the wrench the environment (operator + tool
    weight) applies at the TCP. ``F_e = R F − m G``, ``T_e = R (T − m r × (Rᵀ G))``, ``G = [0, 0, −g]``.
    """
    R = np.asarray(base_R_tcp, dtype=float)
    w = np.asarray(tcp_wrench, dtype=float)
    G = np.array((0.0, 0.0, -gravity_m_s2))
    m = tool.mass_kg
    r = np.asarray(tool.com_m)
    F_e = R @ w[:3] - m * G
    T_e = R @ (w[3:] - m * np.cross(r, R.T @ G))
    return F_e, T_e


# --------------------------------------------------------------------------- eq. 7-10
def map_magnitude(f: float, min_f: float, max_f: float, max_v: float, continuous: bool) -> float:
    """One axis of eq. 8-10 on a signed input ``f``; thresholds on ``|f|``, sign kept."""
    a = abs(f)
    if continuous:
        if a <= min_f:
            return 0.0
        v = max_v * min((a - min_f) / (max_f - min_f), 1.0)
    else:
        if a < min_f:
            return 0.0
        v = max_v * min(a, max_f) / max_f
    return v if f > 0.0 else -v


def twist_from_wrench(F_e: Any, T_e: Any, profile: ForceProfile) -> tuple[float, float, float]:
    """Eq. 7-10: ``(v_x [m/s], v_y [m/s], ω_z [rad/s])`` from the fused force [N] and torque [N·m] (base frame)."""
    return _twist(float(F_e[0]), float(F_e[1]), float(T_e[2]), profile)


def _twist(fx: float, fy: float, tz: float, p: ForceProfile) -> tuple[float, float, float]:
    """Eq. 7-10 on plain floats ``f_e,x``, ``f_e,y`` [N] and ``t_e,z`` [N·m]."""
    c = p.mapping == "continuous"
    return (map_magnitude(fx, p.min_force_n, p.max_force_n, p.max_speed_m_s, c),
            map_magnitude(fy, p.min_force_n, p.max_force_n, p.max_speed_m_s, c),
            map_magnitude(tz, p.min_torque_nm, p.max_torque_nm, p.max_angular_speed_rad_s, c))


# --------------------------------------------------------------------------- the layer
@dataclass(frozen=True, slots=True)
class ForceOutput:
    """One cycle of the force layer; forces [N], torques [N·m] in the base frame."""

    F_e: np.ndarray                      #: fused force (eq. 5), (3,)
    T_e: np.ndarray                      #: fused torque (eq. 6, + midpoint moment if enabled), (3,)
    arm_F_e: dict[str, np.ndarray]       #: per-arm force (eq. 1-2)
    arm_T_e: dict[str, np.ndarray]       #: per-arm torque (eq. 3-4)
    twist: tuple[float, float, float]    #: V = (v_x [m/s], v_y [m/s], ω_z [rad/s]) (eq. 7-10)


class ForceLayer:
    """Eq. 1-10 for any number of arms (the robot has two) with precomputed tool terms.

    Per arm, with ``a = g m r`` (tool weight moment arm, TCP frame) and ``Rᵀ G = −g R[2, :]``
    (``R[2, :]`` the third row of ``R``), eq. 1-4 become::

        F_e = R f + [0, 0, m g]
        T_e = R (t + a × R[2, :])

    two 3×3 matrix-vector products and one cross product. They are written out on Python floats
    (a cycle's 3-vectors are too small for numpy calls to pay off: this halves the layer's time);
    the outputs are numpy arrays as documented in :class:`ForceOutput`.
    """

    def __init__(self, tools: Mapping[str, ToolParams], profile: ForceProfile,
                 gravity_m_s2: float = GRAVITY_M_S2) -> None:
        if not tools:
            raise ValueError("ForceLayer needs at least one arm's ToolParams")
        self.arms: tuple[str, ...] = tuple(tools)
        self.tools = dict(tools)
        self.gravity_m_s2 = float(gravity_m_s2)
        g = self.gravity_m_s2
        # per arm: (m g [N], a = g m r [N·m], three components)
        self._terms = {a: (t.mass_kg * g, g * t.mass_kg * t.com_m[0], g * t.mass_kg * t.com_m[1],
                           g * t.mass_kg * t.com_m[2]) for a, t in tools.items()}
        self._inv_n = 1.0 / len(self.arms)
        self.profile = profile

    def set_profile(self, profile: ForceProfile) -> None:
        """Switch profile (thresholds, maxima, mapping, midpoint option); takes effect next step."""
        self.profile = profile

    def step(self, base_R_tcp_by_arm: Mapping[str, np.ndarray], tcp_wrench_by_arm: Mapping[str, np.ndarray],
             base_p_tcp_by_arm: Mapping[str, Any] | None = None) -> ForceOutput:
        """One cycle: per-arm compensation (eq. 1-4), fusion (eq. 5-6), mapping (eq. 7-10).

        ``base_R_tcp_by_arm[arm]`` is (3, 3); ``tcp_wrench_by_arm[arm]`` is (6,) ``[F; T]`` in the TCP
        frame. ``base_p_tcp_by_arm[arm]`` (TCP position in the base frame [m]) is needed only when the
        profile's ``torque_about_midpoint`` is on. A missing arm raises ``ValueError`` naming it.
        """
        arm_F: dict[str, np.ndarray] = {}
        arm_T: dict[str, np.ndarray] = {}
        sfx = sfy = sfz = stx = sty = stz = 0.0
        terms = self._terms
        for arm in self.arms:
            try:
                R = base_R_tcp_by_arm[arm]
                w = tcp_wrench_by_arm[arm]
            except KeyError:
                raise ValueError(f"force layer: no base_R_tcp or TCP wrench for arm {arm!r}") from None
            (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.asarray(R, dtype=float).tolist()
            fx, fy, fz, tx, ty, tz = np.asarray(w, dtype=float).tolist()
            mg, ax, ay, az = terms[arm]
            # u = t + a × R[2, :]                                               (eq. 3-4)
            ux = tx + ay * r22 - az * r21
            uy = ty + az * r20 - ax * r22
            uz = tz + ax * r21 - ay * r20
            # F_e = R f + [0, 0, m g] (eq. 1-2);  T_e = R u (eq. 3-4)
            Fx = r00 * fx + r01 * fy + r02 * fz
            Fy = r10 * fx + r11 * fy + r12 * fz
            Fz = r20 * fx + r21 * fy + r22 * fz + mg
            Tx = r00 * ux + r01 * uy + r02 * uz
            Ty = r10 * ux + r11 * uy + r12 * uz
            Tz = r20 * ux + r21 * uy + r22 * uz
            arm_F[arm] = np.array((Fx, Fy, Fz))
            arm_T[arm] = np.array((Tx, Ty, Tz))
            sfx += Fx
            sfy += Fy
            sfz += Fz
            stx += Tx
            sty += Ty
            stz += Tz
        k = self._inv_n                                                         # eq. 5-6: mean
        fx_e, fy_e, tz_e = sfx * k, sfy * k, stz * k
        profile = self.profile
        if profile.torque_about_midpoint:
            if base_p_tcp_by_arm is None:
                raise ValueError("force layer: profile torque_about_midpoint needs base_p_tcp_by_arm")
            tz_e += self._midpoint_moment_z(arm_F, base_p_tcp_by_arm)
        return ForceOutput(F_e=np.array((fx_e, fy_e, sfz * k)), T_e=np.array((stx * k, sty * k, tz_e)),
                           arm_F_e=arm_F, arm_T_e=arm_T, twist=_twist(fx_e, fy_e, tz_e, profile))

    def _midpoint_moment_z(self, arm_F: Mapping[str, np.ndarray], base_p: Mapping[str, Any]) -> float:
        """``mean_i ((p_i − c) × F_i)_z`` with ``c`` the centroid of the TCP positions [N·m]."""
        try:
            ps = [(float(base_p[a][0]), float(base_p[a][1])) for a in self.arms]
        except KeyError as exc:
            raise ValueError(f"force layer: no TCP position for arm {exc.args[0]!r}") from None
        cx = sum(p[0] for p in ps) * self._inv_n
        cy = sum(p[1] for p in ps) * self._inv_n
        mz = 0.0
        for (px, py), arm in zip(ps, self.arms):
            F = arm_F[arm]
            mz += (px - cx) * float(F[1]) - (py - cy) * float(F[0])
        return mz * self._inv_n

"""Robot model: TCP orientation and TCP wrench of each arm from its joint torques (Pinocchio).

This feeds the force layer (paper eq. 1-4 use ``base_R_tcp`` and the TCP force/torque of each arm).
The robot description is a URDF (the shipped one is ``urdf/comanip_robot.urdf``: platform + two
LBR iiwa 7 R800); each arm is named by an :class:`ArmSpec` (its joint names, base to tip, and its
TCP frame). At construction every arm gets its own reduced Pinocchio model (all other joints
locked at the neutral configuration), so each arm is an n-DoF chain whose configuration is
exactly that arm's ``q``; frame ids and index maps are resolved once. Per cycle nothing is looked
up by name and nothing is parsed.

Conventions (``docs/architecture.md``, DESIGN.md):

* ``base`` is the URDF root frame (``base_link``); gravity is ``[0, 0, -9.81]`` m/s^2 in it.
* ``J`` is the 6 x n Jacobian of the TCP frame in the TCP (LOCAL) frame, rows ``[v; w]``:
  linear velocity [m/s] then angular velocity [rad/s] of the TCP, both in TCP axes.
* Torque sign (Pinocchio ``rnea``): with the arm at rest,

  .. math:: \\tau = g(q) - J^T W

  where ``W = [F; T]`` is the wrench the environment (operator, tool weight, part) applies at
  the TCP, force [N] then torque [Nm], in the TCP frame.

Wrench estimate (damped least squares). With ``r = g(q) - tau`` (= ``J^T W``) and the SVD
``J = U S V^T`` (``S = diag(s_1 >= ... >= s_6)``):

.. math:: \\hat W = (J J^T + \\lambda^2 I)^{-1} J r = U \\,\\mathrm{diag}\\Big(\\frac{s_i}{s_i^2+\\lambda^2}\\Big) V^T r

Choice of ``lambda`` (adaptive damping, Nakamura/Maciejewski style): with ``s_min`` the smallest
singular value, ``eps = sigma_damping_start`` (default 0.05) and ``lambda_max`` (default 0.025),

.. math:: \\lambda^2 = 0 \\;(s_{min} \\ge \\epsilon), \\qquad
          \\lambda^2 = \\lambda_{max}^2 \\,(1 - (s_{min}/\\epsilon)^2) \\;(s_{min} < \\epsilon).

Where the arm is well conditioned the estimate is the exact least-squares solution (round trip
to ~1e-12 relative, no damping bias), and it is continuous at ``s_min = eps``. A constant
``lambda`` cannot do both: its relative bias is about ``lambda^2 / s_min^2``, e.g. 4e-4 for
``lambda = 1e-3`` at ``s_min = 0.05``. Near a singularity the gain from torque residual to
wrench, ``s/(s^2 + lambda^2)``, is bounded by ``1 / (2 sqrt(a b))`` with
``a = 1 - lambda_max^2/eps^2``, ``b = lambda_max^2``: for the defaults ``2/(sqrt(3) eps)`` = 23.1
N per Nm, instead of ``1/s_min`` -> infinity. The estimate there is biased (the singular
direction is attenuated), which is why :meth:`RobotModel.conditioning` reports ``s_min`` for the
supervisor. Note that ``J`` mixes units ([m] rows and [1] rows), so ``s_min`` is in mixed units
too, as usual for this measure.

Per cycle the SVD is Eigen's two-sided Jacobi SVD (column-pivoting QR preconditioner, through
eigenpy, which ships with Pinocchio) of ``J^T``, an object preallocated per arm: about half the
cost of ``numpy.linalg.svd`` for a 6 x 7 matrix, where numpy's Python wrapper dominates. With
``J^T = V S U^T`` the undamped estimate is the least-squares solution of ``J^T W = r``
(``svd.solve``); the damped one uses ``U``, ``S``, ``V`` as above. Jacobi SVD computes small
singular values to high relative accuracy, so ``s_min`` near a singularity is meaningful.
An :class:`ArmModel` is not thread-safe (its Pinocchio data and SVD are reused).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import eigenpy
import numpy as np
import pinocchio as pin

from iiwa_comanip import resources
from iiwa_comanip.errors import ModelError, ModelInputError

__all__ = [
    "ArmSpec",
    "ArmEstimate",
    "Damping",
    "ArmModel",
    "RobotModel",
    "SHIPPED_ARMS",
    "Mount",
]

Mount = tuple[float, float, float, float, float, float]
"""Arm base placement ``(x, y, z, roll, pitch, yaw)`` [m, rad] in the base frame (URDF rpy)."""


@dataclass(frozen=True)
class ArmSpec:
    """One arm of a URDF.

    ``joint_names``: the arm's joints, base (A1) to tip; ``q``/``tau`` given to the model follow
    this order. ``tcp_frame``: the URDF link (or joint) whose frame is the TCP. ``hold_q``: the
    nominal holding pose [rad], or None.
    """

    joint_names: tuple[str, ...]
    tcp_frame: str
    hold_q: tuple[float, ...] | None = None


@dataclass(frozen=True)
class ArmEstimate:
    """What the controller needs from one arm per cycle.

    ``base_R_tcp``: (3, 3) TCP orientation in the base frame. ``tcp_wrench``: (6,) estimated
    ``[F [N]; T [Nm]]`` the environment applies at the TCP, in the TCP frame. ``sigma_min``:
    smallest singular value of the 6 x n TCP Jacobian (conditioning).
    """

    base_R_tcp: np.ndarray
    tcp_wrench: np.ndarray
    sigma_min: float
    #: (3,) TCP position in the base frame [m] (for the force layer's midpoint-torque option)
    base_p_tcp: np.ndarray | None = None


@dataclass(frozen=True)
class Damping:
    """Adaptive damping of the wrench estimate (see the module docstring).

    No damping while ``sigma_min >= sigma_damping_start``; below it ``lambda^2`` grows to
    ``lambda_max**2`` at ``sigma_min = 0``.
    """

    sigma_damping_start: float = 0.05
    lambda_max: float = 0.025

    def __post_init__(self) -> None:
        if not (self.sigma_damping_start > 0.0 and 0.0 < self.lambda_max <= self.sigma_damping_start):
            raise ModelError(
                f"Damping: need sigma_damping_start > 0 and 0 < lambda_max <= sigma_damping_start, "
                f"got {self.sigma_damping_start!r}, {self.lambda_max!r}")

    @property
    def max_gain(self) -> float:
        """Upper bound of ``|W| / |g - tau|`` over all configurations (mixed units, ~[N/Nm]).

        Below ``eps`` the gain ``s / (a s^2 + b)`` (``a = 1 - lambda_max^2/eps^2``,
        ``b = lambda_max^2``) peaks at ``s* = sqrt(b/a)`` with ``1/(2 sqrt(a b))`` if ``s* < eps``;
        above ``eps`` it is ``1/s <= 1/eps``.
        """
        eps = self.sigma_damping_start
        b = self.lambda_max ** 2
        a = 1.0 - b / (eps * eps)
        if a <= 0.0 or math.sqrt(b / a) >= eps:
            return 1.0 / eps
        return 1.0 / (2.0 * math.sqrt(a * b))


_ARM_JOINTS = tuple(f"joint_a{i}" for i in range(1, 8))

# Nominal holding pose of the shipped URDF with its default mounts (tools/gen_urdf.py
# --print-hold): TCPs at (0.75, +-0.50, 1.00) m in base_link, 1.00 m apart, tool z down,
# tool x backward (base_R_tcp = Ry(pi)). A3 = A5 = 0, elbow up.
_HOLD_A2, _HOLD_A4, _HOLD_A6, _HOLD_A1 = 0.291071, -1.272662, 1.577859, 0.507099

SHIPPED_ARMS: dict[str, ArmSpec] = {
    "left": ArmSpec(
        joint_names=tuple(f"left_{j}" for j in _ARM_JOINTS),
        tcp_frame="left_tcp",
        hold_q=(_HOLD_A1, _HOLD_A2, 0.0, _HOLD_A4, 0.0, _HOLD_A6, _HOLD_A1),
    ),
    "right": ArmSpec(
        joint_names=tuple(f"right_{j}" for j in _ARM_JOINTS),
        tcp_frame="right_tcp",
        hold_q=(-_HOLD_A1, _HOLD_A2, 0.0, _HOLD_A4, 0.0, _HOLD_A6, -_HOLD_A1),
    ),
}
"""Arms of the shipped ``urdf/comanip_robot.urdf``."""


def _se3_from_mount(mount: Sequence[float], arm: str) -> pin.SE3:
    if len(mount) != 6:
        raise ModelError(f"mount of arm {arm!r}: need 6 values (x, y, z, roll, pitch, yaw), got {len(mount)}")
    x, y, z, roll, pitch, yaw = (float(v) for v in mount)
    return pin.SE3(pin.rpy.rpyToMatrix(roll, pitch, yaw), np.array([x, y, z]))


class ArmModel:
    """One arm as a reduced n-DoF Pinocchio model; all per-cycle maths for that arm.

    Built by :meth:`RobotModel.from_urdf`; get it with :meth:`RobotModel.arm` to skip the arm
    name look-up in a hot loop. ``q`` and ``tau`` are the arm's n values in ``spec.joint_names``
    order. Not thread-safe: each arm owns one Pinocchio ``Data`` workspace, so two threads that
    both need the model (e.g. a simulator and the controller) each build their own RobotModel.
    """

    __slots__ = ("name", "spec", "nq", "damping", "_model", "_data", "_tcp_fid", "_perm", "_inv",
                 "_q_lower", "_q_upper", "_tau_max", "_hold_q", "_eps2", "_lmax2", "_q_buf", "_svd")

    def __init__(self, name: str, spec: ArmSpec, model: pin.Model, tcp_fid: int, perm: np.ndarray | None,
                 damping: Damping) -> None:
        self.name = name
        self.spec = spec
        self.nq = len(spec.joint_names)
        self.damping = damping
        self._model = model
        self._data = model.createData()
        self._tcp_fid = tcp_fid
        # perm[i] = index in the reduced model's q of the spec's joint i (None: identity)
        self._perm = perm
        self._inv = None if perm is None else np.argsort(perm)
        self._q_buf = np.zeros(self.nq)
        # SVD of J^T (n x 6), thin U and V, allocated once (see the module docstring)
        self._svd = eigenpy.ColPivHhJacobiSVD(
            self.nq, 6, int(eigenpy.DecompositionOptions.ComputeThinU) | int(eigenpy.DecompositionOptions.ComputeThinV))
        self._q_lower = self._to_spec(np.array(model.lowerPositionLimit, dtype=float))
        self._q_upper = self._to_spec(np.array(model.upperPositionLimit, dtype=float))
        self._tau_max = self._to_spec(np.array(model.effortLimit, dtype=float))
        self._eps2 = damping.sigma_damping_start ** 2
        self._lmax2 = damping.lambda_max ** 2
        self._hold_q: np.ndarray | None = None
        if spec.hold_q is not None:
            hq = np.asarray(spec.hold_q, dtype=float)
            if hq.shape != (self.nq,):
                raise ModelError(f"arm {name!r}: hold_q has {hq.size} values, the arm has {self.nq} joints")
            bad = np.nonzero((hq < self._q_lower) | (hq > self._q_upper))[0]
            if bad.size:
                j = int(bad[0])
                raise ModelError(
                    f"arm {name!r}: hold_q[{j}] = {hq[j]:.4f} rad outside the limits of {spec.joint_names[j]} "
                    f"[{self._q_lower[j]:.4f}, {self._q_upper[j]:.4f}]")
            self._hold_q = hq
            self._hold_q.setflags(write=False)

    # --- index maps ---------------------------------------------------------------------------
    def _to_spec(self, v_model: np.ndarray) -> np.ndarray:
        return v_model if self._perm is None else v_model[self._perm]

    def _vec(self, v: object, what: str) -> np.ndarray:
        """``v`` as a float64 (n,) array in the reduced model's order; checks the length."""
        a = np.asarray(v, dtype=np.float64)
        if a.shape != (self.nq,):
            raise ModelInputError(f"arm {self.name!r}: {what} must have {self.nq} values (A1..A{self.nq}), "
                                  f"got shape {a.shape}")
        if self._perm is None:
            return a
        out = np.empty(self.nq)
        out[self._perm] = a
        return out

    # --- kinematics ---------------------------------------------------------------------------
    def base_H_tcp(self, q: object) -> np.ndarray:
        """(4, 4) homogeneous transform of the TCP in the base frame."""
        qm = self._vec(q, "q")
        pin.forwardKinematics(self._model, self._data, qm)
        return pin.updateFramePlacement(self._model, self._data, self._tcp_fid).homogeneous

    def tcp_rotation(self, q: object) -> np.ndarray:
        """(3, 3) ``base_R_tcp``."""
        qm = self._vec(q, "q")
        pin.forwardKinematics(self._model, self._data, qm)
        return pin.updateFramePlacement(self._model, self._data, self._tcp_fid).rotation.copy()

    def tcp_jacobian(self, q: object) -> np.ndarray:
        """(6, n) TCP Jacobian in the TCP (LOCAL) frame, rows ``[v; w]``, columns in spec order."""
        qm = self._vec(q, "q")
        J = pin.computeFrameJacobian(self._model, self._data, qm, self._tcp_fid, pin.LOCAL)
        return J if self._perm is None else J[:, self._perm]

    def gravity_torques(self, q: object) -> np.ndarray:
        """(n,) ``g(q)`` [Nm]: joint torques holding the arm (without tool) at rest at ``q``."""
        qm = self._vec(q, "q")
        return self._to_spec(pin.computeGeneralizedGravity(self._model, self._data, qm).copy())

    def conditioning(self, q: object) -> float:
        """Smallest singular value of the 6 x n TCP Jacobian (0 at a singularity)."""
        qm = self._vec(q, "q")
        J = pin.computeFrameJacobian(self._model, self._data, qm, self._tcp_fid, pin.LOCAL)
        return self._sigma(J)[-1]

    # --- statics ------------------------------------------------------------------------------
    def joint_torques(self, q: object, tcp_wrench: object) -> np.ndarray:
        """(n,) ``tau = g(q) - J^T W`` [Nm] for the wrench ``W = [F; T]`` applied at the TCP (TCP frame)."""
        qm = self._vec(q, "q")
        w = np.asarray(tcp_wrench, dtype=np.float64)
        if w.shape != (6,):
            raise ModelInputError(f"arm {self.name!r}: tcp_wrench must have 6 values [F; T], got shape {w.shape}")
        g = pin.computeGeneralizedGravity(self._model, self._data, qm)
        J = pin.computeFrameJacobian(self._model, self._data, qm, self._tcp_fid, pin.LOCAL)
        return self._to_spec(g - J.T @ w)

    def compute(self, q: object, tau: object) -> ArmEstimate:
        """``base_R_tcp``, TCP wrench estimate and ``sigma_min`` in one pass (the per-cycle call).

        ``tau``: measured joint torques [Nm] (Pinocchio sign, DESIGN.md). Wrench by damped
        least squares, see the module docstring.
        """
        qm = self._vec(q, "q")
        taum = self._vec(tau, "tau")
        model, data = self._model, self._data
        fid = self._tcp_fid
        r = pin.computeGeneralizedGravity(model, data, qm) - taum  # = J^T W
        pin.computeJointJacobians(model, data, qm)  # forward kinematics + joint Jacobians
        placement = pin.updateFramePlacement(model, data, fid)
        base_R_tcp = placement.rotation.copy()
        J = pin.getFrameJacobian(model, data, fid, pin.LOCAL)
        wrench, s_min = self._solve(J, r)
        return ArmEstimate(base_R_tcp, wrench, s_min, placement.translation.copy())

    def estimate_tcp_wrench(self, q: object, tau: object) -> np.ndarray:
        """(6,) ``[F [N]; T [Nm]]`` the environment applies at the TCP, in the TCP frame."""
        qm = self._vec(q, "q")
        taum = self._vec(tau, "tau")
        r = pin.computeGeneralizedGravity(self._model, self._data, qm) - taum
        J = pin.computeFrameJacobian(self._model, self._data, qm, self._tcp_fid, pin.LOCAL)
        return self._solve(J, r)[0]

    def _sigma(self, J: np.ndarray) -> list[float]:
        """Singular values of ``J`` (descending), from the same SVD as :meth:`_solve`."""
        svd = self._svd
        svd.compute(J.T)
        return svd.singularValues().tolist()

    def _solve(self, J: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, float]:
        """Damped least squares ``(J J^T + lambda^2 I)^-1 J r`` via the SVD of ``J^T``; returns (W, s_min)."""
        svd = self._svd
        svd.compute(J.T)                         # J^T = V S U^T (Eigen: matrixU = V, matrixV = U)
        s = svd.singularValues()
        s_min = float(s[-1])
        if s_min * s_min >= self._eps2:          # no damping: least squares of J^T W = r
            return svd.solve(r), s_min
        lam2 = self._lmax2 * (1.0 - s_min * s_min / self._eps2)
        return svd.matrixV() @ (s / (s * s + lam2) * (svd.matrixU().T @ r)), s_min

    # --- limits and poses ---------------------------------------------------------------------
    def q_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) joint position limits [rad] from the URDF."""
        return self._q_lower.copy(), self._q_upper.copy()

    def tau_limits(self) -> np.ndarray:
        """(n,) maximum joint torques [Nm] (URDF ``effort``)."""
        return self._tau_max.copy()

    def hold_q(self) -> np.ndarray:
        """(n,) nominal holding pose [rad]."""
        if self._hold_q is None:
            raise ModelError(f"arm {self.name!r} has no hold_q (give ArmSpec.hold_q)")
        return self._hold_q.copy()


class RobotModel:
    """Pinocchio model of the robot's arms: per arm TCP pose, Jacobian, gravity and wrench estimate.

    Build with :meth:`from_urdf`. Every method takes the arm name first; :meth:`arm` returns the
    per-arm object with the same methods without it (for hot loops).
    """

    def __init__(self, arms: Mapping[str, ArmModel], urdf_path: Path) -> None:
        if not arms:
            raise ModelError(f"{urdf_path}: no arms")
        self._arms = dict(arms)
        self.urdf_path = urdf_path
        self.arm_names: tuple[str, ...] = tuple(self._arms)

    @classmethod
    def from_config(cls, robot: Any) -> RobotModel:
        """Build from the config's ``[robot]`` section (``urdf``, ``arms.<name>.joints/tcp_frame/mount``).

        The shipped holding poses are kept for arms that are the shipped ones (same URDF, same
        joints, no mount override); other arms get no ``hold_q``.
        """
        shipped_urdf = robot.urdf is None or Path(robot.urdf).resolve() == resources.urdf_path().resolve()
        arms: dict[str, ArmSpec] = {}
        for name, a in robot.arms.items():
            shipped = SHIPPED_ARMS.get(name)
            same = (shipped_urdf and shipped is not None and tuple(a.joints) == shipped.joint_names
                    and a.mount is None)
            arms[name] = ArmSpec(tuple(a.joints), a.tcp_frame,
                                 hold_q=shipped.hold_q if same and shipped is not None else None)
        mounts = {name: tuple(a.mount) for name, a in robot.arms.items() if a.mount is not None}
        return cls.from_urdf(robot.urdf, arms=arms, mounts=mounts or None)

    @classmethod
    def from_urdf(cls, path: str | Path | None = None, arms: Mapping[str, ArmSpec] | None = None,
                  mounts: Mapping[str, Sequence[float]] | None = None, *,
                  damping: Damping | None = None) -> RobotModel:
        """Load a URDF and build one reduced model per arm.

        ``path``: URDF file (None: the shipped ``urdf/comanip_robot.urdf``). ``arms``: arm name ->
        :class:`ArmSpec` (None: :data:`SHIPPED_ARMS`; requires the shipped URDF's joint names).
        ``mounts``: arm name -> ``(x, y, z, roll, pitch, yaw)`` [m, rad], the placement of the
        arm's base link (the parent link of its first joint) in the base frame; replaces the
        URDF's. The arm base must hang rigidly from the URDF root. ``damping``: see
        :class:`Damping`.
        """
        urdf = Path(path) if path is not None else resources.urdf_path()
        if not urdf.is_file():
            raise ModelError(f"{urdf}: URDF file not found")
        try:
            full = pin.buildModelFromUrdf(str(urdf))
        except (ValueError, RuntimeError) as exc:
            raise ModelError(f"{urdf}: cannot parse URDF: {exc}") from exc
        specs = dict(SHIPPED_ARMS if arms is None else arms)
        mounts = dict(mounts or {})
        for name in mounts:
            if name not in specs:
                raise ModelError(f"{urdf}: mounts names unknown arm {name!r}; arms: {sorted(specs)}")
        damping = damping or Damping()
        built = {name: _build_arm(urdf, full, name, spec, mounts.get(name), damping) for name, spec in specs.items()}
        return cls(built, urdf)

    # --- per-arm access -----------------------------------------------------------------------
    def arm(self, arm: str) -> ArmModel:
        """The :class:`ArmModel` of ``arm``; :class:`ModelError` naming it if unknown."""
        try:
            return self._arms[arm]
        except KeyError:
            raise ModelError(f"unknown arm {arm!r}; arms: {', '.join(self.arm_names)}") from None

    def compute(self, arm: str, q: object, tau: object) -> ArmEstimate:
        """``ArmEstimate(base_R_tcp, tcp_wrench, sigma_min)`` in one pass (per-cycle call)."""
        return self.arm(arm).compute(q, tau)

    def tcp_rotation(self, arm: str, q: object) -> np.ndarray:
        """(3, 3) ``base_R_tcp``."""
        return self.arm(arm).tcp_rotation(q)

    def base_H_tcp(self, arm: str, q: object) -> np.ndarray:
        """(4, 4) TCP pose in the base frame."""
        return self.arm(arm).base_H_tcp(q)

    def estimate_tcp_wrench(self, arm: str, q: object, tau: object) -> np.ndarray:
        """(6,) ``[F; T]`` at the TCP, TCP frame, from ``W = (J J^T + lambda^2 I)^-1 J (g(q) - tau)``."""
        return self.arm(arm).estimate_tcp_wrench(q, tau)

    def conditioning(self, arm: str, q: object) -> float:
        """Smallest singular value of the 6 x n TCP Jacobian."""
        return self.arm(arm).conditioning(q)

    def joint_torques(self, arm: str, q: object, tcp_wrench: object) -> np.ndarray:
        """(n,) ``g(q) - J^T W`` [Nm]."""
        return self.arm(arm).joint_torques(q, tcp_wrench)

    def gravity_torques(self, arm: str, q: object) -> np.ndarray:
        """(n,) ``g(q)`` [Nm]."""
        return self.arm(arm).gravity_torques(q)

    def tcp_jacobian(self, arm: str, q: object) -> np.ndarray:
        """(6, n) TCP Jacobian, LOCAL frame."""
        return self.arm(arm).tcp_jacobian(q)

    def q_limits(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) [rad]."""
        return self.arm(arm).q_limits()

    def tau_limits(self, arm: str) -> np.ndarray:
        """(n,) max joint torques [Nm]."""
        return self.arm(arm).tau_limits()

    def hold_q(self, arm: str) -> np.ndarray:
        """(n,) nominal holding pose [rad]."""
        return self.arm(arm).hold_q()


def _build_arm(urdf: Path, full: pin.Model, name: str, spec: ArmSpec, mount: Sequence[float] | None,
               damping: Damping) -> ArmModel:
    where = f"{urdf}: arm {name!r}"
    if len(spec.joint_names) == 0:
        raise ModelError(f"{where}: no joint names")
    if len(set(spec.joint_names)) != len(spec.joint_names):
        raise ModelError(f"{where}: repeated joint names {spec.joint_names}")
    keep: list[int] = []
    for jn in spec.joint_names:
        if not full.existJointName(jn):
            raise ModelError(f"{where}: joint {jn!r} not in the URDF")
        jid = full.getJointId(jn)
        if full.joints[jid].nq != 1 or full.joints[jid].nv != 1:
            raise ModelError(f"{where}: joint {jn!r} is not a 1-DoF revolute/prismatic joint")
        keep.append(jid)
    lock = [j for j in range(1, full.njoints) if j not in keep]
    model = pin.buildReducedModel(full, lock, pin.neutral(full)) if lock else full.copy()
    if not model.existFrame(spec.tcp_frame):
        raise ModelError(f"{where}: TCP frame {spec.tcp_frame!r} not in the URDF")
    tcp_fid = model.getFrameId(spec.tcp_frame)
    # the TCP must move with the arm: its parent joint is one of the arm's joints
    if model.frames[tcp_fid].parentJoint == 0:
        raise ModelError(f"{where}: TCP frame {spec.tcp_frame!r} does not move with the joints {spec.joint_names}")
    ids = [model.getJointId(jn) for jn in spec.joint_names]
    perm = np.array([model.idx_qs[j] for j in ids], dtype=int)
    perm_or_none = None if np.array_equal(perm, np.arange(len(ids))) else perm
    if mount is not None:
        _set_mount(model, ids, _se3_from_mount(mount, name), where)
    return ArmModel(name, spec, model, tcp_fid, perm_or_none, damping)


def _set_mount(model: pin.Model, ids: list[int], base_M_mount: pin.SE3, where: str) -> None:
    """Place the arm's base link at ``base_M_mount``: edit the placement of the root-most arm joint
    (and of the base link's frame and the fixed frames hanging from it)."""
    roots = [j for j in ids if model.parents[j] == 0]
    if len(roots) != 1:
        raise ModelError(f"{where}: mount override needs exactly one arm joint hanging from the fixed base, "
                         f"found {len(roots)}")
    jid = roots[0]
    jf = model.getFrameId(model.names[jid], pin.FrameType.JOINT)
    base_fid = model.frames[jf].parentFrame
    old = model.frames[base_fid].placement
    if model.frames[base_fid].parentJoint != 0:
        raise ModelError(f"{where}: the arm base link {model.frames[base_fid].name!r} is not fixed to the root")
    delta = base_M_mount * old.inverse()
    model.jointPlacements[jid] = delta * model.jointPlacements[jid]
    # fixed frames on the base link (and below it, still on the root joint) move with it
    for fid in range(model.nframes):
        f = model.frames[fid]
        if f.parentJoint != 0 or fid == 0:
            continue
        # walk up the frame tree; bounded, since buildReducedModel leaves the frames of locked
        # joints pointing at themselves (Pinocchio 4.1)
        k = fid
        for _ in range(model.nframes):
            if k in (0, base_fid):
                break
            parent = model.frames[k].parentFrame
            if parent == k:
                break
            k = parent
        if k == base_fid:
            f.placement = delta * f.placement
            model.frames[fid] = f

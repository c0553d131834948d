"""Simulated arms: two iiwa holding a rigid part, joint torques from the operator's wrench.

The arms hold still at their holding pose (the platform moves, the arms do not). What they
carry over the arm link each cycle is exactly what the real arms send: ``q`` (7,) and the
measured joint torques ``tau`` (7,), with the sign of ``docs/design.md``::

    tau = g(q) − J(q)ᵀ W_tcp + noise + bias                         (model.joint_torques)

``W_tcp = [F; T]`` being the wrench the environment applies at the TCP, in the TCP frame.

What acts on each TCP
---------------------
* its own tool's weight (``ToolParams``: mass, CoM in the TCP frame) -- exactly what the force
  layer removes (eq. 1-4): ``F = m·tcp_R_base·G``, ``T = r × F``;
* its share of the wrench on the part: the operator's wrench at the grip point plus the
  part's weight at its centre.

Sharing the part's wrench (statically indeterminate)
-----------------------------------------------------
The part is rigid and held at the two TCPs ``p_i``; the sharing follows the grasp stiffness, as
for any redundant support: the part moves by a small twist ``δ = (δp, δθ)`` about its centre
``c``, each grasp answers like a spring with translational stiffness ``k`` and rotational
stiffness ``k·ρ`` (``ρ = rot_stiffness_ratio_m2``)::

    f_i = k (δp + δθ × r_i),  τ_i = k ρ δθ,   r_i = p_i − c
    Σ f_i = F,  Σ (r_i × f_i + τ_i) = M           (equilibrium about c)

This is the weighted minimum-norm split (minimum grasp energy). For two equal grasps a force
is halved; a moment about z is carried ``2ρ/(2ρ + Σ|r_i|²)`` by the TCP torques and the rest by
a couple of opposite forces (ρ = 0.1 m², TCPs 1 m apart: 29 % / 71 %).

The part's weight
-----------------
The part (``PartParams.mass_kg``) hangs from the two grasps, shared by the same rule (half each,
as its CoM is the centre). The controller knows only the tools, so the part's weight stays in its
estimate -- but only as ``f_z`` and tilting torques ``t_x``, ``t_y``: a vertical force has no
planar component and no moment about z, so it creates no platform motion (eq. 8-10 use
``f_x``, ``f_y``, ``t_z`` only). Set ``mass_kg = 0`` to leave it out.

Noise: white Gaussian ``torque_noise_nm`` per joint and sample, plus a constant per-joint bias
drawn once (``torque_bias_nm`` std), from the given generator.

The map from the wrench on the part to ``tau`` is affine and the arms do not move, so it is
built once (``g``, ``Jᵀ``, the split) and a cycle is one (7×6) product per arm; the result equals
``model.joint_torques(arm, q_hold, W_tcp)`` (tested).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

from iiwa_comanip.errors import ConfigError

if TYPE_CHECKING:
    from iiwa_comanip.layers.force import ToolParams
    from iiwa_comanip.model import RobotModel

__all__ = ["PartParams", "SimulatedArms", "GRAVITY_M_S2"]

GRAVITY_M_S2 = 9.81


@dataclass(frozen=True)
class PartParams:
    """The rigid part held by the two TCPs.

    ``length_m`` along the line through the TCPs, centred between them; ``mass_kg`` [kg];
    ``grip``: where the operator holds it -- ``"centre"`` (both hands on the middle of the part,
    the default), ``"first_end"`` / ``"last_end"`` (the end beyond the first / last arm of
    ``model.arm_names``) or an (x, y, z) point in the base frame [m];
    ``rot_stiffness_ratio_m2`` ρ of the sharing rule (module docstring).
    """

    length_m: float = 2.0
    mass_kg: float = 4.0
    grip: str | tuple[float, float, float] = "centre"
    rot_stiffness_ratio_m2: float = 0.1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.length_m) and self.length_m > 0):
            raise ConfigError("<PartParams>", "length_m", self.length_m, "> 0 [m]")
        if not (math.isfinite(self.mass_kg) and self.mass_kg >= 0):
            raise ConfigError("<PartParams>", "mass_kg", self.mass_kg, ">= 0 [kg]")
        if not (math.isfinite(self.rot_stiffness_ratio_m2) and self.rot_stiffness_ratio_m2 > 0):
            raise ConfigError("<PartParams>", "rot_stiffness_ratio_m2", self.rot_stiffness_ratio_m2, "> 0 [m^2]")
        if isinstance(self.grip, str) and self.grip not in ("centre", "first_end", "last_end"):
            raise ConfigError("<PartParams>", "grip", self.grip, "centre, first_end, last_end or (x, y, z)")


def _skew(r: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


class SimulatedArms:
    """The two arms holding the part (see the module docstring).

    Args:
        model: a :class:`iiwa_comanip.model.RobotModel` (``arm_names``, ``hold_q``, ``base_H_tcp``,
            ``joint_torques``).
        tools: ToolParams per arm (``mass_kg``, ``com_m`` in the TCP frame); a missing arm = no tool.
        part: the part; default 2 m, 4 kg, held in the middle.
        torque_noise_nm: std of the white torque noise per joint [N·m].
        torque_bias_nm: std of the constant per-joint bias, drawn once [N·m].
        rng: the generator for noise and bias (required if either is > 0).
        q_by_arm: holding poses; default ``model.hold_q(arm)``.
    """

    def __init__(self, model: RobotModel, tools: Mapping[str, ToolParams] | None = None,
                 part: PartParams | None = None, *,
                 torque_noise_nm: float = 0.0, torque_bias_nm: float = 0.0,
                 rng: np.random.Generator | None = None,
                 q_by_arm: Mapping[str, Sequence[float]] | None = None,
                 gravity_m_s2: float = GRAVITY_M_S2) -> None:
        self.model = model
        self.part = part or PartParams()
        self.arm_names: tuple[str, ...] = tuple(model.arm_names)
        if len(self.arm_names) < 2:
            raise ConfigError("<SimulatedArms>", "model.arm_names", self.arm_names, "two arms holding the part")
        if (torque_noise_nm > 0 or torque_bias_nm > 0) and rng is None:
            raise ConfigError("<SimulatedArms>", "rng", None, "a numpy Generator when noise or bias > 0")
        if torque_noise_nm < 0 or torque_bias_nm < 0:
            raise ConfigError("<SimulatedArms>", "torque_noise_nm/torque_bias_nm",
                              (torque_noise_nm, torque_bias_nm), ">= 0 [N·m]")
        self._rng = rng
        self.torque_noise_nm = float(torque_noise_nm)
        tools = dict(tools or {})
        G = np.array((0.0, 0.0, -float(gravity_m_s2)))
        self._G = G
        self.q: dict[str, np.ndarray] = {}
        p = {}
        R = {}
        for arm in self.arm_names:
            q = np.array(q_by_arm[arm] if q_by_arm else model.hold_q(arm), dtype=float)
            self.q[arm] = q
            H = np.asarray(model.base_H_tcp(arm, q), dtype=float)
            p[arm], R[arm] = H[:3, 3].copy(), H[:3, :3].copy()
        self.base_p_tcp = p
        self.base_R_tcp = R
        pts = np.array([p[a] for a in self.arm_names])
        self.part_centre = pts.mean(axis=0)
        axis = pts[-1] - pts[0]
        axis /= np.linalg.norm(axis)
        self.part_axis = axis
        g = self.part.grip
        if g == "centre":
            grip = self.part_centre.copy()
        elif g == "first_end":
            grip = self.part_centre - 0.5 * self.part.length_m * axis
        elif g == "last_end":
            grip = self.part_centre + 0.5 * self.part.length_m * axis
        else:
            grip = np.array(g, dtype=float)
        self.grip_point = grip
        #: grip point minus part centre (x, y) in the base frame [m], for NominalOperator(grip_offset_m=...)
        self.grip_offset_m = (float(grip[0] - self.part_centre[0]), float(grip[1] - self.part_centre[1]))

        # --- sharing: wrench about the centre (6, base frame) -> per-arm TCP wrench (base frame)
        rho = self.part.rot_stiffness_ratio_m2
        K = np.zeros((6, 6))
        per_arm_T = {}
        for arm in self.arm_names:
            r = p[arm] - self.part_centre
            S = _skew(r)
            # grasp wrench per unit stiffness as a function of delta = (dp, dth)
            T = np.zeros((6, 6))
            T[:3, :3] = np.eye(3)
            T[:3, 3:] = -S                 # dth x r = -r x dth
            T[3:, 3:] = rho * np.eye(3)
            per_arm_T[arm] = T
            # equilibrium rows: [f; r x f + tau]
            E = np.zeros((6, 6))
            E[:3, :3] = np.eye(3)
            E[3:, :3] = S
            E[3:, 3:] = np.eye(3)
            K += E @ T
        K_inv = np.linalg.inv(K)
        # --- tau affine maps
        self._tau0: dict[str, np.ndarray] = {}
        self._tau_of_part: dict[str, np.ndarray] = {}
        self._share: dict[str, np.ndarray] = {}
        self._tool_w: dict[str, np.ndarray] = {}
        part_weight = np.concatenate((self.part.mass_kg * G, np.zeros(3)))
        for arm in self.arm_names:
            q = self.q[arm]
            g0 = np.asarray(model.joint_torques(arm, q, np.zeros(6)), dtype=float)
            A = np.column_stack([np.asarray(model.joint_torques(arm, q, e), dtype=float) - g0
                                 for e in np.eye(6)])                       # = -J^T
            Rt = R[arm].T
            to_tcp = np.zeros((6, 6))
            to_tcp[:3, :3] = Rt
            to_tcp[3:, 3:] = Rt
            share = to_tcp @ per_arm_T[arm] @ K_inv                         # centre wrench -> TCP wrench
            self._share[arm] = share
            tool = tools.get(arm)
            if tool is not None:
                f = float(tool.mass_kg) * (Rt @ G)
                w_tool = np.concatenate((f, np.cross(np.asarray(tool.com_m, dtype=float), f)))
            else:
                w_tool = np.zeros(6)
            self._tool_w[arm] = w_tool
            self._tau0[arm] = g0 + A @ (w_tool + share @ part_weight)
            self._tau_of_part[arm] = A @ share
        self.bias: dict[str, np.ndarray] = {
            a: (rng.normal(0.0, torque_bias_nm, len(self.q[a])) if torque_bias_nm > 0 and rng is not None
                else np.zeros(len(self.q[a])))
            for a in self.arm_names}
        self._r_grip = self.grip_point - self.part_centre
        self._w_c = np.zeros(6)

    # -------------------------------------------------------------------------------
    def centre_wrench(self, operator_wrench: Sequence[float]) -> np.ndarray:
        """(6,) the operator's wrench moved to the part centre, base frame ``[F; M]``.

        ``operator_wrench``: ``(fx, fy, tz)`` or ``(fx, fy, fz, tx, ty, tz)`` at the grip point, base frame.
        """
        w = self._w_c
        if len(operator_wrench) == 3:
            fx, fy, tz = operator_wrench
            w[:] = (fx, fy, 0.0, 0.0, 0.0, tz)
        else:
            w[:] = operator_wrench
        w[3:] += np.cross(self._r_grip, w[:3])
        return w.copy()

    def tcp_wrenches(self, operator_wrench: Sequence[float]) -> dict[str, np.ndarray]:
        """Noise-free ``W_tcp`` (6,) per arm, TCP frame: tool weight + share of (operator + part weight)."""
        w_c = self.centre_wrench(operator_wrench)
        w_c[:3] += self.part.mass_kg * self._G
        return {a: self._tool_w[a] + self._share[a] @ w_c for a in self.arm_names}

    def sample(self, operator_wrench: Sequence[float]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """What the arm link carries this cycle: per arm ``(q (7,), tau (7,))`` [rad, N·m]."""
        return {a: (q, tau) for a, (q, tau, _d) in self.sample_with_disturbance(operator_wrench).items()}

    def sample_with_disturbance(self, operator_wrench: Sequence[float]
                                ) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """:meth:`sample` with each arm's disturbance (7,) [N·m], the bias + noise part of ``tau``:
        ``tau = g(q) - J^T W_tcp + disturbance`` (the FRI robot emulator forms KUKA's external torque)."""
        w_c = self.centre_wrench(operator_wrench)
        out = {}
        for arm in self.arm_names:
            tau = self._tau0[arm] + self._tau_of_part[arm] @ w_c + self.bias[arm]   # the order of sample() since
            disturbance = self.bias[arm]                                            # round 1: same bits
            if self.torque_noise_nm > 0.0 and self._rng is not None:    # rng required with noise (__init__)
                noise = self._rng.normal(0.0, self.torque_noise_nm, tau.shape[0])
                tau = tau + noise
                disturbance = disturbance + noise
            out[arm] = (self.q[arm].copy(), tau, disturbance)
        return out

    def tool_wrench(self, arm: str) -> np.ndarray:
        """(6,) the weight of ``arm``'s tool at the TCP, TCP frame ``[F; T]`` (zeros without a tool)."""
        return self._tool_w[arm].copy()

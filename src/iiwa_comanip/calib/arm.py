r"""Arm calibration: the arm's own gravity model from its joint torques in static poses.

The wrench estimate rests on ``tau = g(q) − Jᵀ W``: an error in the arm's gravity torques
``g(q)`` is read as a push at the TCP. CAD inertials leave newtons of such error, and every arm
differs (cables, fittings, sensor offsets), so this module identifies ``g`` on the robot.

Model (linear in the parameters)
--------------------------------
At rest, with the tool removed or its calibrated weight ``W_tool`` held fixed,

.. math::
    \tau + J^T W_{tool} = Y(q)\,\varphi + b + e = Y_b(q)\,\beta + b + e

``Y(q)`` (n × 4n) is Pinocchio's joint torque regressor at zero velocity and acceleration
(:meth:`iiwa_comanip.model.ArmModel.gravity_regressor`), ``φ`` the links' masses and first
moments ``m_i c_i`` (:mod:`iiwa_comanip.arm_params`), ``b`` a constant offset per joint sensor,
``e`` the noise. Only the *base parameters* ``β = P φ`` are identifiable.

Base parameters (:func:`base_structure`)
----------------------------------------
The regressor of many random poses over the whole joint range is stacked (together with the
offsets' constant columns); columns are taken in a fixed preference order (the first moments
link 1 → n, x, y, z, then the masses) when they are not in the span of those already taken
(relative residual above ``tol``): the *base columns*. Every other column is a combination of
them, ``Y_d = Y_b K`` (least squares, exact to rounding), so ``Y φ = Y_b (φ_b + K φ_d)``:
``β = φ_b + K φ_d``, ``P = [I K]`` (column-permuted). For an upright 7-axis arm ``p = 12``: two
first moments per link from link 2 on, each with the masses and moments of the links beyond it
that it carries (e.g. ``link2.mz + (m_3 + ... + m_7)·d``). This is the numerical form of the
classical grouping; it depends on the kinematics and on the mount's orientation only.

Pose plan (:func:`plan_arm_poses`)
----------------------------------
The shared planner (:mod:`iiwa_comanip.calib.plan`: clearance rules, seeded candidates, greedy
D-optimality, exchanges, nearest-neighbour order) with the regressor ``A(q) = [Y_b(q) | I]``
(offsets as explicit unknowns) and the exchange criterion ``trace(W C)`` with
``W = mean over reachable poses of Ãᵀ Ã``, ``Ã = ((Jᵀ)⁺)_F A``: the expected squared error of the
TCP *force* the identified model will show at rest at a random reachable pose (I-optimality for
what the force layer uses).

Estimation (:func:`estimate_arm`)
---------------------------------
Each pose's settle-window mean and measured standard error (:mod:`iiwa_comanip.calib.samples`,
stillness and outlier rejection as for the tool), stacked over poses × joints, weighted least
squares (:func:`iiwa_comanip.calib.wls.solve_wls`) for ``(β, b)``, covariance scaled by
``max(1, χ²_ν)``. The condition report: condition number of the column-scaled whitened
regressor, rank, ``χ²_ν``, residual RMS, the base parameters' relative standard deviations and
the predicted TCP-force standard deviation over reachable poses (from the covariance, not from a
truth). A rank below ``p + n`` (poses that do not determine some combination) refuses the file.

What it cannot see: joint friction and hysteresis at rest (a static torque depends on how the
arm came to the pose) show as ``χ²_ν ≫ 1`` and larger standard deviations, not as bias the
model could remove; the offsets drift with temperature (recalibrate after warm-up).
"""

from __future__ import annotations

import datetime as _dt
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from iiwa_comanip.arm_params import ArmParams, BaseParam, grouping, param_names
from iiwa_comanip.calib.plan import (PlanLimits, candidate_poses, exchange_a_optimal, greedy_d_optimal,
                                     information, visiting_order)
from iiwa_comanip.calib.samples import PoseMeasurement
from iiwa_comanip.calib.wls import WlsSolution, solve_wls
from iiwa_comanip.errors import CalibrationError, ModelError

if TYPE_CHECKING:
    from iiwa_comanip.model import RobotModel, ToolLoad

__all__ = ["BaseStructure", "base_structure", "ArmPlan", "plan_arm_poses", "ArmIdentification", "estimate_arm",
           "tool_torques", "reachable_poses", "residual_wrenches", "perturbed_parameters", "CHECK_POSES_Q"]

#: joint angles [rad] of the file's check poses (arbitrary, away from singularities) besides the holding pose
CHECK_POSES_Q = ((0.4, 0.7, -0.3, -1.1, 0.5, 0.9, 0.2), (-0.6, -0.4, 0.8, 1.3, -0.7, -1.0, -0.4))


# ------------------------------------------------------------------------------------ base parameters
@dataclass(frozen=True)
class BaseStructure:
    """The identifiable combinations of one arm's gravity parameters (module docstring).

    ``columns``: indices into ``φ`` of the base columns (p,); ``P`` (p, 4n) with ``β = P φ``;
    ``names`` (p,): the leading parameter of each combination (``link<i>.<kind>``).
    """

    n: int
    columns: tuple[int, ...]
    P: np.ndarray
    names: tuple[str, ...]

    @property
    def p(self) -> int:
        return len(self.columns)

    def regressor(self, model: RobotModel, arm: str, q: npt.ArrayLike) -> np.ndarray:
        """(n, p) ``Y_b(q)``: ``g(q) = Y_b(q) β + b``."""
        return np.asarray(model.arm(arm).gravity_regressor(q), dtype=float)[:, list(self.columns)]

    def beta(self, phi: npt.ArrayLike) -> np.ndarray:
        """(p,) ``β = P φ``."""
        return self.P @ np.asarray(phi, dtype=float)

    def combinations(self, tol: float = 1e-12) -> list[dict[str, float]]:
        """Per base parameter the non-zero coefficients of its row of ``P``, by parameter name."""
        names = param_names(self.n)
        return [{names[j]: float(row[j]) for j in range(row.size) if abs(row[j]) > tol} for row in self.P]


def _preference(n: int) -> list[int]:
    """First moments link 1..n (x, y, z), then the masses: the order base columns are taken in."""
    moments = [4 * i + k for i in range(n) for k in (1, 2, 3)]
    return moments + [4 * i for i in range(n)]


def base_structure(model: RobotModel, arm: str, *, n_poses: int = 120, seed: int = 20240518,
                   tol: float = 1e-8) -> BaseStructure:
    """The base parameters of ``arm`` (module docstring); deterministic for a given model."""
    a = model.arm(arm)
    n = a.nq
    lo, hi = a.q_limits()
    rng = np.random.default_rng(seed)
    Y = np.vstack([a.gravity_regressor(q) for q in rng.uniform(lo, hi, (n_poses, n))])
    const = np.tile(np.eye(n), (n_poses, 1))
    scale = max(float(np.abs(Y).max()), 1e-12)
    basis = [c / np.linalg.norm(c) for c in const.T]         # orthonormal already (disjoint rows)
    Q = np.array(basis).T
    chosen: list[int] = []
    for j in _preference(n):
        c = Y[:, j]
        nc = np.linalg.norm(c)
        if nc <= tol * scale:
            continue
        r = c - Q @ (Q.T @ c)
        r = r - Q @ (Q.T @ r)                                  # re-orthogonalise
        if np.linalg.norm(r) > tol * nc * 1e3 and np.linalg.norm(r) > tol * scale:
            chosen.append(j)
            Q = np.column_stack([Q, r / np.linalg.norm(r)])
    if not chosen:
        raise CalibrationError(f"arm {arm!r}: gravity does not act on any joint (is the model's gravity zero?)")
    P, fit, offset_part = grouping(Y, n, chosen)
    if fit > 1e-9:
        raise CalibrationError(f"arm {arm!r}: base parameters not exact (relative fit {fit:.2e})")
    if offset_part > 1e-9 * max(1.0, float(np.max(np.abs(P)))):
        raise CalibrationError(f"arm {arm!r}: a gravity parameter acts like a constant torque (offset); "
                               "this mount cannot separate it from the sensor offsets")
    names = param_names(n)
    return BaseStructure(n=n, columns=tuple(chosen), P=P, names=tuple(names[j] for j in chosen))


# ------------------------------------------------------------------------------------ tool and residuals
def tool_torques(model: RobotModel, arm: str, q: npt.ArrayLike, tool: ToolLoad | None) -> np.ndarray:
    """(n,) the joint torques the tool's weight adds at rest at ``q`` (``−Jᵀ W_tool``); zeros for no tool."""
    if tool is None or float(tool.mass_kg) == 0.0:
        return np.zeros(model.arm(arm).nq)
    return np.asarray(model.gravity_torques(arm, q, tool), dtype=float) - np.asarray(model.gravity_torques(arm, q))


def reachable_poses(model: RobotModel, arm: str, n: int, *, seed: int, limits: PlanLimits | None = None,
                    exclude: Sequence[npt.ArrayLike] | np.ndarray = (),
                    min_distance_rad: float = math.radians(5.0)) -> np.ndarray:
    """(n, nq) random poses passing the plan's clearance rules, each farther than ``min_distance_rad``
    (max over joints) from every pose of ``exclude`` (e.g. the calibration's)."""
    limits = limits or PlanLimits()
    rng = np.random.default_rng(seed)
    ex = np.array([np.asarray(q, dtype=float) for q in exclude]).reshape(-1, model.arm(arm).nq)
    out: list[np.ndarray] = []
    for _ in range(50):
        qs, _ = candidate_poses(model, arm, n, rng, limits, lambda q: np.zeros((1, 1)), min_candidates=1)
        for q in qs:
            if ex.size and float(np.min(np.max(np.abs(ex - q), axis=1))) <= min_distance_rad:
                continue
            out.append(q)
            if len(out) == n:
                return np.array(out)
    raise CalibrationError(f"arm {arm!r}: only {len(out)} reachable poses away from the calibration's")


def residual_wrenches(model: RobotModel, arm: str, qs: Sequence[npt.ArrayLike] | np.ndarray,
                      taus: Sequence[npt.ArrayLike] | np.ndarray,
                      tool: ToolLoad | None = None) -> np.ndarray:
    """(k, 6) the wrench ``model`` estimates at rest with nobody touching, after removing the tool's
    weight (``tool``: mass_kg, com_m), TCP frame [N, Nm]: the residual the daemon shows when idle."""
    from iiwa_comanip.calib.sources import tool_wrench

    out = []
    for q, tau in zip(qs, taus):
        w = np.asarray(model.estimate_tcp_wrench(arm, q, tau), dtype=float)
        if tool is not None and float(tool.mass_kg) != 0.0:
            w = w - tool_wrench(model.tcp_rotation(arm, q), float(tool.mass_kg), tool.com_m)
        out.append(w)
    return np.array(out)


def perturbed_parameters(model: RobotModel, arm: str, rng: np.random.Generator, *, mass_error: float = 0.2,
                         com_error_m: float = 0.03) -> np.ndarray:
    """(4n,) ``φ`` of a simulated arm: each link's mass times ``1 + U(−mass_error, mass_error)``, each
    CoM coordinate plus ``U(−com_error_m, com_error_m)`` [m], from the model's ``φ``."""
    phi = np.asarray(model.arm(arm).gravity_parameters(), dtype=float).reshape(-1, 4)
    mass = phi[:, 0]
    com = phi[:, 1:] / mass[:, None]
    m2 = mass * (1.0 + rng.uniform(-mass_error, mass_error, mass.size))
    c2 = com + rng.uniform(-com_error_m, com_error_m, com.shape)
    return np.column_stack([m2, m2[:, None] * c2]).ravel()


# ------------------------------------------------------------------------------------ pose plan
@dataclass(frozen=True)
class ArmPlan:
    """Planned static poses for the arm calibration: ``q`` (k, n) [rad] in visiting order;
    ``regressors`` (k, n, p + n) ``[Y_b | I]``; ``force_std_n``: predicted RMS TCP-force error at
    reachable poses per unit torque noise of a pose mean [N per Nm]."""

    arm: str
    q: np.ndarray
    regressors: np.ndarray
    force_std_n: float

    def __len__(self) -> int:
        return int(self.q.shape[0])


def _force_weight(model: RobotModel, arm: str, structure: BaseStructure, qs: np.ndarray) -> np.ndarray:
    """``W`` = mean ``Ãᵀ Ã`` over ``qs`` with ``Ã = ((Jᵀ)⁺)_F [Y_b | I]`` (module docstring)."""
    n, p = structure.n, structure.p
    W = np.zeros((p + n, p + n))
    for q in qs:
        J = np.asarray(model.tcp_jacobian(arm, q), dtype=float)
        F = np.linalg.pinv(J.T)[:3]
        At = F @ np.hstack([structure.regressor(model, arm, q), np.eye(n)])
        W += At.T @ At
    return W / len(qs)


def plan_arm_poses(model: RobotModel, arm: str, structure: BaseStructure, n_poses: int = 30, *, seed: int = 0,
                   limits: PlanLimits | None = None, n_candidates: int = 1500, n_eval: int = 150) -> ArmPlan:
    """A plan of ``n_poses`` static poses (module docstring); deterministic for a ``seed``."""
    need = math.ceil((structure.p + structure.n) / structure.n) + 1
    if n_poses < need:
        raise CalibrationError(f"calibrate-arm: {n_poses} poses cannot determine {structure.p} base parameters "
                               f"and {structure.n} offsets: at least {need} are needed (30 recommended)")
    limits = limits or PlanLimits()
    rng = np.random.default_rng(seed)
    n = structure.n

    def reg(q: np.ndarray) -> np.ndarray:
        return np.hstack([structure.regressor(model, arm, q), np.eye(n)])

    qs, As = candidate_poses(model, arm, n_candidates, rng, limits, reg, min_candidates=n_poses)
    W = _force_weight(model, arm, structure, qs[rng.choice(len(qs), min(n_eval, len(qs)), replace=False)])
    picked = greedy_d_optimal(As, min(n_poses, len(qs)), offsets=False)
    picked = exchange_a_optimal(As, picked, False, W)
    q_sel, A_sel = qs[picked], As[picked]
    order = visiting_order(model, arm, q_sel)
    q_sel, A_sel = q_sel[order], A_sel[order]
    M = information(A_sel, offsets=False)
    try:
        crit = float(np.einsum("ij,ji->", W, np.linalg.inv(M)))
    except np.linalg.LinAlgError:
        crit = math.inf
    return ArmPlan(arm, q_sel, A_sel, math.sqrt(crit) if crit >= 0 else math.inf)


# ------------------------------------------------------------------------------------ estimate
@dataclass(frozen=True)
class ArmIdentification:
    """Result of :func:`estimate_arm`: ``beta`` (p,) and ``offsets_nm`` (n,) with standard deviations,
    ``cov`` (p + n, p + n) of ``(β, b)`` as reported; ``solution`` the least-squares details;
    ``force_std_n``: predicted standard deviation of the TCP force at rest over reachable poses from
    ``cov`` (RMS over ``eval_q``) [N]; ``warnings``: text for the user."""

    structure: BaseStructure
    beta: np.ndarray
    beta_std: np.ndarray
    offsets_nm: np.ndarray
    offsets_std_nm: np.ndarray
    cov: np.ndarray
    solution: WlsSolution
    n_poses: int
    force_std_n: float
    identifiable: bool
    warnings: tuple[str, ...] = field(default=())

    def condition(self) -> dict[str, Any]:
        """The condition report written into the file's ``[condition]`` table."""
        sol = self.solution
        worst = int(np.argmax(self.beta_std))
        return {
            "n_poses": self.n_poses,
            "unknowns": int(self.structure.p + self.structure.n),
            "rank": int(sol.rank),
            "condition_number": float(sol.condition_number),
            "chi2_reduced": float(sol.chi2_reduced),
            "residual_rms_nm": float(sol.residual_rms),
            "predicted_force_std_n": float(self.force_std_n),
            "worst_determined": self.structure.names[worst],
            "worst_std_kg_m": float(self.beta_std[worst]),
            "smallest_singular_values": [float(v) for v in sol.singular_values[-3:]],
        }

    def summary(self) -> str:
        """Multi-line text: parameters with their uncertainty, offsets and the condition report."""
        lines = [f"{self.structure.p} base parameters (value +- std) [kg*m]:"]
        for name, comb, v, s in zip(self.structure.names, self.structure.combinations(), self.beta, self.beta_std):
            others = len(comb) - 1
            lines.append(f"  {name:9s}{' +' + str(others) + ' terms' if others else '':10s} {v:+.5f} +- {s:.5f}")
        lines.append("joint torque offsets = [" + ", ".join(f"{v:+.3f}" for v in self.offsets_nm) + "] Nm  (std ["
                     + ", ".join(f"{v:.3f}" for v in self.offsets_std_nm) + "])")
        c = self.condition()
        lines.append(f"poses = {c['n_poses']}, rank {c['rank']}/{c['unknowns']}, condition number "
                     f"{c['condition_number']:.1f}, chi2/dof {c['chi2_reduced']:.2f}, residual RMS "
                     f"{c['residual_rms_nm']:.4f} Nm, predicted TCP-force std {c['predicted_force_std_n']:.3f} N")
        lines += [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)

    def predict(self, model: RobotModel, arm: str, q: npt.ArrayLike) -> np.ndarray:
        """(n,) ``Y_b(q) β + b``: the identified torques at rest at ``q`` (nothing at the TCP) [Nm]."""
        return self.structure.regressor(model, arm, q) @ self.beta + self.offsets_nm

    def to_params(self, model: RobotModel, arm: str, *, tool: str = "none", source: str = "",
                  date: _dt.date | None = None) -> ArmParams:
        """The :class:`~iiwa_comanip.arm_params.ArmParams` to write (check poses: the holding pose and
        :data:`CHECK_POSES_Q`, clipped to the joint limits)."""
        a = model.arm(arm)
        lo, hi = a.q_limits()
        checks: list[np.ndarray] = []
        try:
            checks.append(np.asarray(a.hold_q(), dtype=float))
        except ModelError:  # a model without a holding pose: only the fixed ones
            pass
        for q in CHECK_POSES_Q:
            if len(q) == a.nq:
                checks.append(np.clip(np.asarray(q), lo, hi))
        if not checks:
            checks.append(np.clip(np.full(a.nq, 0.3), lo, hi))
        base = tuple(BaseParam(name, float(v), float(s), comb) for name, v, s, comb in
                     zip(self.structure.names, self.beta, self.beta_std, self.structure.combinations()))
        return ArmParams(arm=arm, joints=tuple(a.spec.joint_names), base=base,
                         offsets_nm=tuple(float(v) for v in self.offsets_nm),
                         offsets_std_nm=tuple(float(v) for v in self.offsets_std_nm),
                         covariance=self.cov.copy(),
                         check_q_rad=tuple(tuple(float(v) for v in q) for q in checks),
                         check_tau_nm=tuple(tuple(float(v) for v in self.predict(model, arm, q)) for q in checks),
                         condition=self.condition(), tool=tool, source=source,
                         date=(date or _dt.date.today()).isoformat())


def estimate_arm(model: RobotModel, arm: str, structure: BaseStructure, measurements: Sequence[PoseMeasurement], *,
                 tool: ToolLoad | None = None, rank_tol: float = 1e-8, max_condition: float = 1000.0,
                 sigma_floor_nm: float = 1e-4, eval_q: np.ndarray | None = None) -> ArmIdentification:
    """Weighted least squares for ``(β, b)`` from the poses (module docstring).

    ``tool``: the tool's calibrated load (``mass_kg``, ``com_m``), held fixed (None: removed).
    ``eval_q``: poses for the predicted TCP-force standard deviation (default: 100 reachable poses).
    """
    k = len(measurements)
    n, p = structure.n, structure.p
    if k == 0:
        raise CalibrationError("no poses measured")
    rows_A, rows_y, rows_s = [], [], []
    for m in measurements:
        rows_A.append(np.hstack([structure.regressor(model, arm, m.q), np.eye(n)]))
        rows_y.append(np.asarray(m.tau, dtype=float) - tool_torques(model, arm, m.q, tool))
        rows_s.append(np.maximum(m.tau_sem, sigma_floor_nm))
    sol = solve_wls(np.vstack(rows_A), np.concatenate(rows_y), np.concatenate(rows_s), rank_tol=rank_tol)
    warnings: list[str] = []
    identifiable = sol.rank == p + n
    if not identifiable:
        weak = sol.Vt[-1] / sol.col
        top = np.argsort(-np.abs(weak))[:3]
        names = list(structure.names) + [f"offset A{j + 1}" for j in range(n)]
        warnings.append(f"the poses determine only {sol.rank} of {p + n} unknowns; undetermined: "
                        + " ".join(f"{weak[i] / weak[top[0]]:+.2f}·{names[i]}" for i in top) + "; add poses")
    if sol.condition_number > max_condition:
        warnings.append(f"condition number {sol.condition_number:.0f} > {max_condition:.0f}: the poses are nearly "
                        "degenerate; plan more poses")
    if math.isfinite(sol.chi2_reduced) and sol.chi2_reduced > 4.0:
        warnings.append(f"chi2/dof {sol.chi2_reduced:.1f}: the torques scatter more between poses than within a "
                        "window (friction, hysteresis or a moving cable); the standard deviations are scaled up")
    if eval_q is None:
        eval_q = reachable_poses(model, arm, 100, seed=4242, exclude=[m.q for m in measurements])
    W = _force_weight(model, arm, structure, eval_q)
    # undetermined directions have no variance in the truncated solution: their error is unbounded
    force_std = float(math.sqrt(max(float(np.einsum("ij,ji->", W, sol.cov)), 0.0))) if identifiable else math.inf
    std = sol.std
    return ArmIdentification(structure=structure, beta=sol.x[:p].copy(), beta_std=std[:p].copy(),
                             offsets_nm=sol.x[p:].copy(), offsets_std_nm=std[p:].copy(), cov=sol.cov.copy(),
                             solution=sol, n_poses=k, force_std_n=force_std, identifiable=identifiable,
                             warnings=tuple(warnings))

r"""Tool calibration: mass and centre of mass of a tool from the arm's own joint torques.

The force layer (paper eq. 1-4) removes each tool's weight from the TCP wrench with the tool's
mass ``m`` and centre of mass ``c`` (TCP frame). This module measures them on the robot.

Model (linear in the load)
--------------------------
At rest (DESIGN.md sign), with ``base_R_tcp`` the TCP orientation, ``G = [0, 0, -g]`` and
``g_tcp = base_R_tcpᵀ G`` gravity in the TCP frame, the tool's weight applies at the TCP the
wrench ``F = m·g_tcp``, ``T = c × F = (m c) × g_tcp = -[g_tcp]ₓ (m c)``. With the TCP Jacobian
``J = [J_v; J_w]`` (LOCAL frame) the measured torques are ``tau = g(q) − Jᵀ [F; T] + b + noise``,
``b`` a constant offset per joint, so

.. math::
    \tau - g(q) = A(q)\,\theta + b + e,\qquad
    A(q) = \big[\,-J_v^T g_{tcp}\;\big|\; J_w^T [g_{tcp}]_\times\,\big]\ (n\times 4),\qquad
    \theta = (m,\; m c_x,\; m c_y,\; m c_z)

(:func:`gravity_regressor`, tested against ``RobotModel.joint_torques``).

Estimation (:func:`estimate_tool`)
----------------------------------
Each pose ``k`` contributes the settle-window mean torque ``tau_k`` of every joint ``j`` and its
standard error ``s_kj = σ_kj / √N_k``, ``σ_kj`` the within-window scatter (measured, not assumed).
All poses × joints are stacked and solved by weighted least squares (weights ``1/s_kj²``) for
``θ`` and, optionally, ``b`` (7 more unknowns, columns ``I`` per pose). With ``Aw``, ``yw`` the
whitened system and ``D`` the column scaling (unit column norms), the SVD
``Aw D = U S Vᵀ`` gives ``x = D V S⁻¹ Uᵀ yw`` and the covariance ``C = D V S⁻² Vᵀ D``.
Directions with ``s_i < rank_tol · s_1`` are not observable: they are left out of the solution
(minimum-norm) and reported. ``χ²_ν = rᵀ W r / (rows − params)`` says whether the model fits
the measured scatter; the reported standard deviations use ``C · max(1, χ²_ν)`` (honest when the
residual is larger than the noise explains; both are in the result). The condition number is
``s_1 / s_min`` of the column-scaled whitened regressor. The CoM is ``c = (m c)/m`` with the
first-order covariance ``C_c = G C_θ Gᵀ``, ``G = ∂c/∂θ = [−c/m | I/m]``.

With offsets, a load is observable only through how its torques *change* from pose to pose: the
information on ``θ`` left after eliminating ``b`` is ``Σ_k (A_k − Ā)ᵀ W (A_k − Ā)`` (the scatter of
the regressors about their mean). A joint whose gravity column does not change (A1 when the arm
is mounted upright: gravity has no moment about a vertical axis) tells nothing about the load;
its offset is still estimated. A CoM component along a gravity direction that never changes in
the TCP frame is invisible (``c × g_tcp`` does not see it).

Pose plan (:func:`plan_poses`)
------------------------------
From a seeded set of random candidate poses that pass :class:`PlanLimits` (joint limits with a
margin, conditioning above a bound, clearance rules below), pick greedily the pose that most
increases ``log det`` of the load information above (D-optimality; with offsets, the centred
scatter), then improve the set by single exchanges that lower ``trace C_(mc) + (0.3 m)² C_m``
(the variance of ``m·c`` plus that of ``c·Δm`` for a CoM 0.3 m away: A-optimality for what the
force layer uses), and order the poses by nearest neighbour from the holding pose (short moves
for the operator). Both steps keep the gravity directions in the TCP frame at least
``min_separation_rad`` apart, so they spread over the sphere.

The clearance rules (:class:`~iiwa_comanip.calib.plan.PlanLimits`), the candidate, greedy,
exchange and ordering steps are shared with the arm calibration (:mod:`iiwa_comanip.calib.plan`).

Samples per pose (:func:`measure_window`, :func:`collect_pose`)
---------------------------------------------------------------
Stillness detection and outlier rejection: :mod:`iiwa_comanip.calib.samples` (re-exported here);
the weighted least squares: :func:`iiwa_comanip.calib.wls.solve_wls`.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from iiwa_comanip.calib.plan import (PlanLimits, candidate_poses, exchange_a_optimal, greedy_d_optimal,
                                     information, visiting_order)
from iiwa_comanip.calib.samples import PoseMeasurement, Sample, collect_pose, measure_window
from iiwa_comanip.calib.wls import solve_wls
from iiwa_comanip.errors import CalibrationError

if TYPE_CHECKING:
    from iiwa_comanip.model import RobotModel

__all__ = [
    "GRAVITY_M_S2", "PARAM_NAMES", "PlanLimits", "PosePlan", "PoseMeasurement", "ToolEstimate", "Sample",
    "gravity_regressor", "gravity_in_tcp", "load_information", "plan_poses", "suggest_pose",
    "measure_window", "collect_pose", "estimate_tool", "check_plausible", "write_tool_file", "tool_file_text",
]

GRAVITY_M_S2 = 9.81
PARAM_NAMES = ("mass", "m*com_x", "m*com_y", "m*com_z")
_COM_NAMES = ("com_x", "com_y", "com_z")



def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


# ------------------------------------------------------------------------------------ regressor
def gravity_in_tcp(model: RobotModel, arm: str, q: npt.ArrayLike, gravity_m_s2: float = GRAVITY_M_S2) -> np.ndarray:
    """(3,) gravity ``base_R_tcpᵀ [0, 0, −g]`` in the TCP frame [m/s²]."""
    R = np.asarray(model.tcp_rotation(arm, q), dtype=float)
    return R.T @ np.array((0.0, 0.0, -gravity_m_s2))


def gravity_regressor(model: RobotModel, arm: str, q: npt.ArrayLike, gravity_m_s2: float = GRAVITY_M_S2) -> np.ndarray:
    """(n, 4) ``A(q)`` with ``tau − g(q) = A(q) θ``, ``θ = (m, m c_x, m c_y, m c_z)`` [kg, kg·m].

    Column 0: ``−J_vᵀ g_tcp`` [Nm/kg]; columns 1-3: ``J_wᵀ [g_tcp]ₓ`` [Nm/(kg·m)] (module docstring).
    """
    g_t = gravity_in_tcp(model, arm, q, gravity_m_s2)
    J = np.asarray(model.tcp_jacobian(arm, q), dtype=float)
    A = np.empty((J.shape[1], 4))
    A[:, 0] = -J[:3].T @ g_t
    A[:, 1:] = J[3:].T @ _skew(g_t)
    return A


def load_information(As: np.ndarray, offsets: bool = True) -> np.ndarray:
    """(4, 4) information on ``θ`` from the regressors ``As`` (k, n, 4) at unit noise
    (:func:`iiwa_comanip.calib.plan.information`; with ``offsets`` they are eliminated)."""
    return information(As, offsets)


# ------------------------------------------------------------------------------------ pose plan
@dataclass(frozen=True)
class PosePlan:
    """Planned static poses of one arm.

    ``q`` (k, n) [rad] in visiting order; ``g_tcp`` (k, 3) unit gravity direction in the TCP frame;
    ``regressors`` (k, n, 4); ``log_det``: ``log det`` of the load information (at unit noise).
    """

    arm: str
    q: np.ndarray
    g_tcp: np.ndarray
    regressors: np.ndarray
    log_det: float
    offsets: bool

    def __len__(self) -> int:
        return int(self.q.shape[0])

    def min_angle_deg(self) -> float:
        """Smallest angle between two planned gravity directions [deg] (spread diagnostic)."""
        d = np.clip(self.g_tcp @ self.g_tcp.T, -1.0, 1.0)
        np.fill_diagonal(d, -1.0)
        return float(np.degrees(np.arccos(d.max())))


def _candidates(model: RobotModel, arm: str, n_candidates: int, rng: np.random.Generator, limits: PlanLimits,
                gravity_m_s2: float) -> tuple[np.ndarray, np.ndarray]:
    return candidate_poses(model, arm, n_candidates, rng, limits,
                           lambda q: gravity_regressor(model, arm, q, gravity_m_s2))


def _tool_weight(lever_m: float = 0.3) -> np.ndarray:
    """A-criterion weight: ``trace(C_(mc)) + lever_m² C_m``, the variance of ``m·c`` plus that of ``c·Δm``
    for a CoM ``lever_m`` away [kg²·m²]."""
    return np.diag([lever_m ** 2, 1.0, 1.0, 1.0])


def plan_poses(model: RobotModel, arm: str, n_poses: int = 12, *, seed: int = 0, offsets: bool = True,
               limits: PlanLimits | None = None, n_candidates: int = 1500,
               gravity_m_s2: float = GRAVITY_M_S2) -> PosePlan:
    """A plan of ``n_poses`` static poses for ``arm`` (module docstring); deterministic for a ``seed``."""
    if n_poses < 4:
        raise CalibrationError(f"calibrate-tool: {n_poses} poses: at least 4 are needed (12 recommended)")
    limits = limits or PlanLimits()
    rng = np.random.default_rng(seed)
    qs, As = _candidates(model, arm, n_candidates, rng, limits, gravity_m_s2)
    g_c = np.array([gravity_in_tcp(model, arm, q, gravity_m_s2) for q in qs]) / gravity_m_s2
    min_cos = math.cos(limits.min_separation_rad)
    picked = greedy_d_optimal(As, min(n_poses, len(qs)), offsets, g=g_c, min_cos=min_cos)
    picked = exchange_a_optimal(As, picked, offsets, _tool_weight(), g=g_c, min_cos=min_cos)
    q_sel, A_sel = qs[picked], As[picked]
    order = visiting_order(model, arm, q_sel)
    q_sel, A_sel = q_sel[order], A_sel[order]
    g = np.array([gravity_in_tcp(model, arm, q, gravity_m_s2) for q in q_sel]) / gravity_m_s2
    M = load_information(A_sel, offsets)
    sign, logdet = np.linalg.slogdet(M)
    return PosePlan(arm, q_sel, g, A_sel, float(logdet) if sign > 0 else -math.inf, offsets)


def suggest_pose(model: RobotModel, arm: str, q_existing: Sequence[npt.ArrayLike], *, seed: int = 1,
                 offsets: bool = True, limits: PlanLimits | None = None, n_candidates: int = 600,
                 gravity_m_s2: float = GRAVITY_M_S2) -> tuple[np.ndarray, np.ndarray]:
    """The candidate pose that most increases the load information if added: ``(q, g_tcp unit)``."""
    limits = limits or PlanLimits()
    rng = np.random.default_rng(seed)
    qs, As = _candidates(model, arm, n_candidates, rng, limits, gravity_m_s2)
    existing = [gravity_regressor(model, arm, q, gravity_m_s2) for q in q_existing]
    # the scale in _greedy comes from the candidates; existing poses enter the same way
    i = greedy_d_optimal(As, 1, offsets, chosen=existing)[0]
    return qs[i], gravity_in_tcp(model, arm, qs[i], gravity_m_s2) / gravity_m_s2


# ------------------------------------------------------------------------------------ estimate
@dataclass(frozen=True)
class ToolEstimate:
    """Result of :func:`estimate_tool`.

    ``theta`` (4,) ``(m, m c)`` [kg, kg·m]; ``cov_theta`` (4, 4) its covariance as reported (scaled by
    ``max(1, chi2_reduced)``), ``cov_theta_noise`` the one from the measured scatter only;
    ``mass_kg``, ``com_m`` (3,) TCP frame, ``mass_std_kg``, ``com_std_m`` (3,), ``cov_com`` (3, 3);
    ``offsets_nm`` (n,) and ``offsets_std_nm`` (n,) (NaN without the offset option);
    ``residual_rms_nm`` (unweighted, over all poses × joints), ``chi2_reduced``, ``condition_number``
    (column-scaled whitened regressor), ``n_poses``, ``dof``; ``unobservable``: names of parameter
    combinations that the poses do not determine; ``warnings``: text for the user.
    """

    theta: np.ndarray
    cov_theta: np.ndarray
    cov_theta_noise: np.ndarray
    mass_kg: float
    com_m: np.ndarray
    mass_std_kg: float
    com_std_m: np.ndarray
    cov_com: np.ndarray
    offsets_nm: np.ndarray
    offsets_std_nm: np.ndarray
    residual_rms_nm: float
    chi2_reduced: float
    condition_number: float
    n_poses: int
    dof: int
    estimate_offsets: bool
    unobservable: tuple[str, ...] = ()
    warnings: tuple[str, ...] = field(default=())

    @property
    def observable(self) -> bool:
        """True if mass and CoM are determined by the poses."""
        return not self.unobservable

    def summary(self) -> str:
        """Multi-line text of the estimate with its uncertainty."""
        c, sc = self.com_m * 1e3, self.com_std_m * 1e3
        lines = [f"mass  = {self.mass_kg:.4f} kg  (std {self.mass_std_kg * 1e3:.2f} g)",
                 "com   = [" + ", ".join(f"{v:+.2f}" for v in c) + "] mm in the TCP frame  (std ["
                 + ", ".join(f"{v:.2f}" for v in sc) + "] mm)",
                 f"poses = {self.n_poses}, residual RMS {self.residual_rms_nm:.4f} Nm, chi2/dof "
                 f"{self.chi2_reduced:.2f}, condition number {self.condition_number:.1f}"]
        if self.estimate_offsets:
            lines.append("joint offsets = [" + ", ".join(f"{v:+.3f}" for v in self.offsets_nm) + "] Nm")
        lines += [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def _describe_direction(v: np.ndarray, names: Sequence[str]) -> str:
    """``v`` as "+1.00·name ..." (largest component +1, components below 0.2 left out)."""
    v = v / (v[int(np.argmax(np.abs(v)))] or 1.0)
    parts = [f"{c:+.2f}·{n}" for c, n in zip(v, names) if abs(c) > 0.2]
    return " ".join(parts)


def estimate_tool(model: RobotModel, arm: str, measurements: Sequence[PoseMeasurement], *,
                  estimate_offsets: bool = True, gravity_m_s2: float = GRAVITY_M_S2, rank_tol: float = 1e-8,
                  max_condition: float = 200.0,
                  max_com_std_m: float = 0.005, max_anisotropy: float = 3.0, sigma_floor_nm: float = 1e-4,
                  suggest: bool = True) -> ToolEstimate:
    """Weighted least squares for ``(m, m c)`` (+ joint offsets) from the poses (module docstring).

    Warnings: unobservable load directions; condition number above ``max_condition`` (correlated
    parameters); a CoM standard deviation above ``max_com_std_m``; a CoM direction whose standard
    deviation (of ``m·c``) is more than ``max_anisotropy`` times the best one (poses whose gravity
    directions do not vary enough). With ``suggest`` the warning names the weakest load direction,
    a gravity direction in the TCP frame and a pose (:func:`suggest_pose`) to add.
    """
    k = len(measurements)
    if k == 0:
        raise CalibrationError("no poses measured")
    n = measurements[0].q.shape[0]
    rows_A, rows_y, rows_s = [], [], []
    for m in measurements:
        A = gravity_regressor(model, arm, m.q, gravity_m_s2)
        y = m.tau - np.asarray(model.gravity_torques(arm, m.q), dtype=float)
        if estimate_offsets:
            A = np.hstack([A, np.eye(n)])
        rows_A.append(A)
        rows_y.append(y)
        rows_s.append(np.maximum(m.tau_sem, sigma_floor_nm))
    sol = solve_wls(np.vstack(rows_A), np.concatenate(rows_y), np.concatenate(rows_s), rank_tol=rank_tol)
    x, cov, cov_noise, col, As, S = sol.x, sol.cov, sol.cov_noise, sol.col, sol.scaled, sol.singular_values
    r, chi2, dof, cond = sol.residual, sol.chi2_reduced, sol.dof, sol.condition_number

    unobservable: list[str] = []
    warnings: list[str] = []
    # load directions the poses do not determine: null space of the load columns after projecting
    # out the offset columns (which alone always have full rank)
    AL = As[:, :4]
    if estimate_offsets:
        AO = As[:, 4:]
        AL = AL - AO @ np.linalg.lstsq(AO, AL, rcond=None)[0]
    _, SL, VLt = np.linalg.svd(AL, full_matrices=False)
    for i in np.nonzero(SL <= max(rank_tol, 1e-6) * S[0])[0]:
        unobservable.append(_describe_direction(VLt[i] / col[:4], PARAM_NAMES))
    theta = x[:4]
    m_kg = float(theta[0])
    com = theta[1:] / m_kg if m_kg != 0 else np.full(3, math.nan)
    Gc = np.hstack([-com[:, None] / m_kg, np.eye(3) / m_kg]) if m_kg != 0 else np.full((3, 4), math.nan)
    C_t = cov[:4, :4]
    cov_com = Gc @ C_t @ Gc.T
    com_std = np.sqrt(np.maximum(np.diag(cov_com), 0.0))
    if unobservable:
        warnings.append("the poses do not determine " + "; ".join(unobservable))
    if cond > max_condition:
        warnings.append(f"condition number {cond:.0f} > {max_condition:.0f}: the poses are nearly degenerate")
    weak = [(_COM_NAMES[i], float(com_std[i])) for i in range(3) if not (com_std[i] <= max_com_std_m)]
    if weak and not unobservable:
        warnings.append("CoM weakly observable: " + ", ".join(f"{nm} std {v * 1e3:.1f} mm" for nm, v in weak))
    # geometry: is one CoM direction much less determined than the others? (noise-independent)
    weakest = "; ".join(unobservable)
    C_mc = C_t[1:, 1:]
    if not unobservable and np.all(np.isfinite(C_mc)):
        lam, V = np.linalg.eigh(C_mc)
        ratio = math.sqrt(lam[-1] / lam[0]) if lam[0] > 0 else math.inf
        weakest = "CoM along " + _describe_direction(V[:, -1], _COM_NAMES)
        if ratio > max_anisotropy:
            warnings.append(f"{weakest} (TCP frame) is {ratio:.1f} x less determined than across it: "
                            "the gravity directions in the TCP frame do not vary enough")
    if warnings and suggest:
        try:
            q_add, g_add = suggest_pose(model, arm, [m.q for m in measurements], offsets=estimate_offsets,
                                        gravity_m_s2=gravity_m_s2)
            warnings.append(f"weakest: {weakest}; add a pose with gravity along [{g_add[0]:+.2f}, {g_add[1]:+.2f}, "
                            f"{g_add[2]:+.2f}] in the TCP frame, e.g. q = ["
                            + ", ".join(f"{math.degrees(v):.1f}" for v in q_add) + "] deg")
        except CalibrationError:
            pass
    nanv = np.full(n, math.nan)
    return ToolEstimate(
        theta=theta.copy(), cov_theta=C_t.copy(), cov_theta_noise=cov_noise[:4, :4].copy(), mass_kg=m_kg,
        com_m=com, mass_std_kg=float(math.sqrt(max(C_t[0, 0], 0.0))), com_std_m=com_std, cov_com=cov_com,
        offsets_nm=x[4:].copy() if estimate_offsets else nanv,
        offsets_std_nm=np.sqrt(np.maximum(np.diag(cov)[4:], 0.0)) if estimate_offsets else nanv,
        residual_rms_nm=float(np.sqrt(np.mean(r ** 2))), chi2_reduced=chi2, condition_number=cond,
        n_poses=k, dof=dof, estimate_offsets=estimate_offsets, unobservable=tuple(unobservable),
        warnings=tuple(warnings))


def check_plausible(est: ToolEstimate, *, max_com_radius_m: float = 0.4, max_mass_kg: float = 7.0) -> None:
    """Raise :class:`CalibrationError` for a result the force layer must not use.

    Refused: unobservable mass or CoM, ``m <= 0``, ``m > max_mass_kg`` (iiwa 7 payload), a CoM
    farther than ``max_com_radius_m`` from the TCP origin, non-finite values.
    """
    if est.unobservable:
        raise CalibrationError("refused: the poses do not determine " + "; ".join(est.unobservable))
    if not (math.isfinite(est.mass_kg) and np.all(np.isfinite(est.com_m))):
        raise CalibrationError(f"refused: non-finite estimate mass {est.mass_kg!r}, com {est.com_m!r}")
    if est.mass_kg <= 0.0:
        raise CalibrationError(f"refused: mass {est.mass_kg:.4f} kg <= 0 (no tool, or a torque sign error)")
    if est.mass_kg > max_mass_kg:
        raise CalibrationError(f"refused: mass {est.mass_kg:.3f} kg > {max_mass_kg} kg (payload limit)")
    r = float(np.linalg.norm(est.com_m))
    if r > max_com_radius_m:
        raise CalibrationError(f"refused: CoM {r:.3f} m from the TCP > max_com_radius_m = {max_com_radius_m} m")


# ------------------------------------------------------------------------------------ tool file
def tool_file_text(est: ToolEstimate, arm: str, *, date: _dt.date | None = None, source: str | None = None,
                   comment: str = "") -> str:
    """The tool file (``config/tools/*.toml``, keys of ``runtime.config.ToolFile``) as TOML text.

    Diagnostics that the loader does not read go in a comment header.
    """
    import tomli_w

    date = date or _dt.date.today()
    if source is None:
        source = (f"calibrate-tool, {est.n_poses} poses, "
                  f"{'with' if est.estimate_offsets else 'without'} joint offsets")
    data = {
        "arm": arm,
        "mass_kg": round(float(est.mass_kg), 6),
        "com_m": [round(float(v), 6) for v in est.com_m],
        "mass_std_kg": round(float(est.mass_std_kg), 7),
        "com_std_m": [round(float(v), 7) for v in est.com_std_m],
        "date": date,
        "source": source,
    }
    head = [f"# Tool on the {arm} arm, measured by `iiwa-comanip calibrate-tool`; read by "
            "iiwa_comanip.runtime.config.load_tool_file.",
            f"# residual RMS {est.residual_rms_nm:.4f} Nm, chi2/dof {est.chi2_reduced:.2f}, "
            f"condition number {est.condition_number:.1f}"]
    if est.estimate_offsets:
        head.append("# joint torque offsets [Nm]: [" + ", ".join(f"{v:+.3f}" for v in est.offsets_nm) + "]")
    head += [f"# warning: {w}" for w in est.warnings]
    if comment:
        head += [f"# {line}" for line in comment.splitlines()]
    return "\n".join(head) + "\n" + tomli_w.dumps(data)


def write_tool_file(path: str | os.PathLike[str], est: ToolEstimate, arm: str, *, force: bool = False,
                    date: _dt.date | None = None, source: str | None = None, comment: str = "",
                    max_com_radius_m: float = 0.4) -> Path:
    """Check the estimate (:func:`check_plausible`) and write the tool file atomically.

    Refuses (:class:`CalibrationError`) to overwrite an existing file unless ``force``.
    """
    p = Path(path)
    if p.exists() and not force:
        raise CalibrationError(f"{p}: exists; use --force to overwrite")
    check_plausible(est, max_com_radius_m=max_com_radius_m)
    text = tool_file_text(est, arm, date=date, source=source, comment=comment)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=p.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, p)
    except OSError as exc:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise CalibrationError(f"{p}: cannot write the tool file: {exc}") from exc
    return p

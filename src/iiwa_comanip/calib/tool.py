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

Clearance rules (simple and conservative, for an arm mounted upright on the deck):
the TCP and the wrist point (``wrist_offset_m`` back from the TCP along the tool z axis) lie at
least ``min_tcp_z_m`` / ``min_wrist_z_m`` above the base frame's floor (deck 0.5 m + clearance),
on the arm's own side of the platform (``y·side ≥ min_side_y_m``, away from the other arm), and
``|A2| ≤ max_abs_a2_rad`` so the elbow stays above the shoulder (hence above the mount).
These are checks, not a collision model: the integrator watches the first run.

Samples per pose (:func:`measure_window`, :func:`collect_pose`)
---------------------------------------------------------------
A sample is *moving* when a joint speed between successive samples exceeds
``max_joint_speed_rad_s`` (or the arm is farther than ``pose_tolerance_rad`` from the planned
pose): the window restarts, moving samples are never used. After ``settle_s`` of stillness the
next ``window_s`` of samples are averaged; samples with a joint farther than ``outlier_sigma``
robust standard deviations (1.4826·MAD) from the window median are dropped as outliers.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from iiwa_comanip.errors import CalibrationError, ModelError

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

Sample = tuple[float, np.ndarray, np.ndarray]
"""One arm sample ``(t [s], q (n,) [rad], tau (n,) [Nm])``."""


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


# ------------------------------------------------------------------------------------ regressor
def gravity_in_tcp(model: RobotModel, arm: str, q: Sequence[float] | np.ndarray,
                   gravity_m_s2: float = GRAVITY_M_S2) -> np.ndarray:
    """(3,) gravity ``base_R_tcpᵀ [0, 0, −g]`` in the TCP frame [m/s²]."""
    R = np.asarray(model.tcp_rotation(arm, q), dtype=float)
    return R.T @ np.array((0.0, 0.0, -gravity_m_s2))


def gravity_regressor(model: RobotModel, arm: str, q: Sequence[float] | np.ndarray,
                      gravity_m_s2: float = GRAVITY_M_S2) -> np.ndarray:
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
    """(4, 4) information on ``θ`` from the regressors ``As`` (k, n, 4) at unit noise.

    With ``offsets`` the per-joint offsets are eliminated: ``Σ (A_k − Ā)ᵀ (A_k − Ā)``.
    """
    As = np.asarray(As, dtype=float)
    if offsets:
        As = As - As.mean(axis=0, keepdims=True)
    return np.einsum("kji,kjl->il", As, As)


# ------------------------------------------------------------------------------------ pose plan
@dataclass(frozen=True)
class PlanLimits:
    """What a planned pose must satisfy (module docstring, "Clearance rules")."""

    joint_margin_rad: float = math.radians(10.0)   # [rad] from each joint limit
    min_conditioning: float = 0.05                 # smallest singular value of the TCP Jacobian
    min_tcp_z_m: float = 0.75                      # [m] TCP height in the base frame (deck 0.5 m)
    min_wrist_z_m: float = 0.75                    # [m] wrist point height
    wrist_offset_m: float = 0.226                  # [m] A6 axis to TCP along the tool z (shipped URDF)
    min_side_y_m: float = 0.05                     # [m] TCP and wrist y·side (own side of the platform)
    max_abs_a2_rad: float = math.radians(80.0)     # [rad] elbow above the shoulder
    min_separation_rad: float = math.radians(20.0)  # [rad] between planned gravity directions (TCP frame)

    def check(self, model: RobotModel, arm: str, q: np.ndarray, side: float) -> str | None:
        """None if ``q`` is acceptable, else the first rule it breaks (text).

        ``side``: +1 / -1 for an arm on the +y / -y side of the platform, 0: no side rule.
        """
        lo, hi = model.q_limits(arm)
        if np.any(q < lo + self.joint_margin_rad) or np.any(q > hi - self.joint_margin_rad):
            return "joint limit margin"
        if abs(q[1]) > self.max_abs_a2_rad:
            return "elbow below shoulder (|A2|)"
        H = np.asarray(model.base_H_tcp(arm, q), dtype=float)
        p, z = H[:3, 3], H[:3, 2]
        w = p - self.wrist_offset_m * z
        if p[2] < self.min_tcp_z_m:
            return f"TCP z {p[2]:.3f} m < {self.min_tcp_z_m} m"
        if w[2] < self.min_wrist_z_m:
            return f"wrist z {w[2]:.3f} m < {self.min_wrist_z_m} m"
        if side != 0.0 and (side * p[1] < self.min_side_y_m or side * w[1] < self.min_side_y_m):
            return "other arm's side"
        if model.conditioning(arm, q) < self.min_conditioning:
            return "near a singularity"
        return None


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


def _side(model: RobotModel, arm: str) -> float:
    try:
        y = float(np.asarray(model.base_H_tcp(arm, model.hold_q(arm)))[1, 3])
    except ModelError:  # a model without hold_q: no side rule
        return 0.0
    return 1.0 if y >= 0 else -1.0


def _candidates(model: RobotModel, arm: str, n_candidates: int, rng: np.random.Generator, limits: PlanLimits,
                gravity_m_s2: float) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = model.q_limits(arm)
    lo_m, hi_m = lo + limits.joint_margin_rad, hi - limits.joint_margin_rad
    side = _side(model, arm)
    qs: list[np.ndarray] = []
    As: list[np.ndarray] = []
    tries = 0
    while len(qs) < n_candidates and tries < 50 * n_candidates:
        tries += 1
        q = rng.uniform(lo_m, hi_m)
        if limits.check(model, arm, q, side) is None:
            qs.append(q)
            As.append(gravity_regressor(model, arm, q, gravity_m_s2))
    if len(qs) < 8:
        raise CalibrationError(f"arm {arm!r}: only {len(qs)} of {tries} random poses pass the plan limits "
                               f"{limits}; relax them")
    return np.array(qs), np.array(As)


def _separated(g: np.ndarray, chosen: Sequence[int], min_cos: float) -> np.ndarray:
    """Mask of candidates whose gravity direction is more than the separation angle from every chosen one."""
    if not len(chosen):
        return np.ones(g.shape[0], dtype=bool)
    return np.max(g @ g[list(chosen)].T, axis=1) < min_cos


def _greedy(As: np.ndarray, n: int, offsets: bool, chosen: Sequence[np.ndarray] = (),
            g: np.ndarray | None = None, min_cos: float = 1.0) -> list[int]:
    """Indices of ``n`` candidates chosen greedily for the largest ``log det`` (ridge for the first ones).

    With ``g`` (unit gravity directions of the candidates), a candidate closer than ``acos(min_cos)``
    to an already picked one is skipped while others remain.
    """
    scale = np.sqrt(np.einsum("kji,kji->i", As, As) / As.shape[0])   # typical column norm per parameter
    Ac = As / scale
    ridge = 1e-6 * np.eye(4)
    P = np.zeros((4, 4))
    s = np.zeros(As.shape[1:])
    k = 0
    for a in chosen:
        a = np.asarray(a) / scale
        P += a.T @ a
        s += a
        k += 1
    picked: list[int] = []
    available = np.ones(As.shape[0], dtype=bool)
    AtA = np.einsum("cji,cjl->cil", Ac, Ac)
    for _ in range(n):
        Pn = P[None] + AtA
        if offsets:
            sn = s[None] + Ac
            M = Pn - np.einsum("cji,cjl->cil", sn, sn) / (k + 1)
        else:
            M = Pn
        sign, logdet = np.linalg.slogdet(M + ridge[None])
        logdet = np.where((sign > 0) & available, logdet, -np.inf)
        if g is not None and picked:
            sep = _separated(g, picked, min_cos)
            if np.any(np.isfinite(logdet[sep])):
                logdet = np.where(sep, logdet, -np.inf)
        i = int(np.argmax(logdet))
        picked.append(i)
        available[i] = False
        P += AtA[i]
        s += Ac[i]
        k += 1
    return picked


def _a_criterion(M: np.ndarray, lever_m: float) -> np.ndarray:
    """``trace(C_cc) + lever_m² C_mm`` of ``C = M⁻¹`` (batched): the variance of ``m·c`` plus that of
    ``c·Δm`` for a CoM ``lever_m`` away [kg²·m²]; +inf where ``M`` is singular."""
    out = np.full(M.shape[0], np.inf)
    det = np.linalg.det(M)
    ok = det > 1e-300
    if np.any(ok):
        C = np.linalg.inv(M[ok])
        out[ok] = C[:, 1, 1] + C[:, 2, 2] + C[:, 3, 3] + lever_m ** 2 * C[:, 0, 0]
    return out


def _exchange(As: np.ndarray, picked: list[int], offsets: bool, lever_m: float = 0.3,
              passes: int = 4, g: np.ndarray | None = None, min_cos: float = 1.0) -> list[int]:
    """Fedorov-style exchange: swap single planned poses for candidates while :func:`_a_criterion` drops."""
    cur = list(picked)
    AtA = np.einsum("cji,cjl->cil", As, As)

    def info(P: np.ndarray, s: np.ndarray, k: int) -> np.ndarray:
        return P - np.einsum("...ji,...jl->...il", s, s) / k if offsets else P

    best = float(_a_criterion(load_information(As[cur], offsets)[None], lever_m)[0])
    for _ in range(passes):
        improved = False
        for pos in range(len(cur)):
            rest = cur[:pos] + cur[pos + 1:]
            P = AtA[rest].sum(axis=0)
            s = As[rest].sum(axis=0)
            vals = _a_criterion(info(P[None] + AtA, s[None] + As, len(cur)), lever_m)
            vals[cur] = np.inf
            if g is not None:
                vals = np.where(_separated(g, rest, min_cos), vals, np.inf)
            i = int(np.argmin(vals))
            if vals[i] < best * (1.0 - 1e-9):
                best = float(vals[i])
                cur[pos] = i
                improved = True
        if not improved:
            break
    return cur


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
    picked = _greedy(As, min(n_poses, len(qs)), offsets, g=g_c, min_cos=min_cos)
    picked = _exchange(As, picked, offsets, g=g_c, min_cos=min_cos)
    q_sel, A_sel = qs[picked], As[picked]
    # visiting order: nearest neighbour in joint space from the holding pose
    try:
        cur = np.asarray(model.hold_q(arm), dtype=float)
    except ModelError:  # a model without hold_q: start from the first pose
        cur = q_sel[0]
    order: list[int] = []
    left = list(range(len(picked)))
    while left:
        j = min(left, key=lambda i: float(np.max(np.abs(q_sel[i] - cur))))
        order.append(j)
        left.remove(j)
        cur = q_sel[j]
    q_sel, A_sel = q_sel[order], A_sel[order]
    g = np.array([gravity_in_tcp(model, arm, q, gravity_m_s2) for q in q_sel]) / gravity_m_s2
    M = load_information(A_sel, offsets)
    sign, logdet = np.linalg.slogdet(M)
    return PosePlan(arm, q_sel, g, A_sel, float(logdet) if sign > 0 else -math.inf, offsets)


def suggest_pose(model: RobotModel, arm: str, q_existing: Sequence[Sequence[float] | np.ndarray], *,
                 seed: int = 1, offsets: bool = True, limits: PlanLimits | None = None, n_candidates: int = 600,
                 gravity_m_s2: float = GRAVITY_M_S2) -> tuple[np.ndarray, np.ndarray]:
    """The candidate pose that most increases the load information if added: ``(q, g_tcp unit)``."""
    limits = limits or PlanLimits()
    rng = np.random.default_rng(seed)
    qs, As = _candidates(model, arm, n_candidates, rng, limits, gravity_m_s2)
    existing = [gravity_regressor(model, arm, q, gravity_m_s2) for q in q_existing]
    # the scale in _greedy comes from the candidates; existing poses enter the same way
    i = _greedy(As, 1, offsets, chosen=existing)[0]
    return qs[i], gravity_in_tcp(model, arm, qs[i], gravity_m_s2) / gravity_m_s2


# ------------------------------------------------------------------------------------ samples
@dataclass(frozen=True)
class PoseMeasurement:
    """One pose: settle-window mean of the still samples.

    ``q`` (n,) mean joint position [rad]; ``tau`` (n,) mean torque [Nm]; ``tau_std`` (n,) within-window
    sample standard deviation per joint [Nm] (the mean's standard error is ``tau_std / √n_used``);
    ``n_used``; ``n_moving`` samples rejected as motion, ``n_outliers`` rejected as outliers;
    ``t_start_s``, ``t_end_s``: first and last sample used.
    """

    q: np.ndarray
    tau: np.ndarray
    tau_std: np.ndarray
    n_used: int
    n_moving: int = 0
    n_outliers: int = 0
    t_start_s: float = math.nan
    t_end_s: float = math.nan

    @property
    def tau_sem(self) -> np.ndarray:
        """(n,) standard error of the mean torque [Nm]."""
        return self.tau_std / math.sqrt(self.n_used)


def measure_window(t: np.ndarray, q: np.ndarray, tau: np.ndarray, *, max_joint_speed_rad_s: float = 0.01,
                   outlier_sigma: float = 5.0, min_samples: int = 20, n_moving: int = 0) -> PoseMeasurement:
    """Average a window of samples (``t`` (N,), ``q`` (N, n), ``tau`` (N, n)).

    Samples at either end of a step faster than ``max_joint_speed_rad_s`` are dropped (motion),
    then samples with any joint more than ``outlier_sigma`` robust standard deviations from the
    median (outliers). Raises :class:`CalibrationError` if fewer than ``min_samples`` remain.
    """
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    tau = np.asarray(tau, dtype=float)
    N = t.shape[0]
    keep = np.ones(N, dtype=bool)
    if N >= 2:
        dt = np.diff(t)
        dq = np.abs(np.diff(q, axis=0)).max(axis=1)
        fast = (dt <= 0) | (dq > max_joint_speed_rad_s * np.maximum(dt, 0.0))
        keep[1:] &= ~fast
        keep[:-1] &= ~fast
    moving = int(N - keep.sum())
    tk = tau[keep]
    if tk.shape[0] < min_samples:
        raise CalibrationError(f"only {tk.shape[0]} still samples in the window (need {min_samples}): "
                               f"the arm moved")
    med = np.median(tk, axis=0)
    dev = np.abs(tk - med)
    rob = 1.4826 * np.median(dev, axis=0)
    rob = np.maximum(rob, 1e-9 + 1e-9 * np.abs(med))
    good = np.all(dev <= outlier_sigma * rob, axis=1)
    idx = np.nonzero(keep)[0][good]
    if idx.size < min_samples:
        raise CalibrationError(f"only {idx.size} samples left after outlier rejection (need {min_samples})")
    tau_u = tau[idx]
    std = tau_u.std(axis=0, ddof=1) if idx.size > 1 else np.zeros(tau.shape[1])
    return PoseMeasurement(q=q[idx].mean(axis=0), tau=tau_u.mean(axis=0), tau_std=std, n_used=int(idx.size),
                           n_moving=moving + n_moving, n_outliers=int(keep.sum() - idx.size),
                           t_start_s=float(t[idx[0]]), t_end_s=float(t[idx[-1]]))


def collect_pose(samples: Iterable[Sample] | Iterator[Sample], *, window_s: float = 1.0,
                 settle_s: float = 0.25, max_joint_speed_rad_s: float = 0.01,
                 target_q: Sequence[float] | None = None, pose_tolerance_rad: float = math.radians(3.0),
                 timeout_s: float = 120.0, outlier_sigma: float = 5.0, label: str = "pose") -> PoseMeasurement:
    """Consume ``(t, q, tau)`` samples until the arm has been still for ``settle_s + window_s``.

    Still: every joint speed between successive samples at most ``max_joint_speed_rad_s`` and, with
    ``target_q``, every joint within ``pose_tolerance_rad`` of it. Any moving sample restarts the
    wait; the first ``settle_s`` of a still stretch are dropped, the next ``window_s`` are averaged
    with :func:`measure_window`. Raises :class:`CalibrationError` if ``timeout_s`` of sample time
    pass without such a window, or the source ends.
    """
    target = None if target_q is None else np.asarray(target_q, dtype=float)
    ts: list[float] = []
    qs: list[np.ndarray] = []
    taus: list[np.ndarray] = []
    t0 = math.nan
    prev_t, prev_q = math.nan, None
    last_dt_t = math.nan
    still_since = math.nan
    n_moving = 0
    for t, q, tau in samples:
        t = float(t)
        q = np.asarray(q, dtype=float)
        if math.isnan(t0):
            t0 = t
        if t - t0 > timeout_s:
            where = "" if target is None else " at the planned pose"
            raise CalibrationError(f"{label}: the arm was not still{where} for {settle_s + window_s:.2f} s "
                                   f"within {timeout_s:.0f} s")
        if prev_q is not None and t <= prev_t:
            continue  # duplicate / reordered sample
        moving = prev_q is not None and float(np.max(np.abs(q - prev_q))) > max_joint_speed_rad_s * (t - prev_t)
        if target is not None and float(np.max(np.abs(q - target))) > pose_tolerance_rad:
            moving = True
        last_dt_t = prev_t if prev_q is not None else t
        prev_t, prev_q = t, q
        if moving or math.isnan(still_since):
            if moving:
                n_moving += 1
                ts.clear()
                qs.clear()
                taus.clear()
                still_since = math.nan
                continue
            still_since = t
        if t - still_since < settle_s:
            continue
        ts.append(t)
        qs.append(q)
        taus.append(np.asarray(tau, dtype=float))
        if ts[-1] - ts[0] + (t - last_dt_t) >= window_s - 1e-9:
            return measure_window(np.array(ts), np.array(qs), np.array(taus),
                                  max_joint_speed_rad_s=max_joint_speed_rad_s, outlier_sigma=outlier_sigma,
                                  n_moving=n_moving)
    raise CalibrationError(f"{label}: the sample source ended before a still window")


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
    A = np.vstack(rows_A)
    y = np.concatenate(rows_y)
    s = np.concatenate(rows_s)
    Aw, yw = A / s[:, None], y / s
    col = np.linalg.norm(Aw, axis=0)
    col = np.where(col > 0, col, 1.0)
    As = Aw / col
    U, S, Vt = np.linalg.svd(As, full_matrices=False)
    ok = S > rank_tol * S[0]
    Sinv = np.where(ok, 1.0 / np.where(ok, S, 1.0), 0.0)
    x = (Vt.T * Sinv) @ (U.T @ yw) / col
    cov_noise = ((Vt.T * Sinv ** 2) @ Vt) / np.outer(col, col)
    rank = int(ok.sum())
    dof = A.shape[0] - rank
    r = y - A @ x
    chi2 = float(np.sum((r / s) ** 2) / dof) if dof > 0 else math.nan
    cov = cov_noise * max(1.0, chi2 if math.isfinite(chi2) else 1.0)
    cond = float(S[0] / S[-1]) if S[-1] > 0 else math.inf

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

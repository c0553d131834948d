r"""Planning static calibration poses: clearance rules, candidates, optimal designs.

Shared by the tool and the arm calibration. A calibration is linear in its unknowns ``x``: at a
static pose ``q`` the joint torques are ``tau = A(q) x + noise`` with an ``(n, p)`` regressor
``A(q)`` (the tool's :func:`iiwa_comanip.calib.tool.gravity_regressor`, the arm's base-parameter
regressor of :mod:`iiwa_comanip.calib.arm`). A plan of ``k`` poses has, at unit noise, the
information ``M = Σ_k A_kᵀ A_k`` on ``x``; with a constant unknown offset per joint that is not
part of ``x`` the offsets are eliminated first and the information is the scatter
``Σ_k (A_k − Ā)ᵀ (A_k − Ā)`` about the mean regressor (:func:`information`).

From a seeded set of random candidate poses that pass :class:`PlanLimits`
(:func:`candidate_poses`):

* :func:`greedy_d_optimal` picks poses one by one for the largest ``log det M`` (D-optimality;
  columns scaled to unit typical norm, a small ridge for the first, singular steps);
* :func:`exchange_a_optimal` then swaps single poses for candidates while the weighted
  A-criterion ``trace(W M⁻¹)`` drops (Fedorov-style exchange): ``W`` says what the estimate is
  used for (the tool: the variance of ``m·c`` and of ``c·Δm``; the arm: the variance of the TCP
  force predicted at random poses);
* :func:`visiting_order` orders them by nearest neighbour in joint space from the holding pose
  (short moves for the operator).

Both selection steps can keep given unit directions of the candidates (the tool: gravity in the
TCP frame) at least an angle apart (``min_cos``) while candidates that satisfy it remain.

Clearance rules (simple and conservative, for an arm mounted upright on the deck): the TCP and
the wrist point (``wrist_offset_m`` back from the TCP along the tool z axis) lie at least
``min_tcp_z_m`` / ``min_wrist_z_m`` above the base frame's floor (deck 0.5 m + clearance), on the
arm's own side of the platform (``y·side ≥ min_side_y_m``, away from the other arm), and
``|A2| ≤ max_abs_a2_rad`` so the elbow stays above the shoulder (hence above the mount). These are
checks, not a collision model: the integrator watches the first run.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from iiwa_comanip.errors import CalibrationError, ModelError

if TYPE_CHECKING:
    from iiwa_comanip.model import RobotModel

__all__ = ["PlanLimits", "arm_side", "candidate_poses", "information", "greedy_d_optimal", "a_criterion",
           "exchange_a_optimal", "visiting_order", "separated"]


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


def arm_side(model: RobotModel, arm: str) -> float:
    """+1 / -1: the arm's holding pose is on the +y / -y side of the base frame; 0 without a holding pose."""
    try:
        y = float(np.asarray(model.base_H_tcp(arm, model.hold_q(arm)))[1, 3])
    except ModelError:  # a model without hold_q: no side rule
        return 0.0
    return 1.0 if y >= 0 else -1.0


def candidate_poses(model: RobotModel, arm: str, n_candidates: int, rng: np.random.Generator, limits: PlanLimits,
                    regressor: Callable[[np.ndarray], np.ndarray], *,
                    min_candidates: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Up to ``n_candidates`` random poses (uniform within the joint limits less the margin) that pass
    ``limits``, and their regressors: ``(q (c, n), A (c, n, p))``.

    Raises :class:`CalibrationError` when fewer than ``min_candidates`` pass in ``50 n_candidates`` tries.
    """
    lo, hi = model.q_limits(arm)
    lo_m, hi_m = lo + limits.joint_margin_rad, hi - limits.joint_margin_rad
    side = arm_side(model, arm)
    qs: list[np.ndarray] = []
    As: list[np.ndarray] = []
    tries = 0
    while len(qs) < n_candidates and tries < 50 * n_candidates:
        tries += 1
        q = rng.uniform(lo_m, hi_m)
        if limits.check(model, arm, q, side) is None:
            qs.append(q)
            As.append(regressor(q))
    if len(qs) < min_candidates:
        raise CalibrationError(f"arm {arm!r}: only {len(qs)} of {tries} random poses pass the plan limits "
                               f"{limits}; relax them")
    return np.array(qs), np.array(As)


def information(As: np.ndarray, offsets: bool = True) -> np.ndarray:
    """(p, p) information on ``x`` from the regressors ``As`` (k, n, p) at unit noise.

    With ``offsets`` the per-joint offsets are eliminated: ``Σ (A_k − Ā)ᵀ (A_k − Ā)``.
    """
    As = np.asarray(As, dtype=float)
    if offsets:
        As = As - As.mean(axis=0, keepdims=True)
    return np.einsum("kji,kjl->il", As, As)


def separated(g: np.ndarray, chosen: Sequence[int], min_cos: float) -> np.ndarray:
    """Mask of candidates whose direction ``g`` (unit rows) is more than ``acos(min_cos)`` from every chosen one."""
    if not len(chosen):
        return np.ones(g.shape[0], dtype=bool)
    return np.max(g @ g[list(chosen)].T, axis=1) < min_cos


def greedy_d_optimal(As: np.ndarray, n: int, offsets: bool, chosen: Sequence[np.ndarray] = (),
                     g: np.ndarray | None = None, min_cos: float = 1.0) -> list[int]:
    """Indices of ``n`` candidates chosen greedily for the largest ``log det`` (ridge for the first ones).

    ``As`` (c, n, p); ``chosen``: regressors of poses already in the plan. With ``g`` (unit directions
    of the candidates), a candidate closer than ``acos(min_cos)`` to an already picked one is skipped
    while others remain.
    """
    p_dim = As.shape[2]
    scale = np.sqrt(np.einsum("kji,kji->i", As, As) / As.shape[0])   # typical column norm per parameter
    scale = np.where(scale > 0, scale, 1.0)
    Ac = As / scale
    ridge = 1e-6 * np.eye(p_dim)
    P = np.zeros((p_dim, p_dim))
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
            sep = separated(g, picked, min_cos)
            if np.any(np.isfinite(logdet[sep])):
                logdet = np.where(sep, logdet, -np.inf)
        i = int(np.argmax(logdet))
        picked.append(i)
        available[i] = False
        P += AtA[i]
        s += Ac[i]
        k += 1
    return picked


def a_criterion(M: np.ndarray, W: np.ndarray) -> np.ndarray:
    """``trace(W M⁻¹)`` for a batch of information matrices ``M`` (b, p, p); +inf where ``M`` is singular."""
    out = np.full(M.shape[0], np.inf)
    sign, logdet = np.linalg.slogdet(M)
    ok = (sign > 0) & (logdet > math.log(1e-300))
    if np.any(ok):
        C = np.linalg.inv(M[ok])
        out[ok] = np.einsum("ij,bji->b", W, C)
    return out


def _a_criterion_added(P: np.ndarray, As: np.ndarray, W: np.ndarray) -> np.ndarray | None:
    """``trace(W (P + A_cᵀ A_c)⁻¹)`` for every candidate ``c`` by the Woodbury identity (``P`` invertible;
    None if it is not): with ``C = P⁻¹``, ``B = A_c C``, ``S = I + B A_cᵀ`` the value is
    ``trace(W C) − trace(S⁻¹ B W Bᵀ)``: one small ``n × n`` solve per candidate instead of a ``p × p`` inverse."""
    sign, logdet = np.linalg.slogdet(P)
    if sign <= 0 or logdet < math.log(1e-300):
        return None
    C = np.linalg.inv(P)
    B = As @ C                                            # (c, n, p)
    S = np.eye(As.shape[1])[None] + B @ np.swapaxes(As, 1, 2)
    G = B @ W @ np.swapaxes(B, 1, 2)                      # (c, n, n)
    return float(np.einsum("ij,ji->", W, C)) - np.einsum("cii->c", np.linalg.solve(S, G))


def exchange_a_optimal(As: np.ndarray, picked: list[int], offsets: bool, W: np.ndarray, passes: int = 4,
                       g: np.ndarray | None = None, min_cos: float = 1.0) -> list[int]:
    """Fedorov-style exchange: swap single planned poses for candidates while :func:`a_criterion` drops."""
    cur = list(picked)
    AtA = np.einsum("cji,cjl->cil", As, As)

    def info(P: np.ndarray, s: np.ndarray, k: int) -> np.ndarray:
        return P - np.einsum("...ji,...jl->...il", s, s) / k if offsets else P

    best = float(a_criterion(information(As[cur], offsets)[None], W)[0])
    for _ in range(passes):
        improved = False
        for pos in range(len(cur)):
            rest = cur[:pos] + cur[pos + 1:]
            P = AtA[rest].sum(axis=0)
            s = As[rest].sum(axis=0)
            vals = None if offsets else _a_criterion_added(P, As, W)
            if vals is None:
                vals = a_criterion(info(P[None] + AtA, s[None] + As, len(cur)), W)
            vals[cur] = np.inf
            if g is not None:
                vals = np.where(separated(g, rest, min_cos), vals, np.inf)
            i = int(np.argmin(vals))
            if vals[i] < best * (1.0 - 1e-9):
                best = float(vals[i])
                cur[pos] = i
                improved = True
        if not improved:
            break
    return cur


def visiting_order(model: RobotModel, arm: str, q: np.ndarray) -> list[int]:
    """Order of the poses ``q`` (k, n): nearest neighbour (max joint distance) from the holding pose."""
    try:
        cur = np.asarray(model.hold_q(arm), dtype=float)
    except ModelError:  # a model without hold_q: start from the first pose
        cur = q[0]
    order: list[int] = []
    left = list(range(q.shape[0]))
    while left:
        j = min(left, key=lambda i: float(np.max(np.abs(q[i] - cur))))
        order.append(j)
        left.remove(j)
        cur = q[j]
    return order

r"""Weighted least squares with measured standard errors, rank handling and honest covariances.

Shared by the tool and the arm calibration. Rows are poses × joints: ``y = A x + e`` with
``e_i ~ N(0, s_i²)``, ``s_i`` the measured standard error of row ``i`` (the settle window's scatter
over ``√N``, floored). With ``Aw = A / s``, ``yw = y / s`` the whitened system and ``D`` the column
scaling that gives ``Aw`` unit column norms, the SVD ``Aw D = U S Vᵀ`` gives

.. math:: x = D V S^{-1} U^T y_w, \qquad C = D V S^{-2} V^T D .

Directions with ``s_i < rank_tol · s_1`` are not determined by the data: they are left out of the
solution (minimum norm) and reported by the caller. ``χ²_ν = rᵀ W r / (rows − rank)`` says
whether the model fits the measured scatter; the reported covariance is ``C · max(1, χ²_ν)``
(honest when the residual is larger than the noise explains; both are kept). The condition
number is ``s_1 / s_min`` of the column-scaled whitened regressor: it does not depend on the
units of the unknowns.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from iiwa_comanip.errors import CalibrationError

__all__ = ["WlsSolution", "solve_wls"]


@dataclass(frozen=True)
class WlsSolution:
    """Result of :func:`solve_wls`.

    ``x`` (p,); ``cov`` (p, p) as reported (scaled by ``max(1, chi2_reduced)``); ``cov_noise`` from
    the measured scatter only; ``residual`` (rows,) ``y − A x`` unweighted; ``chi2_reduced``;
    ``dof`` = rows − rank; ``rank``; ``condition_number``; ``singular_values`` of the column-scaled
    whitened regressor (descending); ``Vt`` its right singular vectors and ``col`` the column scale
    (``Aw D`` has unit columns, ``D = diag(1/col)``), to name badly determined directions.
    """

    x: np.ndarray
    cov: np.ndarray
    cov_noise: np.ndarray
    residual: np.ndarray
    chi2_reduced: float
    dof: int
    rank: int
    condition_number: float
    singular_values: np.ndarray
    Vt: np.ndarray
    col: np.ndarray
    scaled: np.ndarray

    @property
    def std(self) -> np.ndarray:
        """(p,) standard deviations from :attr:`cov`."""
        return np.sqrt(np.maximum(np.diag(self.cov), 0.0))

    @property
    def residual_rms(self) -> float:
        """RMS of the unweighted residual (the unit of ``y``)."""
        return float(np.sqrt(np.mean(self.residual ** 2)))


def solve_wls(A: np.ndarray, y: np.ndarray, s: np.ndarray, *, rank_tol: float = 1e-8) -> WlsSolution:
    """Weighted least squares ``min Σ ((y − A x)_i / s_i)²`` (module docstring).

    ``A`` (rows, p), ``y`` (rows,), ``s`` (rows,) > 0 standard errors.
    """
    A = np.asarray(A, dtype=float)
    y = np.asarray(y, dtype=float)
    s = np.asarray(s, dtype=float)
    if A.ndim != 2 or y.shape != (A.shape[0],) or s.shape != y.shape:
        raise CalibrationError(f"least squares: shapes A {A.shape}, y {y.shape}, s {s.shape} do not match")
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(y)) and np.all(s > 0)):
        raise CalibrationError("least squares: non-finite regressor or torque, or a standard error <= 0")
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
    return WlsSolution(x=x, cov=cov, cov_noise=cov_noise, residual=r, chi2_reduced=chi2, dof=dof, rank=rank,
                       condition_number=cond, singular_values=S, Vt=Vt, col=col, scaled=As)

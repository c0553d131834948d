r"""The residual at rest: each arm's estimated wrench with nobody touching, as a running estimate.

With the arms at rest and nobody touching, the force layer's per-arm wrench after tool compensation
(eq. 1-4: ``base_F_e``, ``base_T_e``, base frame) should be zero; what remains is the error of the
arm's gravity model, of the tool's calibration and of the torque sensors (plus the weight of a part
held while idle, which shows as ``f_z`` and tilting torques only). It is the figure that says
whether an arm needs ``calibrate-arm`` (``hw/bring-up.md``: p95 at most 1.5 N).

Estimate (per arm, O(1) per sample)
-----------------------------------
While the controller is idle (IDLE, ARRIVED or CANCELLED: the platform does not follow the arms),
each cycle's wrench ``w_k`` (6,) updates a running mean

.. math:: \bar w_k = \bar w_{k-1} + \frac{w_k - \bar w_{k-1}}{\min(k, N)}

(the exact mean of the first ``N`` samples, then an exponential average over about ``N`` samples:
``N = window_samples``, 1 s at 200 Hz). It starts over when the arm moves: when any joint is
farther than ``still_tol_rad`` from where the estimate started (a different pose has a different
residual), and whenever the controller is not idle (co-manipulating, teaching: an operator is
expected to touch; FAULT).

Reported (:meth:`RestResidual.as_dict`, ``status["arm_residual"]`` and the run summary), per arm:
``{"force_n": [fx, fy, fz], "torque_nm": [tx, ty, tz], "force_norm_n": |F|, "samples": k}`` in the
base frame [N, N·m], or ``None`` while there is no estimate (not idle, no sample yet, or the arm
just moved). :meth:`RestResidual.last` keeps each arm's latest estimate for the summary.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["RestResidual", "ResidualEstimate"]


@dataclass(frozen=True)
class ResidualEstimate:
    """One arm's residual at rest: force [N] and torque [N·m] in the base frame, from ``samples`` samples."""

    force_n: tuple[float, float, float]
    torque_nm: tuple[float, float, float]
    samples: int

    @property
    def force_norm_n(self) -> float:
        return math.sqrt(sum(f * f for f in self.force_n))

    def as_dict(self) -> dict[str, object]:
        """The status fields (stable: the tablet's details view renders them)."""
        return {"force_n": [round(v, 4) for v in self.force_n], "torque_nm": [round(v, 4) for v in self.torque_nm],
                "force_norm_n": round(self.force_norm_n, 4), "samples": self.samples}


class _Arm:
    __slots__ = ("w", "n", "q_ref")

    def __init__(self) -> None:
        self.w = [0.0] * 6                     # running mean (fx, fy, fz, tx, ty, tz)
        self.n = 0
        self.q_ref: list[float] | None = None

    def estimate(self) -> ResidualEstimate | None:
        if self.n == 0:
            return None
        w = self.w
        return ResidualEstimate((w[0], w[1], w[2]), (w[3], w[4], w[5]), self.n)


class RestResidual:
    """Running residual wrench at rest per arm (module docstring).

    ``window_samples`` N [samples] of the running mean; ``still_tol_rad``: a joint this far from where
    the estimate started restarts it. :meth:`update` is cheap enough for every control cycle (a few
    microseconds per arm).
    """

    def __init__(self, arms: Sequence[str], *, window_samples: int = 200, still_tol_rad: float = 0.005) -> None:
        if window_samples < 1 or not still_tol_rad > 0:
            raise ValueError(f"RestResidual: window_samples {window_samples} >= 1 and still_tol_rad "
                             f"{still_tol_rad} > 0 needed")
        self.arms = tuple(arms)
        self.window_samples = int(window_samples)
        self.still_tol_rad = float(still_tol_rad)
        self._state = {a: _Arm() for a in self.arms}
        self._last: dict[str, ResidualEstimate | None] = {a: None for a in self.arms}

    def update(self, arm: str, q: npt.ArrayLike, force_n: npt.ArrayLike, torque_nm: npt.ArrayLike) -> None:
        """One idle sample of ``arm``: joint positions [rad], compensated force [N] and torque [N·m] (base frame).

        Non-finite values restart the estimate of that arm (they are never averaged). Plain floats:
        a handful of numpy reductions would cost more than the arithmetic.
        """
        s = self._state[arm]
        qa = np.asarray(q, dtype=float).tolist()
        w = np.asarray(force_n, dtype=float).tolist() + np.asarray(torque_nm, dtype=float).tolist()
        if not all(math.isfinite(v) for v in w) or not all(math.isfinite(v) for v in qa):
            self._restart(arm)
            return
        ref = s.q_ref
        tol = self.still_tol_rad
        if ref is None or len(ref) != len(qa) or any(abs(a - b) > tol for a, b in zip(qa, ref)):
            self._restart(arm)
            s.q_ref = qa
        s.n += 1
        k = s.n if s.n < self.window_samples else self.window_samples
        m = s.w
        for i in range(6):
            m[i] += (w[i] - m[i]) / k

    def reset(self) -> None:
        """Forget the running estimates (the controller is not idle); :meth:`last` keeps them."""
        for a, s in self._state.items():
            if s.n or s.q_ref is not None:
                self._restart(a)

    def _restart(self, arm: str) -> None:
        s = self._state[arm]
        if s.n:
            self._last[arm] = s.estimate()
        s.w = [0.0] * 6
        s.n = 0
        s.q_ref = None

    def estimate(self, arm: str) -> ResidualEstimate | None:
        """The current estimate of ``arm`` (None: none running)."""
        return self._state[arm].estimate()

    def last(self, arm: str) -> ResidualEstimate | None:
        """The latest estimate of ``arm`` (the running one, else the one before the last restart; None: never
        idle with samples)."""
        e = self._state[arm].estimate()
        return e if e is not None else self._last[arm]

    def as_dict(self) -> dict[str, dict[str, object] | None]:
        """``{arm: {"force_n", "torque_nm", "force_norm_n", "samples"} | None}`` for the status."""
        out: dict[str, dict[str, object] | None] = {}
        for a in self.arms:
            e = self.estimate(a)
            out[a] = e.as_dict() if e is not None else None
        return out

    def summary(self) -> dict[str, dict[str, object] | None]:
        """The same fields from each arm's :meth:`last` estimate, for the run summary."""
        out: dict[str, dict[str, object] | None] = {}
        for a in self.arms:
            e = self.last(a)
            out[a] = e.as_dict() if e is not None else None
        return out

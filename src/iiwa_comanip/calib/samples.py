r"""Static samples of one arm: stillness detection, outlier rejection, one mean per pose.

Shared by the tool and the arm calibration (:mod:`iiwa_comanip.calib.tool`,
:mod:`iiwa_comanip.calib.arm`): a sample source yields ``(t [s], q (n,) [rad], tau (n,) [Nm])``;
:func:`collect_pose` waits until the arm is still at the planned pose and averages a settle window
(:func:`measure_window`) into a :class:`PoseMeasurement`.

A sample is *moving* when a joint speed between successive samples exceeds
``max_joint_speed_rad_s`` (or the arm is farther than ``pose_tolerance_rad`` from the planned
pose): the window restarts, moving samples are never used. After ``settle_s`` of stillness the
next ``window_s`` of samples are averaged; samples with a joint farther than ``outlier_sigma``
robust standard deviations (1.4826·MAD) from the window median are dropped as outliers. The
within-window scatter of each joint is measured, so the mean's standard error
``tau_std / √n_used`` is what the least squares weight by.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from iiwa_comanip.errors import CalibrationError

__all__ = ["Sample", "PoseMeasurement", "measure_window", "collect_pose"]

Sample = tuple[float, np.ndarray, np.ndarray]
"""One arm sample ``(t [s], q (n,) [rad], tau (n,) [Nm])``."""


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
                 timeout_s: float = 120.0, outlier_sigma: float = 5.0, label: str = "pose",
                 min_samples: int = 20) -> PoseMeasurement:
    """Consume ``(t, q, tau)`` samples until the arm has been still for ``settle_s + window_s``.

    Still: every joint speed between successive samples at most ``max_joint_speed_rad_s`` and, with
    ``target_q``, every joint within ``pose_tolerance_rad`` of it. Any moving sample restarts the
    wait; the first ``settle_s`` of a still stretch are dropped, the next ``window_s`` (and at least
    ``min_samples`` samples: a source that yields only the newest sample per poll skips some on a
    loaded machine) are averaged with :func:`measure_window`. Raises :class:`CalibrationError` if
    ``timeout_s`` of sample time pass without such a window, or the source ends.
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
        # the window is time, but at least min_samples long: a source that delivers only the latest
        # sample per poll (a loaded machine) may skip many
        if ts[-1] - ts[0] + (t - last_dt_t) >= window_s - 1e-9 and len(ts) >= min_samples:
            return measure_window(np.array(ts), np.array(qs), np.array(taus),
                                  max_joint_speed_rad_s=max_joint_speed_rad_s, outlier_sigma=outlier_sigma,
                                  n_moving=n_moving, min_samples=min_samples)
    raise CalibrationError(f"{label}: the sample source ended before a still window")

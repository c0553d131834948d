"""Pose sources: odometry, external, fused (latency, gating, rate limit, faults) and the must-hold numbers."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from iiwa_comanip.kinematics.mecanum import MecanumGeometry, ik
from iiwa_comanip.runtime.pose import (POSE_INCONSISTENT, POSE_JUMP, POSE_NAN, POSE_STALE, ExternalMeasurement,
                                       ExternalPose, FusedPose, FusionParams, OdometryPose, make_pose_source)

GEOM = MecanumGeometry()
DT = 0.005


def _codes(faults) -> set[str]:
    return {f.split(":")[0] for f in faults}


# ------------------------------------------------------------------ odometry
def test_odometry_straight_and_turn() -> None:
    odo = OdometryPose(GEOM, (1.0, 2.0, 0.0))
    w = ik(GEOM, 0.5, 0.0, 0.0)
    for k in range(201):
        est = odo.update(k * DT, w)
    assert (est.x, est.y, est.yaw) == pytest.approx((1.5, 2.0, 0.0), abs=1e-9)
    odo.reset((0.0, 0.0, 0.0))
    w = ik(GEOM, 0.0, 0.0, 0.5)
    for k in range(201, 201 + 200):
        est = odo.update(k * DT, w)
    # the first turning step averages the straight and the turning wheel speeds (trapezoid)
    assert est.yaw == pytest.approx(0.5 - 0.5 * 0.5 * DT, abs=1e-9)
    assert est.x == pytest.approx(0.5 * 0.5 * DT, abs=1e-6)
    assert est.faults == ()


def test_odometry_trapezoid_matches_a_ramp() -> None:
    """Wheel speeds ramping 0 -> v over 1 s: distance v/2 exactly (mean of successive samples)."""
    odo = OdometryPose(GEOM)
    for k in range(201):
        est = odo.update(k * DT, ik(GEOM, 0.4 * k / 200, 0.0, 0.0))
    assert est.x == pytest.approx(0.2, abs=1e-9)


def test_odometry_nan_wheels_fault_and_hold() -> None:
    odo = OdometryPose(GEOM)
    w = ik(GEOM, 1.0, 0.0, 0.0)
    odo.update(0.0, w)
    odo.update(0.1, w)
    est = odo.update(0.2, (math.nan, 0.0, 0.0, 0.0))
    assert _codes(est.faults) == {POSE_NAN}
    assert est.x == pytest.approx(0.2) and math.isfinite(est.y)
    est = odo.update(0.3, None)                      # no feedback: last speeds held
    assert est.x == pytest.approx(0.3) and est.faults == ()


# ------------------------------------------------------------------ external
def test_external_stale_jump_nan() -> None:
    ext = ExternalPose(FusionParams(max_age_s=0.2, max_jump_m=0.3))
    est = ext.update(0.0)
    assert _codes(est.faults) == {POSE_STALE} and math.isnan(est.x)
    ext.add_measurement(ExternalMeasurement(0.05, 1.0, 2.0, 0.1))
    est = ext.update(0.1)
    assert est.pose == pytest.approx((1.0, 2.0, 0.1)) and est.faults == () and est.external_age_s == pytest.approx(0.05)
    ext.add_measurement(ExternalMeasurement(0.15, 1.5, 2.0, 0.1))      # 0.5 m: refused
    est = ext.update(0.16)
    assert _codes(est.faults) == {POSE_JUMP} and est.x == 1.0
    assert ext.update(0.17).faults == ()                                # reported once
    ext.add_measurement(ExternalMeasurement(0.18, math.nan, 2.0, 0.1))
    assert _codes(ext.update(0.19).faults) == {POSE_NAN}
    assert _codes(ext.update(0.26).faults) == {POSE_STALE}             # 0.21 s since 0.05
    ext.reset((0, 0, 0))                                               # relocalize: next pose accepted
    ext.add_measurement(ExternalMeasurement(0.3, 5.0, 5.0, 0.0))
    assert ext.update(0.31).pose == (5.0, 5.0, 0.0)


# ------------------------------------------------------------------ fused
def _drive_fused(fp: FusedPose, v: tuple[float, float, float], t0: float, t1: float, *, true_scale: float = 1.0,
                 meas_every: int = 10, latency_s: float = 0.1, true0=(0.0, 0.0, 0.0), rng=None,
                 sigma: float = 0.0):
    """Constant odometric twist ``v``; the truth moves at ``true_scale * v``; external poses every
    ``meas_every`` cycles, ``latency_s`` old. Returns (estimates, true poses)."""
    from iiwa_comanip.kinematics.mecanum import integrate_odometry
    w = ik(GEOM, *v)
    true = true0
    hist = [(t0, true)]
    ests, trues = [], []
    n = int(round((t1 - t0) / DT))
    for k in range(1, n + 1):
        t = t0 + k * DT
        true = integrate_odometry(true, tuple(true_scale * c for c in v), DT)
        hist.append((t, true))
        if k % meas_every == 0 and t - latency_s >= t0:
            tm = t - latency_s
            j = int(round((tm - t0) / DT))
            p = hist[j][1]
            nz = rng.normal(0, sigma, 3) if rng is not None else (0, 0, 0)
            fp.add_measurement(ExternalMeasurement(tm, p[0] + nz[0], p[1] + nz[1], p[2] + nz[2] * 0.5,
                                                   (max(sigma, 1e-3) ** 2, 0.0, max(sigma, 1e-3) ** 2, 1e-4)))
        ests.append(fp.update(t, w))
        trues.append(true)
    return ests, trues


def test_fused_equals_odometry_without_measurements() -> None:
    fp = FusedPose(GEOM, FusionParams(required=False), (0.0, 0.0, 0.0))
    odo = OdometryPose(GEOM)
    w = ik(GEOM, 0.3, -0.2, 0.1)
    for k in range(400):
        a, b = fp.update(k * DT, w), odo.update(k * DT, w)
    assert a.pose == pytest.approx(b.pose, abs=1e-12)
    assert a.faults == ()          # not required: no stale fault


def test_fused_learns_slip_and_tracks_truth() -> None:
    """Noise-free delayed poses, 5 % slip: the slip scale is learnt and the error vanishes."""
    fp = FusedPose(GEOM, FusionParams(max_age_s=0.3), (0.0, 0.0, 0.0))
    fp.update(0.0, ik(GEOM, 0.8, 0.0, 0.0))
    ests, trues = _drive_fused(fp, (0.8, 0.0, 0.0), 0.0, 12.0, true_scale=0.95)
    assert fp.scales[0] == pytest.approx(0.95, abs=0.005)
    err = [math.hypot(e.x - t[0], e.y - t[1]) for e, t in zip(ests, trues)]
    assert max(err[-200:]) < 0.003
    # odometry alone would be 0.05 * 0.8 * 12 = 0.48 m off
    assert all(not e.faults for e in ests[100:])


def test_latency_is_applied_at_the_stamp() -> None:
    """A correct measurement 0.3 s old while moving at 1 m/s changes nothing (no false correction)."""
    fp = FusedPose(GEOM, FusionParams(max_age_s=1.0, estimate_scale=False), (0.0, 0.0, 0.0), )
    fp.update(0.0, ik(GEOM, 1.0, 0.0, 0.0))
    ests, trues = _drive_fused(fp, (1.0, 0.0, 0.0), 0.0, 2.0, latency_s=0.3)
    assert max(abs(e.x - t[0]) for e, t in zip(ests, trues)) < 1e-9


def test_correction_is_rate_limited() -> None:
    """A 0.2 m offset (under the jump bound) is released at <= max_correction_m_s, without a jump."""
    p = FusionParams(max_age_s=10.0, max_correction_m_s=0.1, max_jump_m=0.5, estimate_scale=False)
    fp = FusedPose(GEOM, p, (0.0, 0.0, 0.0))
    fp.reset((0.0, 0.0, 0.0), std_xy_m=1.0)           # very uncertain: the filter takes the measurement whole
    still = (0.0,) * 4
    est0 = fp.update(0.0, still)
    fp.update(0.005, still)
    fp.add_measurement(ExternalMeasurement(0.005, 0.2, 0.0, 0.0, (1e-6, 0.0, 1e-6, 1e-6)))
    assert fp.filter_pose[0] == pytest.approx(0.2, abs=1e-3)
    xs = [est0.x] + [fp.update(0.005 + k * DT, still).x for k in range(1, 601)]
    steps = np.diff(xs)
    assert steps.max() <= 0.1 * DT + 1e-12 and steps.min() >= 0.0
    assert xs[200] == pytest.approx(0.1, abs=1e-3)     # 1 s after: 0.1 m released
    assert xs[-1] == pytest.approx(0.2, abs=1e-3)


def test_fused_faults() -> None:
    p = FusionParams(max_age_s=0.2, max_jump_m=0.3)
    fp = FusedPose(GEOM, p, (0.0, 0.0, 0.0))
    est = fp.update(0.0, (0.0,) * 4)
    assert _codes(est.faults) == {POSE_STALE}          # required and nothing received yet
    fp.add_measurement(ExternalMeasurement(0.0, 0.01, 0.0, 0.0))
    assert fp.update(0.005, (0.0,) * 4).faults == ()
    fp.add_measurement(ExternalMeasurement(0.005, 1.0, 0.0, 0.0))      # 1 m jump
    est = fp.update(0.01, (0.0,) * 4)
    assert _codes(est.faults) == {POSE_JUMP} and abs(est.x) < 0.02
    fp.add_measurement(ExternalMeasurement(0.005, 0.0, 0.0, math.radians(20)))   # yaw jump
    assert _codes(fp.update(0.015, (0.0,) * 4).faults) == {POSE_JUMP}
    fp.add_measurement(ExternalMeasurement(0.005, math.nan, 0.0, 0.0))
    assert _codes(fp.update(0.02, (0.0,) * 4).faults) == {POSE_NAN}
    assert fp.refused_jump == 2 and fp.refused_nan == 1
    assert _codes(fp.update(0.25, (0.0,) * 4).faults) == {POSE_STALE}
    fp.add_measurement(ExternalMeasurement(-5.0, 0.0, 0.0, 0.0))        # before the history
    assert fp.too_old == 1


def test_first_external_pose_initializes() -> None:
    fp = FusedPose(GEOM, FusionParams(max_age_s=0.5))
    assert math.isnan(fp.update(0.0, (0.0,) * 4).x)
    fp.add_measurement(ExternalMeasurement(0.0, 3.0, 4.0, 1.0))         # far away: still accepted
    assert fp.update(0.005, (0.0,) * 4).pose == pytest.approx((3.0, 4.0, 1.0))


@settings(max_examples=25, deadline=None)
@given(st.floats(-0.25, 0.25), st.floats(-0.25, 0.25), st.floats(-0.15, 0.15))
def test_output_never_jumps(dx: float, dy: float, dyaw: float) -> None:
    """Whatever accepted correction arrives, the output moves at most (odometry + limit) per cycle."""
    p = FusionParams(max_age_s=10.0, max_jump_m=0.4, max_jump_rad=0.2)
    fp = FusedPose(GEOM, p, (0.0, 0.0, 0.0))
    fp.reset((0.0, 0.0, 0.0), std_xy_m=1.0, std_yaw_rad=1.0)
    v = (0.5, 0.0, 0.0)
    w = ik(GEOM, *v)
    prev = fp.update(0.0, w)
    for k in range(1, 120):
        t = k * DT
        if k % 20 == 0:
            fp.add_measurement(ExternalMeasurement(t - 0.05, prev.x + dx, prev.y + dy, prev.yaw + dyaw,
                                                   (1e-6, 0.0, 1e-6, 1e-6)))
        est = fp.update(t, w)
        assert math.hypot(est.x - prev.x, est.y - prev.y) <= 0.5 * DT * 1.6 + p.max_correction_m_s * DT + 1e-9
        assert abs(math.remainder(est.yaw - prev.yaw, 2 * math.pi)) <= p.max_correction_rad_s * DT + 1e-9
        prev = est


def test_make_pose_source_from_config() -> None:
    sec = SimpleNamespace(source="fused", initial_x_m=1.0, initial_y_m=2.0, initial_yaw_deg=90.0,
                          external_max_age_s=0.3, external_required=False, max_jump_m=0.4, max_jump_deg=12.0,
                          max_correction_m_s=0.05, max_correction_deg_s=3.0, gate_chi2=20.0, gate_streak=4)
    src = make_pose_source(sec, GEOM)
    assert isinstance(src, FusedPose) and src.params.max_jump_rad == pytest.approx(math.radians(12))
    assert (src.params.gate_chi2, src.params.gate_streak) == (20.0, 4)
    assert src.update(0.0, (0.0,) * 4).pose == pytest.approx((1.0, 2.0, math.pi / 2))
    assert isinstance(make_pose_source(SimpleNamespace(**{**vars(sec), "source": "odometry"}), GEOM), OdometryPose)
    assert isinstance(make_pose_source(SimpleNamespace(**{**vars(sec), "source": "external"}), GEOM), ExternalPose)


def test_fused_polls_a_receiver_on_loopback() -> None:
    from iiwa_comanip.hw.pose_stream import PoseStreamReceiver, PoseStreamSender
    with PoseStreamReceiver("127.0.0.1", 0) as rx, PoseStreamSender("127.0.0.1", rx.port) as tx:
        fp = FusedPose(GEOM, FusionParams(max_age_s=0.5), receiver=rx)
        for _ in range(3):                    # the receiver adopts a stream after 3 datagrams in order
            tx.send(123.0, 2.0, 1.0, 0.5)
        for k in range(2000):
            est = fp.update(k * DT, (0.0,) * 4)
            if fp.accepted:
                break
        assert est.pose == pytest.approx((2.0, 1.0, 0.5)) and est.faults == ()


# ------------------------------------------------------------------ Mahalanobis gate (#14 item 3)
def _converged(rng: np.random.Generator, params: FusionParams | None = None) -> tuple[FusedPose, float]:
    """A fused source standing at (1, 2, 0.3), 2 s of 20 Hz poses with 2 cm / 1 deg noise."""
    fp = FusedPose(GEOM, params or FusionParams(), pose=(1.0, 2.0, 0.3))
    cov = (4e-4, 0.0, 4e-4, math.radians(1.0) ** 2)
    t = 0.0
    for k in range(400):
        t = k * DT
        fp.update(t, (0.0,) * 4)
        if k % 10 == 5:
            fp.add_measurement(ExternalMeasurement(t, 1.0 + rng.normal(0, 0.02), 2.0 + rng.normal(0, 0.02),
                                                   0.3 + rng.normal(0, math.radians(1.0)), cov))
    return fp, t


def test_forged_pose_with_a_tiny_covariance_moves_nothing() -> None:
    """#14 problem 3 rerun: a pose 0.19 m off claiming 0.1 mm accuracy, then a stream of them."""
    fp, t = _converged(np.random.default_rng(1))
    before = fp.filter_pose
    forged = ExternalMeasurement(t, 1.0 + 0.19, 2.0, 0.3, (1e-8, 0.0, 1e-8, 1e-8))
    fp.add_measurement(forged)
    assert fp.refused_gate == 1 and fp.filter_pose == before
    est = fp.update(t + DT, (0.0,) * 4)
    assert POSE_INCONSISTENT not in _codes(est.faults)          # one refused pose is no fault
    for k in range(2, 40):
        tk = t + k * DT
        fp.add_measurement(ExternalMeasurement(tk, 1.19, 2.0, 0.3, (1e-8, 0.0, 1e-8, 1e-8)))
        est = fp.update(tk, (0.0,) * 4)
    assert POSE_INCONSISTENT in _codes(est.faults) and fp.refused_gate == 39
    assert math.hypot(est.x - 1.0, est.y - 2.0) < 0.02
    assert fp.as_dict()["refused_gate"] == 39
    # the forger stops: the genuine stream passes the gate again and the fault condition is gone
    tk = t + 40 * DT
    fp.add_measurement(ExternalMeasurement(tk, 1.0, 2.0, 0.3, (4e-4, 0.0, 4e-4, 3e-4)))
    assert POSE_INCONSISTENT not in _codes(fp.update(tk, (0.0,) * 4).faults)


def test_gate_streak_needs_consecutive_refusals() -> None:
    fp, t = _converged(np.random.default_rng(2), FusionParams(gate_streak=3))
    codes = []
    for k in range(1, 13):                # forged, forged, genuine, forged, forged, genuine, ...
        tk = t + k * DT
        x = 1.0 if k % 3 == 0 else 1.5 * 0 + 1.25
        fp.add_measurement(ExternalMeasurement(tk, x, 2.0, 0.3, (4e-4, 0.0, 4e-4, 3e-4)))
        codes.append(POSE_INCONSISTENT in _codes(fp.update(tk, (0.0,) * 4).faults))
    assert not any(codes) and fp.refused_gate == 8


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), sigma=st.floats(0.005, 0.05))
def test_genuine_noise_passes_the_gate(seed: int, sigma: float) -> None:
    """Poses with the noise their covariance states are refused at the gate's rate (99.9 %: about 1 in
    1000), never in a streak."""
    rng = np.random.default_rng(seed)
    fp = FusedPose(GEOM, FusionParams(), pose=(0.0, 0.0, 0.0))
    cov = (sigma ** 2, 0.0, sigma ** 2, math.radians(1.0) ** 2)
    faults = set()
    for k in range(4000):
        t = k * DT
        faults |= _codes(fp.update(t, (0.0,) * 4).faults)
        if k % 10 == 0:
            fp.add_measurement(ExternalMeasurement(t, rng.normal(0, sigma), rng.normal(0, sigma),
                                                   rng.normal(0, math.radians(1.0)), cov))
    assert fp.refused_gate <= 3 and POSE_INCONSISTENT not in faults

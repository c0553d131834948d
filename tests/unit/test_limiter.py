"""Motion limiter (ruckig velocity interface, phase sync) and the braking-distance helpers."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from iiwa_comanip.errors import FieldError, LimiterError
from iiwa_comanip.limiter import MotionLimiter, MotionLimits, max_speed_for_distance, stopping_distance_m

DT = 0.005
LIM = MotionLimits(max_accel_m_s2=0.8, max_jerk_m_s3=3.0, max_angular_accel_rad_s2=1.0, max_angular_jerk_rad_s3=4.0,
                   estop_decel_m_s2=2.0, estop_jerk_m_s3=20.0, estop_angular_decel_rad_s2=3.0,
                   estop_angular_jerk_rad_s3=30.0)
A_MAX = np.array([0.8, 0.8, 1.0])
J_MAX = np.array([3.0, 3.0, 4.0])
A_ESTOP = np.array([2.0, 2.0, 3.0])
J_ESTOP = np.array([20.0, 20.0, 30.0])
TOL = 1e-9


def run(lim: MotionLimiter, targets: list[tuple[float, float, float]], emergency: bool = False) -> np.ndarray:
    return np.array([lim.step(t, emergency=emergency) for t in targets])


def check_limits(v: np.ndarray, v0: np.ndarray, a0: np.ndarray, a_max: np.ndarray, j_max: np.ndarray) -> None:
    """Finite differences of the output: |Δv/dt| <= a_max and |Δ²v/dt²| <= j_max per axis."""
    vv = np.vstack([v0 - a0 * DT, v0, v])  # a virtual sample before v0 carries the initial acceleration
    acc = np.diff(vv, axis=0) / DT
    jerk = np.diff(acc, axis=0) / DT
    assert np.all(np.abs(acc[1:]) <= a_max * (1 + 1e-6) + TOL)
    assert np.all(np.abs(jerk[1:]) <= j_max * (1 + 1e-6) + 1e-6)


# ----------------------------------------------------------------------------- limiter
def test_reaches_the_target_with_the_s_curve_duration() -> None:
    lim = MotionLimiter(DT, LIM)
    out = run(lim, [(1.0, 0.0, 0.0)] * 400)
    # 0 -> 1 m/s with a = 0.8, j = 3: t = v/a + a/j = 1.25 + 0.267 = 1.517 s = 303.3 cycles
    first = int(np.argmax(np.abs(out[:, 0] - 1.0) < 1e-9))
    assert 303 <= first <= 305
    np.testing.assert_allclose(out[-1], (1.0, 0.0, 0.0), atol=1e-12)
    check_limits(out, np.zeros(3), np.zeros(3), A_MAX, J_MAX)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-0.8, 0.8), st.integers(1, 120)),
                min_size=1, max_size=5))
def test_respects_accel_and_jerk_for_any_target_sequence(segments: list[tuple[float, float, float, int]]) -> None:
    lim = MotionLimiter(DT, LIM)
    targets = [(x, y, w) for x, y, w, n in segments for _ in range(n)]
    check_limits(run(lim, targets), np.zeros(3), np.zeros(3), A_MAX, J_MAX)


def assert_on_the_line(out: np.ndarray, v0: np.ndarray, target: np.ndarray) -> None:
    """Every output lies on the segment v0 -> target, monotonically, and ends at the target."""
    dv = target - v0
    n2 = float(dv @ dv)
    lam = (out - v0) @ dv / n2                # projection on the direction of the change
    np.testing.assert_allclose(out, v0 + np.outer(lam, dv), atol=1e-9)
    assert np.all(lam >= -1e-12) and np.all(lam <= 1 + 1e-12)
    assert np.all(np.diff(lam) >= -1e-12)     # monotone: never overshoots nor backs up
    np.testing.assert_allclose(out[-1], target, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-0.8, 0.8))
@example(0.0, 0.5, 0.65625)     # found by hypothesis: omega_z the slowest axis, v_y the jerk-limited one
@example(0.5, 0.0, 0.65625)     # the same with v_x
@example(0.0, 0.4375, 0.5625)   # reported in #12 item 5, the same kind
@example(1.2, -0.3, 0.1)        # v_x slowest, v_y and omega_z follow
@example(0.3, 0.3, -0.8)        # omega_z both slowest and limiting
@example(0.0, 0.0, 0.4)         # a single axis
def test_keeps_direction_from_rest(vx: float, vy: float, wz: float) -> None:
    target = np.array([vx, vy, wz])
    if float(target @ target) < 1e-6:
        return
    lim = MotionLimiter(DT, LIM)
    out = run(lim, [tuple(target)] * 500)
    assert_on_the_line(out, np.zeros(3), target)
    check_limits(out, np.zeros(3), np.zeros(3), A_MAX, J_MAX)


@settings(max_examples=40, deadline=None)
@given(st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-0.8, 0.8)))
@example((0.0, 0.5, 0.65625))
@example((0.5, 0.0, 0.65625))
@example((1.5, -1.5, 0.8))
def test_emergency_stop_keeps_the_direction_of_motion(v0: tuple[float, float, float]) -> None:
    """From any steady twist, the e-stop brakes along a straight line to zero (the platform stops along its
    direction of motion), whichever axes limit, within the e-stop limits."""
    v0a = np.array(v0)
    if float(v0a @ v0a) < 1e-6:
        return
    lim = MotionLimiter(DT, LIM)
    lim.reset(v0)
    out = run(lim, [(0.0, 0.0, 0.0)] * 400, emergency=True)
    assert_on_the_line(out, v0a, np.zeros(3))
    check_limits(out, v0a, np.zeros(3), A_ESTOP, J_ESTOP)


def test_emergency_stops_faster_and_shorter() -> None:
    def stop(emergency: bool) -> tuple[int, float, np.ndarray]:
        lim = MotionLimiter(DT, LIM)
        lim.reset((1.0, 0.0, 0.4))
        out = run(lim, [(0.0, 0.0, 0.0)] * 600, emergency=emergency)
        n = int(np.argmax(np.all(np.abs(out) < 1e-9, axis=1)))
        dist = float(np.sum(out[:, 0]) * DT)
        check_limits(out, np.array([1.0, 0.0, 0.4]), np.zeros(3),
                     A_ESTOP if emergency else A_MAX, J_ESTOP if emergency else J_MAX)
        return n, dist, out
    n_normal, d_normal, _ = stop(False)
    n_estop, d_estop, _ = stop(True)
    # normal: 1/0.8 + 0.8/3 = 1.52 s; e-stop: 1/2 + 2/20 = 0.6 s
    assert n_normal * DT == pytest.approx(1.517, abs=0.011)
    assert n_estop * DT == pytest.approx(0.6, abs=0.011)
    assert d_estop < d_normal
    assert d_estop == pytest.approx(stopping_distance_m(1.0, 2.0, 20.0), rel=0.01)
    assert d_normal == pytest.approx(stopping_distance_m(1.0, 0.8, 3.0), rel=0.01)


def test_emergency_ignores_the_target_and_can_return_to_normal() -> None:
    lim = MotionLimiter(DT, LIM)
    run(lim, [(0.5, 0.0, 0.0)] * 300)
    v_before = lim.twist[0]
    out = run(lim, [(1.0, 1.0, 1.0)] * 20, emergency=True)
    assert np.all(np.diff(out[:, 0]) <= 0) and out[-1, 0] < v_before
    assert lim.acceleration[0] < -LIM.max_accel_m_s2  # braking harder than the normal profile allows
    # back to normal with a target: finite acceleration ramps back inside the normal limits at the normal jerk
    out2 = run(lim, [(0.5, 0.0, 0.0)] * 600)
    np.testing.assert_allclose(out2[-1], (0.5, 0.0, 0.0), atol=1e-9)
    acc = np.diff(out2[:, 0]) / DT
    assert np.all(np.abs(np.diff(acc)) / DT <= 3.0 * (1 + 1e-6) + 1e-6)


def test_reset_and_state() -> None:
    lim = MotionLimiter(DT, LIM)
    lim.reset((0.3, -0.2, 0.1))
    assert lim.twist == (0.3, -0.2, 0.1) and lim.acceleration == (0.0, 0.0, 0.0)
    v = lim.step((0.3, -0.2, 0.1))
    assert v == pytest.approx((0.3, -0.2, 0.1))
    lim.reset()
    assert lim.step((0.0, 0.0, 0.0)) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError):
        lim.reset((math.nan, 0.0, 0.0))


def test_set_limits_applies_next_step() -> None:
    lim = MotionLimiter(DT, LIM)
    slow = replace(LIM, max_accel_m_s2=0.2, max_jerk_m_s3=1.0)
    lim.set_limits(slow)
    out = run(lim, [(1.0, 0.0, 0.0)] * 400)
    check_limits(out, np.zeros(3), np.zeros(3), np.array([0.2, 0.2, 1.0]), np.array([1.0, 1.0, 4.0]))
    assert np.max(np.diff(out[:, 0])) / DT == pytest.approx(0.2, rel=1e-6)  # the new limit is reached
    assert lim.limits is slow


def test_non_finite_target_raises_and_leaves_state() -> None:
    lim = MotionLimiter(DT, LIM)
    run(lim, [(0.5, 0.0, 0.0)] * 50)
    before = (lim.twist, lim.acceleration)
    with pytest.raises(LimiterError, match="non-finite"):
        lim.step((math.nan, 0.0, 0.0))
    assert (lim.twist, lim.acceleration) == before
    lim.step((math.nan, 0.0, 0.0), emergency=True)  # the target is ignored in an emergency
    assert lim.acceleration[0] < before[1][0]         # braking starts (jerk-limited, so v may still rise)
    out = run(lim, [(math.nan, 0.0, 0.0)] * 100, emergency=True)
    assert np.all(np.abs(out[-1]) < 1e-12)


def test_limits_validation() -> None:
    with pytest.raises(FieldError) as exc:
        replace(LIM, estop_jerk_m_s3=0.0)
    assert exc.value.key == "estop_jerk_m_s3"
    with pytest.raises(ValueError, match="dt_s"):
        MotionLimiter(0.0, LIM)


def test_from_profile_copies_the_fields() -> None:
    import tomllib
    from pathlib import Path

    from iiwa_comanip.layers.force import ForceProfile
    toml = Path(__file__).resolve().parents[2] / "config" / "profiles.toml"
    TRANSIT = ForceProfile.from_mapping("transit", tomllib.loads(toml.read_text())["profile"]["transit"])
    m = MotionLimits.from_profile(TRANSIT)
    assert (m.max_accel_m_s2, m.estop_angular_jerk_rad_s3) == (TRANSIT.max_accel_m_s2,
                                                                TRANSIT.estop_angular_jerk_rad_s3)


# ----------------------------------------------------------------------------- braking distance
def test_stopping_distance_values() -> None:
    assert stopping_distance_m(1.0, 2.0, 20.0, 0.03) == pytest.approx(0.03 + 0.05 + 0.25)
    assert stopping_distance_m(-1.0, 2.0, 20.0) == pytest.approx(0.3)
    assert stopping_distance_m(0.0, 2.0, 20.0, 0.1) == 0.0
    # no jerk limit, no latency: v²/(2a)
    assert stopping_distance_m(2.0, 1.0, math.inf) == pytest.approx(2.0)
    assert max_speed_for_distance(2.0, 1.0, math.inf) == pytest.approx(math.sqrt(2 * 1.0 * 2.0))
    assert max_speed_for_distance(0.0, 1.0, 5.0) == 0.0 and max_speed_for_distance(-1.0, 1.0, 5.0) == 0.0
    assert max_speed_for_distance(math.inf, 1.0, 5.0) == math.inf
    with pytest.raises(ValueError, match="decel"):
        stopping_distance_m(1.0, 0.0, 5.0)


@given(st.floats(1e-6, 10.0), st.floats(0.05, 5.0), st.floats(0.1, 100.0), st.floats(0.0, 0.2))
def test_max_speed_inverts_stopping_distance(d: float, a: float, j: float, tl: float) -> None:
    v = max_speed_for_distance(d, a, j, tl)
    assert stopping_distance_m(v, a, j, tl) == pytest.approx(d, rel=1e-9)


@settings(max_examples=25, deadline=None)
@given(st.floats(0.01, 1.5))
def test_stopping_distance_bounds_the_limiters_e_stop(v0: float) -> None:
    """The formula is conservative for ruckig's jerk-limited stop, also when v < a²/j (no constant-decel phase)."""
    lim = MotionLimiter(DT, LIM)
    lim.reset((v0, 0.0, 0.0))
    out = run(lim, [(0.0, 0.0, 0.0)] * 200, emergency=True)
    # distance travelled by the command, trapezoidal between samples
    v = np.concatenate([[v0], out[:, 0]])
    dist = float(np.sum(0.5 * (v[1:] + v[:-1])) * DT)
    assert dist <= stopping_distance_m(v0, 2.0, 20.0) * (1 + 1e-3) + 1e-9
    assert abs(out[-1, 0]) < 1e-12

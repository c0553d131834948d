"""Mecanum kinematics: IK values, IK∘FK identity, direction-keeping saturation, exact odometry."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from iiwa_comanip.kinematics.mecanum import MecanumGeometry, fk, ik, integrate_odometry, saturate

GEOM = MecanumGeometry()  # r 0.1, lx 0.45, ly 0.3, 20 rad/s

speeds = st.floats(-3.0, 3.0)
geoms = st.builds(MecanumGeometry, st.floats(0.03, 0.3), st.floats(0.1, 1.0), st.floats(0.1, 1.0),
                  st.floats(1.0, 50.0))


def test_defaults_fit_the_platform() -> None:
    assert (GEOM.wheel_radius_m, GEOM.lx_m, GEOM.ly_m) == (0.1, 0.45, 0.3)
    assert GEOM.L_m == pytest.approx(0.75)


def test_ik_known_values() -> None:
    assert ik(GEOM, 1.0, 0.0, 0.0) == pytest.approx((10.0, 10.0, 10.0, 10.0))
    # strafe left: FL and RR backward, FR and RL forward
    assert ik(GEOM, 0.0, 0.5, 0.0) == pytest.approx((-5.0, 5.0, -5.0, 5.0))
    # turn CCW: left wheels backward, right wheels forward, |w| = L ω / r
    assert ik(GEOM, 0.0, 0.0, 1.0) == pytest.approx((-7.5, 7.5, 7.5, -7.5))


@given(geoms, speeds, speeds, speeds)
def test_fk_inverts_ik(geom: MecanumGeometry, vx: float, vy: float, wz: float) -> None:
    assert fk(geom, ik(geom, vx, vy, wz)) == pytest.approx((vx, vy, wz), abs=1e-12)


def test_fk_is_least_squares_for_inconsistent_wheels() -> None:
    """One wheel off by e: the residual of the LS fit is orthogonal to the IK columns (normal equations)."""
    w = list(ik(GEOM, 0.3, -0.2, 0.4))
    w[0] += 1.0
    twist = fk(GEOM, w)
    res = [a - b for a, b in zip(w, ik(GEOM, *twist))]
    r, L = GEOM.wheel_radius_m, GEOM.L_m
    cols = ((1 / r,) * 4, (-1 / r, 1 / r, -1 / r, 1 / r), (-L / r, L / r, L / r, -L / r))
    for c in cols:
        assert sum(ci * ri for ci, ri in zip(c, res)) == pytest.approx(0.0, abs=1e-12)
    assert [abs(x) for x in res] == pytest.approx([0.25] * 4)


@given(geoms, speeds, speeds, speeds)
def test_saturation_keeps_direction_and_bounds(geom: MecanumGeometry, vx: float, vy: float, wz: float) -> None:
    wheels = ik(geom, vx, vy, wz)
    sat, s = saturate(geom, wheels)
    assert 0.0 < s <= 1.0 or (s == 1.0 and max(map(abs, wheels)) == 0.0)
    assert max(abs(w) for w in sat) <= geom.max_wheel_speed_rad_s * (1 + 1e-12)
    if s < 1.0:
        assert max(abs(w) for w in sat) == pytest.approx(geom.max_wheel_speed_rad_s)
    else:
        assert sat == pytest.approx(wheels)
    out = fk(geom, sat)
    assert out == pytest.approx((s * vx, s * vy, s * wz), abs=1e-9)


def test_saturation_example_and_non_finite() -> None:
    sat, s = saturate(GEOM, ik(GEOM, 1.5, 1.0, 0.0))  # FR = RL = 25 rad/s > 20
    assert s == pytest.approx(0.8)
    assert fk(GEOM, sat) == pytest.approx((1.2, 0.8, 0.0))
    assert saturate(GEOM, (math.nan, 0.0, 0.0, 0.0)) == ((0.0, 0.0, 0.0, 0.0), 0.0)


def test_geometry_validation() -> None:
    with pytest.raises(ValueError, match="lx_m"):
        MecanumGeometry(lx_m=0.0)


# ----------------------------------------------------------------------------- odometry
def test_straight_line_with_heading() -> None:
    pose = (1.0, 2.0, math.pi / 2)  # facing +y in the map
    for _ in range(100):
        pose = integrate_odometry(pose, (0.5, 0.1, 0.0), 0.01)
    assert pose == pytest.approx((1.0 - 0.1, 2.0 + 0.5, math.pi / 2), abs=1e-12)


@pytest.mark.parametrize("steps", [1, 7, 1000])
def test_circle_is_exact_for_any_step(steps: int) -> None:
    """vx = 0.5 m/s, wz = 0.5 rad/s: a circle of radius 1 m centred at (0, 1); a full turn returns home."""
    T = 2 * math.pi / 0.5
    pose = (0.0, 0.0, 0.0)
    for _ in range(steps):
        pose = integrate_odometry(pose, (0.5, 0.0, 0.5), T / steps)
    assert pose == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)
    quarter = integrate_odometry((0.0, 0.0, 0.0), (0.5, 0.0, 0.5), T / 4)
    assert quarter == pytest.approx((1.0, 1.0, math.pi / 2), abs=1e-12)


def test_lateral_circle() -> None:
    """vy = 0.5 m/s, wz = 0.5 rad/s: a quarter turn ends at (−1, 1) facing +y."""
    pose = integrate_odometry((0.0, 0.0, 0.0), (0.0, 0.5, 0.5), math.pi)
    assert pose == pytest.approx((-1.0, 1.0, math.pi / 2), abs=1e-12)


@given(speeds, speeds, st.floats(-1e-3, 1e-3), st.floats(0.0, 0.1))
def test_small_omega_is_continuous(vx: float, vy: float, wz: float, dt: float) -> None:
    """The series branch (|wz dt| < 1e-4) agrees with the closed form; wz = 0 is a straight line."""
    a = integrate_odometry((0.3, -0.2, 0.7), (vx, vy, wz), dt)
    th = wz * dt
    if abs(th) > 1e-12:
        s, c = math.sin(th) / wz, 2 * math.sin(th / 2) ** 2 / wz  # cancellation-free 1 - cos
    else:
        s, c = dt, 0.0
    bx, by = s * vx - c * vy, c * vx + s * vy
    ref = (0.3 + math.cos(0.7) * bx - math.sin(0.7) * by, -0.2 + math.sin(0.7) * bx + math.cos(0.7) * by, 0.7 + th)
    assert a == pytest.approx(ref, abs=1e-12)

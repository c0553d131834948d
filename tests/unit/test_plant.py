"""Simulated platform plant and simulated arms."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from iiwa_comanip.errors import ConfigError
from iiwa_comanip.sim.plant import (DriveRamp, LocalizationParams, PlatformParams, PlatformPlant,
                                    se2_integrate, twist_to_wheels, wheels_to_twist)

P = PlatformParams(wheel_radius_m=0.1, lx_m=0.4, ly_m=0.3)


def run(plant: PlatformPlant, twist: tuple[float, float, float], t: float, dt: float = 0.005) -> None:
    plant.command(twist_to_wheels(P, *twist))
    for _ in range(round(t / dt)):
        plant.step(dt)


@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1))
def test_fk_inverts_ik(vx: float, vy: float, wz: float) -> None:
    assert wheels_to_twist(P, twist_to_wheels(P, vx, vy, wz)) == pytest.approx((vx, vy, wz), abs=1e-12)


def test_straight_line_exact_with_ideal_drives() -> None:
    plant = PlatformPlant(P, (1.0, 2.0, math.pi / 2))
    run(plant, (0.5, 0.0, 0.0), 4.0)
    x, y, yaw = plant.true_pose
    assert (x, y, yaw) == pytest.approx((1.0, 4.0, math.pi / 2), abs=1e-9)
    assert plant.true_twist == pytest.approx((0.5, 0.0, 0.0))


def test_rotation_in_place_and_arc_exact() -> None:
    plant = PlatformPlant(P)
    run(plant, (0.0, 0.0, math.pi / 4), 2.0)          # quarter turn
    assert plant.true_pose == pytest.approx((0.0, 0.0, math.pi / 2), abs=1e-9)
    plant = PlatformPlant(P)
    run(plant, (0.5, 0.0, 0.5), math.pi)              # about a half circle of radius 1 m
    t = round(math.pi / 0.005) * 0.005
    assert plant.true_pose[0] == pytest.approx(math.sin(0.5 * t), abs=1e-9)
    assert plant.true_pose[1] == pytest.approx(1.0 - math.cos(0.5 * t), abs=1e-9)


def test_se2_integrate_small_angle_limit_is_continuous() -> None:
    a = se2_integrate((0, 0, 0), (1.0, 0.3, 1e-10), 1.0)
    b = se2_integrate((0, 0, 0), (1.0, 0.3, 1e-7), 1.0)
    assert a == pytest.approx(b, abs=1e-6)


def test_ramp_respects_accel_and_decel_limits() -> None:
    ramp = DriveRamp(accel_rad_s2=10.0, decel_rad_s2=20.0)
    dt = 0.005
    prev = np.zeros(4)
    target = np.array([5.0, -5.0, 2.0, 0.0])
    for _ in range(40):                                 # 0.2 s: 10*0.2 = 2 rad/s reached
        v = ramp.step(target, dt).copy()
        assert np.all(np.abs(v - prev) <= 10.0 * dt + 1e-12)
        prev = v
    assert v == pytest.approx([2.0, -2.0, 2.0, 0.0])
    for _ in range(200):
        v = ramp.step(target, dt).copy()
    assert v == pytest.approx(target)
    # reverse: through zero at the deceleration limit, then accelerate
    target = -target
    v = ramp.step(target, dt).copy()
    assert v[0] == pytest.approx(5.0 - 20.0 * dt)
    steps_to_zero = 5.0 / 20.0 / dt                     # 50 steps
    for _ in range(int(steps_to_zero) - 1):
        v = ramp.step(target, dt).copy()
    assert v[0] == pytest.approx(0.0, abs=1e-9)
    v = ramp.step(target, dt).copy()
    assert v[0] == pytest.approx(-10.0 * dt)


def test_ramp_first_order_lag() -> None:
    ramp = DriveRamp(accel_rad_s2=math.inf, decel_rad_s2=math.inf, tau_s=0.1)
    for _ in range(20):                                 # one time constant
        v = ramp.step(np.full(4, 1.0), 0.005)
    assert v == pytest.approx(np.full(4, 1.0 - math.exp(-1.0)))


def test_plant_with_ramp_lags_and_stops_within_braking_distance() -> None:
    ramp = DriveRamp(accel_rad_s2=10.0, decel_rad_s2=10.0)     # 1 m/s^2 at the wheel rim
    plant = PlatformPlant(P, ramp=ramp)
    run(plant, (1.0, 0.0, 0.0), 1.0)                   # ramps up in exactly 1 s: x = 0.5 m
    assert plant.true_pose[0] == pytest.approx(0.5, abs=1e-9)
    run(plant, (0.0, 0.0, 0.0), 2.0)                   # brake: another v^2/2a = 0.5 m
    assert plant.true_pose[0] == pytest.approx(1.0, abs=1e-9)
    assert plant.true_twist == pytest.approx((0, 0, 0))


def test_given_wheel_velocities_override_the_ramp() -> None:
    plant = PlatformPlant(P, ramp=DriveRamp(accel_rad_s2=1.0, decel_rad_s2=1.0))
    w = twist_to_wheels(P, 0.0, 0.4, 0.0)
    for _ in range(100):
        plant.step(0.01, w)
    assert plant.true_pose == pytest.approx((0.0, 0.4, 0.0), abs=1e-9)
    assert plant.true_wheel_rad_s == pytest.approx(w)


def test_slip_makes_odometry_drift_from_truth() -> None:
    plant = PlatformPlant(P, slip=(0.0, 0.1, 0.0))
    run(plant, (0.0, 0.5, 0.0), 2.0)
    assert plant.odometry_pose() == pytest.approx((0.0, 1.0, 0.0), abs=1e-9)
    assert plant.true_pose == pytest.approx((0.0, 0.9, 0.0), abs=1e-9)


def test_localization_latency_and_noise_apart_from_truth() -> None:
    plant = PlatformPlant(P, localization=LocalizationParams(latency_s=0.1), rng=None)
    run(plant, (1.0, 0.0, 0.0), 1.0)
    assert plant.true_pose[0] == pytest.approx(1.0)
    assert plant.measured_pose()[0] == pytest.approx(0.9, abs=1e-9)
    noisy = PlatformPlant(P, localization=LocalizationParams(sigma_xy_m=0.02),
                          rng=np.random.default_rng(3))
    errs = []
    noisy.command(twist_to_wheels(P, 0.5, 0.0, 0.0))
    for _ in range(2000):
        noisy.step(0.005)
        errs.append(noisy.measured_pose()[1] - noisy.true_pose[1])
    assert np.std(errs) == pytest.approx(0.02, rel=0.1)
    with pytest.raises(ConfigError):
        PlatformPlant(P, localization=LocalizationParams(sigma_xy_m=0.02))


def test_bad_parameters_are_named() -> None:
    with pytest.raises(ConfigError, match="slip"):
        PlatformPlant(P, slip=1.0)
    with pytest.raises(ConfigError, match="wheel_radius_m"):
        PlatformParams(wheel_radius_m=0.0)
    with pytest.raises(ConfigError, match="accel_rad_s2"):
        DriveRamp(accel_rad_s2=-1.0)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-20, 20), min_size=4, max_size=4), st.floats(1e-3, 0.05))
def test_ramp_never_exceeds_limits(target: list[float], dt: float) -> None:
    ramp = DriveRamp(accel_rad_s2=15.0, decel_rad_s2=25.0)
    ramp.velocity_rad_s[:] = ramp.ramp_rad_s[:] = [3.0, -3.0, 0.0, 10.0]
    prev = ramp.velocity_rad_s.copy()
    v = ramp.step(np.array(target), dt)
    assert np.all(np.abs(v - prev) <= 25.0 * dt + 1e-9)
    # never overshoots the target
    assert np.all((v - np.array(target)) * (prev - np.array(target)) >= -1e-12)

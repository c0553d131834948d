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


# --------------------------------------------------------------------------- simulated arms
from iiwa_comanip.layers.force import ToolParams  # noqa: E402
from iiwa_comanip.sim.arms import PartParams, SimulatedArms  # noqa: E402

TOOLS = {"left": ToolParams(2.0, (0.0, 0.01, 0.08)), "right": ToolParams(1.5, (0.01, 0.0, 0.06))}


@pytest.fixture(scope="module")
def model():  # type: ignore[no-untyped-def]
    from iiwa_comanip.model import RobotModel
    return RobotModel.from_urdf(None)


def _base_forces(model, arms: SimulatedArms, wrench):  # type: ignore[no-untyped-def]
    """Per arm: (F_e, T_e) in the base frame after removing the tool weight (eq. 1-4)."""
    out = {}
    G = np.array((0.0, 0.0, -9.81))
    for arm, (q, tau) in arms.sample(wrench).items():
        w = model.estimate_tcp_wrench(arm, q, tau)
        R = model.tcp_rotation(arm, q)
        t = TOOLS[arm]
        F = R @ w[:3] - t.mass_kg * G
        T = R @ (w[3:] - t.mass_kg * np.cross(t.com_m, R.T @ G))
        out[arm] = (F, T)
    return out


def test_zero_operator_wrench_estimates_the_tool_weight(model) -> None:  # type: ignore[no-untyped-def]
    arms = SimulatedArms(model, TOOLS, PartParams(mass_kg=0.0))
    for arm, (q, tau) in arms.sample((0.0, 0.0, 0.0)).items():
        assert q == pytest.approx(model.hold_q(arm))
        w = model.estimate_tcp_wrench(arm, q, tau)
        t = TOOLS[arm]
        f = t.mass_kg * (model.tcp_rotation(arm, q).T @ np.array((0, 0, -9.81)))
        assert w == pytest.approx(np.concatenate((f, np.cross(t.com_m, f))), abs=1e-6)
    # the part's weight shows only as f_z / tilting torques: nothing planar after compensation
    arms = SimulatedArms(model, TOOLS, PartParams(mass_kg=4.0))
    for F, T in _base_forces(model, arms, (0.0, 0.0, 0.0)).values():
        assert F == pytest.approx((0.0, 0.0, -2.0 * 9.81), abs=1e-6)
        assert T[2] == pytest.approx(0.0, abs=1e-6)


def test_torques_equal_model_joint_torques_of_the_shared_wrench(model) -> None:  # type: ignore[no-untyped-def]
    arms = SimulatedArms(model, TOOLS, PartParams(grip="first_end"))
    wrench = (30.0, -12.0, 4.0)
    W = arms.tcp_wrenches(wrench)
    for arm, (q, tau) in arms.sample(wrench).items():
        assert tau == pytest.approx(model.joint_torques(arm, q, W[arm]), abs=1e-9)


@pytest.mark.parametrize("grip", ["centre", "first_end", "last_end"])
def test_operator_force_and_moment_recovered_from_torques(model, grip: str) -> None:  # type: ignore[no-untyped-def]
    arms = SimulatedArms(model, TOOLS, PartParams(grip=grip, mass_kg=3.0))
    fx, fy, tz = 35.0, -20.0, 6.0
    est = _base_forces(model, arms, (fx, fy, tz))
    F_sum = sum(F for F, _ in est.values())
    assert F_sum[:2] == pytest.approx((fx, fy), abs=1e-6)
    # with no moment about the centre, each arm takes half of the force
    if grip == "centre":
        for F, T in _base_forces(model, arms, (fx, fy, 0.0)).values():
            assert F[:2] == pytest.approx((fx / 2, fy / 2), abs=1e-6)
            assert T[2] == pytest.approx(0.0, abs=1e-6)
    # the moment about the part centre is carried by TCP torques + the couple of the arm forces
    c = arms.part_centre
    mz = sum(T[2] + float(np.cross(arms.base_p_tcp[a] - c, F)[2]) for a, (F, T) in est.items())
    r = arms.grip_point - c
    assert mz == pytest.approx(tz + r[0] * fy - r[1] * fx, abs=1e-6)


def test_noise_and_bias_within_bounds_and_seeded(model) -> None:  # type: ignore[no-untyped-def]
    def make(seed: int) -> SimulatedArms:
        return SimulatedArms(model, TOOLS, torque_noise_nm=0.3, torque_bias_nm=0.2,
                             rng=np.random.default_rng(seed))
    a, b = make(7), make(7)
    ideal = SimulatedArms(model, TOOLS)
    wrench = (40.0, 0.0, 0.0)
    diffs = []
    for _ in range(300):
        sa, sb, si = a.sample(wrench), b.sample(wrench), ideal.sample(wrench)
        assert sa["left"][1] == pytest.approx(sb["left"][1], abs=0)
        diffs.append(sa["left"][1] - si["left"][1] - a.bias["left"])
    assert np.std(diffs) == pytest.approx(0.3, rel=0.1)
    # the summed planar force is still recovered to within a few newtons
    est = _base_forces(model, a, wrench)
    F_sum = sum(F for F, _ in est.values())
    assert F_sum[:2] == pytest.approx((40.0, 0.0), abs=5.0)
    with pytest.raises(ConfigError, match="rng"):
        SimulatedArms(model, TOOLS, torque_noise_nm=0.3)

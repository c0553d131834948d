"""Force layer (eq. 1-10): tool compensation, fusion, force-to-twist mapping, profiles."""

from __future__ import annotations

import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from iiwa_comanip.errors import FieldError
from iiwa_comanip.layers.force import (ForceLayer, ForceProfile, ToolParams, compensate_tool, map_magnitude,
                                       twist_from_wrench)

PROFILES_TOML = Path(__file__).resolve().parents[2] / "config" / "profiles.toml"
G = 9.81


def load_profiles() -> dict[str, ForceProfile]:
    data = tomllib.loads(PROFILES_TOML.read_text())
    return {name: ForceProfile.from_mapping(name, table) for name, table in data["profile"].items()}


PROFILES = load_profiles()
TRANSIT = PROFILES["transit"]
POSITIONING = PROFILES["positioning"]


def quat_to_R(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


quats = st.lists(st.floats(-1, 1), min_size=4, max_size=4).map(np.array).filter(lambda q: np.linalg.norm(q) > 0.1)
tools = st.builds(ToolParams, st.floats(0.0, 7.0),
                  st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)))


def tool_weight_wrench(R: np.ndarray, tool: ToolParams) -> np.ndarray:
    """The wrench the tool's weight applies at the TCP, in the TCP frame."""
    f_tcp = R.T @ np.array([0.0, 0.0, -tool.mass_kg * G])
    return np.concatenate([f_tcp, np.cross(np.array(tool.com_m), f_tcp)])


# ----------------------------------------------------------------------------- profiles
def test_both_profiles_load_with_plausible_values() -> None:
    assert set(PROFILES) >= {"transit", "positioning"}
    assert TRANSIT.max_speed_m_s == 1.0 and POSITIONING.max_speed_m_s == 0.2
    assert TRANSIT.min_force_n == 8.0 and TRANSIT.max_force_n == 50.0
    assert POSITIONING.mapping == "continuous" and TRANSIT.mapping == "paper"
    for p in PROFILES.values():
        assert p.estop_decel_m_s2 > p.max_accel_m_s2


def test_unknown_key_is_named() -> None:
    table = tomllib.loads(PROFILES_TOML.read_text())["profile"]["transit"]
    with pytest.raises(FieldError) as exc:
        ForceProfile.from_mapping("x", {**table, "max_sped_m_s": 1.0})
    assert exc.value.key == "max_sped_m_s" and "unknown" in str(exc.value)


def test_missing_key_is_named() -> None:
    table = dict(tomllib.loads(PROFILES_TOML.read_text())["profile"]["transit"])
    del table["max_jerk_m_s3"]
    with pytest.raises(FieldError) as exc:
        ForceProfile.from_mapping("x", table)
    assert exc.value.key == "max_jerk_m_s3"


@pytest.mark.parametrize("key, value", [
    ("min_force_n", -1.0), ("max_force_n", 8.0), ("max_speed_m_s", 0.0), ("max_torque_nm", 1.0),
    ("filter_size", 0), ("filter_size", 2.5), ("filter_size", True), ("mapping", "linear"),
    ("max_accel_m_s2", math.nan), ("estop_decel_m_s2", 0.5), ("max_jerk_m_s3", "3"),
    ("torque_about_midpoint", 1),
])
def test_invalid_field_is_named(key: str, value: object) -> None:
    with pytest.raises(ValueError) as exc:
        replace(TRANSIT, **{key: value})
    assert isinstance(exc.value, FieldError) and exc.value.key == key and key in str(exc.value)


def test_tool_params_validation() -> None:
    assert ToolParams(2, (0, 0, 1)).com_m == (0.0, 0.0, 1.0)
    with pytest.raises(FieldError, match="mass_kg"):
        ToolParams(-1.0, (0.0, 0.0, 0.0))
    with pytest.raises(FieldError, match="com_m"):
        ToolParams(1.0, (0.0, 0.0))  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- eq. 8-10
@pytest.mark.parametrize("profile", [TRANSIT, POSITIONING], ids=lambda p: p.name)
def test_dead_band_and_saturation(profile: ForceProfile) -> None:
    lo, hi, vmax = profile.min_force_n, profile.max_force_n, profile.max_speed_m_s
    for f in (0.0, 0.5 * lo, 0.999 * lo, -0.999 * lo):
        assert twist_from_wrench((f, f, 0), (0, 0, 0), profile) == (0.0, 0.0, 0.0)
    for f in (hi, 2 * hi, 100 * hi):
        vx, vy, _ = twist_from_wrench((f, -f, 0), (0, 0, 0), profile)
        assert vx == pytest.approx(vmax) and vy == pytest.approx(-vmax)


def test_paper_mapping_values() -> None:
    p = TRANSIT  # min 8, max 50, 1 m/s
    assert map_magnitude(8.0, 8.0, 50.0, 1.0, False) == pytest.approx(8.0 / 50.0)  # the step at min_F
    assert twist_from_wrench((25.0, -10.0, 0), (0, 0, 0), p)[:2] == pytest.approx((0.5, -0.2))
    # torques: min 3, max 20, 0.5 rad/s
    assert twist_from_wrench((0, 0, 0), (0, 0, 10.0), p)[2] == pytest.approx(0.25)
    assert twist_from_wrench((0, 0, 0), (0, 0, -2.9), p)[2] == 0.0
    assert twist_from_wrench((0, 0, 0), (0, 0, -40.0), p)[2] == pytest.approx(-0.5)


def test_continuous_mapping_values() -> None:
    p = POSITIONING  # min 5, max 40, 0.2 m/s; torques min 2, max 15, 0.2 rad/s
    assert twist_from_wrench((5.0, 0, 0), (0, 0, 0), p)[0] == 0.0
    assert twist_from_wrench((22.5, -12.0, 0), (0, 0, 0), p)[:2] == pytest.approx((0.1, -0.04))
    assert twist_from_wrench((0, 0, 0), (0, 0, 8.5), p)[2] == pytest.approx(0.1)
    # no step: just above the threshold the speed is tiny
    assert 0 < twist_from_wrench((5.001, 0, 0), (0, 0, 0), p)[0] < 1e-4


@given(st.floats(-500, 500), st.floats(-500, 500), st.floats(-100, 100), st.sampled_from([TRANSIT, POSITIONING]))
def test_sign_symmetry_and_bounds(fx: float, fy: float, tz: float, profile: ForceProfile) -> None:
    v = twist_from_wrench((fx, fy, 0.0), (0.0, 0.0, tz), profile)
    vm = twist_from_wrench((-fx, -fy, 0.0), (0.0, 0.0, -tz), profile)
    assert vm == (-v[0], -v[1], -v[2])
    assert abs(v[0]) <= profile.max_speed_m_s and abs(v[1]) <= profile.max_speed_m_s
    assert abs(v[2]) <= profile.max_angular_speed_rad_s
    for f, vi in ((fx, v[0]), (fy, v[1])):
        assert vi == 0.0 or math.copysign(1.0, vi) == math.copysign(1.0, f)


@given(st.floats(0, 200), st.floats(0, 200))
def test_monotone(a: float, b: float) -> None:
    for p in (TRANSIT, POSITIONING):
        lo, hi = sorted((a, b))
        assert twist_from_wrench((lo, 0, 0), (0, 0, 0), p)[0] <= twist_from_wrench((hi, 0, 0), (0, 0, 0), p)[0]


# ----------------------------------------------------------------------------- eq. 1-4
@settings(max_examples=200)
@given(quats, tools)
def test_tool_weight_alone_gives_zero(q: np.ndarray, tool: ToolParams) -> None:
    R = quat_to_R(q)
    w = tool_weight_wrench(R, tool)
    F_e, T_e = compensate_tool(R, w, tool, G)
    np.testing.assert_allclose(F_e, 0.0, atol=1e-9)
    np.testing.assert_allclose(T_e, 0.0, atol=1e-9)
    layer = ForceLayer({"left": tool, "right": tool}, TRANSIT, G)
    out = layer.step({"left": R, "right": R}, {"left": w, "right": w})
    np.testing.assert_allclose(out.F_e, 0.0, atol=1e-9)
    np.testing.assert_allclose(out.T_e, 0.0, atol=1e-9)
    assert out.twist == (0.0, 0.0, 0.0)


@settings(max_examples=100)
@given(quats, tools, st.lists(st.floats(-80, 80), min_size=6, max_size=6))
def test_operator_wrench_is_recovered_in_base_frame(q: np.ndarray, tool: ToolParams, op: list[float]) -> None:
    """Tool weight + an operator wrench (given in the base frame, at the TCP) -> the operator wrench."""
    R = quat_to_R(q)
    base_F_op, base_T_op = np.array(op[:3]), np.array(op[3:])
    w = tool_weight_wrench(R, tool) + np.concatenate([R.T @ base_F_op, R.T @ base_T_op])
    F_e, T_e = compensate_tool(R, w, tool, G)
    np.testing.assert_allclose(F_e, base_F_op, atol=1e-9)
    np.testing.assert_allclose(T_e, base_T_op, atol=1e-9)
    layer = ForceLayer({"a": tool}, TRANSIT, G)
    out = layer.step({"a": R}, {"a": w})
    np.testing.assert_allclose(out.arm_F_e["a"], F_e, atol=1e-9)
    np.testing.assert_allclose(out.arm_T_e["a"], T_e, atol=1e-9)


# ----------------------------------------------------------------------------- eq. 5-6
def test_fusion_is_the_mean_of_both_arms() -> None:
    tool_l, tool_r = ToolParams(1.5, (0.0, 0.0, 0.1)), ToolParams(2.0, (0.02, 0.0, 0.12))
    R_l, R_r = quat_to_R(np.array([0.9, 0.1, -0.3, 0.2])), quat_to_R(np.array([0.2, 0.7, 0.1, -0.4]))
    op_l = np.array([30.0, -4.0, 2.0, 1.0, 0.5, 6.0])
    op_r = np.array([10.0, 12.0, -2.0, -1.0, 0.3, 2.0])
    w_l = tool_weight_wrench(R_l, tool_l) + np.concatenate([R_l.T @ op_l[:3], R_l.T @ op_l[3:]])
    w_r = tool_weight_wrench(R_r, tool_r) + np.concatenate([R_r.T @ op_r[:3], R_r.T @ op_r[3:]])
    layer = ForceLayer({"left": tool_l, "right": tool_r}, TRANSIT, G)
    out = layer.step({"left": R_l, "right": R_r}, {"left": w_l, "right": w_r})
    np.testing.assert_allclose(out.F_e, [20.0, 4.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(out.T_e, [0.0, 0.4, 4.0], atol=1e-9)
    # eq. 8-10 on the mean: f_x 20 N -> 20/50 m/s; f_y 4 N < 8 N -> 0; t_z 4 N·m -> 0.5*4/20 rad/s
    assert out.twist == pytest.approx((0.4, 0.0, 0.1))
    with pytest.raises(ValueError, match="right"):
        layer.step({"left": R_l}, {"left": w_l})


def test_set_profile_changes_mapping() -> None:
    tool = ToolParams(0.0, (0.0, 0.0, 0.0))
    layer = ForceLayer({"a": tool}, TRANSIT)
    args = ({"a": np.eye(3)}, {"a": np.array([25.0, 0, 0, 0, 0, 0])})
    assert layer.step(*args).twist[0] == pytest.approx(0.5)
    layer.set_profile(POSITIONING)
    assert layer.step(*args).twist[0] == pytest.approx(0.2 * 20.0 / 35.0)


def test_torque_about_midpoint_option() -> None:
    """Opposite forces on two arms 1 m apart (an operator twisting the part) give ω_z only with the option."""
    tool = ToolParams(0.0, (0.0, 0.0, 0.0))
    R = {"left": np.eye(3), "right": np.eye(3)}
    # left TCP at y = +0.5 pushed backward, right TCP at y = -0.5 pushed forward: a CCW couple of 20 N·m
    w = {"left": np.array([-20.0, 0, 0, 0, 0, 0]), "right": np.array([20.0, 0, 0, 0, 0, 0])}
    p = {"left": (0.6, 0.5, 1.0), "right": (0.6, -0.5, 1.0)}
    off = ForceLayer({"left": tool, "right": tool}, TRANSIT).step(R, w, p)
    assert off.twist == (0.0, 0.0, 0.0)
    on_profile = replace(TRANSIT, torque_about_midpoint=True)
    on = ForceLayer({"left": tool, "right": tool}, on_profile).step(R, w, p)
    # half the couple (eq. 6 scale: the mean of the arms' moments about the midpoint) = 10 N·m
    assert on.T_e[2] == pytest.approx(10.0)
    assert on.twist == pytest.approx((0.0, 0.0, 0.5 * 10.0 / 20.0))
    # equal forces give no moment about the midpoint
    same = {"left": w["right"], "right": w["right"]}
    assert ForceLayer({"left": tool, "right": tool}, on_profile).step(R, same, p).T_e[2] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="base_p_tcp"):
        ForceLayer({"left": tool, "right": tool}, on_profile).step(R, w)

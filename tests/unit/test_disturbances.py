"""sim.disturbances: drawn tool errors, the arm link's latency and loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from iiwa_comanip.errors import ConfigError
from iiwa_comanip.layers.force import ForceLayer, ToolParams
from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.runtime.controller import build_controller
from iiwa_comanip.sim.arms import PartParams, SimulatedArms
from iiwa_comanip.sim.disturbances import (CALIBRATED_MASS_COM_STD_KG_M, CALIBRATED_MASS_STD_KG, ArmLinkChannel,
                                           plant_tools, tool_error_std)

TOOL = ToolParams(1.2, (0.0, 0.0, 0.05))


@pytest.fixture(scope="module")
def config():
    return load_config(None)


@pytest.fixture(scope="module")
def controller(config):
    return build_controller(config)


def test_calibrated_spread_is_the_calibrations() -> None:
    """README "Tool calibration": sigma_m 1.4 g, sigma(m c) 0.85 mm kg per axis."""
    assert CALIBRATED_MASS_STD_KG == 0.0014 and CALIBRATED_MASS_COM_STD_KG_M == 0.85e-3
    assert tool_error_std("calibrated", TOOL, None) == pytest.approx((0.0014, 0.85e-3 / 1.2))
    assert tool_error_std("none", TOOL, None) == (0.0, 0.0)


def test_drawn_tools_have_the_stated_spread(config) -> None:
    files = {a: arm.tool_params for a, arm in config.robot.arms.items()}
    tools = {a: TOOL for a in files}
    rng = np.random.default_rng(5)
    for kind, s_m, s_c in (("calibrated", 0.0014, 0.85e-3 / 1.2), ("datasheet", 0.1, 0.01)):   # shipped files
        draws = [plant_tools(tools, files, kind, rng) for _ in range(3000)]
        m = np.array([d["left"].mass_kg for d in draws])
        c = np.array([d["right"].com_m for d in draws])
        assert np.std(m) == pytest.approx(s_m, rel=0.08) and np.mean(m) == pytest.approx(1.2, abs=4 * s_m / 50)
        assert np.std(c, axis=0) == pytest.approx([s_c] * 3, rel=0.08)
    same = plant_tools(tools, files, "none", np.random.default_rng(1))
    assert same == tools
    with pytest.raises(ConfigError, match="tool_error"):
        tool_error_std("wild", TOOL, None)                              # type: ignore[arg-type]


@settings(max_examples=25, deadline=None)
@given(dm=st.floats(-0.5, 0.5), dc=st.tuples(*[st.floats(-0.05, 0.05)] * 3),
       push=st.tuples(st.floats(-80, 80), st.floats(-80, 80), st.floats(-20, 20)))
def test_tool_errors_do_not_move_the_platform(controller, dm: float, dc: tuple[float, float, float],
                                              push: tuple[float, float, float]) -> None:
    """A tool's weight acts along gravity: a wrong mass or CoM changes only f_z, t_x, t_y of eq. 1-4, never the
    f_x, f_y, t_z that eq. 8-10 map to a twist (the simulated arms carry the wrong tools, the controller the
    files')."""
    files = controller.tools
    wrong = {a: ToolParams(t.mass_kg + dm, tuple(c + e for c, e in zip(t.com_m, dc))) for a, t in files.items()}
    layer = ForceLayer(files, controller.profiles["transit"])

    def fused(tools: dict[str, ToolParams]) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float]]:
        arms = SimulatedArms(controller.model, tools, PartParams())
        rot, wr = {}, {}
        for arm, (q, tau) in arms.sample(push).items():
            est = controller.model.compute(arm, q, tau)
            rot[arm], wr[arm] = est.base_R_tcp, est.tcp_wrench
        out = layer.step(rot, wr, None)
        return out.F_e, out.T_e, out.twist

    F0, T0, V0 = fused(dict(files))
    F1, T1, V1 = fused(wrong)
    assert F1[:2] == pytest.approx(F0[:2], abs=1e-6)
    assert T1[2] == pytest.approx(T0[2], abs=1e-6)
    assert V1 == pytest.approx(V0, abs=1e-9)
    if abs(dm) > 0.05:
        assert abs(F1[2] - F0[2]) > 0.1                                  # the error is there, along gravity


def _samples(k: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {a: (np.full(7, float(k)), np.full(7, -float(k))) for a in ("left", "right")}


def test_arm_link_latency_delivers_late_with_the_measurement_stamp() -> None:
    ch = ArmLinkChannel(2, 0.0, np.random.default_rng(0), period_s=0.005)
    got = [ch.send(k, _samples(k), 30.0 + 0.005 * k) for k in range(1, 6)]
    # the stream ran before: the first cycle already delivers the samples "measured" 2 cycles earlier
    assert [(d.arm, d.seq) for d in got[0]] == [("left", -1), ("right", -1)]
    assert got[1][0].seq == 0 and got[1][0].t_s == pytest.approx(30.0)
    for k in range(3, 6):
        due = got[k - 1]
        assert [d.seq for d in due] == [k - 2, k - 2]
        assert due[0].t_s == pytest.approx(30.0 + 0.005 * (k - 2))
        assert float(due[0].q[0]) == k - 2
    assert ch.sent == 10 and ch.lost == 0


def test_arm_link_loss_is_seeded_and_at_the_stated_rate() -> None:
    def pattern(seed: int, loss: float) -> list[int]:
        ch = ArmLinkChannel(0, loss, np.random.default_rng(seed))
        return [len(ch.send(k, _samples(k), 0.005 * k)) for k in range(20_000)]

    p = pattern(3, 0.02)
    assert p == pattern(3, 0.02) and p != pattern(4, 0.02)
    lost = 40_000 - sum(p)
    # binomial(40 000, 0.02): mean 800, sd 28
    assert abs(lost - 800) < 5 * 28
    assert sum(pattern(3, 0.0)) == 40_000
    with pytest.raises(ConfigError, match="loss"):
        ArmLinkChannel(0, 1.0, np.random.default_rng(0))
    with pytest.raises(ConfigError, match="latency"):
        ArmLinkChannel(-1, 0.0, np.random.default_rng(0))


def test_loss_and_latency_do_not_change_the_random_stream() -> None:
    """One draw per datagram whatever the loss: the same datagrams survive a lower loss."""
    low, high = (ArmLinkChannel(0, p, np.random.default_rng(8)) for p in (0.01, 0.05))
    kept_low = {(d.arm, d.seq) for k in range(5000) for d in low.send(k, _samples(k), 0.0)}
    kept_high = {(d.arm, d.seq) for k in range(5000) for d in high.send(k, _samples(k), 0.0)}
    assert kept_high < kept_low
    assert math.isclose(len(kept_low) / 10_000, 0.99, abs_tol=0.01)

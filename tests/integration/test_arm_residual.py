"""The residual at rest in the controller's status and the daemon's summary (issue 18 item 3)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from iiwa_comanip import cli
from iiwa_comanip.calib.sources import simulated_arm, tool_wrench
from iiwa_comanip.model import RobotModel
from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.runtime.controller import ControllerState, CycleInputs, build_controller
from iiwa_comanip.sim.arms import PartParams, SimulatedArms

SEED = 6


class Sample:
    def __init__(self, q, tau):
        self.q, self.tau = q, tau


@pytest.fixture(scope="module")
def config():
    return load_config(None)


@pytest.fixture(scope="module")
def truth():
    """The left arm's true gravity differs from the URDF (drawn errors and sensor offsets); the right is the URDF's."""
    base = RobotModel.from_urdf()
    sim = simulated_arm(base, "left", seed=SEED)
    t = sim.model.copy()
    a = t.arm("left")
    a.set_gravity_parameters(a.gravity_parameters(), sim.offsets_nm)
    return t


@pytest.fixture(scope="module")
def left_params(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("arms") / "left.toml"
    assert cli.main(["calibrate-arm", "--arm", "left", "--simulated-arm", "--seed", str(SEED), "--tool", "none",
                     "--out", str(out)]) == 0
    return out


def _run(ctl, arms, seconds: float, t0: float = 0.0, pose=(0.0, 0.0, 0.0)) -> None:
    dt = ctl.params.dt_s
    for k in range(int(round(seconds / dt))):
        samples = {a: Sample(q, tau) for a, (q, tau) in arms.sample((0.0, 0.0, 0.0)).items()}
        ctl.step(CycleInputs(t_s=t0 + k * dt, arm_samples=samples, arm_ages_s={a: 0.004 for a in samples},
                             pose=tuple(pose)))


def _expected(model: RobotModel, truth: RobotModel, config, arm: str) -> np.ndarray:
    """Base-frame force the model reads at the holding pose from the truth's torques, tool removed."""
    q = model.hold_q(arm)
    tool = config.tools[arm]
    R = model.tcp_rotation(arm, q)
    w_tool = tool_wrench(R, tool.mass_kg, tool.com_m)
    tau = truth.joint_torques(arm, q, w_tool)
    return R @ (model.estimate_tcp_wrench(arm, q, tau)[:3] - w_tool[:3])


def test_status_shows_the_residual_while_idle_and_none_while_comanipulating(config, truth, left_params) -> None:
    ctl = build_controller(config)
    arms = SimulatedArms(truth, config.tools, PartParams(mass_kg=0.0), torque_noise_nm=0.2,
                         rng=np.random.default_rng(1))
    start = config.paths.paths["paper_route"].poses[0]
    _run(ctl, arms, 1.0, pose=start)
    st = ctl.status()["arm_residual"]
    assert set(st) == {"left", "right"}
    left, right = st["left"], st["right"]
    assert set(left) == {"force_n", "torque_nm", "force_norm_n", "samples"} and left["samples"] == 200
    expected = _expected(ctl.model, truth, config, "left")
    assert np.linalg.norm(expected) > 3.0                       # the URDF's inertials are off for this arm
    np.testing.assert_allclose(left["force_n"], expected, atol=0.3)
    assert left["force_norm_n"] == pytest.approx(np.linalg.norm(left["force_n"]), abs=1e-3)
    assert right["force_norm_n"] < 0.3                          # the right arm is the URDF's
    # co-manipulating: no residual; back at rest (cancelled) it is estimated again
    ctl.start("paper_route", "forward", None, 0.25)
    _run(ctl, arms, 0.05, t0=1.0, pose=start)
    assert ctl.status()["arm_residual"] == {"left": None, "right": None}
    ctl.cancel()
    assert ctl.state is ControllerState.CANCELLED
    _run(ctl, arms, 0.5, t0=1.1, pose=start)
    assert ctl.status()["arm_residual"]["left"]["samples"] == 100


def test_the_identified_model_removes_the_residual(config, truth, left_params) -> None:
    model = RobotModel.from_urdf(arm_params={"left": left_params})
    ctl = build_controller(config, model=model)
    arms = SimulatedArms(truth, config.tools, PartParams(mass_kg=0.0), torque_noise_nm=0.2,
                         rng=np.random.default_rng(2))
    _run(ctl, arms, 1.0)
    st = ctl.status()["arm_residual"]
    assert st["left"]["force_norm_n"] < 0.3 and st["right"]["force_norm_n"] < 0.3


def test_daemon_summary_and_status_carry_the_residual(config, tmp_path: Path) -> None:
    """The daemon on mock hardware: the mock arms hold the 4 kg part, so the residual is its weight share in
    fz (planar components ~0: the mock arms use the URDF's inertials)."""
    from iiwa_comanip.runtime.daemon import Daemon, DaemonOptions
    from iiwa_comanip.sim.mock_hardware import MockHardware

    d = Daemon(config, DaemonOptions(hardware=MockHardware(), ui=False, realtime=False, max_time_s=1.5,
                                     run_dir=tmp_path / "run"))
    assert d.run() == 0
    res = d.summary.extra["arm_residual"]
    for arm in ("left", "right"):
        r = res[arm]
        assert r is not None and r["samples"] > 50
        fx, fy, fz = r["force_n"]
        assert abs(fz + 2.0 * 9.81) < 0.5 and np.hypot(fx, fy) < 0.5
    import json
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["arm_residual"] == res
    assert d.runtime is not None and set(d.runtime.status(0.0)["arm_residual"]) == {"left", "right"}

"""Every supervisor fault path through the daemon's Runtime with mock hardware on a virtual CAN bus.

Each case gets the platform moving along the path, injects one fault, and checks that the fault is
latched with its code and that the mock drives' wheels are at zero velocity afterwards.
"""

from __future__ import annotations

import math
import time

import can
import numpy as np
import pytest

from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.runtime.controller import ControllerState, build_controller
from iiwa_comanip.runtime.daemon import Runtime
from iiwa_comanip.runtime.pose import OdometryPose, PoseEstimate
from iiwa_comanip.runtime.hardware import wait_for_arm_samples
from iiwa_comanip.runtime.supervisor import FaultCode
from iiwa_comanip.sim.arms import PartParams, SimulatedArms
from iiwa_comanip.sim.mock_hardware import MockWorldParams, open_mock_hardware, relax_for_mock

pytestmark = [pytest.mark.slow,
              # CAN_ERROR: python-can's heartbeat thread ends on the injected send error (reported as a fault)
              pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")]


@pytest.fixture(scope="module")
def config():
    return relax_for_mock(load_config(None))     # the daemon's --hw mock timing (a loaded CI machine)


class Rig:
    def __init__(self, config) -> None:
        self.ctl = build_controller(config)
        path = self.ctl.paths["paper_route"]
        pose0 = tuple(path.poses[0])
        self.hw = open_mock_hardware(config, model=self.ctl.model, tools=self.ctl.tools,
                                     geometry=self.ctl.params.geometry, world=MockWorldParams(start_pose=pose0))
        self.hw.drives.start()
        self.hw.world.start()
        assert wait_for_arm_samples(self.hw.arm_link, self.ctl.arms, 5.0)
        self.pose_source = OdometryPose(self.ctl.params.geometry, pose0)
        self.rt = Runtime(config, self.ctl, self.hw, self.pose_source)
        ux, uy = path.segment_direction(0)
        self.push = (60.0 * ux, 60.0 * uy, 0.0)

    def run(self, seconds: float) -> None:
        dt = self.ctl.params.dt_s
        next_t = time.monotonic()
        for _ in range(int(round(seconds / dt))):
            self.hw.world.tick(dt)
            self.rt.cycle(time.monotonic())
            next_t += dt
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def wheel_speeds(self) -> list[float]:
        md = self.hw.mock_drives
        return [md.velocity_rad_s(n) for n in self.hw.drives.config.node_ids]

    def close(self) -> None:
        self.hw.close()


class NanPose:
    """A pose source gone bad without reporting it: NaN (the supervisor's NON_FINITE)."""

    def __init__(self, inner) -> None:
        self.inner = inner

    def update(self, t_s, wheels):
        self.inner.update(t_s, wheels)
        return PoseEstimate(math.nan, math.nan, 0.0)


class JumpPose(NanPose):
    """A 1 m localization jump the source did not catch: the platform seems outside the lane."""

    def update(self, t_s, wheels):
        x, y, yaw = self.inner.update(t_s, wheels).pose
        return PoseEstimate(x, y + 1.0, yaw)


class FaultyPose(NanPose):
    """A pose source that reports its own fault (external pose stale)."""

    def update(self, t_s, wheels):
        est = self.inner.update(t_s, wheels)
        return PoseEstimate(est.x, est.y, est.yaw, faults=("POSE_STALE: external pose 0.6 s old",))


def inject(rig: Rig, case: str) -> None:
    w = rig.hw.world
    if case == "ARM_STALE":
        w.arm_link_enabled = False
    elif case == "ARM_MALFORMED":
        w.sender.send_raw(b"\x01" * 40)
    elif case == "NON_FINITE":
        rig.rt.pose_source = NanPose(rig.pose_source)
    elif case == "FORCE_LIMIT":
        w.constant_wrench = (400.0, 0.0, 0.0)         # 200 N per arm
    elif case == "ARM_DISAGREEMENT":
        w.constant_wrench = (0.0, 0.0, 80.0)          # a twist: opposite forces on the two arms
    elif case == "SINGULARITY":
        model = rig.ctl.model
        stretched = {"left": np.zeros(7), "right": model.hold_q("right")}
        w.arms = SimulatedArms(model, rig.ctl.tools, PartParams(), q_by_arm=stretched)
    elif case == "DRIVE_FAULT":
        rig.hw.mock_drives.inject_fault(rig.hw.drives.config.node_ids[2], 0x2310)
    elif case == "CAN_ERROR":
        def broken(msg, timeout=None):
            raise can.CanOperationError("Transmit buffer full")
        rig.hw.bus.send = broken
    elif case == "LOOP_OVERRUN":
        rig.rt.overrun_streak = 1000
    elif case == "OUTSIDE_LANE":
        rig.rt.pose_source = JumpPose(rig.pose_source)
    elif case == "POSE_FAULT":
        rig.rt.pose_source = FaultyPose(rig.pose_source)
    else:
        raise AssertionError(case)


CASES = ["ARM_STALE", "ARM_MALFORMED", "NON_FINITE", "FORCE_LIMIT", "ARM_DISAGREEMENT", "SINGULARITY",
         "DRIVE_FAULT", "CAN_ERROR", "LOOP_OVERRUN", "POSE_FAULT", "OUTSIDE_LANE"]


@pytest.mark.parametrize("case", CASES)
def test_fault_stops_the_wheels(config, case: str) -> None:
    rig = Rig(config)
    try:
        rig.rt.apply_command("start", {"path": "paper_route", "route": "forward", "profile": "transit",
                                       "lane_half_width_m": 0.5})
        assert rig.ctl.state is ControllerState.COMANIPULATING
        rig.hw.world.constant_wrench = rig.push
        rig.run(1.0)
        assert rig.ctl.fault is None, rig.ctl.fault
        assert max(abs(v) for v in rig.wheel_speeds()) > 1.0      # moving before the fault
        inject(rig, case)
        rig.run(1.5)
        assert rig.ctl.state is ControllerState.FAULT
        assert rig.ctl.fault.code is FaultCode(case), rig.ctl.fault
        assert rig.wheel_speeds() == pytest.approx([0.0] * 4, abs=1e-6)
    finally:
        rig.close()

"""Every latched fault is recoverable by Reset once its cause is gone, and stays latched while it persists
(#14 item 1): inject, see the stop, Reset refused while the cause lasts, clear it, Reset, back to IDLE,
Start works. In lock-step on simulated time with the real master and mock drives (``_lockstep``).
"""

from __future__ import annotations

import math

import can
import numpy as np
import pytest

from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.runtime.controller import ControllerState
from iiwa_comanip.runtime.pose import PoseEstimate
from iiwa_comanip.runtime.supervisor import FaultCode
from iiwa_comanip.sim.arms import PartParams, SimulatedArms

from _lockstep import LockstepRig
from _lockstep_fri import FriLockstepRig

pytestmark = [pytest.mark.slow,
              # CAN_ERROR: python-can's heartbeat thread ends on the injected send error (reported as a fault)
              pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")]


@pytest.fixture(scope="module")
def config():
    return load_config(None)           # the robot's own timing: simulated time, nothing to relax


class _Wrapped:
    """A pose source gone bad in one of the ways below, around the rig's own."""

    def __init__(self, inner, kind: str) -> None:
        self.inner = inner
        self.kind = kind

    def update(self, t_s, wheels):
        est = self.inner.update(t_s, wheels)
        if self.kind == "nan":                     # NaN without saying so: the supervisor's NON_FINITE
            return PoseEstimate(math.nan, math.nan, 0.0)
        if self.kind == "jump":                    # a 1 m jump the source did not catch: OUTSIDE_LANE
            return PoseEstimate(est.x, est.y + 1.0, est.yaw)
        if self.kind == "stale":                   # the source's own fault report: POSE_FAULT
            return PoseEstimate(est.x, est.y, est.yaw, faults=("POSE_STALE: external pose 0.6 s old",))
        raise RuntimeError("pose source crashed")  # INTERNAL

    def reset(self, pose) -> None:
        self.inner.reset(pose)


class Case:
    """How to cause one fault code, keep the cause, and remove it."""

    def __init__(self, rig: LockstepRig, code: str) -> None:
        self.rig = rig
        self.code = code
        self.saved: dict[str, object] = {}

    def inject(self) -> None:
        r, c = self.rig, self.code
        if c == "ARM_STALE":
            r.arm_link_enabled = False
        elif c == "ARM_MALFORMED":
            self.persist()
        elif c in ("NON_FINITE", "OUTSIDE_LANE", "POSE_FAULT", "INTERNAL"):
            kind = {"NON_FINITE": "nan", "OUTSIDE_LANE": "jump", "POSE_FAULT": "stale", "INTERNAL": "crash"}[c]
            r.rt.pose_source = _Wrapped(r.pose_source, kind)
        elif c == "FORCE_LIMIT":
            r.wrench = (400.0, 0.0, 0.0)                      # 200 N per arm
        elif c == "ARM_DISAGREEMENT":
            r.wrench = (0.0, 0.0, 80.0)                       # a twist: opposite forces on the two arms
        elif c == "SINGULARITY":
            stretched = {"left": np.zeros(7), "right": r.model.hold_q("right")}
            r.arms = SimulatedArms(r.model, r.ctl.tools, PartParams(), q_by_arm=stretched)
        elif c == "DRIVE_FAULT":
            r.mock.inject_fault(r.node_ids[2], 0x2310, persistent=True)
        elif c == "CAN_ERROR":
            def broken(msg, timeout=None):
                raise can.CanOperationError("Transmit buffer full")
            self.saved["send"] = r.bus.send
            r.bus.send = broken
        elif c == "LOOP_OVERRUN":
            r.rt.overrun_streak = 1000
        elif c in FRI_INJECTIONS:                          # the left arm's Sunrise controller (the emulator)
            assert isinstance(r, FriLockstepRig)
            r.robot.controllers["left"].inject(FRI_INJECTIONS[c])
            self.persist()
        else:
            raise AssertionError(f"no injection for {c}")

    def persist(self) -> None:
        """Called every cycle while the cause is kept (most causes persist by themselves)."""
        if self.code == "ARM_MALFORMED":
            self.rig.sender.send_raw(b"\x01" * 40)
            self.rig.extra_datagrams += 1
        elif self.code == "FRI_MALFORMED":                # the robot host sends garbage instead of its messages
            assert isinstance(self.rig, FriLockstepRig)
            self.rig.send_garbage("left")

    def clear(self) -> None:
        r, c = self.rig, self.code
        r.arm_link_enabled = True
        r.wrench = (0.0, 0.0, 0.0)
        r.arms = r.genuine_arms
        r.rt.pose_source = r.pose_source
        r.rt.overrun_streak = 0
        if c == "DRIVE_FAULT":
            r.mock.drive(r.node_ids[2]).persistent_fault = False   # the drive's fault is repaired
        if "send" in self.saved:
            r.bus.send = self.saved.pop("send")
        if c in FRI_INJECTIONS:                            # safety stop released, link repaired, session restarted
            assert isinstance(r, FriLockstepRig)
            r.robot.controllers["left"].clear()


#: every fault code of the supervisor (a new code needs its case above)
CODES = [c.value for c in FaultCode]
#: the FRI faults (arms over KUKA FRI, ``FriLockstepRig``) and the emulator's injection that causes each;
#: FRI_MALFORMED: the left robot sends one garbage datagram per cycle instead of its monitoring messages
FRI_INJECTIONS = {"FRI_SAFETY_STOP": "safety-stop", "FRI_QUALITY": "quality-drop", "FRI_SESSION": "session-idle",
                  "FRI_MALFORMED": "silence"}


def test_every_fault_code_has_a_recovery_case() -> None:
    covered = {"ARM_STALE", "ARM_MALFORMED", "NON_FINITE", "FORCE_LIMIT", "ARM_DISAGREEMENT", "SINGULARITY",
               "DRIVE_FAULT", "CAN_ERROR", "LOOP_OVERRUN", "POSE_FAULT", "OUTSIDE_LANE", "INTERNAL",
               *FRI_INJECTIONS}
    assert set(CODES) <= covered, f"fault codes without a recovery test: {set(CODES) - covered}"


def _moving(rig: LockstepRig, seconds: float = 1.0) -> None:
    rig.push_along_path()
    rig.run(seconds)
    assert rig.ctl.fault is None, rig.ctl.fault
    assert rig.state is ControllerState.COMANIPULATING
    assert max(abs(v) for v in rig.wheel_speeds()) > 1.0


def _run_with(rig: LockstepRig, case: Case, seconds: float) -> None:
    for _ in range(int(round(seconds / rig.dt))):
        case.persist()
        rig.cycle()


@pytest.mark.parametrize("code", CODES)
def test_fault_is_recoverable_once_its_cause_is_gone(config, code: str) -> None:
    rig = FriLockstepRig(config) if code in FRI_INJECTIONS else LockstepRig(config)
    try:
        assert rig.start()["accepted"], rig.ctl.last_command_result
        _moving(rig)
        case = Case(rig, code)
        case.inject()
        _run_with(rig, case, 1.0)
        assert rig.state is ControllerState.FAULT
        assert rig.ctl.fault.code is FaultCode(code), rig.ctl.fault
        assert rig.wheel_speeds() == pytest.approx([0.0] * 4, abs=1e-6)
        x0, y0, _ = rig.plant.true_pose
        # Reset while the cause persists: refused, the fault stays latched, nothing moves
        if code != "OUTSIDE_LANE":                 # (a lane is only checked while co-manipulating)
            rig.command("reset")
            _run_with(rig, case, 1.0)
            assert rig.state is ControllerState.FAULT
            res = rig.rt._last_result
            assert res["kind"] == "reset" and res["accepted"] is False, res
            assert ("exception in the control cycle" if code == "INTERNAL" else "still present") in res["reason"]
        case.clear()
        rig.wrench = (0.0, 0.0, 0.0)               # the operator lets go while resetting
        rig.run(0.2)
        if isinstance(rig, FriLockstepRig):         # a restarted session first comes back to MONITORING_READY
            assert rig.run_until(rig.start_allowed, 5.0), rig.sessions()
        rig.command("reset")
        assert rig.run_until(lambda: rig.state is not ControllerState.FAULT, 3.0), rig.rt._last_result
        assert rig.state is ControllerState.IDLE and rig.rt._last_result["accepted"] is True
        assert rig.drives.read().enabled
        assert math.hypot(rig.plant.true_pose[0] - x0, rig.plant.true_pose[1] - y0) < 1e-3
        assert rig.start()["accepted"], rig.ctl.last_command_result
        _moving(rig)
        assert rig.barrier_timeouts == 0
    finally:
        rig.close()


def test_persistent_drive_fault_keeps_reset_refused_until_repaired(config) -> None:
    """A drive that stays in FAULT after the fault reset: every Reset is refused naming the drive."""
    rig = LockstepRig(config)
    try:
        node = rig.node_ids[1]
        rig.mock.inject_fault(node, 0x4310, persistent=True)           # over temperature
        rig.run(0.5)
        assert rig.ctl.fault.code is FaultCode.DRIVE_FAULT
        for _ in range(3):
            rig.command("reset")
            rig.run(1.0)
            res = rig.rt._last_result
            assert rig.state is ControllerState.FAULT and res["accepted"] is False
            assert "DRIVE_FAULT" in res["reason"] and f"node {node}" in res["reason"], res
        rig.mock.drive(node).persistent_fault = False
        rig.command("reset")
        assert rig.run_until(lambda: rig.state is ControllerState.IDLE, 3.0), rig.rt._last_result
    finally:
        rig.close()


@pytest.mark.parametrize("stall", ["master_silent", "drive_silent"])
def test_spontaneous_pdo_timeouts_are_recoverable(config, stall: str) -> None:
    """A loaded machine: the master sends no RPDO/SYNC for 0.2 s (the drives' RPDO timeout, the
    master's TPDO timeout), or a drive answers nothing for 0.2 s. Then Reset works."""
    rig = LockstepRig(config)
    try:
        rig.run(0.2)
        if stall == "master_silent":
            rig.drives.send = lambda wheels: None
        else:
            rig.mock.silence(rig.node_ids[3])
        rig.run(0.2)
        if stall == "master_silent":
            del rig.drives.send
        else:
            rig.mock.unsilence(rig.node_ids[3])
        rig.run(0.3)
        assert rig.ctl.fault is not None and rig.ctl.fault.code is FaultCode.DRIVE_FAULT, rig.ctl.fault
        events = [e for n in rig.node_ids for _, e in rig.mock.events(n)]
        assert any("rpdo timeout" in e or "silent" in e for e in events)
        rig.command("reset")
        assert rig.run_until(lambda: rig.state is ControllerState.IDLE, 3.0), rig.rt._last_result
        assert rig.start()["accepted"]
        _moving(rig)
    finally:
        rig.close()


def test_cancel_aborts_a_reset_in_progress(config) -> None:
    rig = LockstepRig(config)
    try:
        rig.mock.inject_fault(rig.node_ids[0], 0x2310)
        rig.run(0.5)
        rig.command("reset")
        rig.cycle()
        assert rig.rt._reset is not None and rig.rt._reset.phase == "fault_reset"
        rig.command("cancel")
        assert rig.rt._reset is None
        rig.run(1.0)
        assert rig.state is ControllerState.FAULT and not rig.drives.read().enabled
    finally:
        rig.close()


def test_drive_refusing_to_enable_keeps_reset_refused(config) -> None:
    """The fault reset works but a drive never reaches OPERATION ENABLED: the in-loop walk times out on the
    simulated clock, the Reset is refused naming that drive, and the other drives are stopped again."""
    from iiwa_comanip.hw.cia402 import State

    rig = LockstepRig(config)
    try:
        node = rig.node_ids[2]
        rig.mock.inject_fault(node, 0x2310)
        rig.run(0.5)
        rig.mock.refuse_transition(node, State.SWITCHED_ON)
        rig.command("reset")
        assert rig.run_until(lambda: rig.rt._reset is None, 5.0)
        res = rig.rt._last_result
        assert rig.state is ControllerState.FAULT and res["accepted"] is False, res
        assert "stuck in" in res["reason"] and f"node {node}" in res["reason"], res
        assert not rig.drives.read().enabled
        rig.mock.allow_transition(node, State.SWITCHED_ON)
        rig.command("reset")
        assert rig.run_until(lambda: rig.state is ControllerState.IDLE, 3.0), rig.rt._last_result
    finally:
        rig.close()

"""FRI end to end on loopback: the robot emulator (sim.fri_robot) against the client (hw.fri_link.FriLink,
its responder process) and the daemon's cycle.

Must hold (#13, #18 item 4):
* the TCP wrench estimated from FRI samples equals the one from the UDP arm link for the same q and tau
  to 1e-9, for both torque sources (measured, external) and both Sunrise loads ("none", "tool");
* every robot fault of the supervisor's FRI rules stops the platform in the cycle that receives it.
"""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest

from iiwa_comanip.hw.armlink import ArmLinkReceiver, ArmLinkSender
from iiwa_comanip.hw.fri import Quality, SessionState
from iiwa_comanip.hw.fri_link import FriArmConfig, FriLink, torque_sources
from iiwa_comanip.model import RobotModel
from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.runtime.supervisor import FaultCode
from iiwa_comanip.sim.arms import PartParams, SimulatedArms
from iiwa_comanip.sim.fri_robot import Endpoint, FriRobot, FriRobotParams
from iiwa_comanip.timescale import timeout_scale

ARMS = ("left", "right")
#: every wait below that depends on this machine's speed is stretched by this one factor
SCALE = timeout_scale()


def wait_for(predicate, timeout_s: float, step_s: float = 0.01):
    end = time.monotonic() + timeout_s * SCALE
    while time.monotonic() < end:
        v = predicate()
        if v:
            return v
        time.sleep(step_s)
    return predicate()


class Emulator:
    """A FriRobot in a thread of this process."""

    def __init__(self, arms, model, ports, params: FriRobotParams, push=(0.0, 0.0, 0.0)) -> None:
        eps = [Endpoint(a, "127.0.0.1", "127.0.0.1", ports[a]) for a in ARMS]
        self.robot = FriRobot(arms, model, eps, params, push=push)
        self.thread = threading.Thread(target=self.robot.run, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.robot.stop()
        self.thread.join(timeout=5.0)
        self.robot.close()


@pytest.fixture(scope="module")
def setup():
    config = load_config(env={})
    model = RobotModel.from_config(config.robot)
    return config, model


def _link(model, tools, torque, load, robot_host="127.0.0.1") -> FriLink:
    eps = [FriArmConfig(a, "127.0.0.1", 0, robot_host) for a in ARMS]
    return FriLink(eps, sources=torque_sources(model, tools, ARMS, torque=torque, sunrise_load=load), max_age_s=0.2)


# ------------------------------------------------------------------ the session with the emulator
def test_session_reaches_commanding_active_with_hold_commands_only(setup):
    config, model = setup
    arms = SimulatedArms(model, config.tools, PartParams())
    with _link(model, config.tools, "measured", "none") as link:
        emu = Emulator(arms, model, link.ports, FriRobotParams(receive_multiplier=2))
        try:
            def active():
                link.poll(time.monotonic())
                st = link.session_status()
                return all(s.session_state is SessionState.COMMANDING_ACTIVE and s.quality >= Quality.GOOD
                           for s in st.values()) and st
            assert wait_for(active, 10.0), link.session_status()
            time.sleep(0.2)
        finally:
            emu.close()
        status = emu.robot.status()["arms"]
        for arm in ARMS:
            s = status[arm]
            assert s["violations"] == {}, s                  # header, counters, hold = ipo, nothing else
            assert s["valid"] == s["commands"] > 0
            link.poll(time.monotonic())
            stats = link.stats.by_arm[arm]
            assert stats.accepted == s["sent"] or stats.accepted >= s["sent"] - 2     # the last may be in flight
            # receive multiplier 2: one answer per two messages
            assert abs(stats.answered - stats.accepted / 2) <= 1, stats
            assert stats.malformed == 0 and stats.bad_sender == 0


def test_datagrams_from_another_address_are_never_answered(setup):
    config, model = setup
    arms = SimulatedArms(model, config.tools, PartParams())
    with _link(model, config.tools, "measured", "none", robot_host="127.0.0.2") as link:
        emu = Emulator(arms, model, link.ports, FriRobotParams())
        try:
            assert wait_for(lambda: link.poll(time.monotonic()) or link.stats.by_arm["left"].bad_sender > 50, 5.0)
        finally:
            emu.close()
        link.poll(time.monotonic())
        assert all(link.stats.by_arm[a].answered == 0 and link.stats.by_arm[a].accepted == 0 for a in ARMS)
        assert link.latest("left") is None and math.isinf(link.age_s("left", time.monotonic()))
        assert emu.robot.status()["arms"]["left"]["commands"] == 0


# ------------------------------------------------------------------ Must hold: the same wrench as the UDP link
@pytest.mark.parametrize("torque, load", [("measured", "none"), ("measured", "tool"), ("external", "none"),
                                          ("external", "tool")])
def test_wrench_from_fri_equals_the_udp_arm_links_to_1e_9(setup, torque, load):
    config, model = setup
    rng = np.random.default_rng(7)
    arms = SimulatedArms(model, config.tools, PartParams(), torque_noise_nm=0.3, torque_bias_nm=0.2, rng=rng)
    samples = {a: [] for a in ARMS}
    with _link(model, config.tools, torque, load) as link:
        emu = Emulator(arms, model, link.ports, FriRobotParams(sunrise_load=load), push=(25.0, -12.0, 4.0))
        try:
            def collect():
                link.poll(time.monotonic())
                for a in ARMS:
                    s = link.latest(a)
                    if s is not None and (not samples[a] or samples[a][-1].seq != s.seq):
                        samples[a].append(s)
                return all(len(v) >= 40 for v in samples.values())
            assert wait_for(collect, 15.0, step_s=0.004), {a: len(v) for a, v in samples.items()}
        finally:
            emu.close()
    # resync_count=1: the first datagram of each arm is taken (the arm link's own start-up guard is not tested here)
    receiver = ArmLinkReceiver("127.0.0.1", 0, arms=ARMS, max_age_s=10.0, resync_count=1)
    sender = ArmLinkSender("127.0.0.1", receiver.port, arms=ARMS)
    worst = 0.0
    wrong_load = torque_sources(model, config.tools, ARMS, torque="external",
                                sunrise_load="none" if load == "tool" else "tool")
    worst_wrong = 0.0
    try:
        for a in ARMS:
            truth = emu.robot.truth(a)
            for k, s in enumerate(samples[a]):
                q, tau = truth[s.seq]
                sender.send(a, k + 1, time.monotonic(), q, tau)
                def arrived(a: str = a, seq: int = k + 1) -> bool:
                    receiver.poll(time.monotonic())
                    u = receiver.latest(a)
                    return u is not None and u.seq == seq
                assert wait_for(arrived, 2.0)
                u = receiver.latest(a)
                w_udp = model.compute(a, u.q, u.tau).tcp_wrench
                w_fri = model.compute(a, s.q, s.tau).tcp_wrench
                worst = max(worst, float(np.max(np.abs(w_fri - w_udp))))
                if torque == "external":                     # the other Sunrise load: off by the tool weight
                    tau_wrong = wrong_load[a].tau(s.q, s.measured_torque, s.external_torque)
                    worst_wrong = max(worst_wrong, float(np.max(np.abs(model.compute(a, s.q, tau_wrong).tcp_wrench
                                                                       - w_udp))))
    finally:
        sender.close()
        receiver.close()
    assert worst <= 1e-9, worst
    if torque == "external":
        assert worst_wrong > 1.0, worst_wrong           # the test sees a wrong load setting


# ------------------------------------------------------------------ Must hold: faults stop within one cycle
def _free_ports(n: int) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def _seen(kind: str, link: FriLink, now: float, floor: SessionState) -> bool:
    s = link.session_status()["left"]
    if kind == "safety-stop":
        return bool(s.unsafe_seen)
    if kind == "quality-drop":
        return s.lowest_quality_seen is not None and s.lowest_quality_seen < Quality.GOOD
    if kind == "session-idle":
        return s.lowest_state_seen is not None and s.lowest_state_seen < floor
    if kind == "malformed":
        return s.malformed_streaks_new > 0
    return link.age_s("left", now) > link.max_age_s           # silence


@pytest.mark.parametrize("kind, code", [
    ("safety-stop", FaultCode.FRI_SAFETY_STOP), ("quality-drop", FaultCode.FRI_QUALITY),
    ("session-idle", FaultCode.FRI_SESSION), ("silence", FaultCode.ARM_STALE), ("malformed", FaultCode.FRI_MALFORMED),
])
def test_each_robot_fault_stops_the_platform_in_the_cycle_that_receives_it(kind, code):
    """Lock-step on simulated time (``_lockstep_fri``: the Runtime with the real master and mock drives, the
    FriLink's responder process, the emulator one message per arm and cycle): the first cycle whose poll
    shows the robot's fault latches it and quick-stops the drives; no cycle before it faults. ``malformed``:
    the left robot sends garbage instead of its messages; ``silence``: its samples age past the limit."""
    from _lockstep_fri import FriLockstepRig

    from iiwa_comanip.runtime.controller import ControllerState

    rig = FriLockstepRig(load_config(None))
    try:
        assert rig.start()["accepted"], rig.ctl.last_command_result
        rig.push_along_path()
        rig.run(0.5)
        assert rig.state is ControllerState.COMANIPULATING and max(abs(v) for v in rig.wheel_speeds()) > 0.5
        left = rig.robot.controllers["left"]
        left.inject("silence" if kind == "malformed" else kind)
        for cycle in range(1, 200):
            if kind == "malformed":
                rig.send_garbage("left")
            out = rig.cycle()
            if _seen(kind, rig.link, rig.t, SessionState.COMMANDING_ACTIVE):
                # the cycle that received the fault latched it and asked the drives to stop
                assert out.quick_stop and rig.state is ControllerState.FAULT, (kind, rig.state, rig.sessions())
                assert rig.ctl.fault.code is code and "left" in rig.ctl.fault.message, rig.ctl.fault
                break
            assert rig.ctl.fault is None, (kind, cycle, rig.ctl.fault)   # nothing faults before it is received
        else:
            raise AssertionError(f"{kind}: never received ({rig.sessions()})")
        if kind == "malformed":
            assert cycle == 3                     # malformed_streak = 3 garbage datagrams, one per cycle
        elif kind != "silence":
            assert cycle == 1                     # the first message that reports it
        rig.run(0.5)
        assert rig.wheel_speeds() == pytest.approx([0.0] * 4, abs=1e-6)
        assert rig.barrier_timeouts == 0 and rig.answer_timeouts == 0
    finally:
        rig.close()


def test_one_port_serves_both_arms_told_apart_by_the_robot_host(setup):
    """LBRServer unchanged sends both arms to the client's port 30200: the sender's address picks the session."""
    config, model = setup
    port = _free_ports(1)[0]
    eps = [FriArmConfig("left", "127.0.0.1", port, "127.0.0.1"), FriArmConfig("right", "127.0.0.1", port, "127.0.0.2")]
    with FriLink(eps, max_age_s=0.2) as link:
        assert link.ports == {"left": port, "right": port}
        robot = FriRobot(SimulatedArms(model, config.tools, PartParams()), model,
                         [Endpoint("left", "127.0.0.1", "127.0.0.1", port),
                          Endpoint("right", "127.0.0.2", "127.0.0.1", port)], FriRobotParams())
        thread = threading.Thread(target=robot.run, daemon=True)
        thread.start()
        try:
            def active():
                link.poll(time.monotonic())
                return all(s.session_state is SessionState.COMMANDING_ACTIVE for s in link.session_status().values())
            assert wait_for(active, 10.0), link.session_status()
        finally:
            robot.stop()
            thread.join(timeout=5.0)
            robot.close()
        link.poll(time.monotonic())
        for a in ARMS:
            assert link.stats.by_arm[a].bad_sender == 0 and link.stats.by_arm[a].answered > 0
            assert robot.status()["arms"][a]["violations"] == {}
        assert np.allclose(link.latest("right").q, model.hold_q("right"))

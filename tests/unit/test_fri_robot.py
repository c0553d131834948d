"""The FRI robot emulator's controller (sim.fri_robot.EmulatedController): torques it reports, command checks,
session states and quality, injections; and the fri-robot command's --inject parsing."""

from __future__ import annotations

import socket
import sys
import time

import numpy as np
import pytest

from iiwa_comanip.commands.fri_robot import parse_inject
from iiwa_comanip.errors import ConfigError
from iiwa_comanip.hw import fri
from iiwa_comanip.hw.fri import ClientCommandMode, Quality, SafetyState, SessionState
from iiwa_comanip.hw.fri_link import kernel_rx_ns
from iiwa_comanip.sim.fri_robot import EmulatedController, Endpoint, FriRobot, FriRobotParams, _wait_for_kernel_stamps
from iiwa_comanip.timescale import scaled

Q = np.array([0.1, 0.2, 0.3, -1.0, 0.1, 0.5, 0.0])
TAU = np.arange(1.0, 8.0)
D = np.full(7, 0.05)
W = np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
TOOL = np.array([0.0, 0.0, -11.0, 0.5, 0.0, 0.0])
J = np.arange(42.0).reshape(6, 7) / 20.0
MS = 1_000_000


def controller(**kw) -> EmulatedController:
    params = FriRobotParams(**{"commanding_after_s": 0.0, "active_after_commands": 3, **kw})
    return EmulatedController("left", params, lambda: (Q, TAU, D, W), lambda q: J, TOOL)


def answer(c: EmulatedController, m: fri.FriMonitoring, counter: int, t_ns: int, **kw) -> None:
    hold = {"joint_position": m.ipo_q} if m.session_state >= SessionState.COMMANDING_WAIT else {}
    c.on_command(fri.encode_command(counter, m.sequence_counter, **{**hold, **kw}), t_ns)


@pytest.mark.parametrize("load, w_ext", [("none", W), ("tool", W - TOOL)])
def test_reported_torques_follow_the_sign_facts(load, w_ext):
    m = fri.decode_monitoring(controller(sunrise_load=load).monitoring(0))
    assert np.allclose(m.measured_torque, -TAU)                       # the iiwa's negated measured torque
    assert np.allclose(m.external_torque, J.T @ w_ext - D)            # natural sign, KUKA's model residual
    assert m.measured_q == tuple(Q) == m.ipo_q
    assert m.safety_state is SafetyState.NORMAL_OPERATION and m.send_period_ms == 5


def test_a_prompt_client_brings_the_session_to_commanding_active():
    c = controller()
    states = []
    for k in range(60):
        t = k * 5 * MS
        m = fri.decode_monitoring(c.monitoring(t))
        states.append(m.session_state)
        answer(c, m, k, t + MS)
    assert states[0] is SessionState.MONITORING_WAIT and states[-1] is SessionState.COMMANDING_ACTIVE
    order = [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]
    assert order == [SessionState.MONITORING_WAIT, SessionState.MONITORING_READY, SessionState.COMMANDING_WAIT,
                     SessionState.COMMANDING_ACTIVE]
    assert c.quality(60 * 5 * MS) is Quality.EXCELLENT and c.violations == {}


def _active(c: EmulatedController, n: int = 60) -> int:
    for k in range(n):
        m = fri.decode_monitoring(c.monitoring(k * 5 * MS))
        answer(c, m, k, k * 5 * MS + MS)
    assert c.state is SessionState.COMMANDING_ACTIVE
    return n


def test_silent_client_drops_quality_and_ends_the_session():
    c = controller()
    n = _active(c)
    seen = []
    for k in range(n, n + 100):
        seen.append(fri.decode_monitoring(c.monitoring(k * 5 * MS)))
    assert min(m.quality for m in seen) is Quality.POOR
    assert seen[-1].session_state is SessionState.IDLE
    assert any(m.session_state is SessionState.MONITORING_WAIT for m in seen)    # commanding aborted first


@pytest.mark.parametrize("kwargs, violation", [
    (dict(joint_position=tuple(Q + 1e-3)), "moved"),
    (dict(joint_position=None), "no_joint_position"),
])
def test_a_command_that_is_not_the_hold_is_a_violation(kwargs, violation):
    c = controller()
    n = _active(c)
    m = fri.decode_monitoring(c.monitoring(n * 5 * MS))
    c.on_command(fri.encode_command(n, m.sequence_counter, **{k: v for k, v in kwargs.items() if v is not None}),
                 n * 5 * MS + MS)
    assert c.violations == {violation: 1}


def test_torque_mode_needs_zero_torque_and_counters_are_checked():
    c = controller(client_command_mode=ClientCommandMode.TORQUE)
    for k in range(60):
        m = fri.decode_monitoring(c.monitoring(k * 5 * MS))
        extra = {"joint_torque": (0.0,) * 7} if m.session_state >= SessionState.COMMANDING_WAIT else {}
        answer(c, m, k, k * 5 * MS + MS, **extra)
    assert c.state is SessionState.COMMANDING_ACTIVE and c.violations == {}
    m = fri.decode_monitoring(c.monitoring(60 * 5 * MS))
    answer(c, m, 62, 60 * 5 * MS + MS, joint_torque=(0.1,) * 7)          # counter jumps, torque not zero
    assert c.violations == {"sequence_gap": 1, "torque_not_zero": 1}


def test_answering_an_idle_message_is_a_violation():
    c = controller()
    _active(c)
    c.inject("session-idle")
    m = fri.decode_monitoring(c.monitoring(10**12))
    assert m.session_state is SessionState.IDLE
    answer(c, m, 60, 10**12 + MS)
    assert c.violations == {"answered_idle": 1}


def test_injections_and_clear():
    c = controller()
    n = _active(c)
    c.inject("safety-stop")
    c.inject("quality-drop")
    m = fri.decode_monitoring(c.monitoring(n * 5 * MS))
    assert m.safety_state is SafetyState.SAFETY_STOP_LEVEL_1 and m.quality is Quality.FAIR
    assert m.session_state is SessionState.MONITORING_WAIT
    c.inject("silence")
    assert c.monitoring((n + 1) * 5 * MS) is None
    c.clear()
    m = fri.decode_monitoring(c.monitoring((n + 2) * 5 * MS))
    assert m.safety_state is SafetyState.NORMAL_OPERATION and m.session_state is SessionState.MONITORING_WAIT
    with pytest.raises(ConfigError):
        c.inject("explode")


def test_parse_inject():
    arms = ("left", "right")
    assert parse_inject("safety-stop@2.5", arms) == ("safety-stop", 2.5, "left")
    assert parse_inject("silence@0:right", arms) == ("silence", 0.0, "right")
    for bad in ("safety-stop", "boom@1", "silence@-1", "silence@x", "silence@1:middle", "silence@nan"):
        with pytest.raises(ConfigError, match="--inject"):
            parse_inject(bad, arms)


class _OneArm:
    """What FriRobot needs of SimulatedArms and RobotModel, for one arm with fixed values."""

    def tool_wrench(self, arm: str) -> np.ndarray:
        return TOOL

    def sample_with_disturbance(self, push) -> dict:
        return {"left": (Q, TAU, D)}

    def tcp_wrenches(self, push) -> dict:
        return {"left": W}

    def tcp_jacobian(self, arm: str, q) -> np.ndarray:
        return J


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SO_TIMESTAMPNS is Linux's")
def test_the_emulator_waits_for_kernel_receive_stamps() -> None:
    """Linux turns receive stamps on by deferred work for the first socket that asks; until then a datagram
    is stamped when read (a CI run once judged an on-time answer late that way). After the wait, a datagram
    read 50 ms after it was sent carries a stamp from before its read: the kernel's, not the read's."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", 0))
        s.setblocking(False)
        s.setsockopt(socket.SOL_SOCKET, 35, 1)        # SO_TIMESTAMPNS
        assert _wait_for_kernel_stamps(s, timeout_s=scaled(5.0))
        s.sendto(b"answer", s.getsockname())
        time.sleep(0.05)
        before_read_ns = time.time_ns()
        data, anc, _flags, _addr = s.recvmsg(64, socket.CMSG_SPACE(16))
        stamp = kernel_rx_ns(anc)
        assert data == b"answer" and stamp is not None and stamp < before_read_ns
    finally:
        s.close()


def test_an_answer_that_came_in_time_is_on_time_even_if_the_emulator_reads_it_after_the_deadline():
    """The emulator may itself wait for the CPU (a loaded machine): an answer the kernel received before its
    deadline is on time however late the emulator reads it; one that never came is missed."""
    deadline_s = scaled(2.0)                      # the test's own recv -> send must fit well inside it
    client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    client.bind(("127.0.0.1", 0))
    client.settimeout(10.0)
    robot = FriRobot(_OneArm(), _OneArm(), [Endpoint("left", "127.0.0.1", "127.0.0.1", client.getsockname()[1])],
                     FriRobotParams(answer_deadline_ms=deadline_s * 1e3))
    try:
        c = robot.controllers["left"]
        robot.tick()
        data, addr = client.recvfrom(fri.MAX_DATAGRAM_BYTES)
        client.sendto(fri.encode_command(0, fri.decode_monitoring(data).sequence_counter), addr)
        time.sleep(deadline_s * 1.5)              # the emulator "was not scheduled" past the deadline
        robot.tick()                              # reads the answer first, then judges the due
        assert (c.on_time, c.late, c.missed) == (1, 0, 0)
        client.recvfrom(fri.MAX_DATAGRAM_BYTES)   # this one is never answered
        time.sleep(deadline_s * 1.5)
        robot.tick()
        assert (c.on_time, c.late, c.missed) == (1, 0, 1)
    finally:
        robot.close()
        client.close()


def test_the_deadline_runs_from_when_the_message_left():
    c = controller()                                          # 5 ms send period: 5 ms for the answer
    m = fri.decode_monitoring(c.monitoring(0))
    c.sent_at(10 * MS)                                        # built at 0, sent 10 ms later
    answer(c, m, 0, 12 * MS)
    m = fri.decode_monitoring(c.monitoring(15 * MS))
    c.sent_at(15 * MS)
    answer(c, m, 1, 21 * MS)                                  # 6 ms after it left: late
    c.quality(30 * MS)
    assert (c.on_time, c.late, c.missed) == (1, 1, 0)


def test_a_window_the_emulator_sent_nothing_in_keeps_the_quality_a_silent_client_still_loses_it():
    """The emulator's own stall (no message sent for longer than the quality window) is not the client's
    doing: the quality stays; dues the client leaves unanswered still bring it down to POOR."""
    c = controller()                                          # 5 ms period, 0.25 s window
    t = 0
    for k in range(20):                                       # a prompt client
        m = fri.decode_monitoring(c.monitoring(t))
        c.sent_at(t)
        answer(c, m, k, t + MS)
        t += 5 * MS
    assert c.quality(t) is Quality.EXCELLENT
    t += 1000 * MS                                            # the emulator was not scheduled for 1 s
    assert c.quality(t) is Quality.EXCELLENT and c.state is not SessionState.IDLE
    for _ in range(80):                                       # now the client stops answering
        c.monitoring(t)
        c.sent_at(t)
        t += 5 * MS
    assert c.missed > 0 and c.quality(t) is Quality.POOR and c.state is SessionState.IDLE

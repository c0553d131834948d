"""FRI client session (hw.fri_link.FriSession, pure): when it answers, with what, and what it refuses.

The answers are read back with the independent wire walker of _protowire (not our codec).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import _protowire as w
from iiwa_comanip.hw import fri
from iiwa_comanip.hw.fri import ClientCommandMode, Quality, SafetyState, SessionState
from iiwa_comanip.hw.fri_link import FriSession, TorqueSource, tool_gravity

ROBOT = "172.31.1.147"
Q = (0.1, 0.2, -0.3, -1.2, 0.4, 0.9, 0.0)
IPO = (0.11, 0.21, -0.31, -1.21, 0.41, 0.91, 0.01)


def mon(seq: int, state: SessionState = SessionState.COMMANDING_ACTIVE, *, mode=ClientCommandMode.POSITION,
        mult: int | None = 1, ipo=IPO, quality=Quality.EXCELLENT) -> bytes:
    return fri.encode_monitoring(seq, state, quality, receive_multiplier=mult, client_command_mode=mode,
                                 measured_q=Q, measured_torque=(1.0,) * 7, ipo_q=ipo,
                                 safety_state=SafetyState.NORMAL_OPERATION)


def read(cmd: bytes) -> dict:
    top = w.fields(cmd)
    head = {k: v[0] for k, v in w.fields(top[1][0]).items()}
    out: dict = {"seq": head[2], "refl": head[3], "id": head[1]}
    if 2 in top:
        cd = w.fields(top[2][0])
        if 1 in cd:
            out["jointPosition"] = tuple(w.repeated_doubles(cd[1][0])[0])
        if 3 in cd:
            out["jointTorque"] = tuple(w.repeated_doubles(cd[3][0])[0])
        if 2 in cd:
            out["wrench"] = tuple(w.repeated_doubles(cd[2][0])[0])
    return out


def test_commanding_answer_holds_the_ipo_position_with_own_and_reflected_counters():
    s = FriSession("left", ROBOT)
    r0 = read(s.on_datagram(mon(500), ROBOT, 0.0))
    r1 = read(s.on_datagram(mon(501), ROBOT, 0.005))
    assert (r0["id"], r0["seq"], r0["refl"]) == (0x34001, 0, 500)
    assert (r1["seq"], r1["refl"]) == (1, 501)
    assert r0["jointPosition"] == IPO and "jointTorque" not in r0 and "wrench" not in r0
    assert s.stats.answered == 2 and s.stats.accepted == 2


@pytest.mark.parametrize("state", [SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE])
def test_torque_mode_adds_zero_torque_and_wrench_mode_a_zero_wrench(state):
    s = FriSession("left", ROBOT)
    r = read(s.on_datagram(mon(1, state, mode=ClientCommandMode.TORQUE), ROBOT, 0.0))
    assert r["jointPosition"] == IPO and r["jointTorque"] == (0.0,) * 7
    r = read(s.on_datagram(mon(2, state, mode=ClientCommandMode.WRENCH), ROBOT, 0.005))
    assert r["jointPosition"] == IPO and r["wrench"] == (0.0,) * 6 and "jointTorque" not in r


@pytest.mark.parametrize("state", [SessionState.MONITORING_WAIT, SessionState.MONITORING_READY])
def test_monitoring_answer_is_the_header_only(state):
    s = FriSession("left", ROBOT)
    r = read(s.on_datagram(mon(9, state, mode=ClientCommandMode.TORQUE), ROBOT, 0.0))
    assert set(r) == {"seq", "refl", "id"} and r["refl"] == 9


def test_never_answers_in_idle_and_restarts_the_multiplier_after_it():
    s = FriSession("left", ROBOT)
    assert s.on_datagram(mon(1, SessionState.IDLE, mult=2), ROBOT, 0.0) is None
    assert s.on_datagram(mon(2, SessionState.IDLE), ROBOT, 0.005) is None
    assert s.stats.answered == 0 and s.stats.accepted == 2
    assert s.on_datagram(mon(3, SessionState.MONITORING_WAIT, mult=2), ROBOT, 0.01) is None
    assert read(s.on_datagram(mon(4, SessionState.MONITORING_WAIT, mult=2), ROBOT, 0.015))["refl"] == 4


@settings(max_examples=50, deadline=None)
@given(st.integers(min_value=1, max_value=10), st.integers(min_value=1, max_value=60))
def test_answers_every_receive_multiplier_th_message(mult, n):
    s = FriSession("left", ROBOT)
    answered = [k for k in range(n) if s.on_datagram(mon(k, mult=mult), ROBOT, k * 0.001) is not None]
    assert answered == [k for k in range(n) if (k + 1) % mult == 0]
    assert [read_seq for read_seq in range(len(answered))] == list(range(s.stats.answered))


def test_only_the_configured_robot_address_is_accepted_and_answered():
    s = FriSession("left", ROBOT)
    assert s.on_datagram(mon(1), "172.31.1.99", 0.0) is None
    assert s.on_datagram(mon(1), "127.0.0.1", 0.0) is None
    assert (s.stats.bad_sender, s.stats.accepted, s.stats.received) == (2, 0, 2)
    assert s.last is None
    assert s.on_datagram(mon(1), ROBOT, 0.0) is not None


def test_no_ipo_while_commanding_answers_the_header_only_and_counts_it():
    s = FriSession("left", ROBOT)
    r = read(s.on_datagram(mon(1, ipo=None), ROBOT, 0.0))
    assert set(r) == {"seq", "refl", "id"} and s.stats.no_ipo == 1


def test_malformed_datagrams_are_counted_by_reason_and_streaks_counted_once():
    s = FriSession("left", ROBOT, malformed_streak=3)
    for bad in (b"\xff" * 1501, b"\x0a\x05", b"", mon(1)[:-4]):
        assert s.on_datagram(bad, ROBOT, 0.0) is None
    st_ = s.stats
    assert (st_.oversize, st_.bad_encoding, st_.missing_required) == (1, 2, 1)
    assert st_.malformed == 4 and st_.malformed_streaks == 1           # 4 in a row: one streak of >= 3
    assert s.on_datagram(mon(1), ROBOT, 0.0) is not None              # a good one ends the streak
    for _ in range(2):
        s.on_datagram(b"\x00", ROBOT, 0.0)
    assert st_.malformed_streaks == 1
    s.on_datagram(b"\x00", ROBOT, 0.0)
    assert st_.malformed_streaks == 2 and s.last_malformed == "bad_encoding"


def test_foreign_datagrams_do_not_make_a_malformed_streak():
    s = FriSession("left", ROBOT, malformed_streak=2)
    for _ in range(5):
        s.on_datagram(b"\x00", "10.0.0.9", 0.0)
    assert s.stats.malformed_streaks == 0 and s.stats.bad_sender == 5


def test_reordered_dropped_unless_silent_then_resync():
    s = FriSession("left", ROBOT, max_age_s=0.05)
    assert s.on_datagram(mon(10), ROBOT, 0.0) is not None
    assert s.on_datagram(mon(10), ROBOT, 0.001) is None and s.on_datagram(mon(9), ROBOT, 0.002) is None
    assert s.stats.reordered == 2
    assert s.on_datagram(mon(0), ROBOT, 0.2) is not None            # a new session after silence
    assert s.stats.resyncs == 1 and s.last.sequence_counter == 0
    assert s.on_datagram(mon(2**32 - 1), ROBOT, 0.3) is not None    # and the counter wraps
    assert s.on_datagram(mon(0), ROBOT, 0.301) is not None


def test_torque_sources_measured_sign_and_external_with_gravity():
    q = np.array(Q)
    m = np.arange(7.0)
    assert np.array_equal(TorqueSource("measured").tau(q, m, None), -m)
    assert np.array_equal(TorqueSource("measured", 1).tau(q, m, None), m)
    assert TorqueSource("measured").tau(q, None, m) is None
    src = TorqueSource("external", gravity=lambda q: np.full(7, 10.0))
    assert np.array_equal(src.tau(q, None, m), 10.0 - m)


def test_tool_gravity_is_the_arm_gravity_with_the_tool_weight_at_the_tcp():
    """g_arm+tool = g_arm - J^T W_tool, checked against a hand computation: a 2 kg tool on a TCP whose
    z axis points down (R = diag(1, -1, -1)) weighs +19.62 N along the TCP z axis."""
    class Arm:
        J = np.arange(42.0).reshape(6, 7) / 10.0

        def gravity_torques(self, q):
            return np.full(7, 3.0)

        def joint_torques(self, q, w):
            return self.gravity_torques(q) - self.J.T @ np.asarray(w)

        def tcp_rotation(self, q):
            return np.diag([1.0, -1.0, -1.0])

    class Tool:
        mass_kg = 2.0
        com_m = (0.0, 0.0, 0.1)

    g = tool_gravity(Arm(), Tool())(np.zeros(7))
    w_tool = np.array([0.0, 0.0, 19.62, 0.0, 0.0, 0.0])   # c x f = (0, 0, 0.1) x (0, 0, 19.62) = 0
    assert np.allclose(g, 3.0 - Arm.J.T @ w_tool, atol=1e-12)
    assert tool_gravity(Arm(), None)(np.zeros(7)).tolist() == [3.0] * 7
    assert math.isclose(w_tool[2], 2.0 * 9.81)

"""Supervisor FRI rules (#13 item 3): Start refusal, and every robot fault latched in the cycle that receives it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from iiwa_comanip.errors import StartRefused
from iiwa_comanip.hw.fri import Quality, SafetyState, SessionState
from iiwa_comanip.hw.fri_link import FriArmStatus
from iiwa_comanip.runtime.controller import ControllerState, CycleInputs, build_controller
from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.runtime.supervisor import FaultCode, fri_start_refusal

OK = dict(messages=100, session_state=SessionState.COMMANDING_ACTIVE, quality=Quality.EXCELLENT,
          safety_state=SafetyState.NORMAL_OPERATION, lowest_state_seen=SessionState.COMMANDING_ACTIVE,
          lowest_quality_seen=Quality.EXCELLENT)


def status(arm: str, **kw) -> FriArmStatus:
    return FriArmStatus(arm=arm, **{**OK, **kw})


def both(**right) -> dict[str, FriArmStatus]:
    return {"left": status("left"), "right": status("right", **right)}


@pytest.mark.parametrize("right, words", [
    (dict(quality=Quality.FAIR), ["right arm", "quality FAIR"]),
    (dict(safety_state=SafetyState.SAFETY_STOP_LEVEL_0), ["right arm", "SAFETY_STOP_LEVEL_0"]),
    (dict(safety_state=None), ["right arm", "not reported"]),
    (dict(session_state=SessionState.MONITORING_WAIT), ["right arm", "MONITORING_WAIT"]),
    (dict(session_state=SessionState.IDLE), ["right arm", "IDLE"]),
    (dict(messages=0, session_state=None, quality=None), ["right arm", "no FRI session"]),
])
def test_start_refused_unless_both_sessions_good_and_normal(right, words):
    reason = fri_start_refusal(both(**right), ("left", "right"))
    assert reason is not None and all(w in reason for w in words), reason


@pytest.mark.parametrize("state", [SessionState.MONITORING_READY, SessionState.COMMANDING_WAIT,
                                   SessionState.COMMANDING_ACTIVE])
@pytest.mark.parametrize("quality", [Quality.GOOD, Quality.EXCELLENT])
def test_start_allowed_when_ready_good_and_normal(state, quality):
    assert fri_start_refusal(both(session_state=state, quality=quality), ("left", "right")) is None


# ------------------------------------------------------------------ the controller, one cycle at a time
@pytest.fixture(scope="module")
def config():
    return load_config(env={})


def sample(ctl, arm):
    q = np.asarray(ctl.model.hold_q(arm))
    return type("S", (), {"q": q, "tau": np.asarray(ctl.model.gravity_torques(arm, q))})()


def inputs(ctl, t, fri, pose):
    return CycleInputs(t_s=t, arm_samples={a: sample(ctl, a) for a in ctl.arms},
                       arm_ages_s={a: 0.001 for a in ctl.arms}, pose=pose, fri=fri)


def started(config):
    ctl = build_controller(config)
    name = sorted(ctl.paths)[0]
    pose = tuple(ctl.paths[name].poses[0])
    ctl.step(inputs(ctl, 0.0, both(), pose))
    ctl.start(name, lane_half_width_m=0.5)
    out = ctl.step(inputs(ctl, 0.005, both(), pose))
    assert out.state is ControllerState.COMANIPULATING and not out.quick_stop
    return ctl, pose


@pytest.mark.parametrize("right, code, words", [
    (dict(safety_state=SafetyState.SAFETY_STOP_LEVEL_1), FaultCode.FRI_SAFETY_STOP, ["SAFETY_STOP_LEVEL_1"]),
    (dict(unsafe_seen=("SAFETY_STOP_LEVEL_2",)), FaultCode.FRI_SAFETY_STOP, ["SAFETY_STOP_LEVEL_2"]),  # one message
    (dict(quality=Quality.FAIR, lowest_quality_seen=Quality.FAIR), FaultCode.FRI_QUALITY, ["FAIR"]),
    (dict(lowest_quality_seen=Quality.POOR), FaultCode.FRI_QUALITY, ["POOR"]),          # between two cycles
    (dict(session_state=SessionState.IDLE, lowest_state_seen=SessionState.IDLE), FaultCode.FRI_SESSION,
     ["left COMMANDING_ACTIVE", "IDLE"]),
    (dict(lowest_state_seen=SessionState.MONITORING_WAIT), FaultCode.FRI_SESSION, ["MONITORING_WAIT"]),
    (dict(malformed_streaks_new=1, malformed_reason="bad_encoding"), FaultCode.FRI_MALFORMED, ["bad_encoding"]),
])
def test_each_robot_fault_latches_and_stops_in_the_cycle_that_receives_it(config, right, code, words):
    ctl, pose = started(config)
    out = ctl.step(inputs(ctl, 0.010, both(**right), pose))
    assert out.state is ControllerState.FAULT and out.quick_stop
    assert ctl.fault.code is code
    assert "right arm" in ctl.fault.message and all(w in ctl.fault.message for w in words), ctl.fault.message


#: per FRI fault: the robot's report that causes it (and keeps it), and a recovered session that is no longer
#: commanding (a Reset needs the cause gone, not the session back where it was at Start)
PERSIST = [
    (dict(safety_state=SafetyState.SAFETY_STOP_LEVEL_1), FaultCode.FRI_SAFETY_STOP),
    (dict(quality=Quality.FAIR, lowest_quality_seen=Quality.FAIR), FaultCode.FRI_QUALITY),
    (dict(session_state=SessionState.IDLE, lowest_state_seen=SessionState.IDLE), FaultCode.FRI_SESSION),
    (dict(session_state=SessionState.MONITORING_WAIT, lowest_state_seen=SessionState.MONITORING_WAIT,
          quality=Quality.GOOD), FaultCode.FRI_SESSION),
    (dict(malformed_streaks_new=1, malformed_reason="bad_encoding", in_malformed_streak=True), FaultCode.FRI_MALFORMED),
]


@pytest.mark.parametrize("cause, code", PERSIST)
def test_reset_is_refused_while_the_robot_fault_persists_and_accepted_once_it_is_gone(config, cause, code):
    ctl, pose = started(config)
    ctl.step(inputs(ctl, 0.010, both(**cause), pose))
    assert ctl.fault.code is code
    persisting = dict(cause, malformed_streaks_new=0) if code is FaultCode.FRI_MALFORMED else cause
    t = 0.015
    for _ in range(3):                                   # the cause lasts: every Reset refused, nothing moves
        out = ctl.step(inputs(ctl, t, both(**persisting), pose))
        ctl.reset()
        t += 0.005
        assert ctl.state is ControllerState.FAULT and ctl.fault.code is code
        assert ctl.last_command_result["accepted"] is False
        assert "still present" in ctl.last_command_result["reason"] and "right arm" in ctl.last_command_result["reason"]
        assert out.wheel_rad_s == pytest.approx([0.0] * 4)
    recovered = both(session_state=SessionState.MONITORING_READY, lowest_state_seen=SessionState.MONITORING_READY,
                     quality=Quality.GOOD, lowest_quality_seen=Quality.GOOD)
    ctl.step(inputs(ctl, t, recovered, pose))
    ctl.reset()
    assert ctl.state is ControllerState.IDLE and ctl.last_command_result["accepted"] is True, ctl.last_command_result
    ctl.step(inputs(ctl, t + 0.005, both(), pose))
    ctl.start(sorted(ctl.paths)[0], lane_half_width_m=0.5)
    out = ctl.step(inputs(ctl, t + 0.010, both(), pose))
    assert out.state is ControllerState.COMANIPULATING and ctl.fault is None


def test_an_unrelated_fault_is_not_held_by_a_session_still_coming_up(config):
    """A non-FRI fault (here ARM_STALE) is reset by its own cause; a session not yet ready refuses the Start."""
    ctl, pose = started(config)
    stale = CycleInputs(t_s=0.010, arm_samples={a: sample(ctl, a) for a in ctl.arms},
                        arm_ages_s={"left": 0.001, "right": 10.0}, pose=pose, fri=both())
    ctl.step(stale)
    assert ctl.fault.code is FaultCode.ARM_STALE
    waiting = both(session_state=SessionState.MONITORING_WAIT, lowest_state_seen=SessionState.MONITORING_WAIT)
    ctl.step(inputs(ctl, 0.015, waiting, pose))
    ctl.reset()
    assert ctl.state is ControllerState.IDLE
    with pytest.raises(StartRefused, match="right arm: FRI session MONITORING_WAIT"):
        ctl.start(sorted(ctl.paths)[0], lane_half_width_m=0.5)


def test_start_is_refused_during_a_malformed_streak():
    reason = fri_start_refusal(both(in_malformed_streak=True, malformed_reason="non_finite"), ("left", "right"))
    assert reason is not None and "right arm" in reason and "non_finite" in reason


def test_moving_on_to_commanding_is_no_fault_but_falling_back_is(config):
    ctl = build_controller(config)
    name = sorted(ctl.paths)[0]
    pose = tuple(ctl.paths[name].poses[0])
    ready = {a: status(a, session_state=SessionState.MONITORING_READY,
                       lowest_state_seen=SessionState.MONITORING_READY) for a in ("left", "right")}
    ctl.step(inputs(ctl, 0.0, ready, pose))
    ctl.start(name, lane_half_width_m=0.5)
    t = 0.005
    for state in (SessionState.MONITORING_READY, SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE):
        s = {a: status(a, session_state=state, lowest_state_seen=state) for a in ("left", "right")}
        assert not ctl.step(inputs(ctl, t, s, pose)).quick_stop, ctl.fault
        t += 0.005
    back = {a: status(a, session_state=SessionState.COMMANDING_WAIT, lowest_state_seen=SessionState.COMMANDING_WAIT)
            for a in ("left", "right")}
    ctl.step(inputs(ctl, t, back, pose))
    assert ctl.fault is not None and ctl.fault.code is FaultCode.FRI_SESSION and "left arm" in ctl.fault.message


def test_while_idle_a_robot_fault_refuses_start_but_latches_nothing(config):
    ctl = build_controller(config)
    name = sorted(ctl.paths)[0]
    pose = tuple(ctl.paths[name].poses[0])
    out = ctl.step(inputs(ctl, 0.0, both(safety_state=SafetyState.SAFETY_STOP_LEVEL_0), pose))
    assert out.state is ControllerState.IDLE and ctl.fault is None
    with pytest.raises(StartRefused, match="right arm: FRI safety state SAFETY_STOP_LEVEL_0"):
        ctl.start(name, lane_half_width_m=0.5)
    with pytest.raises(StartRefused, match="right arm"):
        ctl.start_teaching()


def test_teaching_is_stopped_by_the_fri_rules_too(config):
    ctl = build_controller(config)
    pose = (0.0, 0.0, 0.0)
    ctl.step(inputs(ctl, 0.0, both(), pose))
    ctl.start_teaching()
    ctl.step(inputs(ctl, 0.005, both(unsafe_seen=("SAFETY_STOP_LEVEL_0",)), pose))
    assert ctl.fault is not None and ctl.fault.code is FaultCode.FRI_SAFETY_STOP


def test_without_fri_the_rules_are_silent(config):
    ctl = build_controller(config)
    name = sorted(ctl.paths)[0]
    pose = tuple(ctl.paths[name].poses[0])
    ctl.step(inputs(ctl, 0.0, None, pose))
    ctl.start(name, lane_half_width_m=0.5)
    assert not ctl.step(inputs(ctl, 0.005, None, pose)).quick_stop


def test_status_as_dict_names_the_enums():
    d = status("left").as_dict()
    assert d["session_state"] == "COMMANDING_ACTIVE" and d["quality"] == "EXCELLENT"
    assert dataclasses.replace(status("left"), safety_state=None).as_dict()["safety_state"] is None

"""Supervisor rules: each one fires on its condition, with its code and a readable message."""

from __future__ import annotations

import math

import pytest

from iiwa_comanip.runtime.supervisor import (
    FAULT_TEXTS, UNKNOWN_FAULT_TEXT, ArmCheck, Fault, FaultCode, SafetyInputs, SafetyLimits, Supervisor,
)

LIM = SafetyLimits(arm_sample_max_age_s=0.05, max_force_n=150.0, arm_disagreement_n=80.0,
                   min_conditioning=0.02, overrun_streak=5, lane_tolerance_m=0.05)


def healthy(**kw) -> SafetyInputs:
    arms = {"left": ArmCheck(age_s=0.004, force_n=(10.0, 0.0, 0.0), sigma_min=0.3),
            "right": ArmCheck(age_s=0.004, force_n=(12.0, 1.0, 0.0), sigma_min=0.3)}
    base = dict(t_s=1.0, arms=arms, comanipulating=True, deviation_m=0.1, lane_half_width_m=0.25)
    base.update(kw)
    return SafetyInputs(**base)


def test_healthy_cycle_has_no_fault() -> None:
    assert Supervisor(LIM).check(healthy()) is None


def test_released_part_is_not_a_fault() -> None:
    zero = {a: ArmCheck(age_s=0.004, force_n=(0.0, 0.0, 0.0), sigma_min=0.3) for a in ("left", "right")}
    assert Supervisor(LIM).check(healthy(arms=zero)) is None


@pytest.mark.parametrize("age, expected", [(None, "no sample"), (0.051, "51 ms old")])
def test_stale_or_missing_arm_sample(age, expected) -> None:
    inp = healthy()
    inp.arms["right"].age_s = age
    fault = Supervisor(LIM).check(inp)
    assert fault is not None and fault.code is FaultCode.ARM_STALE
    assert "right" in fault.message and expected in fault.message


def test_malformed_packet() -> None:
    fault = Supervisor(LIM).check(healthy(malformed_packets=2))
    assert fault.code is FaultCode.ARM_MALFORMED and "2 malformed" in fault.message


@pytest.mark.parametrize("where", ["force", "sigma", "flag", "other"])
def test_non_finite_anywhere(where) -> None:
    inp = healthy()
    if where == "force":
        inp.arms["left"].force_n = (math.nan, 0.0, 0.0)
    elif where == "sigma":
        inp.arms["left"].sigma_min = math.inf
    elif where == "flag":
        inp.arms["left"].finite = False
    else:
        inp.other_finite = False
    assert Supervisor(LIM).check(inp).code is FaultCode.NON_FINITE


def test_force_limit_on_either_arm() -> None:
    inp = healthy()
    inp.arms["left"].force_n = (100.0, 100.0, 50.0)   # |F| = 150 -> allowed
    inp.arms["right"].force_n = (100.0, 100.0, 50.0)
    assert Supervisor(LIM).check(inp) is None
    inp.arms["right"].force_n = (100.0, 100.0, 51.0)
    fault = Supervisor(LIM).check(inp)
    assert fault.code is FaultCode.FORCE_LIMIT and "right" in fault.message


def test_arm_disagreement_counts_planar_difference() -> None:
    inp = healthy()
    inp.arms["left"].force_n = (40.0, 0.0, 0.0)
    inp.arms["right"].force_n = (-40.0, 0.0, 100.0)     # planar difference exactly 80 N: allowed
    assert Supervisor(LIM).check(inp) is None
    inp.arms["right"].force_n = (-40.5, 0.0, 0.0)
    fault = Supervisor(LIM).check(inp)
    assert fault.code is FaultCode.ARM_DISAGREEMENT and "80 N" in fault.message


def test_singularity() -> None:
    inp = healthy()
    inp.arms["left"].sigma_min = 0.019
    assert Supervisor(LIM).check(inp).code is FaultCode.SINGULARITY


def test_drive_can_overrun_pose_faults() -> None:
    sup = Supervisor(LIM)
    assert sup.check(healthy(drive_faults=["node 2: EMCY 0x2310 overcurrent"])).code is FaultCode.DRIVE_FAULT
    assert sup.check(healthy(can_errors=["bus off"])).code is FaultCode.CAN_ERROR
    assert sup.check(healthy(overrun_streak=4)) is None
    assert sup.check(healthy(overrun_streak=5)).code is FaultCode.LOOP_OVERRUN
    assert sup.check(healthy(pose_faults=["external pose 0.6 s old"])).code is FaultCode.POSE_FAULT


def test_outside_lane_only_while_comanipulating() -> None:
    sup = Supervisor(LIM)
    assert sup.check(healthy(deviation_m=0.30)) is None            # d + tolerance = 0.30
    assert sup.check(healthy(deviation_m=0.301)).code is FaultCode.OUTSIDE_LANE
    assert sup.check(healthy(deviation_m=0.9, comanipulating=False)) is None


@pytest.mark.parametrize("field, value", [("max_force_n", 0.0), ("min_conditioning", -1.0),
                                          ("arm_sample_max_age_s", math.nan), ("overrun_streak", 0)])
def test_limits_validated(field, value) -> None:
    with pytest.raises(ValueError, match=field):
        SafetyLimits(**{field: value})


# ------------------------------------------------------------------ operator texts
@pytest.mark.parametrize("code", list(FaultCode))
def test_every_fault_code_has_an_operator_text(code: FaultCode) -> None:
    """A team that adds a FaultCode adds its text to FAULT_TEXTS: the tablet shows it to the operator."""
    assert code in FAULT_TEXTS, f"FAULT_TEXTS has no entry for {code.value}"
    text = FAULT_TEXTS[code]
    assert 0 < len(text.title) <= 32                        # one line on the tablet's fault card
    for sentence in (text.what_happened, text.what_to_do):
        assert 20 <= len(sentence) <= 120 and sentence.endswith(".")
    words = f"{text.title} {text.what_happened} {text.what_to_do}"
    # operator language: no code names, identifiers, hex, units of the engineers or the software's words
    for jargon in ("_", "0x", "FRI", "CAN", "EMCY", "NaN", "sigma", "Jacobian", "RPDO", "N·m", "[", "="):
        assert jargon not in words, f"{code.value}: {jargon!r} in the operator text {words!r}"
    others = [t.title for c, t in FAULT_TEXTS.items() if c is not code] + [UNKNOWN_FAULT_TEXT.title]
    assert text.title not in others                         # the operator can tell faults apart


def test_fault_as_dict_carries_the_operator_text() -> None:
    fault = Fault(FaultCode.FORCE_LIMIT, "left arm force 171 N exceeds the safety maximum 150 N", 12.3456)
    d = fault.as_dict()
    assert d == {"code": "FORCE_LIMIT", "message": "left arm force 171 N exceeds the safety maximum 150 N",
                 "t_s": 12.346, "title": "Pushed too hard",
                 "what_happened": "The robot stopped: the force on one arm was too high, or the part hit something.",
                 "what_to_do": "Let go of the part and check that it is free. Press Reset, then push more gently."}

"""Safety supervisor: every cycle, look for a reason to stop; latch it as a fault.

The supervisor is pure: it is handed what the cycle measured (:class:`SafetyInputs`) and
returns the first violated rule as a :class:`Fault`, or ``None``. The controller latches the
fault (state FAULT, e-stop profile of the limiter, quick stop of the drives) until an operator
Reset, which is only accepted once no rule is violated any more.

An operator who lets go gives zero force: the platform stays still. That is not a fault.

With the arms over KUKA FRI (``hw/fri.md``), :func:`fri_start_refusal` refuses a Start unless both
sessions are MONITORING_READY or a commanding state, at quality GOOD or better and NORMAL_OPERATION;
while the platform moves (co-manipulating or teaching) the ``FRI_*`` rules look at every message
received since the previous cycle (:class:`~iiwa_comanip.hw.fri_link.FriArmStatus`), so a fault the
robot reports for one message only still stops the platform in the cycle that receives it. While an
``FRI_*`` fault is latched the same rules keep judging the sessions, with MONITORING_READY as the lowest
state allowed: a Reset is refused until the robot is back to NORMAL_OPERATION, quality GOOD or better,
a session at least MONITORING_READY and no malformed streak (a Start then needs what it always needs).

Rules, in the order they are checked (the first one found is reported):

====================  ==========================================================================
code                  condition
====================  ==========================================================================
``ARM_STALE``         an arm's latest sample is missing or older than ``arm_sample_max_age_s``
``FRI_SAFETY_STOP``   while moving: an arm's FRI ``safetyState`` is not NORMAL_OPERATION (or not reported)
``FRI_QUALITY``       while moving: an arm's FRI connection quality fell below GOOD
``FRI_SESSION``       while moving: an arm's FRI session left its state (below the one at Start, e.g. IDLE)
``FRI_MALFORMED``     while moving: ``malformed_streak`` malformed FRI datagrams in a row from an arm (and
                      while no valid message has come since)
``ARM_MALFORMED``     the arm link rejected a malformed packet since the last cycle
``NON_FINITE``        NaN or inf in q, tau, an estimated wrench, the pose or a commanded twist
``FORCE_LIMIT``       an arm's estimated external force ``|F_e|`` > ``max_force_n`` [N]
``ARM_DISAGREEMENT``  ``|F_e,left - F_e,right|`` > ``arm_disagreement_n`` [N] (planar components)
``SINGULARITY``       smallest singular value of an arm's TCP Jacobian < ``min_conditioning``
``DRIVE_FAULT``       a wheel drive reports a fault (EMCY, fault bit, refused transition, heartbeat lost)
``CAN_ERROR``         sending on or reading from the CAN bus failed
``LOOP_OVERRUN``      ``overrun_streak`` consecutive cycles overran their period
``POSE_FAULT``        the pose source reports a fault (stale, jump, NaN)
``OUTSIDE_LANE``      while co-manipulating, deviation > ``d + lane_tolerance_m`` [m]
====================  ==========================================================================

Each code has an operator's text in :data:`FAULT_TEXTS` (what happened, what to do, in the
workshop's words); :meth:`Fault.as_dict` carries it next to the technical message, and the tablet
shows it first, with the code and the message behind "details".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from collections.abc import Mapping, Sequence

from iiwa_comanip.hw.fri import Quality, SafetyState, SessionState
from iiwa_comanip.hw.fri_link import FriArmStatus

#: session states in which the platform may start (the robot streams; commanding or ready to)
FRI_START_STATES = (SessionState.MONITORING_READY, SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)


class FaultCode(str, Enum):  # noqa: UP042 - str() stays "FaultCode.X" in logs (StrEnum: "X")
    """Why the supervisor stopped the platform."""

    ARM_STALE = "ARM_STALE"
    ARM_MALFORMED = "ARM_MALFORMED"
    FRI_SAFETY_STOP = "FRI_SAFETY_STOP"
    FRI_QUALITY = "FRI_QUALITY"
    FRI_SESSION = "FRI_SESSION"
    FRI_MALFORMED = "FRI_MALFORMED"
    NON_FINITE = "NON_FINITE"
    FORCE_LIMIT = "FORCE_LIMIT"
    ARM_DISAGREEMENT = "ARM_DISAGREEMENT"
    SINGULARITY = "SINGULARITY"
    DRIVE_FAULT = "DRIVE_FAULT"
    CAN_ERROR = "CAN_ERROR"
    LOOP_OVERRUN = "LOOP_OVERRUN"
    POSE_FAULT = "POSE_FAULT"
    OUTSIDE_LANE = "OUTSIDE_LANE"
    INTERNAL = "INTERNAL"


#: the fault codes of the FRI rules (judged while moving, and while one of them is latched)
FRI_FAULTS = frozenset({FaultCode.FRI_SAFETY_STOP, FaultCode.FRI_QUALITY, FaultCode.FRI_SESSION,
                        FaultCode.FRI_MALFORMED})


@dataclass(frozen=True, slots=True)
class OperatorText:
    """What the operator reads about a fault on the tablet, in the workshop's words (no codes, no units
    they do not use): a ``title`` of a few words, ``what_happened`` and ``what_to_do``."""

    title: str
    what_happened: str
    what_to_do: str


#: The operator's text for every :class:`FaultCode` (``tests/unit/test_supervisor.py`` checks that none
#: is missing): a team that adds a code adds its text here. The code, the technical message and the time
#: stay on the tablet behind "details".
FAULT_TEXTS: dict[FaultCode, OperatorText] = {
    FaultCode.ARM_STALE: OperatorText(
        "Arm signal lost",
        "The robot stopped: it no longer receives data from one of its arms.",
        "Let go of the part. Check that both arm controllers are on and connected, then press Reset."),
    FaultCode.ARM_MALFORMED: OperatorText(
        "Damaged arm data",
        "The robot stopped: it received damaged data from one of its arms.",
        "Let go of the part and press Reset. If it happens again, call maintenance."),
    FaultCode.FRI_SAFETY_STOP: OperatorText(
        "Arm safety stop",
        "The robot stopped: the safety system of one of its arms stopped that arm.",
        "Let go of the part. Clear the stop on that arm's control panel, then press Reset."),
    FaultCode.FRI_QUALITY: OperatorText(
        "Poor arm connection",
        "The robot stopped: the connection to one of its arms became unreliable.",
        "Let go of the part and press Reset. If it happens again, call maintenance."),
    FaultCode.FRI_SESSION: OperatorText(
        "Arm program stopped",
        "The robot stopped: the program on one arm's controller stopped working with it.",
        "Let go of the part. Restart that arm's program on its control panel, then press Reset."),
    FaultCode.FRI_MALFORMED: OperatorText(
        "Damaged arm messages",
        "The robot stopped: it received damaged messages from one of its arms several times in a row.",
        "Let go of the part and press Reset. If it happens again, call maintenance."),
    FaultCode.NON_FINITE: OperatorText(
        "Invalid measurement",
        "The robot stopped: a sensor gave an impossible reading.",
        "Let go of the part and press Reset. If it happens again, call maintenance."),
    FaultCode.FORCE_LIMIT: OperatorText(
        "Pushed too hard",
        "The robot stopped: the force on one arm was too high, or the part hit something.",
        "Let go of the part and check that it is free. Press Reset, then push more gently."),
    FaultCode.ARM_DISAGREEMENT: OperatorText(
        "Uneven force on the arms",
        "The robot stopped: its two arms felt very different forces, as if the part were caught or twisted.",
        "Let go of the part and check that it is free and held evenly, then press Reset."),
    FaultCode.SINGULARITY: OperatorText(
        "Arm stretched too far",
        "The robot stopped: an arm is in a position where it cannot feel your push reliably.",
        "Let go of the part. Call the robot specialist to bring the arm back to its carrying pose."),
    FaultCode.DRIVE_FAULT: OperatorText(
        "Wheel drive fault",
        "The robot stopped: a wheel drive reported a fault.",
        "Check that nothing blocks the wheels, then press Reset. If it does not clear, call maintenance."),
    FaultCode.CAN_ERROR: OperatorText(
        "No contact with the wheels",
        "The robot stopped: it cannot talk to its wheel drives.",
        "Press Reset. If it does not clear, call maintenance."),
    FaultCode.LOOP_OVERRUN: OperatorText(
        "Controller overloaded",
        "The robot stopped: its computer fell behind.",
        "Press Reset. If it happens again, call maintenance."),
    FaultCode.POSE_FAULT: OperatorText(
        "Position lost",
        "The robot stopped: it is no longer sure where it is on the floor.",
        "Check that nothing covers the robot's position sensors, then press Reset."),
    FaultCode.OUTSIDE_LANE: OperatorText(
        "Outside the lane",
        "The robot stopped: it left the lane around the path.",
        "Press Reset. The robot must be back inside the lane (see the map) before you press Start."),
    FaultCode.INTERNAL: OperatorText(
        "Software error",
        "The robot stopped because of an error in its software.",
        "Press Reset. If it happens again, call maintenance and show them the details."),
}

#: shown for a code without an entry in :data:`FAULT_TEXTS` (a test keeps the table complete)
UNKNOWN_FAULT_TEXT = OperatorText("Robot stopped", "The robot stopped because of a fault.",
                                  "Let go of the part and press Reset. If it does not clear, call maintenance.")


@dataclass(frozen=True, slots=True)
class Fault:
    """A latched reason to stop: ``code`` for machines, ``message`` for engineers; :attr:`text` (from
    :data:`FAULT_TEXTS`) for the operator."""

    code: FaultCode
    message: str
    t_s: float = 0.0

    @property
    def text(self) -> OperatorText:
        return FAULT_TEXTS.get(self.code, UNKNOWN_FAULT_TEXT)

    def as_dict(self) -> dict[str, object]:
        """``code``, ``message``, ``t_s`` [s] and the operator's ``title``, ``what_happened``, ``what_to_do``."""
        text = self.text
        return {"code": self.code.value, "message": self.message, "t_s": round(self.t_s, 3),
                "title": text.title, "what_happened": text.what_happened, "what_to_do": text.what_to_do}


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    """Bounds of the supervisor's rules (config section ``[safety]``)."""

    arm_sample_max_age_s: float = 0.05
    max_force_n: float = 150.0
    arm_disagreement_n: float = 120.0
    min_conditioning: float = 0.02
    overrun_streak: int = 10
    lane_tolerance_m: float = 0.05

    def __post_init__(self) -> None:
        for name in ("arm_sample_max_age_s", "max_force_n", "arm_disagreement_n", "min_conditioning",
                     "lane_tolerance_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if self.overrun_streak < 1:
            raise ValueError(f"overrun_streak must be >= 1, got {self.overrun_streak!r}")


@dataclass(slots=True)
class ArmCheck:
    """What one cycle measured on one arm."""

    age_s: float | None                 #: age of the latest sample [s]; None = no sample yet
    finite: bool = True                 #: q, tau and the wrench estimate are all finite
    force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)  #: F_e in the base frame [N]
    sigma_min: float = 1.0              #: smallest singular value of the TCP Jacobian


@dataclass(slots=True)
class SafetyInputs:
    """Everything the supervisor looks at in one cycle."""

    t_s: float
    arms: Mapping[str, ArmCheck]
    malformed_packets: int = 0          #: arm-link packets rejected as malformed since the last cycle
    other_finite: bool = True           #: pose and commanded twist are finite
    drive_faults: Sequence[str] = ()    #: readable reasons, one per active drive fault
    can_errors: Sequence[str] = ()      #: readable reasons of CAN send/bus errors
    overrun_streak: int = 0
    pose_faults: Sequence[str] = ()
    comanipulating: bool = False
    deviation_m: float = 0.0
    lane_half_width_m: float = math.inf
    extra: dict[str, object] = field(default_factory=dict)
    #: FRI sessions per arm (None: the arms are not on FRI), and the lowest session state each may be in
    #: (the state at Start, raised as the session moves on to commanding); the rules apply while ``moving``
    fri: Mapping[str, FriArmStatus] | None = None
    fri_floor: Mapping[str, SessionState] = field(default_factory=dict)
    moving: bool = False


class Supervisor:
    """Checks :class:`SafetyInputs` against :class:`SafetyLimits`; pure, no state but the limits."""

    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits

    def check(self, inp: SafetyInputs) -> Fault | None:
        """The first violated rule (table in the module docstring), or ``None``."""
        lim = self.limits
        t = inp.t_s
        for arm, a in inp.arms.items():
            if a.age_s is None:
                return Fault(FaultCode.ARM_STALE, f"no sample from the {arm} arm", t)
            if a.age_s > lim.arm_sample_max_age_s:
                return Fault(FaultCode.ARM_STALE,
                             f"{arm} arm sample is {a.age_s * 1e3:.0f} ms old "
                             f"(limit {lim.arm_sample_max_age_s * 1e3:.0f} ms)", t)
        if inp.fri is not None and inp.moving:
            fault = _fri_fault(inp.fri, inp.fri_floor, t)
            if fault is not None:
                return fault
        if inp.malformed_packets > 0:
            return Fault(FaultCode.ARM_MALFORMED,
                         f"arm link rejected {inp.malformed_packets} malformed packet(s)", t)
        for arm, a in inp.arms.items():
            if not a.finite or not all(math.isfinite(c) for c in a.force_n) or not math.isfinite(a.sigma_min):
                return Fault(FaultCode.NON_FINITE, f"NaN or inf in the {arm} arm's data", t)
        if not inp.other_finite:
            return Fault(FaultCode.NON_FINITE, "NaN or inf in the pose or the commanded twist", t)
        for arm, a in inp.arms.items():
            f = math.sqrt(a.force_n[0] ** 2 + a.force_n[1] ** 2 + a.force_n[2] ** 2)
            if f > lim.max_force_n:
                return Fault(FaultCode.FORCE_LIMIT,
                             f"{arm} arm force {f:.0f} N exceeds the safety maximum {lim.max_force_n:.0f} N", t)
        if len(inp.arms) == 2:
            a, b = inp.arms.values()
            dx = a.force_n[0] - b.force_n[0]
            dy = a.force_n[1] - b.force_n[1]
            diff = math.hypot(dx, dy)
            if diff > lim.arm_disagreement_n:
                return Fault(FaultCode.ARM_DISAGREEMENT,
                             f"the arms' force estimates differ by {diff:.0f} N "
                             f"(limit {lim.arm_disagreement_n:.0f} N)", t)
        for arm, a in inp.arms.items():
            if a.sigma_min < lim.min_conditioning:
                return Fault(FaultCode.SINGULARITY,
                             f"{arm} arm near a singularity (sigma_min {a.sigma_min:.3g} "
                             f"< {lim.min_conditioning:.3g})", t)
        if inp.drive_faults:
            return Fault(FaultCode.DRIVE_FAULT, "; ".join(inp.drive_faults), t)
        if inp.can_errors:
            return Fault(FaultCode.CAN_ERROR, "; ".join(inp.can_errors), t)
        if inp.overrun_streak >= lim.overrun_streak:
            return Fault(FaultCode.LOOP_OVERRUN,
                         f"{inp.overrun_streak} consecutive loop overruns (limit {lim.overrun_streak})", t)
        if inp.pose_faults:
            return Fault(FaultCode.POSE_FAULT, "; ".join(inp.pose_faults), t)
        if inp.comanipulating and inp.deviation_m > inp.lane_half_width_m + lim.lane_tolerance_m:
            return Fault(FaultCode.OUTSIDE_LANE,
                         f"platform {inp.deviation_m:.3f} m from the path, outside the lane "
                         f"(d = {inp.lane_half_width_m:.3f} m + {lim.lane_tolerance_m:.3f} m)", t)
        return None


def fri_start_refusal(sessions: Mapping[str, FriArmStatus], arms: Sequence[str]) -> str | None:
    """Why a co-manipulation Start must be refused with these FRI sessions, or None (module docstring)."""
    for arm in arms:
        s = sessions.get(arm)
        if s is None or s.session_state is None:
            return f"no FRI session with the {arm} arm yet: start the FRI application on its Sunrise controller"
        if s.safety_state is not SafetyState.NORMAL_OPERATION:
            state = s.safety_state.name if s.safety_state is not None else "not reported"
            return f"{arm} arm: FRI safety state {state}, NORMAL_OPERATION needed"
        if s.quality is None or s.quality < Quality.GOOD:
            return f"{arm} arm: FRI connection quality {s.quality.name if s.quality else '?'}, GOOD or EXCELLENT needed"
        if s.session_state not in FRI_START_STATES:
            return (f"{arm} arm: FRI session {s.session_state.name}, needs MONITORING_READY, COMMANDING_WAIT or "
                    "COMMANDING_ACTIVE")
        if s.in_malformed_streak:
            return f"{arm} arm: malformed FRI datagrams in a row (last: {s.malformed_reason})"
    return None


def _fri_fault(sessions: Mapping[str, FriArmStatus], floor: Mapping[str, SessionState], t: float) -> Fault | None:
    for arm, s in sessions.items():
        if s.unsafe_seen or s.safety_state is not SafetyState.NORMAL_OPERATION:
            what = ", ".join(s.unsafe_seen) or (s.safety_state.name if s.safety_state else "absent")
            what = what.replace("absent", "not reported")
            return Fault(FaultCode.FRI_SAFETY_STOP, f"{arm} arm: robot safety state {what}", t)
    for arm, s in sessions.items():
        low = s.lowest_quality_seen if s.lowest_quality_seen is not None else s.quality
        if low is None or low < Quality.GOOD:
            return Fault(FaultCode.FRI_QUALITY,
                         f"{arm} arm: FRI connection quality fell to {low.name if low is not None else '?'} "
                         "(GOOD needed)", t)
    for arm, s in sessions.items():
        low_state = s.lowest_state_seen if s.lowest_state_seen is not None else s.session_state
        need = floor.get(arm, SessionState.MONITORING_READY)
        if low_state is None or low_state < need:
            return Fault(FaultCode.FRI_SESSION,
                         f"{arm} arm: FRI session left {need.name} "
                         f"(now {low_state.name if low_state is not None else '?'})", t)
    for arm, s in sessions.items():
        if s.malformed_streaks_new > 0 or s.in_malformed_streak:
            return Fault(FaultCode.FRI_MALFORMED,
                         f"{arm} arm: malformed FRI datagrams in a row (last: {s.malformed_reason})", t)
    return None

"""The controller: one control cycle composing the paper's four layers, and the operator's state machine.

One :meth:`Controller.step` is the whole cycle of ``docs/architecture.md``::

    q, tau per arm ─► RobotModel.compute ─► ForceLayer (eq. 1-10) ─► MovingAverage (eq. 11)
        ─► Lane.step (eq. 12-27) ─► MotionLimiter ─► Mecanum IK + saturation ─► wheel commands
                                  └► feedback (eq. 28, LEDs, events)

It is identical in simulation, HIL and on the robot: the caller (daemon or simulator) gathers the
inputs from whatever backends it has and sends the outputs to them. The controller does no I/O.

State machine::

    IDLE ──start──► COMANIPULATING ──destination reached (and stopped)──► ARRIVED
      ▲                 │  └──cancel──► CANCELLED
      │                 └──any fault──► FAULT (latched) ──reset (conditions cleared)──► IDLE
      └── start is accepted from IDLE, ARRIVED and CANCELLED

    IDLE ──start_teaching──► TEACHING (force control without a lane, for path teach-in)
                                │ ──finish_teaching / cancel──► IDLE;  any fault ──► FAULT

Outside COMANIPULATING the limiter brings the commanded twist to zero with the profile's limits;
in FAULT it uses its emergency-stop profile and asks the drives for a quick stop. ARRIVED is
declared by the lane (within the arrival radius of the last pose, at the end of the route, the
platform's commanded speed at most ``arrival_speed_m_s``: ``Lane.step(..., speed_m_s=...)``), and
from that cycle the drives are commanded zero (the limiter restarts from rest: no coasting past).

The arrow (eq. 28) points at :class:`~iiwa_comanip.layers.feedback.LookAhead`'s target on the
path without its collinear poses: the first vertex at least ``lookahead_m`` ahead of the progress,
never past the next bend of ``sharp_bend_deg`` or more; ``CycleOutputs.next_index`` is its index
among the path's poses.

With a heading band, "turn the part" (``CycleOutputs.turn_cue``, ``FeedbackEvent.TURN_THE_PART`` once when it
comes on) is :class:`~iiwa_comanip.layers.feedback.TurnCue` on the band's ``turn_needed`` after its
``limit`` on V_p, "pushing" being the filtered force twist above the LEDs' dead band.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from enum import Enum
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from iiwa_comanip.errors import ModelError, StartRefused
from iiwa_comanip.kinematics import mecanum
from iiwa_comanip.layers import feedback
from iiwa_comanip.layers.feedback import FeedbackEvent, LedPattern, LedState, LookAhead, TurnCue
from iiwa_comanip.layers.filter import MovingAverage
from iiwa_comanip.layers.force import ForceLayer, ForceProfile, ToolParams
from iiwa_comanip.layers.heading import AngularBraking, HeadingBand
from iiwa_comanip.layers.path import Braking, Lane, LaneMode, Path, PathStep
from iiwa_comanip.limiter import MotionLimiter, MotionLimits
from iiwa_comanip.runtime.residual import RestResidual
from iiwa_comanip.runtime.supervisor import (FRI_FAULTS, ArmCheck, Fault, FaultCode, SafetyInputs, SafetyLimits,
                                             Supervisor, fri_start_refusal)

if TYPE_CHECKING:
    from iiwa_comanip.model import RobotModel
    from iiwa_comanip.runtime.config import Config

log = logging.getLogger(__name__)

ZERO3 = (0.0, 0.0, 0.0)


def _vec3(v: Sequence[float] | np.ndarray) -> tuple[float, float, float]:
    """A twist ``(vx, vy, wz)`` as a tuple (from a tuple or a (3,) array, elements unchanged)."""
    return (v[0], v[1], v[2])


class ControllerState(str, Enum):  # noqa: UP042 - str() stays "ControllerState.X" in logs (StrEnum: "X")
    IDLE = "IDLE"
    COMANIPULATING = "COMANIPULATING"
    ARRIVED = "ARRIVED"
    CANCELLED = "CANCELLED"
    FAULT = "FAULT"
    TEACHING = "TEACHING"


#: states in which the platform does not follow the arms: the residual at rest is estimated there
_IDLE_STATES = frozenset((ControllerState.IDLE, ControllerState.ARRIVED, ControllerState.CANCELLED))


class ArmSampleLike(Protocol):
    """What the controller reads of an arm sample (``runtime.interfaces.ArmSampleView``)."""

    @property
    def q(self) -> np.ndarray: ...               # (7,) [rad]

    @property
    def tau(self) -> np.ndarray: ...             # (7,) [Nm]


@dataclass(frozen=True, slots=True)
class ControllerParams:
    """Everything the controller needs besides the model, tools, profiles and paths."""

    dt_s: float
    geometry: mecanum.MecanumGeometry
    safety: SafetyLimits = SafetyLimits()
    lane_mode: LaneMode = "projection"
    arrival_radius_m: float = 0.15
    #: ARRIVED only when the platform's commanded speed is at most this [m/s] (it stopped there)
    arrival_speed_m_s: float = 0.05
    #: the arrow's target: the first path pose at least this far ahead of the progress [m] ...
    lookahead_m: float = 1.0
    #: ... but never past a bend of at least this much [deg] (heading change since the progress)
    sharp_bend_deg: float = 45.0
    #: taken off the operator's d before the lane is enforced [m]: the lane lives on the *estimated*
    #: pose, so a localization error e lets the true platform reach d + e; a margin >= e keeps it in d
    pose_margin_m: float = 0.0
    #: heading band half-width [deg] for a path that sets none (``heading_band_deg`` in its file) and a
    #: Start that gives none; 0: off (``layers/heading.py``)
    heading_band_deg: float = 0.0
    #: the band's reference blends the path's tangent across each vertex over this [m] on either side
    heading_blend_m: float = 1.0
    min_lane_half_width_m: float = 0.05
    max_lane_half_width_m: float = 2.0
    led_dead_band_m_s: float = 0.03
    led_blink_period_s: float = 0.5
    #: the "turn the part" cue (``feedback.TurnCue``): on once the heading band has cut the linear speed by
    #: at least this fraction [0-1] for ``turn_cue_on_delay_s`` [s] while the operator pushes (the filtered
    #: force twist ``|V_f|`` above ``led_dead_band_m_s``), off ``turn_cue_off_delay_s`` [s] after it stops
    turn_cue_min_held: float = 0.5
    turn_cue_on_delay_s: float = 0.3
    turn_cue_off_delay_s: float = 0.8
    require_vacuum: bool = False
    #: braking model of the lane's wall margin (V_p, before the limiter): fraction of the profile's
    #: acceleration limit assumed available for braking, and the latency [s] between a command and
    #: the wheels following it. The margin limits the speed toward the nearest wall and, along the
    #: motion, toward the walls ahead (bends, end cap) of the lane inflated by
    #: ``brake_ahead_tolerance_m`` [m] (``None``: nearest wall only).
    brake_fraction: float = 0.8
    brake_latency_s: float = 0.03
    brake_ahead_tolerance_m: float | None = 0.005
    #: post-limiter lane guard (the limiter's output, which the drives follow): the drives' profile
    #: deceleration at the wheel [rad/s^2] (CiA 402 0x6084, ``[can] profile_decel_rad_s2``), the
    #: fraction of it assumed available, and the latency [s] from a command to the wheels braking
    #: (one cycle + CAN + the drives' velocity loop). ``drive_decel_rad_s2 = None`` disables the guard.
    drive_decel_rad_s2: float | None = 20.0
    drive_brake_fraction: float = 0.8
    drive_brake_latency_s: float = 0.04
    #: the limiter restarts from the guarded twist only when the guard changed its output by more than
    #: this [m/s, rad/s] (each restart zeroes the limiter's acceleration: tiny clips while sliding along
    #: a wall, every cycle, would freeze it; below this there is no wind-up worth undoing).
    guard_reset_m_s: float = 0.005


@dataclass(slots=True)
class CycleInputs:
    """What the caller measured for this cycle."""

    t_s: float
    arm_samples: Mapping[str, ArmSampleLike | None]
    arm_ages_s: Mapping[str, float | None]
    pose: tuple[float, float, float]                  #: map_H_base as (x [m], y [m], yaw [rad])
    malformed_packets: int = 0
    drive_faults: Sequence[str] = ()
    can_errors: Sequence[str] = ()
    overrun_streak: int = 0
    pose_faults: Sequence[str] = ()
    vacuum_ok: bool | None = None                     #: None = no vacuum inputs wired
    fri: Mapping[str, Any] | None = None              #: FRI sessions per arm (hw.fri_link.FriArmStatus); None: no FRI


@dataclass(slots=True)
class CycleOutputs:
    """What the caller sends to the backends, and what the recorder and UI show."""

    wheel_rad_s: tuple[float, float, float, float]    #: FL, FR, RR, RL [rad/s]
    twist_cmd: tuple[float, float, float]             #: limited twist sent to IK (vx, vy, wz)
    quick_stop: bool                                  #: drives must quick-stop (latched fault)
    leds: LedState
    events: list[FeedbackEvent]
    state: ControllerState
    V: tuple[float, float, float] = ZERO3             #: force-layer twist (eq. 7-10)
    V_f: tuple[float, float, float] = ZERO3           #: filtered twist (eq. 11)
    V_p: tuple[float, float, float] = ZERO3           #: lane-corrected twist (eq. 27)
    forces_n: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    progress: float = 0.0
    deviation_m: float = 0.0
    arrow: feedback.Direction | None = None
    next_index: int = 0
    #: the heading band's reference ψ_ref at its position [rad] (None: no band); yaw - it = the heading error
    heading_ref_rad: float | None = None
    #: "turn the part": "left" (counter-clockwise) / "right" (clockwise) while the heading band holds the
    #: platform at a bend (``feedback.TurnCue``); None otherwise
    turn_cue: str | None = None
    #: per arm: the estimated TCP wrench ``[F [N]; T [Nm]]`` in the TCP frame (model output, for the record)
    tcp_wrenches: dict[str, np.ndarray] = field(default_factory=dict)
    F_e: np.ndarray | Sequence[float] = ZERO3         #: fused operator force in the base frame [N] (eq. 5)
    T_e: np.ndarray | Sequence[float] = ZERO3         #: fused operator torque in the base frame [Nm] (eq. 6)


@dataclass(slots=True)
class _Mission:
    path_name: str
    route: str
    path: Path
    lane: Lane
    lane_half_width_m: float
    arrow: LookAhead
    band: HeadingBand | None = None


class Controller:
    """Composes the layers for one cycle and owns the co-manipulation state machine."""

    def __init__(self, model: RobotModel, tools: Mapping[str, ToolParams], profiles: Mapping[str, ForceProfile],
                 paths: Mapping[str, Path], params: ControllerParams, default_profile: str | None = None) -> None:
        if not profiles:
            raise ValueError("at least one force profile is needed")
        self.model = model
        self.arms: tuple[str, ...] = tuple(model.arm_names)
        missing = [a for a in self.arms if a not in tools]
        if missing:
            raise ValueError(f"no tool parameters for arm(s) {missing}")
        self.tools = dict(tools)
        self.profiles = dict(profiles)
        self.paths = dict(paths)
        for path in self.paths.values():
            path.prepare()            # the lane's index for both routes, now rather than at a Start
        self.params = params
        self.profile_name = default_profile or next(iter(self.profiles))
        if self.profile_name not in self.profiles:
            raise ValueError(f"default profile {self.profile_name!r} not in {sorted(self.profiles)}")
        profile = self.profiles[self.profile_name]
        self.force_layer = ForceLayer(self.tools, profile)
        self.filter = MovingAverage(profile.filter_size)
        self.limiter = MotionLimiter(params.dt_s, self._limits(profile))
        self._guard_braking = self._drive_braking()
        self.leds = LedPattern(params.led_dead_band_m_s, params.led_blink_period_s)
        #: "turn the part" (CycleOutputs.turn_cue, status["turn_cue"], FeedbackEvent.TURN_THE_PART)
        self.turn_cue = TurnCue(params.turn_cue_min_held, params.turn_cue_on_delay_s, params.turn_cue_off_delay_s)
        self.supervisor = Supervisor(params.safety)
        #: each arm's compensated wrench at rest while idle (status["arm_residual"], run summary)
        self.rest_residual = RestResidual(self.arms, window_samples=max(1, round(1.0 / params.dt_s)))
        self.state = ControllerState.IDLE
        self.fault: Fault | None = None
        self.mission: _Mission | None = None
        self.last_reason = "started"
        self.last_command_result: dict[str, Any] | None = None
        self._pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._vacuum_ok: bool | None = None
        self._fri: Mapping[str, Any] | None = None
        self._fri_floor: dict[str, Any] = {}         # per arm: lowest FRI session state allowed while moving
        self._events: list[FeedbackEvent] = []
        self.last_output: CycleOutputs | None = None
        self._conditions_clear = True
        self._speed_m_s = 0.0              # linear speed of the last commanded twist [m/s]
        #: the supervisor's objection in the last cycle (None: nothing would latch a fault now)
        self.condition: Fault | None = None

    # ------------------------------------------------------------------ commands
    def start(self, path_name: str, route: str = "forward", profile: str | None = None,
              lane_half_width_m: float = 0.25, vacuum_ok: bool | None = None,
              heading_band_deg: float | None = None) -> None:
        """Start co-manipulation along ``path_name``; raises :class:`StartRefused` with the reason.

        ``vacuum_ok``: the grippers' vacuum inputs; ``None`` uses the latest :class:`CycleInputs`
        value. With ``ControllerParams.require_vacuum`` a Start needs it ``True``.
        ``heading_band_deg``: the heading band's half-width [deg] (0: off; ``None``: the path file's
        ``heading_band_deg``, else ``ControllerParams.heading_band_deg``).
        """
        if vacuum_ok is None:
            vacuum_ok = self._vacuum_ok
        try:
            self._start(path_name, route, profile, lane_half_width_m, vacuum_ok, heading_band_deg)
        except StartRefused as exc:
            self.last_command_result = {"kind": "start", "accepted": False, "reason": exc.reason}
            log.warning("start refused: %s", exc.reason)
            raise
        self.last_command_result = {"kind": "start", "accepted": True, "reason": self.last_reason}

    def _start(self, path_name: str, route: str, profile: str | None, d: float, vacuum_ok: bool | None,
               heading_band_deg: float | None = None) -> None:
        if self.state is ControllerState.FAULT:
            raise StartRefused(f"a fault is active ({self.fault.code.value if self.fault else '?'}): reset first")
        if self.state is ControllerState.COMANIPULATING:
            raise StartRefused("co-manipulation is already running: cancel it first")
        if self.state is ControllerState.TEACHING:
            raise StartRefused("already teaching a path: finish the teach-in first")
        if path_name not in self.paths:
            raise StartRefused(f"unknown path {path_name!r}; known: {', '.join(sorted(self.paths))}")
        if route not in ("forward", "reverse"):
            raise StartRefused(f"route must be 'forward' or 'reverse', got {route!r}")
        if profile is not None and profile not in self.profiles:
            raise StartRefused(f"unknown profile {profile!r}; known: {', '.join(sorted(self.profiles))}")
        if not (isinstance(d, (int, float)) and math.isfinite(d)
                and self.params.min_lane_half_width_m <= d <= self.params.max_lane_half_width_m):
            raise StartRefused(f"lane half-width {d!r} m outside [{self.params.min_lane_half_width_m}, "
                               f"{self.params.max_lane_half_width_m}] m")
        band_deg = heading_band_deg
        if band_deg is None:
            own = getattr(self.paths[path_name], "heading_band_deg", None) if path_name in self.paths else None
            band_deg = self.params.heading_band_deg if own is None else own
        if not (isinstance(band_deg, (int, float)) and not isinstance(band_deg, bool) and math.isfinite(band_deg)
                and 0.0 <= band_deg < 180.0):
            raise StartRefused(f"heading band {band_deg!r} deg outside [0, 180) deg (0: off)")
        if self.params.require_vacuum and vacuum_ok is not True:
            raise StartRefused("the grippers' vacuum is not established on both arms")
        self._check_fri_start()
        if profile is not None:
            self._apply_profile(profile)
        margin = self.params.pose_margin_m
        enforced = d - margin
        if enforced < self.params.min_lane_half_width_m:
            raise StartRefused(f"lane half-width {d:.3f} m minus the pose margin {margin:.3f} m leaves "
                               f"{enforced:.3f} m, below the minimum {self.params.min_lane_half_width_m} m: "
                               "choose a wider lane")
        path = self.paths[path_name]
        if route == "reverse":
            path = path.reversed()
        lane = Lane(path, enforced, mode=self.params.lane_mode, arrival_radius_m=self.params.arrival_radius_m,
                    braking=self._braking(self.profiles[self.profile_name]),
                    arrival_speed_m_s=self.params.arrival_speed_m_s)
        x, y, _ = self._pose
        if not lane.contains(x, y):
            dev = lane.distance_to_path(x, y)
            within = f"{d:.2f} m" + (f" less the pose margin {margin:.2f} m" if margin else "")
            excess = dev - lane.enforced_half_width_m     # in mm when small: 0.25 m against 0.25 m is not inside
            how = f"{excess:.2f} m" if excess >= 0.01 else f"{1000.0 * excess:.1f} mm"
            raise StartRefused(f"the platform is {dev:.2f} m from path {path_name!r} ({route}), {how} "
                               f"outside the lane of half-width {within}: bring it into the lane first")
        lane.reset(self._pose)
        band = None
        if band_deg > 0.0:
            band = HeadingBand(path, math.radians(band_deg), self._angular_braking(self.profiles[self.profile_name]),
                               lane.braking, blend_m=self.params.heading_blend_m)
            band.reset(self._pose, lane.observe(self._pose).tracked_m)   # OutsideHeadingBandError: refused
        corners = path.simplified
        arrow = LookAhead(corners.arc_m, corners.heading_rad, self.params.lookahead_m,
                          math.radians(self.params.sharp_bend_deg))
        self.mission = _Mission(path_name, route, path, lane, float(d), arrow, band)
        self.filter.reset()
        self.turn_cue.reset()
        self._transition(ControllerState.COMANIPULATING,
                         f"start: path {path_name} {route}, profile {self.profile_name}, d = {d:.2f} m"
                         + (f", heading band ±{band_deg:g} deg" if band is not None else ""))
        self._events.append(FeedbackEvent.START)

    def start_teaching(self, profile: str | None = "positioning") -> None:
        """Force control without a lane (path teach-in): force -> filter -> limiter -> IK.

        Raises :class:`StartRefused` with the reason (fault active, already moving, unknown profile).
        """
        try:
            if self.state is ControllerState.FAULT:
                raise StartRefused(f"a fault is active ({self.fault.code.value if self.fault else '?'}): reset first")
            if self.state in (ControllerState.COMANIPULATING, ControllerState.TEACHING):
                raise StartRefused(f"already {self.state.value.lower()}: cancel it first")
            if profile is not None and profile not in self.profiles:
                raise StartRefused(f"unknown profile {profile!r}; known: {', '.join(sorted(self.profiles))}")
            self._check_fri_start()
        except StartRefused as exc:
            self.last_command_result = {"kind": "teach", "accepted": False, "reason": exc.reason}
            raise
        if profile is not None:
            self._apply_profile(profile)
        self.mission = None
        self.filter.reset()
        self._transition(ControllerState.TEACHING, f"teaching with profile {self.profile_name} (no lane)")
        self._events.append(FeedbackEvent.START)
        self.last_command_result = {"kind": "teach", "accepted": True, "reason": self.last_reason}

    def finish_teaching(self, reason: str = "teaching finished") -> None:
        if self.state is ControllerState.TEACHING:
            self._transition(ControllerState.IDLE, reason)

    def cancel(self, reason: str = "cancelled by the operator") -> None:
        if self.state is ControllerState.TEACHING:
            self.finish_teaching(reason)
        if self.state is ControllerState.COMANIPULATING:
            self._transition(ControllerState.CANCELLED, reason)
            self._events.append(FeedbackEvent.CANCELLED)
        self.last_command_result = {"kind": "cancel", "accepted": True, "reason": reason}

    def reset(self) -> None:
        """Clear a latched fault; refused while its condition persists."""
        if self.state is not ControllerState.FAULT:
            self.last_command_result = {"kind": "reset", "accepted": True, "reason": "no fault to reset"}
            return
        if not self._conditions_clear:
            still = self.condition or self.fault
            msg = f"fault condition still present: {still.code.value + ': ' + still.message if still else ''}"
            self.last_command_result = {"kind": "reset", "accepted": False, "reason": msg}
            log.warning("reset refused: %s", msg)
            return
        log.info("fault %s reset by the operator", self.fault.code.value if self.fault else "?")
        self.fault = None
        self.mission = None
        self.limiter.reset()
        self.filter.reset()
        self._transition(ControllerState.IDLE, "reset by the operator")
        self.last_command_result = {"kind": "reset", "accepted": True, "reason": "fault reset"}

    def set_profile(self, name: str) -> None:
        if name not in self.profiles:
            self.last_command_result = {"kind": "profile", "accepted": False, "reason": f"unknown profile {name!r}"}
            return
        self._apply_profile(name)
        self.last_command_result = {"kind": "profile", "accepted": True, "reason": f"profile {name}"}

    def latch(self, code: FaultCode, message: str, t_s: float = 0.0) -> None:
        """Latch a fault from outside the cycle (e.g. an exception caught by the daemon)."""
        self.condition = Fault(code, message, t_s)
        self._latch(self.condition)
        self._conditions_clear = False

    # ------------------------------------------------------------------ the cycle
    def step(self, inp: CycleInputs) -> CycleOutputs:
        """One control cycle; never raises for bad data (it latches a fault instead)."""
        p = self.params
        self._pose = inp.pose
        self._vacuum_ok = inp.vacuum_ok
        self._fri = inp.fri
        arm_checks: dict[str, ArmCheck] = {}
        rotations: dict[str, np.ndarray] = {}
        wrenches: dict[str, np.ndarray] = {}
        positions: dict[str, np.ndarray] = {}
        all_finite = True
        for arm in self.arms:
            sample = inp.arm_samples.get(arm)
            age = inp.arm_ages_s.get(arm)
            if sample is None:
                arm_checks[arm] = ArmCheck(age_s=None)
                all_finite = False
                continue
            try:
                est = self.model.compute(arm, sample.q, sample.tau)
            except (ModelError, ValueError):     # wrong-length sample: treat as not finite
                arm_checks[arm] = ArmCheck(age_s=age, finite=False)
                all_finite = False
                continue
            finite = bool(np.isfinite(est.tcp_wrench).all())
            rotations[arm] = est.base_R_tcp
            wrenches[arm] = est.tcp_wrench
            if est.base_p_tcp is not None:
                positions[arm] = est.base_p_tcp
            arm_checks[arm] = ArmCheck(age_s=age, finite=finite, sigma_min=float(est.sigma_min))
            all_finite = all_finite and finite

        V: Sequence[float] = ZERO3              # (vx, vy, wz): tuples or (3,) arrays
        V_f: Sequence[float] | np.ndarray = ZERO3
        V_p: Sequence[float] | np.ndarray = ZERO3
        F_e: np.ndarray | Sequence[float] = ZERO3
        T_e: np.ndarray | Sequence[float] = ZERO3
        forces: dict[str, tuple[float, float, float]] = {}
        if all_finite:
            # TCP positions only matter for the profile option torque_about_midpoint (force layer docs)
            fout = self.force_layer.step(rotations, wrenches,
                                         positions if self.force_layer.profile.torque_about_midpoint else None)
            for arm in self.arms:
                f = fout.arm_F_e[arm]
                forces[arm] = (float(f[0]), float(f[1]), float(f[2]))
                arm_checks[arm].force_n = forces[arm]
            V = fout.twist
            F_e, T_e = fout.F_e, fout.T_e                 # (3,) arrays, fresh each cycle
            if self.state in _IDLE_STATES:                # the residual at rest (runtime.residual)
                for arm in self.arms:
                    sample = inp.arm_samples.get(arm)
                    if sample is not None:
                        self.rest_residual.update(arm, sample.q, fout.arm_F_e[arm], fout.arm_T_e[arm])
        if self.state not in _IDLE_STATES:
            self.rest_residual.reset()
        pose_finite = all(math.isfinite(c) for c in inp.pose)

        progress = deviation = 0.0
        arrow = None
        next_index = 0
        mission = self.mission
        comanip = self.state is ControllerState.COMANIPULATING
        if self.state is ControllerState.TEACHING and pose_finite:
            V_f = V_p = self.filter.update(V)             # teach-in: no lane (the path does not exist yet)
        ps: PathStep | None = None
        if mission is not None and pose_finite:
            if comanip:
                V_f = self.filter.update(V)
                ps = mission.lane.step(inp.pose, V_f, p.dt_s, speed_m_s=self._speed_m_s)
                V_p = ps.twist
                if mission.band is not None:       # the heading band (layers/heading.py) on V_p
                    V_p, _ = mission.band.limit(inp.pose, V_p, ps.tracked_m)
                    turn, held = mission.band.turn_needed
                    # pushing: the operator's requested speed (filtered force twist) shows on the LEDs
                    pushing = math.hypot(V_f[0], V_f[1]) > p.led_dead_band_m_s
                    self.turn_cue.update(turn, held, pushing, inp.t_s)
                    if self.turn_cue.came_on:
                        self._events.append(FeedbackEvent.TURN_THE_PART)
            else:
                ps = mission.lane.observe(inp.pose) if hasattr(mission.lane, "observe") else None
                if ps is not None and mission.band is not None:
                    mission.band.follow(inp.pose, ps.tracked_m)
            if ps is not None:
                progress, deviation = ps.progress, ps.deviation_m
                corners = mission.path.simplified
                ahead = mission.arrow.update(ps.progress_m)       # eq. 28: the look-ahead pose
                next_index = corners.pose_index[ahead]
                arrow = feedback.direction_to_next(inp.pose, corners.path.poses[ahead][:2])
                if comanip and ps.arrived:
                    self._transition(ControllerState.ARRIVED, f"destination of {mission.path_name} reached "
                                     f"({self.final_distance_m():.3f} m from its last pose)")
                    self._events.append(FeedbackEvent.DESTINATION_REACHED)
                    V_p = ZERO3
                    self.limiter.reset()          # stopped there: the drives are commanded zero from now

        if self.state is not ControllerState.COMANIPULATING or mission is None or mission.band is None:
            self.turn_cue.reset()              # no band holding anything: cancel, fault, arrival, no band
        moving_now = comanip or self.state is ControllerState.TEACHING
        fri_latched = self.state is ControllerState.FAULT and self.fault is not None and self.fault.code in FRI_FAULTS
        fault = self.supervisor.check(SafetyInputs(
            t_s=inp.t_s, arms=arm_checks, malformed_packets=inp.malformed_packets,
            other_finite=pose_finite and all(math.isfinite(c) for c in V_p),
            drive_faults=inp.drive_faults, can_errors=inp.can_errors, overrun_streak=inp.overrun_streak,
            pose_faults=inp.pose_faults, comanipulating=comanip, deviation_m=deviation,
            lane_half_width_m=mission.lane_half_width_m if mission else math.inf, fri=inp.fri,
            # the FRI rules: while moving (floor: the state at Start), and while an FRI fault is latched, so a
            # Reset waits for its cause to be gone (floor MONITORING_READY, the supervisor's default)
            fri_floor=self._fri_floor if moving_now else {}, moving=moving_now or fri_latched))
        self._conditions_clear = fault is None
        self.condition = fault
        if fault is None and inp.fri is not None:       # a session moving on to commanding raises its floor
            for arm, st in inp.fri.items():
                if st.session_state is not None and st.session_state > self._fri_floor.get(arm, -1):
                    self._fri_floor[arm] = st.session_state
        if fault is not None and self.state is not ControllerState.FAULT:
            self._latch(fault)

        emergency = self.state is ControllerState.FAULT
        moving = self.state is ControllerState.COMANIPULATING or self.state is ControllerState.TEACHING
        target = V_p if moving else ZERO3
        cmd = self.limiter.step(target, emergency=emergency)
        cmd = (float(cmd[0]), float(cmd[1]), float(cmd[2]))
        if mission is not None and pose_finite and self._guard_braking is not None:
            # post-limiter lane guard (see _drive_braking): the twist the drives follow must keep the
            # next commanded position in the lane and a stop along the motion inside it
            guarded, clipped = mission.lane.guard(inp.pose, cmd, p.dt_s, self._guard_braking)
            if clipped:
                cmd = guarded
                if (all(math.isfinite(c) for c in cmd)
                        and max(abs(a - b) for a, b in zip(self.limiter.twist, cmd)) > p.guard_reset_m_s):
                    self.limiter.reset(current_twist=cmd)    # no wind-up: restart from what was sent
        if mission is not None and pose_finite and mission.band is not None and ps is not None and moving:
            # the heading band on the twist the drives follow, with the drives' braking (as the lane guard)
            guarded, clipped = mission.band.limit(inp.pose, cmd, ps.tracked_m, self._guard_braking,
                                                  self._drive_angular_braking(), update=False)
            if clipped:
                cmd = guarded
                if (all(math.isfinite(c) for c in cmd)
                        and max(abs(a - b) for a, b in zip(self.limiter.twist, cmd)) > p.guard_reset_m_s):
                    self.limiter.reset(current_twist=cmd)
        if not all(math.isfinite(c) for c in cmd):
            cmd = ZERO3
        self._speed_m_s = math.hypot(cmd[0], cmd[1])
        wheels = mecanum.ik(p.geometry, *cmd)
        wheels, _scale = mecanum.saturate(p.geometry, wheels)
        wheel_t = (float(wheels[0]), float(wheels[1]), float(wheels[2]), float(wheels[3]))
        leds = self.leds.update(cmd, inp.t_s)
        events, self._events = self._events, []
        out = CycleOutputs(wheel_rad_s=wheel_t, twist_cmd=cmd, quick_stop=emergency, leds=leds, events=events,
                           state=self.state, V=_vec3(V), V_f=_vec3(V_f), V_p=_vec3(V_p), forces_n=forces,
                           progress=progress, deviation_m=deviation, arrow=arrow, next_index=next_index,
                           heading_ref_rad=(mission.band.reference.at(mission.band.position_m)
                                            if mission is not None and mission.band is not None else None),
                           turn_cue=self.turn_cue.value, tcp_wrenches=wrenches, F_e=F_e, T_e=T_e)
        self.last_output = out
        return out

    # ------------------------------------------------------------------ status
    def final_distance_m(self) -> float | None:
        """Distance [m] of the last cycle's pose to the last pose of the mission's path (its route);
        ``None`` without a mission (the recorder's ``final_distance_m``)."""
        m = self.mission
        if m is None:
            return None
        fx, fy, _ = m.path.poses[-1]
        return math.hypot(self._pose[0] - fx, self._pose[1] - fy)

    @property
    def pose(self) -> tuple[float, float, float]:
        """``map_H_base`` as ``(x [m], y [m], yaw [rad])``: the pose of the last cycle's inputs."""
        return self._pose

    def status(self) -> dict[str, Any]:
        """A JSON-ready snapshot for the UI and logs (call at UI rate, not every cycle)."""
        out = self.last_output
        m = self.mission
        x, y, yaw = self._pose
        st: dict[str, Any] = {
            "state": self.state.value,
            "reason": self.last_reason,
            "path": m.path_name if m else None,
            "route": m.route if m else None,
            "profile": self.profile_name,
            "lane_half_width_m": m.lane_half_width_m if m else None,
            "heading_band_deg": math.degrees(m.band.half_width_rad) if m and m.band else None,
            "heading_error_deg": (round(math.degrees(m.band.error_at(yaw)), 2) if m and m.band else None),
            "turn_cue": out.turn_cue if out else None,
            "progress_pct": round(100.0 * out.progress, 2) if out else 0.0,
            "deviation_m": round(out.deviation_m, 4) if out else 0.0,
            "pose": {"x": x, "y": y, "yaw": yaw},
            "twist": dict(zip(("vx", "vy", "wz"), out.twist_cmd)) if out else {"vx": 0.0, "vy": 0.0, "wz": 0.0},
            "forces": {k: list(v) for k, v in out.forces_n.items()} if out else {},
            "arrow": ({"angle_rad": out.arrow.angle_rad, "distance_m": out.arrow.distance_m,
                       "next_index": out.next_index} if out and out.arrow else None),
            "movement": None,
            "leds": ({"front": out.leds.front, "rear": out.leds.rear, "left": out.leds.left,
                      "right": out.leds.right} if out else None),
            "faults": [self.fault.as_dict()] if self.fault else [],
            "last_command_result": self.last_command_result,
            "arm_residual": self.rest_residual.as_dict(),
        }
        if out:
            vx, vy, _ = out.twist_cmd
            speed = math.hypot(vx, vy)
            st["movement"] = {"angle_rad": math.atan2(vy, vx) if speed > 1e-6 else 0.0, "speed_m_s": speed}
        return st

    # ------------------------------------------------------------------ internals
    def _check_fri_start(self) -> None:
        """With the arms on FRI: both sessions ready, GOOD or better, NORMAL_OPERATION (supervisor rules)."""
        if self._fri is None:
            return
        reason = fri_start_refusal(self._fri, self.arms)
        if reason is not None:
            raise StartRefused(reason)
        self._fri_floor = {a: st.session_state for a, st in self._fri.items()}

    def _transition(self, new: ControllerState, reason: str) -> None:
        log.info("state %s -> %s: %s", self.state.value, new.value, reason)
        self.state = new
        self.last_reason = reason

    def _latch(self, fault: Fault) -> None:
        self.fault = fault
        self._transition(ControllerState.FAULT, f"fault {fault.code.value}: {fault.message}")
        self._events.append(FeedbackEvent.FAULT)

    def _apply_profile(self, name: str) -> None:
        profile = self.profiles[name]
        self.profile_name = name
        self.force_layer.set_profile(profile)
        if profile.filter_size != self.filter.size:
            self.filter = MovingAverage(profile.filter_size)
        self.limiter.set_limits(self._limits(profile))
        if self.mission is not None and hasattr(self.mission.lane, "set_braking"):
            self.mission.lane.set_braking(self._braking(profile))
        if self.mission is not None and self.mission.band is not None:
            self.mission.band.linear = self.mission.lane.braking
            self.mission.band.angular = self._angular_braking(profile)

    @staticmethod
    def _limits(profile: ForceProfile) -> MotionLimits:
        return MotionLimits.from_profile(profile)

    def _braking(self, profile: ForceProfile) -> Braking:
        """The lane's wall margin on V_p: what the motion limiter can brake (``docs/design.md``, "Finite
        braking": ``v_toward_wall <= sqrt(2 a_brake distance_to_wall)``, here with the
        limiter's jerk and a latency, toward the nearest wall and along the motion to the walls ahead)."""
        return Braking(decel_m_s2=self.params.brake_fraction * profile.max_accel_m_s2,
                       jerk_m_s3=profile.max_jerk_m_s3, latency_s=self.params.brake_latency_s,
                       ahead_tolerance_m=self.params.brake_ahead_tolerance_m)

    def _angular_braking(self, profile: ForceProfile) -> AngularBraking:
        """The heading band's margin on V_p: the limiter's angular deceleration (``brake_fraction`` of the
        profile's), its angular jerk and the same latency as the lane's (``layers/heading.py``)."""
        return AngularBraking(self.params.brake_fraction * profile.max_angular_accel_rad_s2,
                              profile.max_angular_jerk_rad_s3, self.params.brake_latency_s)

    def _drive_angular_braking(self) -> AngularBraking | None:
        """The heading band's post-limiter guard: the drives' wheel ramp as a yaw deceleration,
        ``alpha·r/(lx + ly)`` (the wheels carry ``L·ω/r``), times ``drive_brake_fraction``."""
        p = self.params
        if p.drive_decel_rad_s2 is None:
            return None
        g = p.geometry
        return AngularBraking(p.drive_brake_fraction * p.drive_decel_rad_s2 * g.wheel_radius_m / (g.lx_m + g.ly_m),
                              math.inf, p.drive_brake_latency_s)

    def _drive_braking(self) -> Braking | None:
        """The post-limiter guard's margin: what the wheel drives can brake.

        The lane's margin on V_p assumes the limiter's deceleration, but the limiter lags behind V_p
        (jerk-limited, and it cannot turn at once), so the twist actually sent may still head at a
        wall ahead too fast. The guard applies the lane (projection + margins) to the limiter's
        output with the drives' braking: a wheel ramp ``alpha`` [rad/s^2] brakes a planar twist at
        ``alpha·r·|v|/(|vx| + |vy|) >= alpha·r/sqrt(2)`` [m/s^2] (the fastest wheel carries
        ``(|vx| + |vy|)/r``), times ``drive_brake_fraction`` for rotation and margin, no jerk
        limit (trapezoidal ramp), ``drive_brake_latency_s``. If it clips the command, the limiter
        restarts from the clipped twist, so it does not wind up against the wall.
        """
        p = self.params
        if p.drive_decel_rad_s2 is None:
            return None
        decel = p.drive_brake_fraction * p.drive_decel_rad_s2 * p.geometry.wheel_radius_m / math.sqrt(2.0)
        return Braking(decel_m_s2=decel, jerk_m_s3=math.inf, latency_s=p.drive_brake_latency_s,
                       ahead_tolerance_m=p.brake_ahead_tolerance_m or 0.0)


def build_controller(config: Config, model: RobotModel | None = None) -> Controller:
    """A :class:`Controller` from a loaded :class:`~iiwa_comanip.runtime.config.Config`."""
    from iiwa_comanip.model import RobotModel

    if model is None:
        model = RobotModel.from_config(config.robot)
    plat = config.platform
    geometry = mecanum.MecanumGeometry(wheel_radius_m=plat.wheel_radius_m, lx_m=plat.lx_m, ly_m=plat.ly_m,
                                       max_wheel_speed_rad_s=plat.max_wheel_speed_rad_s)
    s = config.safety
    params = ControllerParams(
        dt_s=1.0 / config.loop.rate_hz, geometry=geometry,
        safety=SafetyLimits(arm_sample_max_age_s=s.arm_sample_max_age_s, max_force_n=s.max_force_n,
                            arm_disagreement_n=s.arm_disagreement_n, min_conditioning=s.min_conditioning,
                            overrun_streak=s.overrun_streak, lane_tolerance_m=s.lane_tolerance_m),
        lane_mode=config.paths.lane_mode, arrival_radius_m=config.paths.arrival_radius_m,
        arrival_speed_m_s=config.paths.arrival_speed_m_s, lookahead_m=config.paths.lookahead_m,
        sharp_bend_deg=config.paths.sharp_bend_deg,
        pose_margin_m=config.paths.pose_margin_m,
        heading_band_deg=config.paths.heading_band_deg, heading_blend_m=config.paths.heading_blend_m,
        drive_decel_rad_s2=config.can.profile_decel_rad_s2,
        led_dead_band_m_s=config.leds.dead_band_m_s, led_blink_period_s=config.leds.blink_period_s,
        turn_cue_min_held=config.paths.turn_cue_min_held, turn_cue_on_delay_s=config.paths.turn_cue_on_delay_s,
        turn_cue_off_delay_s=config.paths.turn_cue_off_delay_s)
    return Controller(model, config.tools, config.profiles.profiles, config.paths.paths, params,
                      default_profile=config.profiles.default)

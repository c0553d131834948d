"""``iiwa-comanip simulate``: the daemon's controller in lock-step with a simulated world.

The controller, the CANopen master and the four mock CiA 402 drives are the daemon's own
(:class:`~iiwa_comanip.runtime.daemon.Runtime` around :class:`~iiwa_comanip.runtime.controller.Controller`,
:class:`~iiwa_comanip.hw.drives.WheelDrives` on a python-can ``virtual`` bus,
:class:`~iiwa_comanip.hw.mock_drives.MockDrives` on a second instance of the same channel, the UDP
:class:`~iiwa_comanip.hw.armlink.ArmLinkReceiver` on loopback). Only time is different: a
:class:`SimClock` is the clock of the master and of the mock drives, and one thread steps everything
in lock-step on simulated time, so a run is faster than real time and deterministic for a seed.

One cycle ``k`` (``t_k = T0 + k·dt``, ``dt = 1 / loop.rate_hz``)::

    1. world:    plant.step(dt, the mock drives' actual wheel velocities)          (true pose)
                 wrench = operator.wrench(t since Start, true pose, true twist)
                 (q, tau) per arm = SimulatedArms.sample(wrench) -> UDP datagrams, stamped t_k
                 barrier A: poll the arm link until both datagrams are in
    2. control:  Runtime.cycle(t_k)  (arm link, drives.read, pose, Controller.step, drives.send = 4 RPDO + SYNC)
    3. drives:   barrier B: wait until the master has received one TPDO per drive per SYNC sent
                 (so the mock drives applied this cycle's RPDOs, ramped and answered)
                 mock.step(t_k) (ramps, RPDO / heartbeat timeouts on the simulated clock)
                 barrier C: every EMCY the mock drives sent has been processed by the master
    4. score:    true deviation = distance of the TRUE position to the path polyline;
                 trace row at 15 Hz of simulated time (``runtime.recorder``)

Design choices (determinism):

* **Arm samples** go over the real UDP loopback path (``ArmLinkSender`` -> ``ArmLinkReceiver``),
  stamped with simulated time; barrier A polls the receiver (with ``now = t_k``) until the cycle's
  datagrams are counted, so ``Runtime.cycle``'s own poll finds the same latest samples.
* **CAN**: python-can ``virtual`` delivers into the other bus's queue synchronously, but canopen
  dispatches on notifier threads; barriers B and C count frames (:class:`CountingVirtualBus` on the
  sending side, subscriptions on the master's network after its own handlers) and wait for them.
  A barrier that times out (a stuck thread on a loaded machine) is counted in the summary
  (``barrier_timeouts``): the run goes on, but is then no longer guaranteed to be reproducible.
* **Heartbeats** are produced by canopen on wall-clock threads. Faster than real time, their spacing
  in simulated time grows, so the simulator relaxes the heartbeat timeouts (:data:`SIM_TIMING`). The
  RPDO timeout stays as configured: "master silent -> drives stop" still holds in simulated time.
* **Start-up** (NMT, SDO configuration, enable) is blocking code with timeouts: it runs on a clock
  that follows the wall clock from 0, with the mock drives' RPDO timeout suspended (on a loaded test
  machine a thread descheduled for 50 ms would otherwise fault the drives before the run begins; the
  timeout is re-armed at ``T0`` and holds in simulated time from there); lock-step then begins at
  the fixed ``T0 =`` :data:`LOCKSTEP_T0_S` (so every run does the same floating-point arithmetic),
  after one priming exchange that gives the master fresh TPDOs at ``T0``. At the end the clock
  follows the wall clock again for the shutdown.
* **Pose** (``SimOptions.pose_source``): ``"plant"`` (default) gives the controller the plant's
  ``measured_pose()`` directly (no noise by default; optional localization noise and latency, seeded).
  ``"odometry"`` / ``"external"`` / ``"fused"`` give it the daemon's own source
  (:func:`~iiwa_comanip.runtime.pose.make_pose_source` on the ``[pose]`` section with that ``source``,
  reset to the path's first pose), updated by ``Runtime.cycle`` exactly as in the daemon:
  ``pose_source.update(t_k, drives.read().wheel_rad_s)``. Those wheel speeds are the mock drives'
  velocities **as the master received them in TPDOs** (velocity actual, integer drive units): the
  mock drives ramp and answer on the SYNC of cycle ``k-1``, barrier B waits until the master has
  dispatched those TPDOs, so cycle ``k`` reads exactly them -- deterministic although the TPDOs are
  received on a notifier thread. They are also the velocities the plant integrates over step ``k``
  (held for the step; the sources take the trapezoid of two samples). External poses come from
  :class:`SimLocalization`, which stands in for the daemon's ``PoseStreamReceiver``: polled by the
  source in ``update``, it gives ``plant.measured_pose()`` at ``localization_rate_hz`` of simulated
  time (from the first cycle), stamped ``t_k - localization_latency_s`` (the measurement time, exact
  when the latency is a multiple of ``dt``), with the covariance of the configured noise.
  ``slip`` makes the plant lose that fraction of every twist component (odometry blind to it).
  An :class:`~iiwa_comanip.runtime.pose.OdometryPose` runs alongside on the same wheel speeds, so
  every run reports the pose error of what the controller saw and the drift of odometry alone.
  ``warmup_s``: simulated time the platform stands (no Start, operator not pushing) while the
  source takes its first external poses, as on the robot between power-on and Start.
* **Records** (``summary.json``, ``trace.csv``, ``run.mcap``) carry simulated time only: the summary's
  ``started_utc`` and the MCAP epoch are :data:`SIM_EPOCH_UTC`, the summary names its directory ``"."``, and
  the wall time a run took is in :attr:`SimResult.wall_time_s` (printed, not written), so the same seed and
  options give byte-identical files wherever they are written.
* Seeds: the subject (``draw_subjects(seed, 1)`` / ``draw_guided_subjects(seed, 1)``) or the adversarial
  operator, the torque noise of the simulated arms, the localization noise and the disturbances all
  derive from ``seed``.
* **Operators** (:data:`OPERATORS`): ``"nominal"`` knows the path and d (path-aware pure pursuit,
  :mod:`~iiwa_comanip.sim.operator`); ``"guided"`` knows only the robot's cues, the destination once in
  sight and what it feels (:mod:`~iiwa_comanip.sim.guided`; its cues are the controller's last cycle,
  read as the projector and the LEDs show them, ``arrow=False``: the projector off); ``"adversarial"``
  pushes at random. The guided person's tablet actions (select a profile once the destination is in
  sight: ``destination_profile``; cancel when giving up) are carried out before the next cycle.
* **Disturbances** (:mod:`~iiwa_comanip.sim.disturbances`, for every operator): the simulated arms carry
  tools that differ from the tool files by a drawn error (``tool_error``), the torque sensors add noise
  and a constant offset, the arm link delays each datagram by ``arm_latency_s`` (whole cycles) and loses
  it with probability ``arm_loss`` (barrier A waits for the datagrams actually sent), and the nominal and
  guided operators turn the part at bends (``twist``).

Pose scores (from Start to the end of the run, every cycle): ``max_pose_error_m`` distance of the
pose the controller saw to the true position (``max_pose_error_t_s`` when, since Start);
``max_odometry_drift_m`` / ``final_odometry_drift_m`` the same for odometry alone; ``max_pose_yaw_error_deg``.

Scores (Tables 1-2 of the paper): ``time_s`` from Start to ARRIVED; the deviation statistics over
the 15 Hz samples from Start to ARRIVED (``mean``, population ``std``); ``max_deviation_m`` is the
maximum over EVERY cycle of the run (including the stop after ARRIVED), so the lane check
``max_deviation_m <= d + 0.01`` is not blind between samples. While co-manipulating, every cycle:
``wall_contact_s`` the time the true position is within :data:`WALL_CONTACT_M` of the lane border
(deviation >= d - 1 cm), ``peak_force_n`` the largest planar force the operator applied [N],
``max_heading_change_deg`` the largest turn of the platform from its start heading.
``final_distance_m``: distance of the TRUE position at the end of the run (``settle_s`` after ARRIVED)
to the last pose of the route.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Literal

import can
import numpy as np
from can.interfaces.virtual import VirtualBus

from iiwa_comanip.errors import ConfigError, HardwareError, PathError
from iiwa_comanip.runtime.pose import PoseEstimate
from iiwa_comanip.timescale import scaled

if TYPE_CHECKING:
    from iiwa_comanip.hw.armlink import ArmLinkReceiver, ArmLinkSender
    from iiwa_comanip.hw.drives import DriveConfig, WheelDrives
    from iiwa_comanip.hw.mock_drives import MockDrives
    from iiwa_comanip.kinematics.mecanum import MecanumGeometry
    from iiwa_comanip.layers.path import Path
    from iiwa_comanip.model import RobotModel
    from iiwa_comanip.runtime.config import Config
    from iiwa_comanip.runtime.controller import Controller, CycleOutputs
    from iiwa_comanip.runtime.daemon import Runtime
    from iiwa_comanip.runtime.mcap_recorder import McapRecorder
    from iiwa_comanip.runtime.pose import ExternalMeasurement, PoseSource
    from iiwa_comanip.runtime.recorder import Recorder
    from iiwa_comanip.runtime.supervisor import Fault
    from iiwa_comanip.sim.arms import SimulatedArms
    from iiwa_comanip.sim.mock_hardware import MockDevices
    from iiwa_comanip.sim.disturbances import ArmLinkChannel, ToolErrorName
    from iiwa_comanip.sim.guided import GuidedSubject
    from iiwa_comanip.sim.operator import Operator, Subject
    from iiwa_comanip.sim.plant import PlatformPlant

log = logging.getLogger(__name__)

__all__ = ["SimClock", "CountingVirtualBus", "SimLocalization", "SimOptions", "SimResult", "Simulation",
           "simulate", "SIM_TIMING", "LOCKSTEP_T0_S", "SIM_EPOCH_UTC", "SIM_EPOCH_NS",
           "OPERATORS", "POSE_SOURCES", "LANE_TOLERANCE_M",
           "WALL_CONTACT_M"]

OPERATORS = ("nominal", "guided", "adversarial")
#: a cycle counts as wall contact when the true position is this close to the lane border [m]
WALL_CONTACT_M = 0.01
#: what the controller's pose comes from (see the module docstring)
PoseSourceName = Literal["plant", "odometry", "external", "fused"]
POSE_SOURCES: tuple[PoseSourceName, ...] = ("plant", "odometry", "external", "fused")
#: the must-hold: the true position never leaves the lane by more than this [m]
LANE_TOLERANCE_M = 0.01
#: simulated time at which lock-step begins [s] (start-up must take less wall time than this)
LOCKSTEP_T0_S = 30.0
#: a simulated run's records are stamped on simulated time from this epoch (``started_utc`` of
#: ``summary.json``, the MCAP ``log_time``\ s), never the wall clock: the same seed gives the same bytes
SIM_EPOCH_UTC = "2000-01-01T00:00:00+00:00"
SIM_EPOCH_NS = 946_684_800 * 1_000_000_000
#: drive timing overrides for lock-step runs (see the module docstring): heartbeats relaxed, the
#: RPDO timeout as configured. 65 s is the largest 16-bit-millisecond consumer time (0x1016).
SIM_TIMING: dict[str, float] = {"master_heartbeat_timeout_s": 65.0, "drive_heartbeat_timeout_s": 1.0e6}
#: the blocking waits of the wall-clock bring-up (boot-up, one SDO exchange) [s], times the machine-speed
#: factor (``iiwa_comanip.timescale``): a loaded machine stalls canopen's threads for longer than the
#: robot's 0.5 s SDO timeout, and these waits never enter a result (lock-step begins after them)
SIM_BRINGUP_S: dict[str, float] = {"bootup_timeout_s": 10.0, "sdo_timeout_s": 5.0}
#: a barrier wait normally takes well under a millisecond; this bound [s] (times the machine-speed factor) only
#: catches a stuck thread -- a 2-core machine at load 15-28 once stalled canopen's notifier for more than 2 s
_BARRIER_TIMEOUT_S = 10.0
_MAX_CONSECUTIVE_TIMEOUTS = 5
_EMCY_BASE = 0x80
_TPDO1_BASE = 0x180
_SYNC_ID = 0x80


class SimClock:
    """The master's and the mock drives' clock [s].

    Free mode follows the wall clock (``base + elapsed``) for the blocking start-up and shutdown;
    locked mode returns exactly the value last :meth:`set` (lock-step). Reading is thread-safe (a
    float attribute); only the simulator thread changes it.
    """

    def __init__(self, wall: Callable[[], float] = time.monotonic) -> None:
        self._wall = wall
        self._base = 0.0
        self._wall0 = wall()
        self._locked: float | None = None

    def __call__(self) -> float:
        t = self._locked
        return t if t is not None else self._base + (self._wall() - self._wall0)

    def set(self, t_s: float) -> None:
        """Lock the clock at ``t_s`` (must not go back)."""
        self._locked = float(t_s)

    def release(self) -> None:
        """Follow the wall clock again, from the current value."""
        self._base = self()
        self._wall0 = self._wall()
        self._locked = None


class CountingVirtualBus(VirtualBus):
    """A python-can ``virtual`` bus that counts the SYNC, TPDO1 and EMCY frames it sends.

    Sends happen on the simulator thread and on canopen's threads, so counts are taken under a lock.
    """

    def __init__(self, channel: str, **kwargs: Any) -> None:
        super().__init__(channel=channel, receive_own_messages=False, **kwargs)
        self._count_lock = threading.Lock()
        self.sent_by_id: dict[int, int] = {}

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        super().send(msg, timeout)
        cob = msg.arbitration_id
        if cob == _SYNC_ID or _EMCY_BASE < cob < 0x100 or _TPDO1_BASE < cob < 0x200:
            with self._count_lock:
                self.sent_by_id[cob] = self.sent_by_id.get(cob, 0) + 1

    def sent(self, cob_id: int) -> int:
        with self._count_lock:
            return self.sent_by_id.get(cob_id, 0)


class _FrameCounter:
    """Counts frames the master's canopen network has dispatched (subscribed after its handlers)."""

    def __init__(self, network: Any, cob_ids: list[int]) -> None:     # a canopen.Network
        self.cond = threading.Condition()
        self.counts = {c: 0 for c in cob_ids}
        for c in cob_ids:
            network.subscribe(c, self._on_frame)

    def _on_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self.cond:
            self.counts[can_id] += 1
            self.cond.notify_all()

    def wait_at_least(self, targets: dict[int, int], timeout_s: float) -> bool:
        counts = self.counts
        with self.cond:
            return self.cond.wait_for(lambda: all(counts[c] >= n for c, n in targets.items()), timeout_s)


class _PlantPose:
    """``pose_source`` for :class:`Runtime`: the plant's localization (``measured_pose``)."""

    def __init__(self, plant: PlatformPlant) -> None:
        self.plant = plant

    @property
    def pose(self) -> tuple[float, float, float]:
        return self.plant.measured_pose()

    def update(self, t_s: float, wheel_rad_s: Sequence[float] | np.ndarray | None) -> PoseEstimate:
        x, y, yaw = self.plant.measured_pose()
        return PoseEstimate(x, y, yaw)

    def add_measurement(self, m: ExternalMeasurement) -> None:
        """Nothing to fuse: the plant's localization is the pose."""

    def reset(self, pose: Sequence[float]) -> None:
        """Nothing to reset: the plant's localization is the pose."""


@dataclass(frozen=True, slots=True)
class _LocSample:
    """What :meth:`ExternalMeasurement.from_sample` reads of a ``PoseSample``."""

    t_s: float
    x: float
    y: float
    yaw: float
    cov: tuple[float, float, float, float]
    quality: float = 1.0


class SimLocalization:
    """The simulated localization system, in place of the daemon's ``PoseStreamReceiver``.

    ``poll(now_s)`` (called by the pose source's ``update``) takes ``plant.measured_pose()`` -- the
    true pose ``latency_s`` ago plus noise -- when one is due at ``rate_hz`` of simulated time (the
    first at the first poll), stamped ``now_s - latency_s``; ``new`` / ``latest()`` as the receiver.
    ``cov`` = (var_xx, var_xy, var_yy, var_yaw) [m², m², m², rad²] sent with every pose.
    """

    def __init__(self, plant: PlatformPlant, rate_hz: float, latency_s: float,
                 cov: tuple[float, float, float, float]) -> None:
        self.plant = plant
        self.period_s = 1.0 / float(rate_hz)
        self.latency_s = float(latency_s)
        self.cov = cov
        self.new = False
        self.sent = 0
        self._latest: _LocSample | None = None
        self._next_s = -math.inf

    def poll(self, now_s: float) -> int:
        self.new = False
        if now_s + 1e-9 < self._next_s:
            return 0
        x, y, yaw = self.plant.measured_pose()
        self._latest = _LocSample(now_s - self.latency_s, x, y, yaw, self.cov)
        self._next_s = now_s + self.period_s if self._next_s == -math.inf else self._next_s + self.period_s
        self.new = True
        self.sent += 1
        return 1

    def latest(self) -> _LocSample | None:
        return self._latest


class _ScoredPose:
    """``pose_source`` for :class:`Runtime`: the configured source, with odometry alongside.

    Both get the same ``(t_s, wheel_rad_s)`` from ``Runtime.cycle``; the last estimates are kept for
    scoring against the truth.
    """

    def __init__(self, source: PoseSource, odometry: PoseSource) -> None:
        self.source = source
        self.odometry = odometry
        self.last: PoseEstimate | None = None
        self.last_odometry: PoseEstimate | None = None

    def update(self, t_s: float, wheel_rad_s: Sequence[float] | np.ndarray | None) -> PoseEstimate:
        self.last_odometry = self.odometry.update(t_s, wheel_rad_s)
        self.last = est = self.source.update(t_s, wheel_rad_s)
        return est

    def add_measurement(self, m: ExternalMeasurement) -> None:
        self.source.add_measurement(m)

    def reset(self, pose: Sequence[float]) -> None:
        self.source.reset(pose)
        self.odometry.reset(pose)


@dataclass(frozen=True)
class SimOptions:
    """One simulated run.

    ``path``: a path file (``config/paths/*.toml``) or the name of a configured path;
    ``lane_half_width_m`` d [m]; ``operator`` ``"nominal"`` | ``"adversarial"``; ``route``
    ``"forward"`` | ``"reverse"``; ``max_time_s`` bound on simulated time after Start [s];
    ``subject`` overrides the nominal subject drawn from ``seed`` (the experiment passes its own);
    ``settle_s`` simulated time kept after ARRIVED (the platform stops; still lane-checked);
    ``localization_sigma_m`` [m] / ``localization_sigma_yaw_deg`` [deg] (``None``: half of
    ``localization_sigma_m`` in rad, the former default) / ``localization_latency_s`` [s] pose noise
    and latency, ``localization_rate_hz`` rate of the external poses [Hz];
    ``pose_source`` one of :data:`POSE_SOURCES`; ``slip`` fraction of the twist lost to wheel slip
    in [0, 1); ``warmup_s`` simulated time standing before Start [s] (module docstring).
    Disturbances: ``tool_error`` one of :data:`~iiwa_comanip.sim.disturbances.TOOL_ERRORS`;
    ``arm_latency_s`` [s] (rounded to whole cycles) and ``arm_loss`` (fraction in [0, 1)) of the arm
    link; ``twist`` the operator turns the part at bends. Guided operator: ``arrow`` the projector shows
    the arrow; ``destination_profile`` the profile it selects once the destination is in sight.
    """

    path: str | FsPath = "paper_route"
    lane_half_width_m: float = 0.25
    operator: str = "nominal"
    seed: int = 0
    route: str = "forward"
    max_time_s: float = 180.0
    realtime: bool = False
    profile: str | None = None
    subject: Subject | GuidedSubject | None = None
    settle_s: float = 1.0
    torque_noise_nm: float = 0.2
    torque_bias_nm: float = 0.05
    localization_sigma_m: float = 0.0
    localization_latency_s: float = 0.0
    localization_sigma_yaw_deg: float | None = None
    localization_rate_hz: float = 20.0
    pose_source: PoseSourceName = "plant"
    slip: float = 0.0
    warmup_s: float = 0.0
    #: the full-rate MCAP record in ``out_dir`` (``runtime.mcap_recorder``): off | fault | always
    mcap: str = "always"
    #: HOST:PORT of a live Foxglove WebSocket view of the run (None: off)
    foxglove: str | None = None
    tool_error: ToolErrorName = "calibrated"
    arm_latency_s: float = 0.005
    arm_loss: float = 0.005
    twist: bool = True
    arrow: bool = True
    destination_profile: str | None = None
    #: heading band half-width [deg] at Start (0: off; None: the path file's, else the config's)
    heading_band_deg: float | None = None

    @property
    def localization_sigma_yaw_rad(self) -> float:
        if self.localization_sigma_yaw_deg is None:
            return self.localization_sigma_m / 2.0
        return math.radians(self.localization_sigma_yaw_deg)

    def validate(self) -> None:
        d = self.lane_half_width_m
        if not (isinstance(d, (int, float)) and math.isfinite(d) and d > 0):
            raise ConfigError("--lane-half-width", "lane_half_width_m", d, "a finite number > 0 [m]")
        if self.operator not in OPERATORS:
            raise ConfigError("--operator", "operator", self.operator, f"one of {', '.join(OPERATORS)}")
        if self.route not in ("forward", "reverse"):
            raise ConfigError("--route", "route", self.route, "forward or reverse")
        if not (math.isfinite(self.max_time_s) and self.max_time_s > 0):
            raise ConfigError("--max-time", "max_time_s", self.max_time_s, "a finite number > 0 [s]")
        if self.pose_source not in POSE_SOURCES:
            raise ConfigError("--pose-source", "pose_source", self.pose_source, f"one of {', '.join(POSE_SOURCES)}")
        if not (isinstance(self.slip, (int, float)) and 0.0 <= self.slip < 1.0):
            raise ConfigError("--slip", "slip", self.slip, "a fraction in [0, 1)")
        if self.mcap not in ("off", "fault", "always"):
            raise ConfigError("--mcap", "mcap", self.mcap, "off, fault or always")
        from iiwa_comanip.sim.disturbances import TOOL_ERRORS

        if self.tool_error not in TOOL_ERRORS:
            raise ConfigError("--tool-error", "tool_error", self.tool_error, f"one of {', '.join(TOOL_ERRORS)}")
        if not (isinstance(self.arm_loss, (int, float)) and 0.0 <= self.arm_loss < 1.0):
            raise ConfigError("--arm-link", "arm_loss", self.arm_loss, "a fraction in [0, 1)")
        if not (isinstance(self.arm_latency_s, (int, float)) and 0.0 <= self.arm_latency_s <= 0.5):
            raise ConfigError("--arm-link", "arm_latency_s", self.arm_latency_s, "in [0, 0.5] [s]")
        if not (math.isfinite(self.localization_rate_hz) and self.localization_rate_hz > 0):
            raise ConfigError("--localization", "localization_rate_hz", self.localization_rate_hz,
                              "a finite number > 0 [Hz]")
        keys = ["settle_s", "torque_noise_nm", "torque_bias_nm", "localization_sigma_m", "localization_latency_s",
                "warmup_s"]
        if self.localization_sigma_yaw_deg is not None:
            keys.append("localization_sigma_yaw_deg")
        for key in keys:
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError("<SimOptions>" if key in ("settle_s", "torque_noise_nm", "torque_bias_nm")
                                  else ("--warmup" if key == "warmup_s" else "--localization"),
                                  key, v, "a finite number >= 0")


@dataclass
class SimResult:
    """What a run gives (``summary.json`` holds the scalar fields).

    ``samples``: the 15 Hz samples from Start to the end ``(t [s], progress [%], true deviation [m],
    x [m], y [m], state)``; ``time_s`` is ``None`` unless the run completed.
    """

    completed: bool
    time_s: float | None
    max_deviation_m: float
    mean_deviation_m: float
    std_deviation_m: float
    faults: list[dict[str, Any]]
    lane_half_width_m: float
    lane_excess_m: float
    path_name: str
    route: str
    operator: str
    seed: int
    subject: str
    end_state: str
    sim_time_s: float
    cycles: int
    wall_time_s: float
    barrier_timeouts: int
    pose_source: PoseSourceName = "plant"
    max_pose_error_m: float = 0.0
    max_pose_error_t_s: float = 0.0
    max_pose_yaw_error_deg: float = 0.0
    max_odometry_drift_m: float = 0.0
    final_odometry_drift_m: float = 0.0
    final_distance_m: float = math.nan
    wall_contact_s: float = 0.0
    peak_force_n: float = 0.0
    max_heading_change_deg: float = 0.0
    #: the heading band on: the largest |true yaw - the band's reference| while comanipulating [deg]
    max_heading_error_deg: float | None = None
    arm_datagrams_lost: int = 0
    operator_requests: list[str] = field(default_factory=list)
    deviation_samples_m: list[float] = field(default_factory=list)
    samples: list[tuple[float, float, float, float, float, str]] = field(default_factory=list)
    path_xy: list[tuple[float, float]] = field(default_factory=list)
    run_dir: str | None = None

    def summary_fields(self) -> dict[str, Any]:
        return {
            "completed": self.completed, "time_s": self.time_s, "max_deviation_m": self.max_deviation_m,
            "mean_deviation_m": self.mean_deviation_m, "std_deviation_m": self.std_deviation_m,
            "faults": self.faults, "lane_half_width_m": self.lane_half_width_m,
            "lane_excess_m": self.lane_excess_m, "lane_ok": self.lane_excess_m <= LANE_TOLERANCE_M,
            "path": self.path_name, "route": self.route, "operator": self.operator, "seed": self.seed,
            "subject": self.subject, "end_state": self.end_state, "sim_time_s": self.sim_time_s,
            "cycles": self.cycles,
            "barrier_timeouts": self.barrier_timeouts, "pose_source": self.pose_source,
            "max_pose_error_m": self.max_pose_error_m, "max_pose_error_t_s": self.max_pose_error_t_s,
            "max_pose_yaw_error_deg": self.max_pose_yaw_error_deg,
            "max_odometry_drift_m": self.max_odometry_drift_m,
            "final_odometry_drift_m": self.final_odometry_drift_m,
            "final_distance_m": self.final_distance_m,
            "wall_contact_s": self.wall_contact_s, "peak_force_n": self.peak_force_n,
            "max_heading_change_deg": self.max_heading_change_deg,
            "max_heading_error_deg": self.max_heading_error_deg, "arm_datagrams_lost": self.arm_datagrams_lost,
            "operator_requests": self.operator_requests,
        }


def _resolve_path(config: Config, spec: str | FsPath) -> tuple[str, Path]:
    """``(name, layers.path.Path)`` from a path file or a configured path name."""
    from iiwa_comanip.pathfile import load_path

    text = str(spec)
    known = config.paths.paths
    if text in known and not FsPath(text).suffix:
        return text, known[text]
    if not FsPath(text).exists() and not FsPath(text).suffix and "/" not in text:   # a name, not a file
        raise PathError(f"unknown path {text!r}; the configured paths ({config.paths.directory}) are: "
                        f"{', '.join(sorted(known)) or 'none'} (or give a path file)")
    pf = load_path(text, config.paths.max_poses)     # PathError naming the file, pose and key
    return pf.name, pf.path


@dataclass(frozen=True)
class _Rig:
    """The simulator's devices (:class:`~iiwa_comanip.sim.mock_hardware.MockDevices`, no mock world: the
    run is the world) and typed handles on its parts: the counting buses, the master, the mock drives."""

    hw: MockDevices
    dcfg: DriveConfig
    bus: CountingVirtualBus
    mock_bus: CountingVirtualBus
    drives: WheelDrives
    mock: MockDrives
    link: ArmLinkReceiver


class Simulation:
    """One lock-step run (see the module docstring); use :func:`simulate`."""

    def __init__(self, config: Config, options: SimOptions, *, controller: Controller | None = None) -> None:
        options.validate()
        self.config = config
        self.options = options
        self.path_name, base_path = _resolve_path(config, options.path)
        self.path = base_path.reversed() if options.route == "reverse" else base_path
        self._base_path = base_path
        self._controller = controller

    # ------------------------------------------------------------------ hardware
    def _open(self, clock: SimClock, model: RobotModel, arms: tuple[str, ...]) -> _Rig:
        from iiwa_comanip.hw.armlink import ArmLinkReceiver
        from iiwa_comanip.hw.audio import RecordingAudioBackend
        from iiwa_comanip.hw.drives import WheelDrives
        from iiwa_comanip.hw.leds import RecordingLedBackend
        from iiwa_comanip.hw.mock_drives import MockDrives
        from iiwa_comanip.runtime.hardware import drive_config
        from iiwa_comanip.sim.mock_hardware import MockDevices

        cfg = self.config
        dcfg = drive_config(cfg, **SIM_TIMING, **{key: scaled(s) for key, s in SIM_BRINGUP_S.items()})
        channel = f"iiwa-comanip-sim-{id(self):x}-{time.monotonic_ns()}"
        bus = CountingVirtualBus(channel)
        mock_bus = CountingVirtualBus(channel)
        mock: MockDrives | None = None
        drives: WheelDrives | None = None
        link: ArmLinkReceiver | None = None
        try:
            mock = MockDrives(mock_bus, dcfg, clock=clock, tick_s=None).start()
            drives = WheelDrives(bus, dcfg, clock=clock)
            # its own sender on loopback: the stream is adopted on its first datagram (lock-step from cycle 1)
            link = ArmLinkReceiver("127.0.0.1", 0, arms=arms, max_age_s=cfg.safety.arm_sample_max_age_s,
                                   resync_count=1)
        except BaseException:
            for closer in (getattr(drives, "close", None), getattr(mock, "stop", None),
                           getattr(link, "close", None), bus.shutdown, mock_bus.shutdown):
                if closer is not None:
                    try:
                        closer()
                    except Exception:  # noqa: BLE001 - best effort while failing
                        pass
            raise
        hw = MockDevices(bus, drives, link, RecordingLedBackend(clock=clock), RecordingAudioBackend(clock=clock),
                         "sim", mock_bus=mock_bus, mock_drives=mock)
        return _Rig(hw, dcfg, bus, mock_bus, drives, mock, link)

    @staticmethod
    def _start_drives(rig: _Rig) -> None:
        """The blocking bring-up, with a helper thread stepping the mock drives on the free clock."""
        stop = threading.Event()

        def tick() -> None:
            while not stop.wait(0.002):
                try:
                    rig.mock.step()
                except Exception:  # noqa: BLE001 - logged, bring-up reports the consequence
                    log.exception("mock drives: step during start-up failed")

        th = threading.Thread(target=tick, name="sim-mock-startup", daemon=True)
        th.start()
        try:
            rig.drives.start()
        finally:
            stop.set()
            th.join(2.0)

    def _pose_source(self, cfg: Config, geom: MecanumGeometry, plant: PlatformPlant,
                     start_pose: tuple[float, ...]) -> _PlantPose | _ScoredPose:
        """What ``Runtime`` asks the pose from (module docstring, "Pose")."""
        import dataclasses

        from iiwa_comanip.runtime.pose import OdometryPose, make_pose_source

        opt = self.options
        if opt.pose_source == "plant":
            return _PlantPose(plant)
        s_xy = opt.localization_sigma_m
        s_yaw = opt.localization_sigma_yaw_rad
        receiver = SimLocalization(plant, opt.localization_rate_hz, opt.localization_latency_s,
                                   (s_xy * s_xy, 0.0, s_xy * s_xy, s_yaw * s_yaw))
        section = dataclasses.replace(cfg.pose, source=opt.pose_source)
        source = make_pose_source(section, geom, receiver if opt.pose_source != "odometry" else None)
        source.reset(start_pose)
        return _ScoredPose(source, OdometryPose(geom, start_pose))

    # ------------------------------------------------------------------ the run
    def run(self, out_dir: str | FsPath | None = None, *,
            progress: Callable[[float, float, str], None] | None = None) -> SimResult:
        """The world, the devices and their bring-up, the priming exchange at ``T0``, the lock-step
        cycles until the end of the run, the result; the devices are closed whatever happens."""
        from iiwa_comanip.hw.armlink import ArmLinkSender
        from iiwa_comanip.runtime.controller import build_controller
        from iiwa_comanip.runtime.daemon import Runtime
        from iiwa_comanip.runtime.recorder import Recorder

        cfg = self.config
        wall0 = time.monotonic()
        controller = self._controller if self._controller is not None else build_controller(cfg)
        controller.paths[self.path_name] = self._base_path
        arms = controller.arms
        world = self._make_world(controller)
        clock = SimClock()
        rig = self._open(clock, controller.model, arms)
        sender = ArmLinkSender("127.0.0.1", rig.link.port, arms=arms)
        recorder = None
        mcap = None
        mcap_stats: dict[str, Any] | None = None
        result: SimResult | None = None
        try:
            node_ids = tuple(rig.dcfg.node_ids)
            barriers = _Barriers(rig, clock, node_ids)   # subscribed before the bring-up: EMCYs counted from it
            rig.mock.set_rpdo_monitoring(False)           # wall-clock bring-up (module docstring)
            self._start_drives(rig)
            if clock() >= LOCKSTEP_T0_S - 1.0:
                log.warning("start-up took %.1f s: lock-step begins late, the run may not be reproducible", clock())
                t0 = math.ceil(clock()) + 1.0
            else:
                t0 = LOCKSTEP_T0_S
            runtime = Runtime(cfg, controller, rig.hw, world.pose_source)
            if out_dir is not None:
                recorder = Recorder(out_dir, rate_hz=cfg.recorder.rate_hz, arms=arms, started_utc=SIM_EPOCH_UTC,
                                    relative_paths=True)
            mcap = self._mcap(cfg, out_dir, arms, world, runtime)
            self._prime(rig, clock, barriers, world, t0, controller.params.dt_s)
            scores = _Scores(self.path, world, arms, cfg.recorder.rate_hz, recorder, progress)
            scores.d = float(self.options.lane_half_width_m)
            k, start_k = self._lockstep(controller, runtime, rig, clock, barriers, world, sender, scores, t0)
            result = self._result(scores, world, barriers, k, start_k, controller.params.dt_s, out_dir)
        finally:
            clock.release()
            try:
                sender.close()
            finally:
                rig.hw.close()
                mcap_stats = mcap.close().as_dict() if mcap is not None else None
                if recorder is not None and result is None:
                    recorder.close(completed=False, end_state="error", mcap=mcap_stats)
        result.wall_time_s = time.monotonic() - wall0
        if recorder is not None:
            if mcap_stats is not None and mcap_stats["error"]:
                recorder.note_error(mcap_stats["error"])
            recorder.close(**result.summary_fields(), mcap=mcap_stats)
        return result

    def _mcap(self, cfg: Config, out_dir: str | FsPath | None, arms: tuple[str, ...], world: _World,
              runtime: Runtime) -> McapRecorder | None:
        """The MCAP record (``options.mcap``, in ``out_dir``) and the live view (``options.foxglove``), fed by
        ``runtime`` each cycle; the writer waits for nobody but ``capture`` waits for it (lock-step)."""
        opt = self.options
        if (out_dir is None or opt.mcap == "off") and opt.foxglove is None:
            return None
        from iiwa_comanip.runtime.mcap_recorder import open_mcap_recorder, parse_live_bind

        live = parse_live_bind(opt.foxglove) if opt.foxglove is not None else None
        mode = opt.mcap if out_dir is not None else "off"
        mcap = open_mcap_recorder(cfg, out_dir if out_dir is not None else ".", arms, mode=mode, live=live,
                                  backpressure=not opt.realtime, epoch_ns=SIM_EPOCH_NS,
                                  metadata={"simulated": "true", "path": self.path_name, "route": opt.route,
                                            "seed": str(opt.seed), "operator": opt.operator})
        runtime.mcap = mcap
        if world.scored is not None:
            runtime.pose_receiver = getattr(world.scored.source, "receiver", None)
        return mcap

    def _make_world(self, controller: Controller) -> _World:
        """Plant, pose source, simulated arms and operator, all seeded from ``options.seed``."""
        import numpy as np

        from iiwa_comanip.sim.arms import PartParams, SimulatedArms
        from iiwa_comanip.sim.disturbances import ArmLinkChannel, plant_tools
        from iiwa_comanip.sim.guided import Cues, GuidedOperator, GuidedSubject, draw_guided_subjects
        from iiwa_comanip.sim.operator import AdversarialOperator, NominalOperator, Subject, draw_subjects
        from iiwa_comanip.sim.plant import LocalizationParams, PlatformParams, PlatformPlant

        opt = self.options
        d = float(opt.lane_half_width_m)
        profile_name = opt.profile or controller.profile_name
        if profile_name not in controller.profiles:
            raise ConfigError("--profile", "profile", opt.profile, f"one of {', '.join(sorted(controller.profiles))}")
        profile = controller.profiles[profile_name]
        if opt.destination_profile is not None and opt.destination_profile not in controller.profiles:
            raise ConfigError("--destination-profile", "destination_profile", opt.destination_profile,
                              f"one of {', '.join(sorted(controller.profiles))}")
        ss = np.random.SeedSequence(int(opt.seed))
        rng_arms, rng_loc, rng_tools, rng_link = (np.random.default_rng(s) for s in ss.spawn(4))
        loc = LocalizationParams(latency_s=opt.localization_latency_s, sigma_xy_m=opt.localization_sigma_m,
                                 sigma_yaw_rad=opt.localization_sigma_yaw_rad)
        p0 = self.path.poses[0]
        start_pose = (float(p0[0]), float(p0[1]), float(p0[2]))
        plant = PlatformPlant(PlatformParams.from_geometry(controller.params.geometry), start_pose,
                              slip=float(opt.slip), localization=loc, rng=rng_loc)
        pose_source = self._pose_source(self.config, controller.params.geometry, plant, start_pose)
        files = {name: arm.tool_params for name, arm in self.config.robot.arms.items()}
        tools = plant_tools(controller.tools, files, opt.tool_error, rng_tools)
        sim_arms = SimulatedArms(controller.model, tools, PartParams(),
                                 torque_noise_nm=opt.torque_noise_nm, torque_bias_nm=opt.torque_bias_nm,
                                 rng=rng_arms)
        channel = ArmLinkChannel(int(round(opt.arm_latency_s / controller.params.dt_s)), float(opt.arm_loss),
                                 rng_link, controller.params.dt_s)
        subject_name = ""
        grip = sim_arms.grip_offset_m
        if opt.operator == "nominal":
            subject = opt.subject if isinstance(opt.subject, Subject) else draw_subjects(int(opt.seed), 1)[0]
            subject_name = subject.name
            # the robot's admittance as the person feels it: eq. 8-9 on the mean of the two arms
            admittance = profile.max_speed_m_s / (2.0 * profile.max_force_n)
            operator: Operator = NominalOperator(subject, self.path, d, admittance_m_s_per_n=admittance,
                                                 grip_offset_m=(float(grip[0]), float(grip[1])), twist=opt.twist)
        elif opt.operator == "guided":
            gsub = (opt.subject if isinstance(opt.subject, GuidedSubject)
                    else draw_guided_subjects(int(opt.seed), 1)[0])
            subject_name = gsub.name
            show_arrow = bool(opt.arrow)

            def cues() -> Cues | None:
                return Cues.from_outputs(controller.last_output, arrow=show_arrow)

            end = self.path.poses[-1]
            operator = GuidedOperator(gsub, (float(end[0]), float(end[1])), cues,
                                      grip_offset_m=(float(grip[0]), float(grip[1])), twist=opt.twist,
                                      destination_profile=opt.destination_profile)
        else:
            s = self.config.safety
            # up to the saturation of the force mapping on both arms, below the supervisor's limit
            operator = AdversarialOperator(int(opt.seed), max_force_n=min(2.4 * profile.max_force_n,
                                                                          1.6 * s.max_force_n),
                                           max_torque_nm=2.0 * profile.max_torque_nm)
        scored = pose_source if isinstance(pose_source, _ScoredPose) else None
        return _World(plant, pose_source, scored, sim_arms, operator, subject_name, len(controller.arms), channel,
                      start_pose[2])

    def _prime(self, rig: _Rig, clock: SimClock, barriers: _Barriers, world: _World, t0: float, dt: float) -> None:
        """The priming exchange at ``T0`` (fresh TPDOs on the simulated clock before the first cycle), then
        the pose source's pre-roll: it runs alone, the platform standing, until it has accepted an
        external pose, so the controller's first cycle is not stale (module docstring)."""
        opt = self.options
        clock.set(t0)
        rig.mock.set_rpdo_monitoring(True)
        barriers.arm(t0)
        rig.drives.send((0.0,) * len(barriers.node_ids))
        barriers.wait_drives()
        rig.mock.step(t0)
        barriers.wait_emcy()
        if world.scored is not None:
            n_pre = int(math.ceil((opt.localization_latency_s + 1.0 / opt.localization_rate_hz) / dt)) + 1
            still = (0.0,) * len(barriers.node_ids)
            for j in range(n_pre):
                world.plant.step(dt, still)
                world.scored.update(t0 - (n_pre - 1 - j) * dt, still)

    def _lockstep(self, controller: Controller, runtime: Runtime, rig: _Rig, clock: SimClock,
                  barriers: _Barriers, world: _World, sender: ArmLinkSender, scores: _Scores,
                  t0: float) -> tuple[int, int | None]:
        """The cycles ``k = 1, 2, ...`` of the module docstring until the time limit or ``settle_s`` after
        the end; returns ``(k, start_k)`` (the last cycle, the cycle of the Start or None)."""
        from iiwa_comanip.runtime.controller import ControllerState

        opt = self.options
        dt = controller.params.dt_s
        warmup_k = int(round(opt.warmup_s / dt))
        loop = None
        if opt.realtime:
            from iiwa_comanip.runtime.loop import RateLoop
            loop = RateLoop(self.config.loop.rate_hz, busy_wait_s=self.config.loop.busy_wait_us * 1e-6)
        start_k: int | None = None
        k = 0
        while True:
            if loop is not None:
                loop.wait_next()
            k += 1
            t = t0 + k * dt
            clock.set(t)
            # 1. the world (seq = k)
            tau = (k - start_k) * dt if start_k is not None else None
            self._step_world(world, rig, barriers, sender, k, t, dt, tau)
            self._tablet(controller, world, scores)
            # 2. the controller cycle
            out = runtime.cycle(t)
            if start_k is None and k > warmup_k:   # Start once the controller has seen the pose
                controller.start(self.path_name, opt.route, opt.profile, float(opt.lane_half_width_m),
                                 heading_band_deg=opt.heading_band_deg)
                start_k = k
            # 3. the drives
            barriers.wait_drives()
            rig.mock.step(t)
            barriers.wait_emcy()
            # 4. scores
            scores.state = controller.state
            scores.note_fault(controller.fault, t0, (start_k or k) * dt)
            if start_k is None:                 # warm-up: scored from Start on
                continue
            tau = (k - start_k) * dt
            scores.update(tau, out)
            if tau >= opt.max_time_s:
                if scores.state is ControllerState.COMANIPULATING:
                    controller.cancel(f"simulated time limit {opt.max_time_s:g} s")
                    scores.state = controller.state
                break
            if scores.end_tau is not None and tau - scores.end_tau >= opt.settle_s:
                break
        return k, start_k

    @staticmethod
    def _tablet(controller: Controller, world: _World, scores: _Scores) -> None:
        """The guided person's tablet actions of this cycle (select a profile, cancel), as the daemon would
        carry out UI commands between two cycles."""
        from iiwa_comanip.sim.guided import GuidedOperator

        op = world.operator
        if not isinstance(op, GuidedOperator):
            return
        for req in op.take_requests():
            scores.requests.append(f"{req.kind}:{req.value}")
            if req.kind == "profile":
                controller.set_profile(req.value)
            elif req.kind == "cancel":
                controller.cancel(req.value)

    @staticmethod
    def _step_world(world: _World, rig: _Rig, barriers: _Barriers, sender: ArmLinkSender, seq: int, t: float,
                    dt: float,
                    tau: float | None) -> None:
        """Step 1 of a cycle: the plant on the mock drives' wheel velocities, the operator's wrench
        (``tau`` [s] since Start; None before it: nobody pushes), the arm samples through the arm link's
        latency and loss over UDP, barrier A (for the datagrams sent)."""
        plant = world.plant
        plant.step(dt, tuple(rig.mock.velocity_rad_s(n) for n in barriers.node_ids))
        wrench = (0.0, 0.0, 0.0)
        if tau is not None:
            wrench = world.operator.wrench(tau, plant.true_pose, plant.true_twist)
        world.last_force_n = math.hypot(wrench[0], wrench[1])
        received0 = rig.link.stats.received
        due = world.channel.send(seq, world.sim_arms.sample(wrench), t)
        for dg in due:
            sender.send(dg.arm, dg.seq, dg.t_s, dg.q, dg.tau)
        barriers.wait_arms(rig.link, received0, len(due), t)

    def _result(self, scores: _Scores, world: _World, barriers: _Barriers, k: int, start_k: int | None,
                dt: float, out_dir: str | FsPath | None) -> SimResult:
        import numpy as np

        opt = self.options
        d = float(opt.lane_half_width_m)
        arr = np.asarray(scores.devs, dtype=float)
        return SimResult(
            completed=scores.arrived_tau is not None, time_s=scores.arrived_tau,
            max_deviation_m=float(scores.max_dev), mean_deviation_m=float(arr.mean()) if arr.size else 0.0,
            std_deviation_m=float(arr.std()) if arr.size else 0.0, faults=scores.faults, lane_half_width_m=d,
            lane_excess_m=max(0.0, float(scores.max_dev) - d), path_name=self.path_name, route=opt.route,
            operator=opt.operator, seed=int(opt.seed), subject=world.subject_name, end_state=scores.state.value,
            sim_time_s=(k - (start_k or 0)) * dt, cycles=k, wall_time_s=0.0,
            barrier_timeouts=barriers.timeouts, pose_source=opt.pose_source,
            max_pose_error_m=float(scores.max_pose_err), max_pose_error_t_s=float(scores.max_pose_err_tau),
            max_pose_yaw_error_deg=math.degrees(scores.max_yaw_err),
            max_odometry_drift_m=float(scores.max_odom), final_odometry_drift_m=float(scores.odom_drift),
            final_distance_m=math.hypot(world.plant.true_pose[0] - self.path.poses[-1][0],
                                        world.plant.true_pose[1] - self.path.poses[-1][1]),
            wall_contact_s=float(scores.wall_contact_s), peak_force_n=float(scores.peak_force_n),
            max_heading_change_deg=math.degrees(scores.max_turn),
            max_heading_error_deg=None if scores.max_heading_err is None else math.degrees(scores.max_heading_err),
            arm_datagrams_lost=world.channel.lost,
            operator_requests=list(scores.requests),
            deviation_samples_m=list(scores.devs), samples=scores.samples,
            path_xy=[(float(p[0]), float(p[1])) for p in self.path.poses],
            run_dir=str(out_dir) if out_dir is not None else None)


@dataclass
class _World:
    """What :meth:`Simulation._make_world` builds: the simulated side of one run."""

    plant: PlatformPlant
    pose_source: _PlantPose | _ScoredPose
    scored: _ScoredPose | None          #: the pose source when it is scored against the truth
    sim_arms: SimulatedArms
    operator: Operator
    subject_name: str
    n_arms: int                         #: datagrams per cycle (one per arm of the controller)
    channel: ArmLinkChannel              #: the arm link's latency and loss
    start_yaw: float                    #: the platform's heading at the start [rad]
    last_force_n: float = 0.0           #: planar force of the operator's last wrench [N]


class _Barriers:
    """Barriers A, B and C of the module docstring, and how often one timed out (``timeouts``)."""

    def __init__(self, rig: _Rig, clock: SimClock, node_ids: tuple[int, ...]) -> None:
        self.rig = rig
        self.clock = clock
        self.node_ids = node_ids
        self.tpdo_ids = [_TPDO1_BASE + n for n in node_ids]
        self.emcy_ids = [_EMCY_BASE + n for n in node_ids]
        self.counter = _FrameCounter(rig.drives.network, self.tpdo_ids + self.emcy_ids)
        self.timeouts = 0
        self.timeout_s = scaled(_BARRIER_TIMEOUT_S)     # wall clock: the machine-speed factor
        self._consecutive = 0
        self._t0 = 0.0
        self._sync_seen = 0
        self._tpdo_target: dict[int, int] = {}

    def arm(self, t0: float) -> None:
        """At the priming exchange: the SYNCs sent and TPDOs received so far are the baseline."""
        self._t0 = t0
        self._sync_seen = self.rig.bus.sent(_SYNC_ID)
        self._tpdo_target = {c: self.counter.counts[c] for c in self.tpdo_ids}

    def wait_arms(self, link: ArmLinkReceiver, received0: int, n_arms: int, t: float) -> None:
        """A: poll the arm link (at ``t``) until this cycle's ``n_arms`` datagrams are in."""
        deadline = time.monotonic() + self.timeout_s
        while link.stats.received - received0 < n_arms:
            link.poll(t)
            if link.stats.received - received0 >= n_arms:
                break
            if time.monotonic() > deadline:
                self.timeouts += 1
                break
            time.sleep(0)

    def wait_drives(self) -> None:
        """B: one TPDO per drive per SYNC sent, and every EMCY sent, dispatched by the master."""
        counter, tpdo_target = self.counter, self._tpdo_target
        targets = {c: self.rig.mock_bus.sent(c) for c in self.emcy_ids}
        sync_now = self.rig.bus.sent(_SYNC_ID)
        n_sync = sync_now - self._sync_seen
        self._sync_seen = sync_now
        for c in self.tpdo_ids:
            tpdo_target[c] += n_sync
        targets.update(tpdo_target)
        if not counter.wait_at_least(targets, self.timeout_s):
            self.timeouts += 1
            self._consecutive += 1
            log.warning("simulation: CAN barrier timed out at t = %.3f s", self.clock() - self._t0)
            if self._consecutive >= _MAX_CONSECUTIVE_TIMEOUTS:
                raise HardwareError(f"simulation: the mock drives stopped answering (no TPDO for "
                                    f"{self._consecutive} cycles in a row at t = {self.clock() - self._t0:.3f} s)")
            for c in self.tpdo_ids:            # resynchronize on what arrived
                tpdo_target[c] = counter.counts[c]
        else:
            self._consecutive = 0

    def wait_emcy(self) -> None:
        """C: every EMCY the mock drives sent (in their step) dispatched by the master."""
        targets = {c: self.rig.mock_bus.sent(c) for c in self.emcy_ids}
        if not self.counter.wait_at_least(targets, self.timeout_s):
            self.timeouts += 1


class _Scores:
    """Step 4 of a cycle: deviation of the TRUE position, pose errors, 15 Hz samples and trace rows, faults,
    and when the run arrived / ended (module docstring, "Scores")."""

    def __init__(self, path: Path, world: _World, arms: tuple[str, ...], rate_hz: float, recorder: Recorder | None,
                 progress: Callable[[float, float, str], None] | None) -> None:
        from iiwa_comanip.runtime.controller import ControllerState

        self.path = path
        self.world = world
        self.arms = arms
        self.rate_hz = rate_hz
        self.recorder = recorder
        self.progress = progress
        self.state = ControllerState.IDLE
        self.max_dev = 0.0
        self.devs: list[float] = []
        self.samples: list[tuple[float, float, float, float, float, str]] = []
        self.faults: list[dict[str, Any]] = []
        self._fault_keys: set[tuple[str, str]] = set()
        self.max_pose_err = self.max_yaw_err = self.max_odom = self.odom_drift = self.max_pose_err_tau = 0.0
        self.arrived_tau: float | None = None
        self.end_tau: float | None = None
        self._next_sample = 0
        self.d = float("inf")               #: the lane half-width (set by the simulation) [m]
        self.wall_contact_s = 0.0
        self.peak_force_n = 0.0
        self.max_turn = 0.0
        self.max_heading_err: float | None = None
        self.requests: list[str] = []
        self._last_tau: float | None = None

    def note_fault(self, fault: Fault | None, t0: float, start_offset_s: float) -> None:
        """Each distinct fault once, its time since Start (``start_offset_s``: Start's cycle time after ``t0``)."""
        if fault is None:
            return
        key = (fault.code.value, fault.message)
        if key not in self._fault_keys:
            self._fault_keys.add(key)
            fd = dict(fault.as_dict())
            fd["t_s"] = round(round(fault.t_s, 3) - t0 - start_offset_s, 3)   # since Start (as_dict's t_s)
            self.faults.append(fd)

    def update(self, tau: float, out: CycleOutputs) -> None:
        """One cycle ``tau`` [s] after Start, with the controller's outputs ``out``."""
        from iiwa_comanip.runtime.controller import ControllerState
        from iiwa_comanip.runtime.recorder import TraceRow

        plant = self.world.plant
        x, y, yaw = plant.true_pose
        dev = self.path.distance_to(x, y)
        if dev > self.max_dev:
            self.max_dev = dev
        step = 0.0 if self._last_tau is None else tau - self._last_tau
        self._last_tau = tau
        if self.state is ControllerState.COMANIPULATING:
            if dev >= self.d - WALL_CONTACT_M:
                self.wall_contact_s += step
            self.peak_force_n = max(self.peak_force_n, self.world.last_force_n)
            self.max_turn = max(self.max_turn, abs(math.remainder(yaw - self.world.start_yaw, math.tau)))
            if out.heading_ref_rad is not None:
                err = abs(math.remainder(yaw - out.heading_ref_rad, math.tau))
                self.max_heading_err = err if self.max_heading_err is None else max(self.max_heading_err, err)
        self._pose_errors(tau, x, y, yaw)
        state = self.state
        if self.arrived_tau is None and tau * self.rate_hz >= self._next_sample - 1e-9:
            self._next_sample = int(tau * self.rate_hz + 1e-9) + 1
            pct = 100.0 * out.progress
            self.devs.append(dev)
            self.samples.append((tau, pct, dev, x, y, state.value))
            if self.recorder is not None:
                forces = tuple(out.forces_n.get(a, (math.nan,) * 3) for a in self.arms)
                self.recorder.offer(tau, TraceRow(tau, (x, y, yaw), pct, dev, out.V, out.V_f, out.V_p, forces,
                                                  state.value))
            if self.progress is not None:
                self.progress(tau, pct, state.value)
        if state is ControllerState.ARRIVED and self.arrived_tau is None:
            self.arrived_tau = tau
        if self.end_tau is None and state in (ControllerState.ARRIVED, ControllerState.FAULT,
                                              ControllerState.CANCELLED):
            self.end_tau = tau

    def _pose_errors(self, tau: float, x: float, y: float, yaw: float) -> None:
        """The pose the controller saw and odometry alone against the true pose ``(x, y, yaw)``."""
        scored, plant = self.world.scored, self.world.plant
        if scored is not None:
            est, od = scored.last, scored.last_odometry
            if est is None or od is None:        # not before this cycle's Runtime.cycle updated them
                return
            e = math.hypot(est.x - x, est.y - y)
            if not e <= self.max_pose_err:       # NaN (no pose yet) counts
                self.max_pose_err = e
                self.max_pose_err_tau = tau
            ey = abs(math.remainder(est.yaw - yaw, math.tau))
            if not ey <= self.max_yaw_err:
                self.max_yaw_err = ey
            self.odom_drift = math.hypot(od.x - x, od.y - y)
            if self.odom_drift > self.max_odom:
                self.max_odom = self.odom_drift
        else:
            mx, my, myaw = plant.measured_pose()
            e = math.hypot(mx - x, my - y)
            if e > self.max_pose_err:
                self.max_pose_err = e
                self.max_pose_err_tau = tau
            self.max_yaw_err = max(self.max_yaw_err, abs(math.remainder(myaw - yaw, math.tau)))
            ox, oy, _ = plant.odometry_pose()
            self.odom_drift = math.hypot(ox - x, oy - y)
            self.max_odom = max(self.max_odom, self.odom_drift)


def simulate(config: Config, options: SimOptions, out_dir: str | FsPath | None = None, *,
             progress: Callable[[float, float, str], None] | None = None,
             controller: Controller | None = None) -> SimResult:
    """Run one simulated co-manipulation (module docstring); writes ``summary.json`` and ``trace.csv``
    to ``out_dir`` if given. Raises :class:`ConfigError` / :class:`PathError` / :class:`StartRefused`
    for bad input, :class:`HardwareError` if the simulated drives do not come up."""
    return Simulation(config, options, controller=controller).run(out_dir, progress=progress)

"""``iiwa-comanip teach-path --out config/paths/NAME.toml``: record a path by guiding the robot.

The operator guides the robot along the route in force control *without a lane* (force layer ->
moving average -> motion limiter -> Mecanum IK: the controller's ``TEACHING`` state,
:meth:`~iiwa_comanip.runtime.controller.Controller.start_teaching`), with the slow ``positioning``
profile; the platform pose the controller uses (the configured ``[pose] source``: fused, external
or odometry) is recorded at ``--record-hz``. At the end the recording is thinned (``--min-step``),
simplified to a polyline by Douglas-Peucker with ``--tolerance`` (well under the lane half-width
d: default 0.05 m, d/5 for the paper's d = 0.25 m), shown (vertex table, length, largest distance
of the recording from the polyline) and written as a path file that
:func:`iiwa_comanip.pathfile.load_path` accepts.

Three backends:

``--hw real`` (default): the daemon of ``iiwa-comanip run`` (:class:`~iiwa_comanip.runtime.daemon.Daemon`:
CAN drives, UDP arm link, LEDs, the pose stream, the tablet page) with the controller in TEACHING.
The teach-in ends with Enter in this terminal, Ctrl-C (SIGINT: the daemon's controlled stop), or
Cancel on the tablet (TEACHING -> IDLE); each of these then simplifies, shows and writes the path.
A fault ends it too, and then nothing is written. With ``[pose] source = "odometry"`` (the shipped
config) the recording is wheel odometry and drifts with wheel slip: the command warns; set
``source = "fused"`` with a localization stream on the robot (hw/pose_stream.md).

``--hw mock``: the same daemon on mock hardware (``run --hw mock``: mock CiA 402 drives on a virtual
CAN bus, simulated arms on the UDP link, the simulated platform integrating the drives' wheel
speeds), in real time, with a simulated operator who follows a hidden reference route
(``--reference``) and lets go at its end; the teach-in ends when the operator has let go and the
platform stands still (or at ``--max-time``, or with Enter on a terminal). The mock platform starts
at the reference's first pose and has no slip and no localization noise: this exercises the
command's wiring (daemon, TEACHING, recording, end, writing), not the pose's accuracy.

``--hw sim``: no daemon; the layers composed in lock-step with simulated time, faster than real
time, on a platform with drive ramps, ``--slip`` and a noisy, delayed localization fused by
:class:`~iiwa_comanip.runtime.pose.FusedPose`. This exercises the recording's accuracy: the
must-hold test (the taught paper route, replayed, keeps the platform inside its lane) runs on it.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:
    from iiwa_comanip.layers.force import ForceProfile
    from iiwa_comanip.layers.path import Path
    from iiwa_comanip.runtime.config import Config
    from iiwa_comanip.runtime.daemon import Daemon, Runtime
    from iiwa_comanip.sim.operator import NominalOperator

HELP = ("record a path by guiding the robot (force control without a lane, positioning profile) and "
        "write a path file; --hw real (default) or mock run the daemon, sim is a fast simulation")

log = logging.getLogger(__name__)

#: ``--max-time`` when not given [s]: the robot has none (the operator ends the teach-in)
DEFAULT_MAX_TIME_S = {"real": None, "mock": 120.0, "sim": 200.0}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="path file to write, e.g. config/paths/NAME.toml")
    parser.add_argument("--name", default=None, help="path name (default: the file's stem)")
    parser.add_argument("--description", default="", help="shown in the UI")
    parser.add_argument("--hw", choices=("real", "mock", "sim"), default="real",
                        help="real: the daemon on the robot (end with Enter, Ctrl-C or the tablet's Cancel); "
                             "mock: the daemon on mock hardware with a simulated operator, in real time; "
                             "sim: a fast simulation with slip and a noisy localization (default real)")
    parser.add_argument("--config", type=FsPath, default=None,
                        help="robot config TOML (default: the shipped config/robot.toml); its [pose] source "
                             "is what gets recorded")
    parser.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    parser.add_argument("--tolerance", type=float, default=0.05,
                        help="Douglas-Peucker tolerance [m] (default 0.05; keep it well under d)")
    parser.add_argument("--min-step", type=float, default=0.02,
                        help="drop recorded points closer than this to the previous one [m] (default 0.02)")
    parser.add_argument("--record-hz", type=float, default=20.0, help="recording rate [Hz] (default 20)")
    parser.add_argument("--profile", default="positioning",
                        help="force profile, a name in the config's profiles file (default positioning)")
    parser.add_argument("--max-time", type=float, default=None, metavar="SECONDS",
                        help="end the teach-in after this long (default: none with --hw real, "
                             f"{DEFAULT_MAX_TIME_S['mock']:g} s mock, {DEFAULT_MAX_TIME_S['sim']:g} s "
                             "simulated time sim)")
    daemon = parser.add_argument_group("daemon (--hw real, --hw mock)")
    daemon.add_argument("--no-ui", action="store_true",
                        help="do not start the operator interface (then there is no tablet Cancel)")
    daemon.add_argument("--no-realtime", action="store_true",
                        help="skip the real-time setup (SCHED_FIFO, mlockall); --hw mock always skips it")
    daemon.add_argument("--run-dir", type=FsPath, default=None,
                        help="the daemon's trace and summary here (default: as `run`)")
    sim = parser.add_argument_group("simulated operator (--hw mock, --hw sim)")
    sim.add_argument("--reference", default=None,
                     help="hidden route the simulated operator follows (default config/paths/paper_route.toml)")
    sim.add_argument("--seed", type=int, default=0,
                     help="seed of the simulated operator (and of --hw sim's noise) (default 0)")
    sim.add_argument("--slip", type=float, default=0.05, help="--hw sim: wheel slip fraction (default 0.05)")


@dataclass
class Recording:
    """A teach-in run: poses ``(t [s], x [m], y [m], yaw [rad])`` and, in simulation, the true
    ``(x, y, yaw)`` at the same instants; ``finished``: the teach-in was ended (not timed out)."""

    samples: list[tuple[float, float, float, float]] = field(default_factory=list)
    truth: list[tuple[float, float, float]] = field(default_factory=list)
    finished: bool = False
    faults: list[str] = field(default_factory=list)


def teacher_operator(reference: Path, profile: ForceProfile, seed: int = 0,
                     grip_offset_m: tuple[float, float] = (0.0, 0.0)) -> NominalOperator:
    """A careful simulated teacher following ``reference`` (a ``layers.path.Path``): slow (0.9 of
    the profile's top speed), little wander, small corner cutting; it lets go at the end."""
    from iiwa_comanip.sim.operator import NominalOperator, Subject

    subject = Subject(name="teacher", preferred_speed_m_s=0.9 * profile.max_speed_m_s, wander_fraction=0.05,
                      cut_fraction=0.2, lookahead_base_m=0.15, lookahead_per_d=0.5, caution_m=0.0,
                      start_duration_s=2.0, stop_duration_s=3.0, seed=seed)
    # force per operator newton at the arms' mean: F_e = F/2 (two arms); speed per F_e from the profile
    admittance = 0.5 * profile.max_speed_m_s / profile.max_force_n
    # the lane the teacher imagines is 0.1 m: it keeps close to the route
    return NominalOperator(subject, reference, 0.1, admittance_m_s_per_n=admittance, grip_offset_m=grip_offset_m)


def teach_sim(reference: Path, *, profile: ForceProfile, seed: int = 0, slip: float = 0.05, record_hz: float = 20.0,
              dt: float = 0.005, t_max_s: float = 200.0, loc_rate_hz: float = 20.0,
              loc_latency_s: float = 0.1, loc_sigma_xy_m: float = 0.02,
              loc_sigma_yaw_rad: float = math.radians(1.0)) -> Recording:
    """``--hw sim``: guide the simulated platform along ``reference`` (a ``layers.path.Path``) with
    :func:`teacher_operator`; record the fused pose. No lane: the operator alone keeps the route.

    The layers are composed here as in the controller's TEACHING state (force -> filter ->
    limiter -> IK, eq. 1-11), in lock-step with the plant (drive ramps, ``slip``, localization at
    ``loc_rate_hz`` with ``loc_latency_s`` and Gaussian noise)."""
    import numpy as np

    from iiwa_comanip.kinematics import mecanum
    from iiwa_comanip.layers.filter import MovingAverage
    from iiwa_comanip.layers.force import ForceLayer, ToolParams
    from iiwa_comanip.limiter import MotionLimiter, MotionLimits
    from iiwa_comanip.model import RobotModel
    from iiwa_comanip.runtime.pose import ExternalMeasurement, FusedPose, FusionParams
    from iiwa_comanip.sim.arms import PartParams, SimulatedArms
    from iiwa_comanip.sim.plant import DriveRamp, LocalizationParams, PlatformParams, PlatformPlant

    rng = np.random.default_rng(seed)
    geom = mecanum.MecanumGeometry()
    loc = LocalizationParams(loc_latency_s, loc_sigma_xy_m, loc_sigma_yaw_rad)
    start = reference.poses[0]
    plant = PlatformPlant(PlatformParams.from_geometry(geom), start,
                          ramp=DriveRamp(accel_rad_s2=15.0, decel_rad_s2=25.0, tau_s=0.02),
                          slip=slip, localization=loc, rng=rng)
    tools = {"left": ToolParams(2.0, (0.0, 0.01, 0.08)), "right": ToolParams(2.0, (0.0, -0.01, 0.08))}
    model = RobotModel.from_urdf()
    arms = SimulatedArms(model, tools, PartParams(), torque_noise_nm=0.3, torque_bias_nm=0.1, rng=rng)
    grip = arms.grip_offset_m
    op = teacher_operator(reference, profile, seed, grip_offset_m=(grip[0], grip[1]))
    force = ForceLayer(tools, profile)
    filt = MovingAverage(profile.filter_size)
    limiter = MotionLimiter(dt, MotionLimits.from_profile(profile))
    cov = (loc_sigma_xy_m ** 2, 0.0, loc_sigma_xy_m ** 2, loc_sigma_yaw_rad ** 2)
    fused = FusedPose(geom, FusionParams(max_age_s=0.5), start)
    rec = Recording()
    warmup_s = 2.0
    t = 0.0
    next_loc = 0.0
    next_rec = 0.0
    est = fused.update(0.0, plant.true_wheel_rad_s)
    while t < t_max_s:
        if t >= warmup_s:
            w = op.wrench(t - warmup_s, plant.true_pose, plant.true_twist)
        else:
            w = (0.0, 0.0, 0.0)
        Rs, Ws = {}, {}
        for arm, (q, tau) in arms.sample(w).items():
            e = model.compute(arm, q, tau)
            Rs[arm], Ws[arm] = e.base_R_tcp, e.tcp_wrench
        V_f = filt.update(force.step(Rs, Ws, arms.base_p_tcp).twist)
        cmd = limiter.step(tuple(float(v) for v in V_f))
        wheels, _ = mecanum.saturate(geom, mecanum.ik(geom, *cmd))
        plant.command(np.asarray(wheels))
        plant.step(dt)
        t = plant.time_s
        if t + 1e-9 >= next_loc:
            mx, my, myaw = plant.measured_pose()
            fused.add_measurement(ExternalMeasurement(max(0.0, t - loc_latency_s), mx, my, myaw, cov))
            next_loc += 1.0 / loc_rate_hz
        est = fused.update(t, plant.true_wheel_rad_s)
        rec.faults.extend(est.faults)
        if t >= warmup_s and t + 1e-9 >= next_rec:
            rec.samples.append((t, est.x, est.y, est.yaw))
            rec.truth.append(plant.true_pose)
            next_rec += 1.0 / record_hz
        if op.released and math.hypot(*plant.true_twist[:2]) < 1e-3:
            rec.finished = True
            break
    return rec


class TeachSession:
    """The daemon's ``on_cycle`` and ``stop_when`` for a teach-in (called in the loop thread).

    On the first cycle (the daemon is READY) it asks the controller for TEACHING with ``profile``.
    Every cycle it checks how the teach-in ends: the controller left TEACHING (tablet Cancel, the
    daemon's controlled stop on SIGINT/SIGTERM or its time limit, a fault), ``end_request`` was set
    (Enter in the terminal: then :meth:`Controller.finish_teaching`), or the simulated ``operator``
    let go and the mock platform stands still. Once ended, :meth:`stop_when` is true and the daemon
    brings the platform to a stop. Poses are recorded at ``record_hz`` from the start of the
    teach-in to the end of the run (also while the platform comes to rest), except in FAULT.

    The loop thread only appends to lists and compares numbers here (no I/O); other threads may
    read :attr:`state`, :attr:`t_s`, :attr:`distance_m`, :attr:`speed_m_s` for a progress line.
    """

    def __init__(self, profile: str | None, record_hz: float, *, end_request: threading.Event | None = None,
                 operator: NominalOperator | None = None) -> None:
        if not (math.isfinite(record_hz) and 0.0 < record_hz <= 1000.0):
            from iiwa_comanip.errors import ConfigError

            raise ConfigError("<command line>", "--record-hz", record_hz, "a number in (0, 1000] Hz")
        self.profile = profile
        self.period_s = 1.0 / record_hz
        self.end_request = end_request if end_request is not None else threading.Event()
        self.operator = operator
        self.rec = Recording()
        self.started = False
        self.refused: str | None = None      #: the controller's reason when TEACHING was refused
        self.fault: str | None = None        #: ``CODE: message`` of a fault that ended the teach-in
        self.ended: str | None = None        #: why the teach-in ended (None: still teaching)
        self.state = "STARTING"
        self.t_s = 0.0
        self.distance_m = 0.0
        self.speed_m_s = 0.0
        self._t0 = 0.0
        self._next_t = 0.0

    def on_cycle(self, runtime: Runtime, t: float) -> None:
        from iiwa_comanip.errors import StartRefused
        from iiwa_comanip.runtime.controller import ControllerState

        ctl = runtime.controller
        if not self.started:
            self.started = True
            self._t0 = self._next_t = t
            self.end_request.clear()                  # an Enter pressed while the daemon was starting
            try:
                ctl.start_teaching(self.profile)
            except StartRefused as exc:
                self.refused = exc.reason
                self.ended = f"teaching refused: {exc.reason}"
                return
        if self.refused is not None:
            return
        state = ctl.state
        self.state = state.value
        self.t_s = t - self._t0
        out = runtime.last
        if out is not None:
            self.speed_m_s = math.hypot(out.twist_cmd[0], out.twist_cmd[1])
        if self.ended is None:
            if state is ControllerState.FAULT:
                f = ctl.fault
                self.fault = f"{f.code.value}: {f.message}" if f is not None else "fault"
                self.ended = f"fault {self.fault}"
            elif state is not ControllerState.TEACHING:
                self.ended = ctl.last_reason          # e.g. "cancelled by the operator" (tablet)
            elif self.end_request.is_set():
                ctl.finish_teaching("teach-in ended with Enter")
                self.ended = ctl.last_reason
            elif self.operator is not None and self.operator.released and self._mock_still(runtime):
                ctl.finish_teaching("the simulated operator let go at the end of the route")
                self.ended = ctl.last_reason
            if self.ended is not None:
                self.rec.finished = self.fault is None
        if state is not ControllerState.FAULT and t + 1e-9 >= self._next_t:
            self._next_t += self.period_s
            if self._next_t <= t:                     # after a stall: no burst of samples
                self._next_t = t + self.period_s
            self._record(runtime, t)

    def _record(self, runtime: Runtime, t: float) -> None:
        from iiwa_comanip.sim.mock_hardware import MockWorld

        # the pose the controller used in this cycle
        x, y, yaw = (float(v) for v in runtime.controller.pose)
        if not (math.isfinite(x) and math.isfinite(y)):
            return
        samples = self.rec.samples
        if samples:
            self.distance_m += math.hypot(x - samples[-1][1], y - samples[-1][2])
        samples.append((t - self._t0, x, y, yaw))
        world = runtime.hw.world
        if isinstance(world, MockWorld):
            self.rec.truth.append(world.plant.true_pose)

    @staticmethod
    def _mock_still(runtime: Runtime) -> bool:
        from iiwa_comanip.sim.mock_hardware import MockWorld

        world = runtime.hw.world
        if not isinstance(world, MockWorld):
            return True
        vx, vy, _ = world.plant.true_twist
        return math.hypot(vx, vy) < 1e-3

    def stop_when(self, runtime: Runtime, t: float) -> bool:
        """The daemon's ``stop_when``: true once the teach-in has ended."""
        return self.ended is not None


def watch_enter(stream: TextIO, event: threading.Event) -> threading.Thread:
    """Set ``event`` whenever a line (Enter) arrives on ``stream``, from a daemon thread (the loop
    never reads the terminal). End of file (stdin closed, e.g. under systemd) sets nothing."""
    def read() -> None:
        while True:
            try:
                line = stream.readline()
            except (OSError, ValueError):
                return
            if not line:
                return
            event.set()

    th = threading.Thread(target=read, name="teach-path-enter", daemon=True)
    th.start()
    return th


class ProgressPrinter:
    """A progress line every ``period_s`` from its own thread (terminal output never in the loop)."""

    def __init__(self, session: TeachSession, stream: TextIO = sys.stdout, period_s: float = 2.0) -> None:
        self.session = session
        self.stream = stream
        self.period_s = period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="teach-path-progress", daemon=True)

    def start(self) -> ProgressPrinter:
        self._thread.start()
        return self

    def _run(self) -> None:
        s = self.session
        while not self._stop.wait(self.period_s):
            if not s.started or s.refused is not None:
                continue
            self.stream.write(f"teach-path: {s.state:<9s} {s.t_s:6.1f} s  {len(s.rec.samples):5d} points  "
                              f"{s.distance_m:6.2f} m guided  speed {s.speed_m_s:4.2f} m/s\n")
            self.stream.flush()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)


def teach_daemon(config: Config, hw: str, *, profile: str | None = "positioning", record_hz: float = 20.0,
                 operator: NominalOperator | None = None, end_request: threading.Event | None = None,
                 max_time_s: float | None = None, ui: bool | None = None, realtime: bool | None = None,
                 run_dir: FsPath | None = None, progress: TextIO | None = None) -> tuple[TeachSession, Daemon]:
    """``--hw real|mock``: run the daemon with the controller in TEACHING until the teach-in ends.

    Returns the session (recording, how it ended) and the daemon (``exit_reason``, ``summary``).
    With ``hw="mock"`` the daemon's mock platform starts at the first pose of the first path of
    ``config`` (pass a config whose ``paths`` hold the reference, see :func:`run`)."""
    from iiwa_comanip.runtime.daemon import Daemon, DaemonOptions
    from iiwa_comanip.runtime.hardware import RealHardware
    from iiwa_comanip.runtime.interfaces import HardwareFactory
    from iiwa_comanip.sim.mock_hardware import MockHardware

    session = TeachSession(profile, record_hz, end_request=end_request, operator=operator)
    printer = ProgressPrinter(session, progress).start() if progress is not None else None
    hardware: HardwareFactory = MockHardware(operator) if hw == "mock" else RealHardware()
    options = DaemonOptions(hardware=hardware, ui=ui, ui_optional=hw == "mock", realtime=realtime,
                            max_time_s=max_time_s, run_dir=run_dir, on_cycle=session.on_cycle,
                            stop_when=session.stop_when)
    daemon = Daemon(config, options)
    try:
        daemon.run()
    finally:
        if printer is not None:
            printer.stop()
    return session, daemon


def simplify(samples: list[tuple[float, float, float, float]], tolerance_m: float,
             min_step_m: float) -> tuple[list[tuple[float, float, float]], float]:
    """Thin, simplify (Douglas-Peucker) and give headings; returns (poses, largest distance [m] of a
    recorded point from the polyline)."""
    from iiwa_comanip.errors import PathError
    from iiwa_comanip.pathsimplify import douglas_peucker, drop_close_points, hausdorff_m, poses_from_polyline

    xy = [(s[1], s[2]) for s in samples if math.isfinite(s[1]) and math.isfinite(s[2])]
    if len(xy) < 2:
        raise PathError(f"recording has {len(xy)} valid points; guide the robot along the route first")
    thin = [xy[k] for k in drop_close_points(xy, min_step_m)]
    if len(thin) < 2:
        raise PathError(f"the robot moved less than {min_step_m} m: nothing to record")
    kept = [thin[k] for k in douglas_peucker(thin, tolerance_m)]
    return poses_from_polyline(kept), hausdorff_m(thin, kept)


def show(poses: list[tuple[float, float, float]], max_dev_m: float, n_samples: int) -> str:
    """The text shown to the integrator: vertices, turn angles, length."""
    lines = [f"{n_samples} recorded points -> {len(poses)} poses; recording within {max_dev_m:.3f} m of the polyline",
             "  #        x [m]     y [m]   yaw [deg]   turn [deg]"]
    length = 0.0
    for k, (x, y, yaw) in enumerate(poses):
        turn = math.degrees(math.remainder(yaw - poses[k - 1][2], 2 * math.pi)) if k else 0.0
        if k:
            length += math.hypot(x - poses[k - 1][0], y - poses[k - 1][1])
        lines.append(f"{k:3d}  {x:10.3f}{y:10.3f}{math.degrees(yaw):12.1f}{turn:13.1f}")
    start_end_m = math.hypot(poses[-1][0] - poses[0][0], poses[-1][1] - poses[0][1])
    lines.append(f"length {length:.2f} m, start-end {start_end_m:.2f} m")
    return "\n".join(lines)


def pose_source_warning(config: Config) -> str | None:
    """What to tell the integrator about the recorded pose of ``config``'s ``[pose] source``."""
    if config.pose.source == "odometry":
        return (f"[pose] source = \"odometry\" in {config.file}: the recording is wheel odometry and drifts "
                "with wheel slip; set source = \"fused\" with a localization stream (hw/pose_stream.md) for a "
                "path in the map frame")
    return None


def _mock_config(config: Config, name: str, reference: Path) -> Config:
    """``config`` with ``reference`` as its only path: the daemon's mock platform starts at its first pose."""
    import dataclasses
    import types

    return dataclasses.replace(config, paths=dataclasses.replace(
        config.paths, paths=types.MappingProxyType({name: reference})))


def run(args: argparse.Namespace) -> int:
    from iiwa_comanip.errors import ConfigError, TeachInError
    from iiwa_comanip.layers.path import Path
    from iiwa_comanip.pathfile import PathFile, load_path, save_path
    from iiwa_comanip.resources import config_dir
    from iiwa_comanip.runtime.config import load_config

    out = FsPath(args.out)
    if out.exists() and not args.force:
        raise ConfigError(str(out), "--out", str(out), "a file that does not exist yet (or pass --force)")
    if not out.parent.is_dir():
        raise ConfigError(str(out), "--out", str(out), "a file in an existing directory")
    if not (0.0 < args.tolerance < 1.0):
        raise ConfigError("<command line>", "--tolerance", args.tolerance, "a number in (0, 1) m, well under d")
    if not (math.isfinite(args.record_hz) and 0.0 < args.record_hz <= 1000.0):
        raise ConfigError("<command line>", "--record-hz", args.record_hz, "a number in (0, 1000] Hz")
    max_time = args.max_time if args.max_time is not None else DEFAULT_MAX_TIME_S[args.hw]
    if max_time is not None and not (math.isfinite(max_time) and max_time > 0):
        raise ConfigError("<command line>", "--max-time", max_time, "a finite number > 0 [s]")
    config = load_config(args.config)
    profiles = config.profiles.profiles
    if args.profile not in profiles:
        raise ConfigError(str(config.profiles.file), "--profile", args.profile, f"one of {', '.join(sorted(profiles))}")
    profile = profiles[args.profile]
    ref: PathFile | None = None
    if args.hw != "real":
        ref_file = args.reference or (config_dir() / "paths" / "paper_route.toml")
        ref = load_path(ref_file)
        print(f"teach-path: simulated operator guiding along the hidden route {ref_file} ({args.profile} profile)")
    if args.hw == "sim":
        if ref is None or max_time is None:         # both set for --hw sim above
            raise AssertionError("teach-path --hw sim: reference and time limit")
        rec = teach_sim(ref.path, profile=profile, seed=args.seed, slip=args.slip, record_hz=args.record_hz,
                        t_max_s=max_time)
        if not rec.finished:
            print(f"teach-path: warning: the operator had not finished after {max_time:g} s")
    else:
        warning = pose_source_warning(config)
        if warning:
            print(f"teach-path: warning: {warning}")
        enter = threading.Event()
        operator = None
        if args.hw == "mock" and ref is not None:
            operator = teacher_operator(ref.path, profile, args.seed)
            config = _mock_config(config, ref.name, ref.path)
        ends = []
        if args.hw == "real" or sys.stdin.isatty():
            watch_enter(sys.stdin, enter)
            ends.append("Enter here")
        ends.append("Ctrl-C")
        if not args.no_ui:
            ends.append("Cancel on the tablet")
        how = ("the simulated operator guides the mock robot" if args.hw == "mock" else
               "guide the robot along the route")
        print(f"teach-path: {how} ({args.profile} profile, no lane); the teach-in ends "
              + ("when the simulated operator lets go, or " if args.hw == "mock" else "")
              + "with " + (f"{', '.join(ends[:-1])} or {ends[-1]}" if len(ends) > 1 else ends[0])
              + (f", at the latest after {max_time:g} s" if max_time is not None else ""))
        root = logging.getLogger()
        old_level = root.level
        if args.hw == "mock" and not getattr(args, "verbose", 0):
            root.setLevel(logging.WARNING)              # the progress lines are the output
        try:
            session, daemon = teach_daemon(config, args.hw, profile=args.profile, record_hz=args.record_hz,
                                           operator=operator, end_request=enter, max_time_s=max_time,
                                           ui=False if args.no_ui else None,
                                           realtime=False if args.hw == "mock" or args.no_realtime else None,
                                           run_dir=args.run_dir, progress=sys.stdout)
        finally:
            root.setLevel(old_level)
        rec = session.rec
        if session.refused is not None:
            raise TeachInError(f"the controller refused teaching: {session.refused}")
        if session.fault is not None:
            raise TeachInError(f"the teach-in ended in a fault ({session.fault})", len(rec.samples))
        ended = session.ended or f"the daemon stopped ({daemon.exit_reason or 'error'})"
        print(f"teach-path: teach-in ended: {ended}; {session.distance_m:.2f} m guided in {session.t_s:.1f} s")
    if rec.faults:
        print(f"teach-path: warning: {len(rec.faults)} pose faults, first: {rec.faults[0]}")
    poses, max_dev = simplify(rec.samples, args.tolerance, args.min_step)
    print(show(poses, max_dev, len(rec.samples)))
    name = args.name or out.stem
    save_path(out, name, Path.from_poses(poses),
              args.description or f"taught with teach-path --hw {args.hw} (tolerance {args.tolerance} m)")
    load_path(out, config.paths.max_poses)   # what we wrote must load, here and by the daemon
    print(f"teach-path: wrote {out}")
    return 0

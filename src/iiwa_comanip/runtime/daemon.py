"""The daemon: config + devices + controller + fixed-rate loop + UI + recorder + systemd.

:class:`Runtime` is one cycle's I/O around :meth:`Controller.step` (gather inputs from the
devices, step, send outputs); the daemon calls it from a :class:`~iiwa_comanip.runtime.loop.RateLoop`,
the simulator calls it in lock-step with simulated time. :class:`Daemon` is ``iiwa-comanip run``;
its devices come from the :class:`~iiwa_comanip.runtime.interfaces.HardwareFactory` the command
chose (``DaemonOptions.hardware``: real or mock). :meth:`Daemon.run` runs these phases in order:

1. ``_open``: model and controller (on the config as the factory adapts it: ``--hw mock`` relaxes the
   timing), the devices opened, the mock world started, arm samples awaited;
2. ``_start_ui``: the operator interface's server process; ``_start_recorder``: the recorder;
3. ``_start_runtime``: the pose source (warmed up on the localization stream) and the :class:`Runtime`;
4. ``_setup_realtime``; ``_enable_drives``: boot and enable the drives (blocking), ``READY=1``;
5. ``_loop``, until SIGTERM/SIGINT/SIGHUP, ``max_time_s`` or ``stop_when``: then a controlled stop
   (cancel, ramp to zero); ``_teardown``: ``STOPPING=1``, the drives disabled and the devices closed
   first (once the loop stops feeding them, the drives' RPDO timeout runs), then the loop statistics
   thread, the UI and the recorder's summary; exit 0.

Before ``_open`` the daemon takes the instance lock of its CAN channel (:mod:`~iiwa_comanip.runtime.instance`):
a second daemon on the same channel is refused, naming the first one's pid.

Every exit path stops the platform: a fault latches a quick stop; an exception in a cycle is
caught, logged and latched as an ``INTERNAL`` fault; leaving the loop disables the drives; and
if this process dies, the drives stop by themselves (heartbeat consumer and RPDO timeouts).
"""

from __future__ import annotations

import logging
import logging.handlers
import math
import queue
import signal
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any
from collections.abc import Callable

# RateLoop.stats() (np.percentile -> np.unique) imports numpy.ma on its first call, which _loop makes on
# tick 0 with the drives already enabled: ~10 ms here, 1.2 s in the HIL VM (> the drives' RPDO timeout).
import numpy.ma  # noqa: E402,F401  (imported at start-up instead)

from iiwa_comanip.errors import HardwareError, StartRefused, UiError
from iiwa_comanip.hw.drives import FaultCode as DriveFaultCode
from iiwa_comanip.hw.fri_link import FriLink
from iiwa_comanip.layers.feedback import FeedbackEvent
from iiwa_comanip.runtime.controller import Controller, ControllerState, CycleInputs, CycleOutputs
from iiwa_comanip.runtime.interfaces import Hardware, HardwareFactory
from iiwa_comanip.runtime.recovery import ResetSequence
from iiwa_comanip.runtime.metrics import FaultCounts, LatenessHistogram
from iiwa_comanip.runtime.supervisor import FaultCode

if TYPE_CHECKING:
    from iiwa_comanip.runtime.config import Config
    from iiwa_comanip.runtime.instance import InstanceLock
    from iiwa_comanip.runtime.loop import LoopMonitor, LoopStats, RateLoop, Tick
    from iiwa_comanip.runtime.mcap_recorder import McapRecorder
    from iiwa_comanip.runtime.notify import Notifier, WatchdogPinger
    from iiwa_comanip.runtime.pose import Pose, PoseSource
    from iiwa_comanip.runtime.recorder import Recorder, Summary, TraceRow
    from iiwa_comanip.ui.bridge import UiBridge

log = logging.getLogger(__name__)

#: how the browser names the cue events
CUE_KIND = {FeedbackEvent.START: "start", FeedbackEvent.DESTINATION_REACHED: "arrived",
            FeedbackEvent.CANCELLED: "cancelled", FeedbackEvent.FAULT: "fault",
            FeedbackEvent.TURN_THE_PART: "turn"}
_CAN_CODES = {DriveFaultCode.CAN_SEND, DriveFaultCode.BUS_ERROR}
_STILL = (0.0, 0.0, 0.0, 0.0)
#: exit code of a run that stopped normally but whose record (trace, summary or MCAP) could not be written
EXIT_RECORD_FAILED = 3
_INPUT_FAULTS = {FaultCode.ARM_STALE, FaultCode.ARM_MALFORMED, FaultCode.DRIVE_FAULT, FaultCode.CAN_ERROR,
                 FaultCode.LOOP_OVERRUN, FaultCode.INTERNAL}


@dataclass
class LoopInfo:
    """What the runtime reports about the loop into the status (filled by the daemon)."""

    rate_hz: float = 0.0
    p50_us: float = 0.0
    p99_us: float = 0.0
    max_us: float = 0.0
    overruns: int = 0
    skipped: int = 0

    def as_dict(self) -> dict[str, float | int]:
        return {"rate_hz": self.rate_hz, "p50_us": self.p50_us, "p99_us": self.p99_us, "max_us": self.max_us,
                "overruns": self.overruns, "skipped": self.skipped}

    @classmethod
    def from_stats(cls, s: LoopStats) -> LoopInfo:
        return cls(rate_hz=s.rate_hz, p50_us=s.lateness_p50_us, p99_us=s.lateness_p99_us,
                   max_us=s.lateness_max_us, overruns=s.overruns, skipped=s.skipped)


class Runtime:
    """One cycle of I/O around the controller; the same for the daemon and the simulator."""

    def __init__(self, config: Config, controller: Controller, hw: Hardware, pose_source: PoseSource, *,
                 recorder: Recorder | None = None, ui: UiBridge | None = None, watchdog: WatchdogPinger | None = None,
                 notifier: Notifier | None = None, mcap: McapRecorder | None = None) -> None:
        self.config = config
        self.controller = controller
        self.hw = hw
        self.pose_source = pose_source
        self.recorder = recorder
        self.ui = ui
        self.watchdog = watchdog
        self.notifier = notifier
        self.arms = controller.arms
        self.loop_info = LoopInfo(rate_hz=config.loop.rate_hz)
        self.overrun_streak = 0
        self.events: deque[dict[str, Any]] = deque(maxlen=8)
        self._event_seq = 0
        self._malformed_seen = 0
        self._quick_stopped = False
        self._t0: float | None = None
        self._last_result: dict[str, Any] | None = None
        self._reset: ResetSequence | None = None       #: an operator Reset in progress (runtime.recovery)
        self._t_s = 0.0                                 #: loop time of the current cycle [s]
        self._status_period_s = 1.0
        self._next_status_t = 0.0
        self.healthy = False
        self.cycles = 0
        self.exceptions = 0
        self.last: CycleOutputs | None = None
        #: the full-rate record (capture each cycle) and what /metrics exports (see runtime.metrics)
        self.mcap = mcap
        self.pose_receiver = hw.pose_receiver if hw.pose_receiver is not None else getattr(pose_source, "receiver",
                                                                                           None)
        self.lateness = LatenessHistogram()
        self.fault_counts = FaultCounts()
        self._drive_fb: Any = None

    # ------------------------------------------------------------------ commands
    def apply_command(self, kind: str, args: dict[str, Any], cmd_id: int = 0) -> None:
        ctl = self.controller
        was_fault = ctl.state is ControllerState.FAULT
        if kind == "start":
            try:
                ctl.start(str(args.get("path")), str(args.get("route", "forward")), args.get("profile"),
                          float(args.get("lane_half_width_m", self.config.paths.lane_half_width_m)),
                          heading_band_deg=(None if args.get("heading_band_deg") is None
                                            else float(args["heading_band_deg"])))
            except StartRefused:
                pass                                     # the reason is in last_command_result
        elif kind == "cancel":
            if self._reset is not None:
                self._last_result = self._reset.abort("cancelled by the operator")
                self._reset = None
            ctl.cancel()
        elif kind == "reset":
            if was_fault:
                # drives' fault reset, wait for no objection, re-enable, then the controller (runtime.recovery)
                self._reset = ResetSequence(self.hw.drives, ctl, self._t_s, cmd_id=cmd_id)
                self._last_result = {"id": cmd_id, "kind": "reset", "accepted": True,
                                     "reason": "reset in progress: fault reset sent to the drives"}
                return
            ctl.reset()
        elif kind == "profile":
            ctl.set_profile(str(args.get("profile")))
        else:
            log.warning("unknown command %r ignored", kind)
            return
        res = dict(ctl.last_command_result or {"kind": kind, "accepted": True, "reason": ""})
        res["id"] = cmd_id
        self._last_result = res

    def _step_reset(self, t_s: float, drives_enabled: bool) -> None:
        """One cycle of an operator Reset in progress (after ``Controller.step``)."""
        assert self._reset is not None
        res = self._reset.step(t_s, drives_enabled)
        if res is not None:
            self._reset = None
            self._last_result = res
            if self.controller.state is ControllerState.IDLE:
                self._quick_stopped = False

    def input_stats(self) -> dict[str, dict[str, int]]:
        """Every input's reject counters by name (``Hardware.inputs``, and the pose source's own)."""
        out = {name: stats.as_dict() for name, stats in getattr(self.hw, "inputs", {}).items()}
        as_dict = getattr(self.pose_source, "as_dict", None)
        if as_dict is not None:
            out["pose_source"] = as_dict()
        return out

    # ------------------------------------------------------------------ the cycle
    def cycle(self, t_s: float) -> CycleOutputs:
        """Gather inputs, step the controller, send outputs. Never raises."""
        try:
            return self._cycle(t_s)
        except Exception as exc:  # noqa: BLE001 - the loop must survive and stop the platform
            self.exceptions += 1
            log.exception("exception in the control cycle; latching a fault and stopping")
            self.controller.latch(FaultCode.INTERNAL, f"{type(exc).__name__}: {exc}", t_s)
            if self._reset is not None:
                self._last_result = self._reset.abort(f"exception in the control cycle: {exc}")
                self._reset = None
            self._stop_drives()
            raise_out = self.last
            return raise_out if raise_out is not None else self.controller.step(
                CycleInputs(t_s=t_s, arm_samples={}, arm_ages_s={}, pose=(math.nan,) * 3))

    def _stop_drives(self) -> None:
        try:
            self.hw.drives.quick_stop()
            self._quick_stopped = True
        except Exception as exc:  # noqa: BLE001
            log.error("quick stop failed: %s", exc)

    def _cycle(self, t_s: float) -> CycleOutputs:
        hw = self.hw
        ctl = self.controller
        self._t_s = t_s
        if self.ui is not None:
            for cmd in self.ui.poll_commands():
                self.apply_command(cmd.kind, cmd.args, cmd.id)

        link = hw.arm_link
        link.poll(t_s)
        malformed = link.stats.malformed
        new_malformed = malformed - self._malformed_seen
        self._malformed_seen = malformed
        fri = link.session_status() if isinstance(link, FriLink) else None
        if fri is not None:
            new_malformed = 0       # FRI: single malformed datagrams are counted; a streak is FRI_MALFORMED
        samples = {a: link.latest(a) for a in self.arms}
        ages = {a: (link.age_s(a, t_s) if samples[a] is not None else None) for a in self.arms}

        fb = hw.drives.read()
        drive_faults: list[str] = []
        can_errors: list[str] = []
        for f in fb.faults:
            text = f"{f.wheel or 'bus'} (node {f.node_id}): {f.reason}"
            (can_errors if f.node_id == 0 or f.code in _CAN_CODES else drive_faults).append(text)
        est = self.pose_source.update(t_s, fb.wheel_rad_s)
        pose = est.pose

        out = ctl.step(CycleInputs(t_s=t_s, arm_samples=samples, arm_ages_s=ages, pose=pose,
                                   malformed_packets=new_malformed, drive_faults=drive_faults,
                                   can_errors=can_errors, overrun_streak=self.overrun_streak,
                                   pose_faults=est.faults, fri=fri))
        self.fault_counts.update(ctl.fault)
        self._drive_fb = fb
        if self.mcap is not None:
            rx = self.pose_receiver
            self.mcap.capture(t_s, samples, fb, est, rx.latest() if rx is not None and rx.new else None, out,
                              ctl.fault, ctl.mission)
        if out.quick_stop and not self._quick_stopped:
            self._stop_drives()
        resetting = self._reset is not None
        if resetting:
            self._step_reset(t_s, fb.enabled)
        hw.drives.send(_STILL if resetting else out.wheel_rad_s)
        hw.leds.set(out.leds)
        for ev in out.events:
            hw.audio.play(ev)
            self._event_seq += 1
            self.events.append({"seq": self._event_seq, "kind": CUE_KIND[ev], "stamp": t_s})

        fault = ctl.fault
        self.healthy = (all(a is not None and a <= link.max_age_s for a in ages.values())
                        and not drive_faults and not can_errors
                        and not (fault is not None and fault.code in _INPUT_FAULTS))
        if self.watchdog is not None:
            self.watchdog.update(t_s, self.healthy)
        if self._t0 is None:
            self._t0 = t_s
        if self.recorder is not None and self.recorder.due(t_s - self._t0):
            self.recorder.offer(t_s - self._t0, self.trace_row(t_s - self._t0, pose, out))
        if self.ui is not None and self.ui.wants_status():
            self.ui.publish(self.status(t_s))
        if self.notifier is not None and t_s >= self._next_status_t:
            self._next_status_t = t_s + self._status_period_s
            self.notifier.status(self.status_line())
        self.cycles += 1
        self.last = out
        return out

    def set_loop_stats(self, stats: LoopStats) -> None:
        """The loop's figures for the status (a :class:`~iiwa_comanip.runtime.loop.LoopMonitor` calls this
        from its thread every second: one reference swapped, never a half-updated record)."""
        self.loop_info = LoopInfo.from_stats(stats)

    def loop_cycle(self, tick: Tick, loop: RateLoop) -> CycleOutputs:
        """One iteration of a :class:`~iiwa_comanip.runtime.loop.RateLoop` (the daemon's and the bench's):
        the overrun streak for the supervisor, the mock world's tick, then :meth:`cycle` at the time
        read after that tick (the arm link compares receive times with the senders' stamps: a receive
        time before the send would poison its staleness check). The loop's statistics are not computed
        here: the daemon's :class:`~iiwa_comanip.runtime.loop.LoopMonitor` refreshes them off this thread."""
        self.overrun_streak = loop.overrun_streak
        self.lateness.observe(tick.lateness_s)
        world = self.hw.world
        if world is not None:
            world.tick(tick.dt_s)
        return self.cycle(time.monotonic())

    # ------------------------------------------------------------------ reporting
    def trace_row(self, t_s: float, pose: Pose, out: CycleOutputs) -> TraceRow:
        from iiwa_comanip.runtime.recorder import TraceRow

        forces = tuple(out.forces_n.get(a, (math.nan,) * 3) for a in self.arms)
        return TraceRow(t_s, (pose[0], pose[1], pose[2]), 100.0 * out.progress, out.deviation_m, out.V, out.V_f,
                        out.V_p, forces, out.state.value)

    def status(self, t_s: float) -> dict[str, Any]:
        st = self.controller.status()
        st["loop"] = self.loop_info.as_dict()
        st["events"] = list(self.events)
        st["last_command_result"] = self._last_result
        st["stamp"] = t_s
        record = self.record_status()
        st["healthy"] = self.healthy and record["ok"]
        st["recorder"] = record
        fb = self._drive_fb
        st["drives"] = ({"states": [s.name for s in fb.states], "enabled": bool(fb.enabled)} if fb is not None
                        else None)
        st["metrics"] = {"lateness": self.lateness.as_dict(), "faults_by_code": dict(self.fault_counts.by_code)}
        st["inputs"] = self.input_stats()
        link = self.hw.arm_link
        if isinstance(link, FriLink):
            st["fri"] = {arm: s.as_dict() for arm, s in link.session_status().items()}
        return st

    def record_status(self) -> dict[str, Any]:
        """``{"ok", "error", "run_dir", "dropped"}`` of the run's record (trace, summary, MCAP)."""
        rec, mcap = self.recorder, self.mcap
        error = (rec.error if rec is not None else None) or (mcap.stats.error if mcap is not None else None)
        return {"ok": error is None, "error": error,
                "run_dir": str(rec.run_dir) if rec is not None else (str(mcap.run_dir) if mcap is not None else None),
                "dropped": (rec.dropped if rec is not None else 0) + (mcap.stats.dropped if mcap is not None else 0)}

    def status_line(self) -> str:
        ctl = self.controller
        out = self.last
        text = f"{ctl.state.value}"
        if ctl.mission is not None and out is not None:
            text += (f" {ctl.mission.path_name} {ctl.mission.route} {100 * out.progress:5.1f}% "
                     f"dev {out.deviation_m:.3f} m")
        if ctl.fault is not None:
            text += f" fault {ctl.fault.code.value}: {ctl.fault.message}"
        return text


class _StopRequest:
    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: int | None = None

    def __call__(self, signum: int, frame: Any) -> None:
        if self.signal is None:
            self.signal = signum
        self.event.set()


def _nonblocking_logging() -> logging.handlers.QueueListener | None:
    """Route log records through a queue so the loop never waits on stderr or the journal."""
    root = logging.getLogger()
    handlers = [h for h in root.handlers if not isinstance(h, logging.handlers.QueueHandler)]
    if not handlers:
        return None
    q: queue.SimpleQueue[logging.LogRecord] = queue.SimpleQueue()
    listener = logging.handlers.QueueListener(q, *handlers, respect_handler_level=True)
    for h in handlers:
        root.removeHandler(h)
    root.addHandler(logging.handlers.QueueHandler(q))
    listener.start()
    return listener


#: each gives the controlled stop (SIGHUP: the terminal or the SSH session of a foreground daemon closed)
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


def _install_signal_handlers(stop: _StopRequest) -> dict[int, Any]:
    """:data:`STOP_SIGNALS` set ``stop`` (only from the main thread; elsewhere nothing is installed)."""
    old: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in STOP_SIGNALS:
            old[sig] = signal.signal(sig, stop)
    return old


def _restore_signal_handlers(old: dict[int, Any]) -> None:
    for sig, handler in old.items():
        signal.signal(sig, handler)


@dataclass
class DaemonOptions:
    #: the devices: ``runtime.hardware.RealHardware()`` (``--hw real``) or ``sim.mock_hardware.MockHardware(operator)``
    hardware: HardwareFactory
    ui_bind: str | None = None
    ui: bool | None = None                 #: None: as configured
    realtime: bool | None = None           #: None: as configured
    max_time_s: float | None = None        #: stop by itself after this long (tests, demo)
    arm_wait_s: float = 5.0
    run_dir: Path | None = None
    on_cycle: Callable[[Runtime, float], None] | None = None   #: called after each cycle (demo status line, --inject)
    auto_start: dict[str, Any] | None = None   #: a Start command issued once READY (demo)
    stop_when: Callable[[Runtime, float], bool] | None = None  #: controlled stop once this is true (demo)
    ui_optional: bool = False              #: a UI that cannot start is a warning, not an error (demo)
    mcap: str | None = None                #: None: ``recorder.mcap``; else off | fault | always
    foxglove: str | None = None            #: HOST:PORT of the live Foxglove WebSocket view (None: off)


class Daemon:
    """``iiwa-comanip run``: see the module docstring.

    :meth:`run` is the start-up phases in their order, the loop, and the teardown; each phase keeps
    what it opened on ``self`` (``hw``, ``ui``, ``recorder``) so that :meth:`_teardown` closes exactly
    what was opened, whichever phase failed.
    """

    def __init__(self, config: Config, options: DaemonOptions) -> None:
        self.config = config
        self.options = options
        self.runtime: Runtime | None = None
        self.summary: Summary | None = None
        self.exit_reason = ""
        self.hw: Hardware | None = None
        self.ui: UiBridge | None = None
        self.recorder: Recorder | None = None
        self.mcap: McapRecorder | None = None
        self.exit_code = 0
        self.notifier: Notifier | None = None     #: created by :meth:`run`
        self.monitor: LoopMonitor | None = None   #: the loop statistics' thread, started by :meth:`_loop`
        self.lock: InstanceLock | None = None     #: this CAN channel's instance lock, held by :meth:`run`

    def run(self) -> int:
        """Start up, run the loop until a stop is asked, stop the platform; 0 after a controlled stop.

        Everything slow happens before the drives are enabled: once enabled they expect an RPDO
        every cycle and stop themselves (RPDO timeout) if the loop does not start at once.
        """
        from iiwa_comanip.runtime.notify import Notifier

        cfg = self.config = self.options.hardware.configure(self.config)
        lock = self.lock = self._instance_lock(cfg).acquire()
        stop = _StopRequest()
        old_handlers = _install_signal_handlers(stop)
        self.notifier = Notifier()
        listener = _nonblocking_logging()
        try:
            self.notifier.status("starting")
            controller, hw = self._open(cfg)
            self._start_ui(cfg, controller)
            self._start_recorder(cfg, controller)
            runtime = self._start_runtime(cfg, controller, hw)
            self._setup_realtime(cfg)
            loop = self._enable_drives(cfg, runtime)
            self._loop(runtime, loop, stop)
        finally:
            try:
                self._teardown()                  # a second signal meanwhile changes nothing
            finally:
                _restore_signal_handlers(old_handlers)
                lock.release()
                if listener is not None:
                    listener.stop()
        return self.exit_code

    def _instance_lock(self, cfg: Config) -> InstanceLock:
        """The lock of the CAN channel these devices drive (``--hw mock``: its virtual channel)."""
        from iiwa_comanip.runtime.instance import InstanceLock

        if self.options.hardware.mode == "real":
            return InstanceLock(cfg.can.interface, cfg.can.channel)
        return InstanceLock("virtual", cfg.can.channel)

    @property
    def _notify(self) -> Notifier:
        if self.notifier is None:
            raise RuntimeError("Daemon: the notifier is created by run()")
        return self.notifier

    # ------------------------------------------------------------------ start-up phases, in order
    def _open(self, cfg: Config) -> tuple[Controller, Hardware]:
        """Model and controller, the devices (drives opened, not started), the mock world, arm samples."""
        from iiwa_comanip.runtime.controller import build_controller
        from iiwa_comanip.runtime.hardware import wait_for_arm_samples

        opt = self.options
        controller = build_controller(cfg)
        hw = self.hw = opt.hardware.open(cfg, controller)
        if hw.world is not None:
            hw.world.start()
        self._notify.status("waiting for arm samples")
        if not wait_for_arm_samples(hw.arm_link, controller.arms, opt.arm_wait_s):
            link = hw.arm_link
            where = (f"{link.describe()}; counters {link.stats.as_dict()}" if isinstance(link, FriLink)
                     else f"UDP {cfg.arm_link.bind_host}:{link.port}")
            raise HardwareError(f"no arm samples from {', '.join(controller.arms)} on {where} "
                                f"within {opt.arm_wait_s:g} s")
        return controller, hw

    def _start_ui(self, cfg: Config, controller: Controller) -> None:
        """The operator interface's server process (blocks until it listens), if enabled."""
        opt = self.options
        if not (cfg.ui.enabled if opt.ui is None else opt.ui):
            return
        from iiwa_comanip.ui.bridge import UiBridge, UiCatalog, UiConfig, apply_overrides

        ui_cfg = apply_overrides(UiConfig(token=cfg.ui.token, bind_host=cfg.ui.bind_host, port=cfg.ui.port,
                                          projector_rotation_deg=cfg.ui.projector_rotation_deg,
                                          projector_flip=cfg.ui.projector_flip,
                                          link_timeout_s=cfg.ui.link_timeout_s), opt.ui_bind)
        ui = self.ui = UiBridge()
        try:
            # returns as soon as the server listens (~1 s); the bound is for a slow machine or test rig
            ui.start(ui_cfg, sorted(controller.paths), sorted(controller.profiles),
                     catalog=UiCatalog.from_config(cfg, controller.paths), ready_timeout_s=cfg.ui.start_timeout_s)
            log.info("operator interface: %s/ (projector: %s/projector.html)", ui.url, ui.url)
        except UiError as exc:
            if not opt.ui_optional:
                raise
            log.warning("the operator interface could not start (%s); continuing without it", exc)
            self.ui = None

    def _start_recorder(self, cfg: Config, controller: Controller) -> None:
        """The trace recorder (its writer thread), if enabled."""
        from iiwa_comanip.runtime.recorder import Recorder, default_runs_dir, make_run_dir

        rc = cfg.recorder
        mode = self.options.mcap or rc.mcap
        live = None
        if self.options.foxglove is not None:
            from iiwa_comanip.runtime.mcap_recorder import parse_live_bind

            try:
                live = parse_live_bind(self.options.foxglove)
            except ValueError as exc:
                raise HardwareError(f"--foxglove: {exc}") from None
        if rc.enabled or mode != "off" or live is not None:
            run_dir = self.options.run_dir or make_run_dir(rc.directory or default_runs_dir(), "run")
            if rc.enabled:
                self.recorder = Recorder(run_dir, rate_hz=rc.rate_hz, arms=controller.arms,
                                         flush_interval_s=rc.flush_interval_s,
                                         summary_interval_s=rc.summary_interval_s, fallback_dir=rc.fallback_directory)
            if mode != "off" or live is not None:
                from iiwa_comanip.runtime.mcap_recorder import open_mcap_recorder

                try:
                    self.mcap = open_mcap_recorder(cfg, run_dir, controller.arms, mode=mode, live=live)
                except RuntimeError as exc:          # foxglove: the server cannot bind
                    raise HardwareError(f"live Foxglove view on {self.options.foxglove}: {exc}") from None
            log.info("recording to %s (MCAP: %s)", run_dir, mode)

    def _start_runtime(self, cfg: Config, controller: Controller, hw: Hardware) -> Runtime:
        """The pose source (warmed up on the localization stream) and the cycle's :class:`Runtime`."""
        from iiwa_comanip.runtime.hardware import initial_pose
        from iiwa_comanip.runtime.notify import WatchdogPinger
        from iiwa_comanip.runtime.pose import make_pose_source

        pinger = WatchdogPinger(self._notify)
        pose0 = hw.world.start_pose if hw.world is not None else initial_pose(cfg)
        pose_source = make_pose_source(cfg.pose, controller.params.geometry, hw.pose_receiver)
        pose_source.reset(pose0)
        if hw.pose_receiver is not None:
            self._notify.status("waiting for the localization stream")
            self._warm_up_pose(pose_source, hw, cfg.loop.rate_hz)
        runtime = Runtime(cfg, controller, hw, pose_source, recorder=self.recorder, ui=self.ui, watchdog=pinger,
                          notifier=self._notify, mcap=self.mcap)
        self.runtime = runtime
        return runtime

    def _setup_realtime(self, cfg: Config) -> None:
        """SCHED_FIFO, affinity, mlockall, ... for this (the loop's) thread, if enabled."""
        from iiwa_comanip.runtime.rt import setup_realtime

        rt = cfg.loop.realtime
        if rt.enabled if self.options.realtime is None else self.options.realtime:
            report = setup_realtime(priority=rt.priority, cpus=tuple(rt.cpus) or None,
                                    lock_memory=rt.lock_memory, timer_slack_ns=rt.timer_slack_ns,
                                    freeze_gc=rt.freeze_gc)
            log.info("real-time setup: %s", report.as_dict())

    def _enable_drives(self, cfg: Config, runtime: Runtime) -> RateLoop:
        """The loop's schedule, the drives booted and enabled (last), ``READY=1``, the demo's Start."""
        from iiwa_comanip.runtime.loop import RateLoop

        loop = RateLoop(cfg.loop.rate_hz, busy_wait_s=cfg.loop.busy_wait_us * 1e-6)
        self._notify.status("enabling the wheel drives")
        runtime.hw.drives.start()
        self._notify.ready(f"ready: {runtime.status_line()}")
        log.info("ready: drives enabled, arm samples arriving, loop at %g Hz", cfg.loop.rate_hz)
        if self.options.auto_start:
            runtime.apply_command("start", self.options.auto_start)
        return loop

    # ------------------------------------------------------------------ teardown
    def _teardown(self) -> None:
        """``STOPPING=1``; the devices closed, drives disabled first; then the loop statistics' thread,
        the UI (up to seconds with a browser connected) and the recorder's summary.

        The drives come first: from the loop's last cycle on nobody sends them RPDOs, and a drive left
        enabled that long stops by its RPDO timeout with an EMCY (a fault on a normal stop)."""
        self._notify.stopping(f"stopping: {self.exit_reason}")
        if self.hw is not None:
            self.hw.close()
        if self.monitor is not None:
            self.monitor.stop()
        if self.ui is not None:
            self.ui.stop()
        self._close_record()
        log.info("stopped: %s", self.exit_reason or "error")

    def _close_record(self) -> None:
        """The MCAP record closed, then the summary (with the MCAP's figures); a record that could not be
        written is logged as an error and makes :meth:`run` return :data:`EXIT_RECORD_FAILED`."""
        extra: dict[str, Any] = {}
        if self.runtime is not None:
            ctl = self.runtime.controller
            extra = {"completed": ctl.state is ControllerState.ARRIVED, "state": ctl.state.value,
                     "faults": [ctl.fault.as_dict()] if ctl.fault else [],
                     "fault_counts": dict(self.runtime.fault_counts.by_code),
                     "arm_residual": ctl.rest_residual.summary(),
                     "inputs": self.runtime.input_stats(),
                     "final_distance_m": ctl.final_distance_m()}  # to the route's last pose; None: no run
        errors: list[str] = []
        if self.mcap is not None:
            stats = self.mcap.close()
            extra["mcap"] = stats.as_dict()
            if stats.error is not None:
                errors.append(stats.error)
                if self.recorder is not None:
                    self.recorder.note_error(stats.error)
        if self.recorder is not None:
            self.summary = self.recorder.close(**extra)
            errors = list(self.summary.errors) or errors
        if errors:
            self.exit_code = EXIT_RECORD_FAILED
            log.error("the run's record is incomplete: %s", "; ".join(errors))

    @staticmethod
    def _warm_up_pose(pose_source: PoseSource, hw: Hardware, rate_hz: float, timeout_s: float = 3.0) -> None:
        """Run an external/fused pose source standing still until it reports no fault (or ``timeout_s``).

        External poses arrive with their latency: stamped before the source's first cycle they are too
        old for it, so a source updated only from the loop's first cycle on would report POSE_STALE
        at once and latch a fault before anyone pressed Start.
        """
        period = 1.0 / rate_hz
        end = time.monotonic() + timeout_s
        faults: tuple[str, ...] = ()
        while time.monotonic() < end:
            if hw.world is not None:
                hw.world.tick(period)
            faults = pose_source.update(time.monotonic(), (0.0, 0.0, 0.0, 0.0)).faults
            if not faults:
                return
            time.sleep(period)
        log.warning("localization not ready after %.1f s: %s", timeout_s, "; ".join(faults))

    # ------------------------------------------------------------------ the loop and the controlled stop
    def _loop(self, runtime: Runtime, loop: RateLoop, stop: _StopRequest) -> None:
        """Cycles on the loop's schedule (its statistics refreshed every second by a
        :class:`~iiwa_comanip.runtime.loop.LoopMonitor` thread); on a stop signal, ``max_time_s`` or
        ``stop_when``: Cancel and run on until the commanded twist is zero (at most 3 s)."""
        from iiwa_comanip.runtime.loop import LoopMonitor

        self.monitor = LoopMonitor(loop, on_stats=runtime.set_loop_stats).start()
        opt = self.options
        ctl = runtime.controller
        t_end = math.inf if opt.max_time_s is None else opt.max_time_s
        stop_t: float | None = None
        t0 = None
        for tick in loop:
            if t0 is None:
                t0 = tick.t_s
            t = tick.t_s - t0
            out = runtime.loop_cycle(tick, loop)
            if opt.on_cycle is not None:
                opt.on_cycle(runtime, t)
            asked = opt.stop_when is not None and opt.stop_when(runtime, t)
            if stop_t is None and (stop.event.is_set() or t >= t_end or asked):
                self.exit_reason = (f"signal {signal.Signals(stop.signal).name}" if stop.signal
                                    else "done" if asked else f"time limit {t_end:g} s")
                log.info("controlled stop (%s)", self.exit_reason)
                ctl.cancel(f"service stopping ({self.exit_reason})")
                stop_t = t
            if stop_t is not None:
                still = all(abs(v) < 1e-6 for v in out.twist_cmd)
                if still or t - stop_t > 3.0:
                    break
        if runtime.last is not None:
            log.info("final: %s; loop %s", runtime.status_line(), loop.stats().summary_line())

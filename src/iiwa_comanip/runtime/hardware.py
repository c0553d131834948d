"""The robot's devices for the daemon: real (``--hw real``) or mock (``--hw mock``) behind one record.

Real: SocketCAN (``can.interface``/``can.channel``) with the CiA 402 master, the UDP arm link,
gpiod LEDs and the speaker. Mock: the same master on a python-can ``virtual`` bus with four
emulated drives on it, a simulated platform that integrates the mock drives' wheel velocities,
simulated arms that send the same UDP stream on loopback, recording LEDs and audio.
"""

from __future__ import annotations

import itertools
import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import can

from iiwa_comanip.errors import ConfigError, HardwareError
from iiwa_comanip.hw.armlink import ArmLinkReceiver, ArmLinkSender
from iiwa_comanip.hw.fri_link import FriLink
from iiwa_comanip.hw.audio import AudioBackend, RecordingAudioBackend, SpeakerAudioBackend
from iiwa_comanip.hw.drives import DriveConfig, WheelDrives
from iiwa_comanip.hw.leds import GpiodLedBackend, LedBackend, LedGpioConfig, RecordingLedBackend

log = logging.getLogger(__name__)

_virtual_ids = itertools.count(1)


#: ``--hw mock`` runs on development and CI machines without real-time guarantees: the
#: communication timeouts are relaxed there so that a loaded machine does not stop the demo.
#: (The HIL and integration tests exercise the real timeouts with configs of their own.)
MOCK_TIMING: dict[str, float] = {"rpdo_timeout_s": 0.5, "tpdo_timeout_s": 0.5,
                                 "master_heartbeat_timeout_s": 1.0, "drive_heartbeat_timeout_s": 1.0}


#: Environment variable: a factor >= 1 on the master's *blocking* CAN timeouts (boot-up, SDO, state
#: transition, stop), for slow emulated test rigs (``tests/hil`` sets it to ``IIWA_HIL_TIME_SCALE``
#: under qemu). It never touches the drives' communication timeouts, which come from ``[can]``.
CAN_TIMEOUT_SCALE_ENV = "IIWA_COMANIP_CAN_TIMEOUT_SCALE"
_BLOCKING_TIMEOUTS = ("bootup_timeout_s", "sdo_timeout_s", "transition_timeout_s", "stop_timeout_s")


def blocking_timeout_overrides(environ: Any = None) -> dict[str, float]:
    """``DriveConfig`` overrides from :data:`CAN_TIMEOUT_SCALE_ENV` (empty when it is unset)."""
    text = (os.environ if environ is None else environ).get(CAN_TIMEOUT_SCALE_ENV, "")
    if not text:
        return {}
    try:
        scale = float(text)
    except ValueError:
        scale = math.nan
    if not (math.isfinite(scale) and 1.0 <= scale <= 1000.0):
        raise ConfigError("environment", CAN_TIMEOUT_SCALE_ENV, text, "a number in [1, 1000]")
    base = DriveConfig()
    if scale != 1.0:
        log.warning("%s=%g: blocking CAN timeouts stretched (test rigs only)", CAN_TIMEOUT_SCALE_ENV, scale)
    return {k: getattr(base, k) * scale for k in _BLOCKING_TIMEOUTS}


#: ... the arm samples may be this old [s] (a loaded machine can deschedule the loop thread
#: between the simulated arms' send and the receive for tens of milliseconds) ...
MOCK_ARM_SAMPLE_MAX_AGE_S = 0.25
#: ... and this many consecutive late cycles latch LOOP_OVERRUN (the robot's default is meant for a
#: real-time kernel; a shared development VM misses deadlines in bursts).
MOCK_OVERRUN_STREAK = 40


def relax_for_mock(config: Any) -> Any:
    """The config with the timing limits of ``--hw mock`` (see :data:`MOCK_TIMING`)."""
    import dataclasses

    s = config.safety
    safety = dataclasses.replace(s, arm_sample_max_age_s=max(s.arm_sample_max_age_s, MOCK_ARM_SAMPLE_MAX_AGE_S),
                                 overrun_streak=max(s.overrun_streak, MOCK_OVERRUN_STREAK))
    return dataclasses.replace(config, safety=safety) if safety != s else config


def drive_config(config: Any, **overrides: Any) -> DriveConfig:
    """The master's :class:`DriveConfig` from the ``[can]`` and ``[loop]`` sections."""
    c = config.can
    hb = c.heartbeat_period_ms / 1000.0
    kwargs: dict[str, Any] = dict(
        node_ids=tuple(c.node_ids), direction=tuple(c.directions), gear_ratio=c.gear_ratio,
        encoder_counts_per_rev=c.encoder_counts_per_rev, velocity_unit=c.velocity_unit, bitrate=c.bitrate,
        cycle_hz=config.loop.rate_hz, master_heartbeat_period_s=hb,
        master_heartbeat_timeout_s=c.consumer_timeout_ms / 1000.0, drive_heartbeat_period_s=hb,
        drive_heartbeat_timeout_s=c.consumer_timeout_ms / 1000.0, rpdo_timeout_s=c.rpdo_timeout_ms / 1000.0,
        tpdo_timeout_s=max(c.rpdo_timeout_ms / 1000.0, 4.0 / config.loop.rate_hz),
        profile_accel_rad_s2=c.profile_accel_rad_s2, profile_decel_rad_s2=c.profile_decel_rad_s2,
        quick_stop_decel_rad_s2=c.quick_stop_decel_rad_s2,
        max_wheel_rad_s=config.platform.max_wheel_speed_rad_s * 1.05,
        max_bus_load=c.bus_load_limit, source=str(config.file))
    kwargs.update(overrides)
    return DriveConfig(**kwargs)


@dataclass
class MockWorldParams:
    """Simulated world of ``--hw mock``."""

    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_noise_nm: float = 0.2
    torque_bias_nm: float = 0.0
    seed: int = 0


class MockWorld:
    """Simulated platform + arms (+ optional operator), ticked by the loop before each cycle.

    Ticking from the loop thread (not a thread of its own) keeps the simulated arms' stream as
    regular as the loop itself on a loaded machine. Each tick: the platform integrates the mock drives' actual wheel velocities (their CiA 402
    ramps are the drive dynamics), the operator (if any) pushes the part, the arms' joint torques
    are computed by Pinocchio and sent on the UDP arm link exactly as the robot's arms would.
    """

    def __init__(self, model: Any, tools: Any, mock_drives: Any, drive_cfg: DriveConfig, geometry: Any,
                 arm_port: int | None, rate_hz: float, params: MockWorldParams, operator: Any = None,
                 pose_port: int | None = None) -> None:
        import numpy as np

        from iiwa_comanip.sim.arms import PartParams, SimulatedArms
        from iiwa_comanip.sim.plant import PlatformParams, PlatformPlant

        self.mock_drives = mock_drives
        self.node_ids = tuple(drive_cfg.node_ids)
        self.plant = PlatformPlant(PlatformParams.from_geometry(geometry), params.start_pose)
        self.arms = SimulatedArms(model, tools, PartParams(), torque_noise_nm=params.torque_noise_nm,
                                  torque_bias_nm=params.torque_bias_nm, rng=np.random.default_rng(params.seed))
        #: the simulated arms' UDP stream (None when the arms are real or emulated elsewhere: --arms fri|udp)
        self.sender = ArmLinkSender("127.0.0.1", arm_port, arms=tuple(model.arm_names)) if arm_port else None
        self.operator = operator
        self.period_s = 1.0 / rate_hz
        #: a simulated localization system (20 Hz, the plant's measured pose) when the config asks for one
        self.pose_sender = None
        if pose_port is not None:
            from iiwa_comanip.hw.pose_stream import PoseStreamSender

            self.pose_sender = PoseStreamSender("127.0.0.1", pose_port)
        self._pose_period_s = 0.05
        self._next_pose_t = 0.0
        self.arm_link_enabled = True          #: tests cut the arm link by clearing this
        self.constant_wrench: tuple[float, float, float] = (0.0, 0.0, 0.0)   #: operator wrench without an operator
        self._lock = threading.Lock()
        self._seq = 0
        self.t_s = 0.0

    def start(self) -> None:
        """Send the first arm samples (the daemon waits for them before READY)."""
        self.tick(0.0)

    def stop(self) -> None:
        if self.sender is not None:
            self.sender.close()
        if self.pose_sender is not None:
            self.pose_sender.close()

    def tick(self, dt_s: float) -> None:
        """Advance the world by ``dt_s`` and send one arm sample per arm."""
        with self._lock:
            md = self.mock_drives
            wheels = tuple(md.velocity_rad_s(n) for n in self.node_ids)
            if dt_s > 0.0:
                self.plant.step(dt_s, wheels)
                self.t_s += dt_s
            wrench = self.constant_wrench
            if self.operator is not None:
                wrench = self.operator.wrench(self.t_s, self.plant.true_pose, self.plant.true_twist)
            samples = self.arms.sample(wrench)
            stamp = time.monotonic()
            if self.arm_link_enabled and self.sender is not None:
                self._seq += 1
                for arm, (q, tau) in samples.items():
                    self.sender.send(arm, self._seq, stamp, q, tau)
            if self.pose_sender is not None and self.t_s >= self._next_pose_t:
                self._next_pose_t = self.t_s + self._pose_period_s
                x, y, yaw = self.plant.measured_pose()
                self.pose_sender.send(stamp, x, y, yaw)


@dataclass
class Hardware:
    """The devices the daemon drives; :meth:`close` releases them in a safe order."""

    bus: can.BusABC
    drives: WheelDrives
    arm_link: ArmLinkReceiver | FriLink      #: the UDP arm link, or both arms' FRI sessions (hw.fri_link)
    leds: LedBackend
    audio: AudioBackend
    mode: str
    mock_bus: can.BusABC | None = None
    mock_drives: Any = None
    world: MockWorld | None = None
    #: external localization stream (``[pose] source = "external" | "fused"``), else None
    pose_receiver: Any = None
    _closers: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        """Disable the drives, then close everything; never raises."""
        def shutdown() -> None:
            fb = self.drives.shutdown()
            log.info("wheel drives disabled: %s", ", ".join(s.label for s in fb.states))

        steps: list[tuple[str, Callable[[], Any]]] = [
            ("drives shutdown", shutdown), ("drives close", self.drives.close)]
        if self.world is not None:
            steps.append(("mock world", self.world.stop))
        if self.mock_drives is not None:
            steps.append(("mock drives", self.mock_drives.stop))
        if self.pose_receiver is not None:
            steps.append(("pose stream", self.pose_receiver.close))
        steps += [("arm link", self.arm_link.close), ("LEDs", self.leds.close), ("audio", self.audio.close),
                  ("CAN bus", self.bus.shutdown)]
        if self.mock_bus is not None:
            steps.append(("mock CAN bus", self.mock_bus.shutdown))
        for name, fn in steps:
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 - closing must go on whatever one device does
                log.warning("closing %s: %s", name, exc)


def open_hardware(config: Any, mode: str, *, model: Any = None, tools: Any = None, geometry: Any = None,
                  world: MockWorldParams | None = None, operator: Any = None,
                  drive_overrides: dict[str, Any] | None = None, arms_link: str | None = None,
                  realtime: bool = True) -> Hardware:
    """Open the devices of ``mode`` (``"real"`` or ``"mock"``); the drives are not started yet.

    ``arms_link``: where the arm samples come from: ``"udp"`` (the arm link of ``[arm_link]``), ``"fri"``
    (KUKA FRI, ``[arm_link.fri]``), None: ``[arm_link] protocol`` for ``real``, the mock world's simulated
    arms (UDP on loopback) for ``mock``. ``realtime``: the FRI responder may ask for SCHED_FIFO.
    """
    if mode not in ("real", "mock"):
        raise HardwareError(f"--hw {mode!r}: allowed 'real' or 'mock'")
    if arms_link not in (None, "udp", "fri"):
        raise HardwareError(f"--arms {arms_link!r}: allowed 'udp' or 'fri'")
    link_kind = arms_link or (config.arm_link.protocol if mode == "real" else "sim")
    arms = tuple(config.robot.arms)
    overrides = dict(MOCK_TIMING if mode == "mock" else {})
    overrides.update(blocking_timeout_overrides())
    overrides.update(drive_overrides or {})
    dcfg = drive_config(config, **overrides)
    if mode == "real":
        try:
            bus = can.Bus(interface=config.can.interface, channel=config.can.channel, bitrate=config.can.bitrate)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise HardwareError(f"cannot open CAN {config.can.interface}:{config.can.channel}: {exc}") from exc
        mock_bus = mock = None
        arm_host, arm_port = config.arm_link.bind_host, config.arm_link.port
    else:
        channel = f"iiwa-comanip-mock-{next(_virtual_ids)}-{time.monotonic_ns()}"
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        mock_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        from iiwa_comanip.hw.mock_drives import MockDrives

        mock = MockDrives(mock_bus, dcfg).start()
        arm_host, arm_port = ("127.0.0.1", 0) if link_kind == "sim" else (config.arm_link.bind_host,
                                                                           config.arm_link.port)
    try:
        drives = WheelDrives(bus, dcfg)
        arm_link: ArmLinkReceiver | FriLink
        if link_kind == "fri":
            arm_link = open_fri_link(config, model, tools, realtime=realtime)
        else:
            arm_link = ArmLinkReceiver(arm_host, arm_port, arms=arms, max_age_s=config.safety.arm_sample_max_age_s)
        leds: LedBackend
        if mode == "real" and config.leds.backend == "gpiod":
            leds = GpiodLedBackend(LedGpioConfig.from_section(config.leds))
        else:
            leds = RecordingLedBackend()
        audio: AudioBackend
        if mode == "real" and config.audio.backend == "speaker":
            audio = SpeakerAudioBackend(config.audio.cue_dir, config.audio.player)
        else:
            audio = RecordingAudioBackend()
    except BaseException:
        if mock is not None:
            mock.stop()
        bus.shutdown()
        if mock_bus is not None:
            mock_bus.shutdown()
        raise
    hw = Hardware(bus, drives, arm_link, leds, audio, mode, mock_bus=mock_bus, mock_drives=mock)
    if config.pose.source != "odometry":
        from iiwa_comanip.hw.pose_stream import PoseStreamReceiver

        host, port = (config.pose.stream_bind_host, config.pose.stream_port) if mode == "real" else ("127.0.0.1", 0)
        try:
            hw.pose_receiver = PoseStreamReceiver(host, port, extra_latency_s=config.pose.external_latency_s)
        except BaseException:
            hw.close()
            raise
    if mode == "mock":
        hw.world = MockWorld(model, tools, mock, dcfg, geometry, arm_link.port if link_kind == "sim" else None,
                             config.loop.rate_hz,
                             world or MockWorldParams(), operator,
                             pose_port=hw.pose_receiver.port if hw.pose_receiver is not None else None)
    return hw


#: fault injections of ``--hw mock`` (``iiwa-comanip run --inject KIND@SECONDS``), for tests and demos
INJECTIONS = ("arm-link-cut", "arm-link-garbage", "drive-fault", "drive-silent", "push")


def inject(hw: Hardware, kind: str) -> None:
    """Apply one mock fault injection now (see :data:`INJECTIONS`)."""
    if hw.world is None or hw.mock_drives is None:
        raise HardwareError(f"--inject {kind}: only with --hw mock")
    node = hw.drives.config.node_ids[1]
    if kind in ("arm-link-cut", "arm-link-garbage") and hw.world.sender is None:
        raise HardwareError(f"--inject {kind}: only with the mock world's simulated arms (not --arms fri|udp)")
    if kind == "arm-link-cut":
        hw.world.arm_link_enabled = False
    elif kind == "arm-link-garbage" and hw.world.sender is not None:
        hw.world.sender.send_raw(b"\x00" * 17)
    elif kind == "drive-fault":
        hw.mock_drives.inject_fault(node, 0x2310)
    elif kind == "drive-silent":
        hw.mock_drives.silence(node)
    elif kind == "push":
        hw.world.constant_wrench = (60.0, 0.0, 0.0)
    else:
        raise HardwareError(f"--inject {kind!r}: allowed {', '.join(INJECTIONS)}")
    log.warning("mock fault injection: %s", kind)


def open_fri_link(config: Any, model: Any, tools: Any, *, realtime: bool = True) -> FriLink:
    """Both arms' FRI sessions from ``[arm_link.fri]`` (torque source and Sunrise load from there, g(q) from
    ``model`` and the ``tools``), answered by a responder process at the loop's real-time priority."""
    from iiwa_comanip.hw.fri_link import FriArmConfig, torque_sources

    f = config.arm_link.fri
    arms = tuple(config.robot.arms)
    sources = torque_sources(model, tools or {}, arms, torque=f.torque, measured_sign=f.measured_torque_sign,
                             sunrise_load=f.sunrise_load)
    rt = config.loop.realtime
    endpoints = [FriArmConfig("left", f.bind_host, f.left_port, f.left_robot_host),
                 FriArmConfig("right", f.bind_host, f.right_port, f.right_robot_host)]
    link = FriLink(endpoints, sources=sources, max_age_s=config.safety.arm_sample_max_age_s,
                   malformed_streak=f.malformed_streak, rt_priority=rt.priority if realtime and rt.enabled else None)
    log.info("KUKA FRI: %s (torque %s, Sunrise load %s, responder %s)", link.describe(), f.torque,
             f.sunrise_load, link.realtime)
    return link


def wait_for_arm_samples(arm_link: ArmLinkReceiver | FriLink, arms: tuple[str, ...], timeout_s: float,
                         clock: Callable[[], float] = time.monotonic) -> bool:
    """Poll the arm link until every arm has a fresh sample (before the loop starts)."""
    deadline = clock() + timeout_s
    while clock() < deadline:
        now = clock()
        arm_link.poll(now)
        if all(arm_link.age_s(a, now) <= arm_link.max_age_s for a in arms):
            return True
        time.sleep(0.005)
    return False

"""The robot's devices for the daemon (``--hw real``), and what every device bundle shares.

Real: SocketCAN (``can.interface``/``can.channel``) with the CiA 402 master, the UDP arm link,
gpiod LEDs and the speaker, and the workshop localization's UDP pose stream when the pose source
needs it. :class:`RealHardware` is the :class:`~iiwa_comanip.runtime.interfaces.HardwareFactory`
of ``--hw real``; :class:`Devices` the bundle it opens (a
:class:`~iiwa_comanip.runtime.interfaces.Hardware`). The mock devices of ``--hw mock`` build on
:func:`open_devices` and :class:`Devices` in :mod:`iiwa_comanip.sim.mock_hardware`.
"""

from __future__ import annotations

import errno
import logging
import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any
from collections.abc import Callable, Mapping

import can

from iiwa_comanip.errors import CanOpenError
from iiwa_comanip.hw.armlink import ArmLinkReceiver
from iiwa_comanip.hw.fri_link import FriLink
from iiwa_comanip.hw.audio import AudioBackend, RecordingAudioBackend, SpeakerAudioBackend
from iiwa_comanip.hw.drives import DriveConfig, WheelDrives
from iiwa_comanip.hw.leds import GpiodLedBackend, LedBackend, LedGpioConfig, RecordingLedBackend
from iiwa_comanip.hw.pose_stream import PoseStreamReceiver
from iiwa_comanip.hw.udp import InputStats, load_key_file
from iiwa_comanip.runtime.interfaces import ArmLink, World
from iiwa_comanip.timescale import scale_source

if TYPE_CHECKING:
    from iiwa_comanip.layers.force import ToolParams
    from iiwa_comanip.model import RobotModel
    from iiwa_comanip.runtime.config import Config
    from iiwa_comanip.runtime.controller import Controller

log = logging.getLogger(__name__)


#: The older name of :data:`iiwa_comanip.timescale.TIMEOUT_SCALE_ENV` for the CAN master alone, still read.
CAN_TIMEOUT_SCALE_ENV = "IIWA_COMANIP_CAN_TIMEOUT_SCALE"
_BLOCKING_TIMEOUTS = ("bootup_timeout_s", "sdo_timeout_s", "transition_timeout_s", "stop_timeout_s")


def blocking_timeout_overrides(environ: Mapping[str, str] | None = None) -> dict[str, float]:
    """``DriveConfig`` overrides: the master's *blocking* CAN timeouts (boot-up, SDO, state transition,
    stop) times the machine-speed factor ``$IIWA_COMANIP_TIMEOUT_SCALE`` (:mod:`iiwa_comanip.timescale`;
    also its older names, e.g. :data:`CAN_TIMEOUT_SCALE_ENV`), for slow test rigs (HIL under qemu).
    Empty when no such variable is set. Never the drives' communication timeouts (from ``[can]``)."""
    found = scale_source(environ)
    if found is None:
        return {}
    name, scale = found
    base = DriveConfig()
    if scale != 1.0:
        log.warning("%s=%g: blocking CAN timeouts stretched (test rigs only)", name, scale)
    return {k: getattr(base, k) * scale for k in _BLOCKING_TIMEOUTS}


def drive_config(config: Config, **overrides: Any) -> DriveConfig:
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


def initial_pose(config: Config) -> tuple[float, float, float]:
    """The configured start pose ``[pose] initial_*`` as ``(x [m], y [m], yaw [rad])``, map frame."""
    p = config.pose
    return (p.initial_x_m, p.initial_y_m, math.radians(p.initial_yaw_deg))


@dataclass
class Devices:
    """The devices the daemon drives; :meth:`close` releases them in a safe order."""

    bus: can.BusABC
    drives: WheelDrives
    arm_link: ArmLinkReceiver | FriLink      #: the UDP arm link, or both arms' FRI sessions (hw.fri_link)
    leds: LedBackend
    audio: AudioBackend
    mode: str
    #: external localization stream (``[pose] source = "external" | "fused"``), else None
    pose_receiver: PoseStreamReceiver | None = None
    world: World | None = None
    #: every input's reject counters by name (``hw.udp.InputStats``: live objects with ``as_dict()``), shown
    #: in the daemon's status and summary as ``inputs``: "arm_link", "pose_stream", ...
    inputs: dict[str, InputStats] = field(default_factory=dict)

    def close(self) -> None:
        """Disable the drives, then close everything; never raises."""
        for name, fn in self._close_steps():
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 - closing must go on whatever one device does
                log.warning("closing %s: %s", name, exc)

    def _close_steps(self) -> list[tuple[str, Callable[[], Any]]]:
        """``(name, close)`` in the order :meth:`close` runs them: the drives first, the CAN bus last."""
        def shutdown() -> None:
            fb = self.drives.shutdown()
            log.info("wheel drives disabled: %s", ", ".join(s.label for s in fb.states))

        steps: list[tuple[str, Callable[[], Any]]] = [
            ("drives shutdown", shutdown), ("drives close", self.drives.close)]
        if self.pose_receiver is not None:
            steps.append(("pose stream", self.pose_receiver.close))
        steps += [("arm link", self.arm_link.close), ("LEDs", self.leds.close), ("audio", self.audio.close),
                  ("CAN bus", self.bus.shutdown)]
        return steps


#: the accepted senders outside ``mode`` ``"real"``: the mock world sends on loopback
LOOPBACK_SENDERS: tuple[str, ...] = ("127.0.0.1",)


def input_keys(config: Config) -> tuple[bytes | None, bytes | None]:
    """The HMAC keys of the arm link and the pose stream (``arm_link.hmac_key_file``,
    ``pose.stream_hmac_key_file``; None without): :class:`~iiwa_comanip.errors.KeyFileError` if unusable."""
    al, ps = config.arm_link, config.pose
    return (load_key_file(al.hmac_key_file) if al.hmac_key_file is not None else None,
            load_key_file(ps.stream_hmac_key_file) if ps.stream_hmac_key_file is not None else None)


def open_devices(config: Config, mode: str, bus: can.BusABC, dcfg: DriveConfig, arm_host: str,
                 arm_port: int, *, fri: bool = False, model: RobotModel | None = None,
                 tools: Mapping[str, ToolParams] | None = None,
                 realtime: bool = True) -> tuple[WheelDrives, ArmLinkReceiver | FriLink, LedBackend, AudioBackend]:
    """The master on ``bus``, the arm link receiver (with ``fri``: the FRI sessions of ``[arm_link.fri]``,
    :func:`open_fri_link`), and the LEDs and audio (the configured backends in ``mode`` ``"real"``,
    recording ones otherwise). The UDP arm link accepts ``arm_link.allowed_senders`` (loopback only outside
    ``"real"``) and requires the configured key; FRI answers only the configured robot hosts. The caller
    owns ``bus`` if this raises."""
    drives = WheelDrives(bus, dcfg)
    arm_link: ArmLinkReceiver | FriLink
    if fri:
        arm_link = open_fri_link(config, model, tools, realtime=realtime)
    else:
        al = config.arm_link
        arm_key, _ = input_keys(config)
        arm_link = ArmLinkReceiver(arm_host, arm_port, arms=tuple(config.robot.arms),
                                   max_age_s=config.safety.arm_sample_max_age_s,
                                   allowed_senders=al.allowed_senders if mode == "real" else LOOPBACK_SENDERS,
                                   key=arm_key, max_seq_jump=al.max_seq_jump, resync_count=al.resync_datagrams)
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
    return drives, arm_link, leds, audio


def open_pose_receiver(config: Config, host: str, port: int, *, mode: str = "real") -> PoseStreamReceiver | None:
    """The localization stream's receiver when ``[pose] source`` needs one, else None (accepted senders
    and key as for the arm link in :func:`open_devices`)."""
    ps = config.pose
    if ps.source == "odometry":
        return None
    _, key = input_keys(config)
    return PoseStreamReceiver(host, port, extra_latency_s=ps.external_latency_s,
                              allowed_senders=ps.stream_allowed_senders if mode == "real" else LOOPBACK_SENDERS,
                              key=key, max_seq_jump=ps.stream_max_seq_jump, resync_count=ps.stream_resync_datagrams,
                              max_delay_s=ps.external_max_age_s)


def register_inputs(hw: Devices) -> None:
    """``hw.inputs`` from its arm link and pose receiver (the counters the daemon reports)."""
    if isinstance(hw.arm_link, FriLink):
        hw.inputs.update(hw.arm_link.inputs())           # fri_left, fri_right
    else:
        hw.inputs["arm_link"] = hw.arm_link.stats
    if hw.pose_receiver is not None:
        hw.inputs["pose_stream"] = hw.pose_receiver.stats


def open_fri_link(config: Config, model: RobotModel | None, tools: Mapping[str, ToolParams] | None, *,
                  realtime: bool = True) -> FriLink:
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


#: what an OS error while opening the CAN socket means on this machine (``{channel}``, ``{bitrate}``)
_CAN_OPEN_ERRNO = {
    errno.EAFNOSUPPORT: "this machine has no SocketCAN (its kernel has no CAN support)",
    errno.ENODEV: "there is no CAN interface {channel} on this machine (`ip link show` lists them)",
    errno.ENETDOWN: "{channel} is down (`ip link set {channel} up type can bitrate {bitrate}`)",
}


def can_open_error(config: Config, exc: BaseException) -> CanOpenError:
    """The :class:`~iiwa_comanip.errors.CanOpenError` for ``exc`` raised while opening ``[can]``."""
    code = exc.errno if isinstance(exc, OSError) else getattr(exc.__cause__, "errno", None)
    code = code if isinstance(code, int) else None
    known = _CAN_OPEN_ERRNO.get(code) if code is not None else None
    if known is None:
        return CanOpenError(config.can.interface, config.can.channel, str(exc), code)
    meaning = known.format(channel=config.can.channel, bitrate=config.can.bitrate)
    return CanOpenError(config.can.interface, config.can.channel, f"{meaning} ({exc})", code)


def open_real_hardware(config: Config, *, drive_overrides: dict[str, Any] | None = None, arms: str | None = None,
                       model: RobotModel | None = None, tools: Mapping[str, ToolParams] | None = None,
                       realtime: bool = True) -> Devices:
    """Open the robot's devices (``--hw real``); the drives are not started yet.

    ``arms``: ``"udp"`` (the arm link of ``[arm_link]``) or ``"fri"`` (KUKA FRI, ``[arm_link.fri]``, g(q)
    from ``model`` and ``tools``); None: as ``[arm_link] protocol`` says. ``realtime``: the FRI responder
    may ask for SCHED_FIFO at the loop's priority."""
    overrides = blocking_timeout_overrides()
    overrides.update(drive_overrides or {})
    dcfg = drive_config(config, **overrides)
    try:
        bus = can.Bus(interface=config.can.interface, channel=config.can.channel, bitrate=config.can.bitrate)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise can_open_error(config, exc) from exc
    try:
        drives, arm_link, leds, audio = open_devices(
            config, "real", bus, dcfg, config.arm_link.bind_host, config.arm_link.port,
            fri=(arms or config.arm_link.protocol) == "fri", model=model, tools=tools, realtime=realtime)
    except BaseException:
        bus.shutdown()
        raise
    hw = Devices(bus, drives, arm_link, leds, audio, "real")
    try:
        hw.pose_receiver = open_pose_receiver(config, config.pose.stream_bind_host, config.pose.stream_port)
    except BaseException:
        hw.close()
        raise
    register_inputs(hw)
    return hw


@dataclass
class RealHardware:
    """The :class:`~iiwa_comanip.runtime.interfaces.HardwareFactory` of ``--hw real``."""

    mode: str = "real"
    arms: str | None = None              #: "udp" | "fri": overrides [arm_link] protocol (run --arms)
    realtime: bool | None = None         #: False: the FRI responder stays at normal priority (run --no-realtime)

    def configure(self, config: Config) -> Config:
        return config

    def open(self, config: Config, controller: Controller) -> Devices:
        realtime = config.loop.realtime.enabled if self.realtime is None else self.realtime
        return open_real_hardware(config, arms=self.arms, model=controller.model, tools=controller.tools,
                                  realtime=realtime)


def wait_for_arm_samples(arm_link: ArmLink, arms: tuple[str, ...], timeout_s: float,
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

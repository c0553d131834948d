"""``--hw mock``: the robot's devices without the robot, behind the daemon's hardware interfaces.

The same CiA 402 master (:class:`~iiwa_comanip.hw.drives.WheelDrives`) on a python-can ``virtual``
bus with four emulated drives on it, a simulated platform that integrates the mock drives' wheel
velocities, simulated arms that send the robot's UDP arm stream on loopback (and, with ``[pose]
source = "external" | "fused"``, a simulated localization stream), recording LEDs and audio.
:class:`MockHardware` is the :class:`~iiwa_comanip.runtime.interfaces.HardwareFactory` the command
layer gives the daemon; :func:`open_mock_hardware` opens the bundle for tests and the bench;
:func:`inject` applies the fault injections of ``iiwa-comanip run --inject``.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import threading
import time
from dataclasses import dataclass
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import can

from iiwa_comanip.errors import HardwareError
from iiwa_comanip.hw.armlink import ArmLinkSender
from iiwa_comanip.hw.drives import DriveConfig
from iiwa_comanip.runtime.hardware import (Devices, blocking_timeout_overrides, drive_config, initial_pose,
                                           input_keys, open_devices, open_pose_receiver, register_inputs)
from iiwa_comanip.timescale import timeout_scale

if TYPE_CHECKING:
    from iiwa_comanip.hw.mock_drives import MockDrives
    from iiwa_comanip.hw.pose_stream import PoseStreamSender
    from iiwa_comanip.kinematics.mecanum import MecanumGeometry
    from iiwa_comanip.layers.force import ToolParams
    from iiwa_comanip.model import RobotModel
    from iiwa_comanip.runtime.config import Config
    from iiwa_comanip.runtime.controller import Controller
    from iiwa_comanip.runtime.daemon import Runtime
    from iiwa_comanip.runtime.interfaces import Hardware
    from iiwa_comanip.sim.operator import Operator

log = logging.getLogger(__name__)

_virtual_ids = itertools.count(1)


#: ``--hw mock`` runs on development and CI machines without real-time guarantees: the
#: communication timeouts are relaxed there so that a loaded machine does not stop the demo.
#: (The HIL and integration tests exercise the real timeouts with configs of their own.) These
#: limits, and the two below, are multiplied by the machine-speed factor
#: ``$IIWA_COMANIP_TIMEOUT_SCALE`` (:mod:`iiwa_comanip.timescale`, default 1).
MOCK_TIMING: dict[str, float] = {"rpdo_timeout_s": 0.5, "tpdo_timeout_s": 0.5,
                                 "master_heartbeat_timeout_s": 1.0, "drive_heartbeat_timeout_s": 1.0}


#: ... the arm samples may be this old [s] (a loaded machine can deschedule the loop thread
#: between the simulated arms' send and the receive for tens of milliseconds) ...
MOCK_ARM_SAMPLE_MAX_AGE_S = 0.25
#: ... and this many consecutive late cycles latch LOOP_OVERRUN (the robot's default is meant for a
#: real-time kernel; a shared development VM misses deadlines in bursts).
MOCK_OVERRUN_STREAK = 40


def relax_for_mock(config: Config) -> Config:
    """The config with the timing limits of ``--hw mock`` (see :data:`MOCK_TIMING`)."""
    s = config.safety
    k = timeout_scale()
    safety = dataclasses.replace(s, arm_sample_max_age_s=max(s.arm_sample_max_age_s, MOCK_ARM_SAMPLE_MAX_AGE_S * k),
                                 overrun_streak=max(s.overrun_streak, int(round(MOCK_OVERRUN_STREAK * k))))
    return dataclasses.replace(config, safety=safety) if safety != s else config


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
    regular as the loop itself on a loaded machine. Each tick: the platform integrates the mock
    drives' actual wheel velocities (their CiA 402 ramps are the drive dynamics), the operator (if
    any) pushes the part, the arms' joint torques are computed by Pinocchio and sent on the UDP arm
    link exactly as the robot's arms would.
    """

    def __init__(self, model: RobotModel, tools: Mapping[str, ToolParams], mock_drives: MockDrives,
                 drive_cfg: DriveConfig, geometry: MecanumGeometry, arm_port: int | None, rate_hz: float,
                 params: MockWorldParams, operator: Operator | None = None, pose_port: int | None = None,
                 arm_key: bytes | None = None, pose_key: bytes | None = None) -> None:
        import numpy as np

        from iiwa_comanip.sim.arms import PartParams, SimulatedArms
        from iiwa_comanip.sim.plant import PlatformParams, PlatformPlant

        self.mock_drives = mock_drives
        self.node_ids = tuple(drive_cfg.node_ids)
        self.start_pose = params.start_pose
        self.plant = PlatformPlant(PlatformParams.from_geometry(geometry), params.start_pose)
        self.arms = SimulatedArms(model, tools, PartParams(), torque_noise_nm=params.torque_noise_nm,
                                  torque_bias_nm=params.torque_bias_nm, rng=np.random.default_rng(params.seed))
        #: the simulated arms' UDP stream (None when the arms are real or emulated elsewhere: --arms fri|udp)
        self.sender = (ArmLinkSender("127.0.0.1", arm_port, arms=tuple(model.arm_names), key=arm_key)
                       if arm_port else None)
        self.operator = operator
        self.period_s = 1.0 / rate_hz
        #: a simulated localization system (20 Hz, the plant's measured pose) when the config asks for one;
        #: it runs on the wall clock, as a real one does: a loop stalled or not yet started (the drives'
        #: blocking start-up) must not make its first pose after the gap an old one
        self.pose_sender: PoseStreamSender | None = None
        if pose_port is not None:
            from iiwa_comanip.hw.pose_stream import PoseStreamSender

            self.pose_sender = PoseStreamSender("127.0.0.1", pose_port, key=pose_key)
        self._pose_period_s = 0.05
        self._next_pose_t = 0.0
        self.arm_link_enabled = True          #: tests cut the arm link by clearing this
        self.constant_wrench: tuple[float, float, float] = (0.0, 0.0, 0.0)   #: operator wrench without an operator
        self._lock = threading.Lock()
        self._seq = 0
        self.t_s = 0.0

    def start(self) -> None:
        """Send the first arm samples (the daemon waits for them before READY; the receiver adopts a
        stream after ``arm_link.resync_datagrams`` in order, at most 16)."""
        for _ in range(16):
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
            if self.pose_sender is not None and stamp >= self._next_pose_t:
                self._next_pose_t = stamp + self._pose_period_s
                x, y, yaw = self.plant.measured_pose()
                self.pose_sender.send(stamp, x, y, yaw)


@dataclass
class MockDevices(Devices):
    """:class:`~iiwa_comanip.runtime.hardware.Devices` plus the emulated drives, their bus and the world."""

    mock_bus: can.BusABC | None = None
    mock_drives: MockDrives | None = None
    world: MockWorld | None = None

    def _close_steps(self) -> list[tuple[str, Callable[[], Any]]]:
        """The world and the mock drives stop after the master has disabled its drives; their bus last."""
        steps = super()._close_steps()
        mock: list[tuple[str, Callable[[], Any]]] = []
        if self.world is not None:
            mock.append(("mock world", self.world.stop))
        if self.mock_drives is not None:
            mock.append(("mock drives", self.mock_drives.stop))
        steps[2:2] = mock                               # after "drives shutdown", "drives close"
        if self.mock_bus is not None:
            steps.append(("mock CAN bus", self.mock_bus.shutdown))
        return steps


def open_mock_hardware(config: Config, *, model: RobotModel, tools: Mapping[str, ToolParams],
                       geometry: MecanumGeometry, world: MockWorldParams | None = None,
                       operator: Operator | None = None, drive_overrides: dict[str, Any] | None = None,
                       arms_link: str | None = None, realtime: bool = False) -> MockDevices:
    """Open the ``--hw mock`` devices: the drives are not started yet, the world is not started.

    ``arms_link``: None: the world's simulated arms on a loopback arm link; ``"udp"``: the arm link of
    ``[arm_link]`` (an external sender such as ``sim-arms``); ``"fri"``: KUKA FRI per ``[arm_link.fri]``
    (``iiwa-comanip fri-robot`` or real robots). ``realtime``: the FRI responder may ask for SCHED_FIFO."""
    if arms_link not in (None, "udp", "fri"):
        raise HardwareError(f"--arms {arms_link!r}: allowed 'udp' or 'fri'")
    k = timeout_scale()
    overrides = {key: value * k for key, value in MOCK_TIMING.items()}
    overrides.update(blocking_timeout_overrides())
    overrides.update(drive_overrides or {})
    dcfg = drive_config(config, **overrides)
    channel = f"iiwa-comanip-mock-{next(_virtual_ids)}-{time.monotonic_ns()}"
    bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    mock_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    from iiwa_comanip.hw.mock_drives import MockDrives

    mock = MockDrives(mock_bus, dcfg).start()
    try:
        host, port = (("127.0.0.1", 0) if arms_link is None
                      else (config.arm_link.bind_host, config.arm_link.port))
        drives, arm_link, leds, audio = open_devices(config, "mock", bus, dcfg, host, port, fri=arms_link == "fri",
                                                     model=model, tools=tools, realtime=realtime)
    except BaseException:
        mock.stop()
        bus.shutdown()
        mock_bus.shutdown()
        raise
    hw = MockDevices(bus, drives, arm_link, leds, audio, "mock", mock_bus=mock_bus, mock_drives=mock)
    try:
        hw.pose_receiver = open_pose_receiver(config, "127.0.0.1", 0, mode="mock")
    except BaseException:
        hw.close()
        raise
    register_inputs(hw)
    arm_key, pose_key = input_keys(config)                # the mock senders sign as the real ones must
    hw.world = MockWorld(model, tools, mock, dcfg, geometry, arm_link.port if arms_link is None else None,
                         config.loop.rate_hz,
                         world or MockWorldParams(), operator,
                         pose_port=hw.pose_receiver.port if hw.pose_receiver is not None else None,
                         arm_key=arm_key, pose_key=pose_key)
    return hw


@dataclass
class MockHardware:
    """The :class:`~iiwa_comanip.runtime.interfaces.HardwareFactory` of ``--hw mock``.

    :meth:`configure` relaxes the timing limits (:func:`relax_for_mock`); :meth:`open` starts the
    simulated platform at the first pose of the first configured path (else the config's initial
    pose) and lets ``operator`` (a simulated operator, e.g. ``sim.operator.NominalOperator``; None:
    nobody pushes) carry the part.
    """

    operator: Operator | None = None
    mode: str = "mock"
    arms: str | None = None              #: None: simulated arms; "udp" | "fri": external ones (run --arms)

    def configure(self, config: Config) -> Config:
        return relax_for_mock(config)

    def open(self, config: Config, controller: Controller) -> MockDevices:
        pose0 = initial_pose(config)
        if controller.paths:
            # the simulated platform starts at the first pose of the first shipped path
            p0 = controller.paths[sorted(controller.paths)[0]].poses[0]
            pose0 = (p0[0], p0[1], p0[2])
        return open_mock_hardware(config, model=controller.model, tools=controller.tools,
                                  geometry=controller.params.geometry, world=MockWorldParams(start_pose=pose0),
                                  operator=self.operator, arms_link=self.arms)


#: fault injections of ``--hw mock`` (``iiwa-comanip run --inject KIND@SECONDS``), for tests and demos
INJECTIONS = ("arm-link-cut", "arm-link-garbage", "drive-fault", "drive-silent", "push")


def inject(hw: Hardware, kind: str) -> None:
    """Apply one mock fault injection now (see :data:`INJECTIONS`)."""
    if not isinstance(hw, MockDevices) or hw.world is None or hw.mock_drives is None:
        raise HardwareError(f"--inject {kind}: only with --hw mock")
    node = hw.drives.config.node_ids[1]
    if kind == "arm-link-cut":
        hw.world.arm_link_enabled = False
    elif kind == "arm-link-garbage":
        if hw.world.sender is None:
            raise HardwareError(f"--inject {kind}: only with the mock world's simulated arms (not --arms fri|udp)")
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


class Injector:
    """The daemon's ``on_cycle`` for ``--inject``: each ``(kind, seconds)`` applied once the loop has run that
    long (seconds since the first tick, checked after each cycle)."""

    def __init__(self, injections: tuple[tuple[str, float], ...]) -> None:
        self.pending = sorted(injections, key=lambda kv: kv[1])

    def __call__(self, runtime: Runtime, t: float) -> None:
        while self.pending and t >= self.pending[0][1]:
            inject(runtime.hw, self.pending.pop(0)[0])

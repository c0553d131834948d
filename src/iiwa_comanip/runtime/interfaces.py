"""The hardware the daemon's loop drives, as the loop uses it: small Protocols, no implementation.

:class:`~iiwa_comanip.runtime.daemon.Daemon` and :class:`~iiwa_comanip.runtime.daemon.Runtime`
depend on these and nothing else; which devices stand behind them is chosen by the command layer
through a :class:`HardwareFactory`:

- ``--hw real``: :class:`iiwa_comanip.runtime.hardware.RealHardware` (SocketCAN CiA 402 master, UDP
  arm link, gpiod LEDs, speaker, UDP localization stream);
- ``--hw mock``: :class:`iiwa_comanip.sim.mock_hardware.MockHardware` (the same master and receivers
  against mock drives on a virtual CAN bus and a simulated world on loopback UDP);
- the simulator (:mod:`iiwa_comanip.sim.simulate`) builds its bundle itself, on a simulated clock.

Members are read-only properties so that an implementation may narrow their types (a frozen
dataclass or a plain attribute satisfies them). Times are the loop's clock [s]; wheel order
FL, FR, RR, RL [rad/s].
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol
from collections.abc import Sequence

import numpy as np

from iiwa_comanip.hw.audio import AudioBackend
from iiwa_comanip.hw.drives import DriveFeedback
from iiwa_comanip.hw.leds import LedBackend

if TYPE_CHECKING:
    from iiwa_comanip.runtime.config import Config
    from iiwa_comanip.runtime.controller import Controller

__all__ = ["ArmLink", "ArmLinkCounters", "ArmSampleView", "AudioBackend", "Drives", "Hardware", "HardwareFactory",
           "LedBackend", "PoseReceiver", "PoseSampleView", "World"]


class ArmSampleView(Protocol):
    """One arm sample as the controller reads it: joint positions and measured torques, (7,) each."""

    @property
    def q(self) -> np.ndarray: ...               # [rad]

    @property
    def tau(self) -> np.ndarray: ...             # [Nm]


class ArmLinkCounters(Protocol):
    """The receive counters the loop reads (``hw.armlink.ArmLinkStats`` has more)."""

    @property
    def malformed(self) -> int: ...              # datagrams rejected as malformed, since creation


class ArmLink(Protocol):
    """Where the arms' ``(q, tau)`` come from (UDP arm link, or an FRI link), polled once per cycle."""

    @property
    def max_age_s(self) -> float: ...            # a sample older than this is stale [s]

    @property
    def port(self) -> int: ...                   # the bound UDP port (0 if none)

    @property
    def stats(self) -> ArmLinkCounters: ...

    def poll(self, now_s: float) -> int: ...     # read what arrived, never blocks; returns how many accepted

    def latest(self, arm: str) -> ArmSampleView | None: ...   # newest accepted sample, None before the first

    def age_s(self, arm: str, now_s: float) -> float: ...     # since the newest sample [s]; inf before one

    def close(self) -> None: ...


class Drives(Protocol):
    """The four wheel drives (``hw.drives.WheelDrives``: CiA 402 over CANopen)."""

    def start(self) -> None: ...                 # boot, configure and enable (blocking); RPDOs expected after

    def read(self) -> DriveFeedback: ...         # latest wheel speeds, states and latched faults (non-blocking)

    def send(self, wheel_rad_s: Sequence[float]) -> None: ...   # one RPDO per drive + SYNC (non-blocking)

    def quick_stop(self) -> None: ...

    def fault_reset(self) -> None: ...

    def enable(self) -> None: ...                # back to OPERATION ENABLED after a fault reset (blocking)

    def shutdown(self) -> DriveFeedback: ...     # quick stop, disable, NMT stop (blocking)

    def close(self) -> None: ...


class PoseSampleView(Protocol):
    """An external pose as a pose source reads it (``hw.pose_stream.PoseSample`` has more)."""

    @property
    def t_s(self) -> float: ...                  # measured at, on the receiver's clock [s]

    @property
    def x(self) -> float: ...                    # map frame [m]

    @property
    def y(self) -> float: ...

    @property
    def yaw(self) -> float: ...                  # [rad]

    @property
    def cov(self) -> tuple[float, float, float, float]: ...   # var_xx, var_xy, var_yy [m^2], var_yaw [rad^2]

    @property
    def quality(self) -> float: ...              # [0, 1]


class PoseReceiver(Protocol):
    """The workshop localization's pose stream (``hw.pose_stream.PoseStreamReceiver``), polled by a pose source."""

    @property
    def new(self) -> bool: ...                   # the last poll accepted a pose

    def poll(self, now_s: float) -> int: ...

    def latest(self) -> PoseSampleView | None: ...


class World(Protocol):
    """A simulated world (``--hw mock``): ticked by the loop before each cycle, on the loop thread."""

    @property
    def start_pose(self) -> tuple[float, float, float]: ...  # where the platform starts, map frame (x, y, yaw)

    def start(self) -> None: ...                 # send the first arm samples (before the daemon waits for them)

    def tick(self, dt_s: float) -> None: ...     # advance by dt_s [s]; sends one arm sample per arm


class Hardware(Protocol):
    """The devices the daemon drives, opened by a :class:`HardwareFactory`; :meth:`close` releases them all."""

    @property
    def mode(self) -> str: ...                   # "real", "mock" or "sim" (logs, status)

    @property
    def drives(self) -> Drives: ...

    @property
    def arm_link(self) -> ArmLink: ...

    @property
    def leds(self) -> LedBackend: ...

    @property
    def audio(self) -> AudioBackend: ...

    @property
    def pose_receiver(self) -> PoseReceiver | None: ...   # with [pose] source = "external" | "fused"

    @property
    def world(self) -> World | None: ...         # None on the robot

    def close(self) -> None: ...                 # disable the drives first, then close the rest; never raises


class HardwareFactory(Protocol):
    """What the command layer hands the daemon (``DaemonOptions.hardware``): real or mock devices."""

    @property
    def mode(self) -> str: ...                   # "real" | "mock"

    def configure(self, config: Config) -> Config: ...   # the config these devices run with (mock: relaxed timing)

    def open(self, config: Config, controller: Controller) -> Hardware: ...   # drives opened, not started

"""CANopen master for the four Mecanum wheel drives (CiA 402, profile velocity mode).

Built on the ``canopen`` library over any python-can bus (``virtual`` in tests,
``socketcan`` on the robot). ``canopen`` does NMT, SDO, the PDO configuration, EMCY and
heartbeat reception; this module adds the CiA 402 sequencing (:mod:`~iiwa_comanip.hw.cia402`
tables), the unit conversion and the fault bookkeeping, and builds the per-cycle frames
itself (preallocated :class:`can.Message` objects, ``struct.pack_into``), because the loop
runs at 200 Hz.

Boot (:meth:`WheelDrives.start`, blocking, never in the loop)::

    bus-load check (refuse > 70 %)  ->  master heartbeat producer on 0x700+master
    NMT reset communication (0x82)  ->  wait for every boot-up (0x700+n, [0x00])
    NMT enter pre-operational (0x80)
    SDO: 0x6060 = 3 (profile velocity), 0x6083/0x6084/0x6085 ramps, 0x605A, 0x6007,
         0x1017 producer heartbeat, 0x1016:1 consumer heartbeat of the master,
         RPDO1 = 0x6040 controlword + 0x60FF target velocity, synchronous, event timer =
         RPDO timeout; TPDO1 = 0x6041 statusword + 0x606C velocity actual, on every SYNC;
         the other PDOs disabled
    NMT start (0x01)  ->  enable: walk every drive to OPERATION ENABLED (cia402 tables)

Per cycle (:meth:`WheelDrives.send`, :meth:`WheelDrives.read`, never block)::

    4 x RPDO 0x200+n [controlword u16, target velocity i32] (little endian)  +  SYNC 0x080 []
    the drives answer each SYNC with TPDO 0x180+n [statusword u16, velocity actual i32]

Units: ``drive = wheel_rad_s * direction * gear_ratio * counts_per_rev / (2 pi)`` [counts/s
at the motor] (``velocity_unit = "counts_per_s"``), or ``* gear_ratio * 60 / (2 pi)`` [motor
rpm] (``"rpm"``); ramps [rad/s^2] convert with the same factor.

Faults never raise from :meth:`~WheelDrives.send` / :meth:`~WheelDrives.read`: they are
latched as :class:`DriveFault` records in :attr:`DriveFeedback.faults` until
:meth:`~WheelDrives.fault_reset`; while running, the first fault also switches every drive
to quick stop (a Mecanum platform with one wheel dropping out would veer).
"""

from __future__ import annotations

import enum
import functools
import logging
import math
import struct
import threading
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, Final

import can
import canopen
from canopen.sdo.exceptions import SdoError

from iiwa_comanip.errors import CanBusError, ConfigError, DriveError
from iiwa_comanip.hw import cia402
from iiwa_comanip.hw.busload import check_bus_load
from iiwa_comanip.hw.cia402 import Goal, State, Timeouts
from iiwa_comanip.hw.emcy import describe as describe_emcy

if TYPE_CHECKING:
    from iiwa_comanip.runtime.config import CanSection

log = logging.getLogger(__name__)

#: Wheel order everywhere in the package.
WHEEL_NAMES: Final[tuple[str, ...]] = ("FL", "FR", "RR", "RL")

SYNC_COB_ID: Final[int] = 0x080
NMT_COB_ID: Final[int] = 0x000
RPDO1_COB_BASE: Final[int] = 0x200
TPDO1_COB_BASE: Final[int] = 0x180
HEARTBEAT_COB_BASE: Final[int] = 0x700
EMCY_COB_BASE: Final[int] = 0x080

# NMT command specifiers (CiA 301 7.2.8.3.1).
NMT_START: Final[int] = 0x01
NMT_STOP: Final[int] = 0x02
NMT_ENTER_PRE_OPERATIONAL: Final[int] = 0x80
NMT_RESET_NODE: Final[int] = 0x81
NMT_RESET_COMMUNICATION: Final[int] = 0x82
# NMT states in heartbeat messages.
NMT_STATE_BOOTUP: Final[int] = 0x00
NMT_STATE_STOPPED: Final[int] = 0x04
NMT_STATE_OPERATIONAL: Final[int] = 0x05
NMT_STATE_PRE_OPERATIONAL: Final[int] = 0x7F

MODE_PROFILE_VELOCITY: Final[int] = 3     # object 0x6060
TRANS_TYPE_SYNC: Final[int] = 1           # PDO transmission type: every SYNC
INT32_MAX: Final[int] = 2**31 - 1

#: RPDO1 / TPDO1 payload: u16 control/statusword + i32 velocity, little endian (6 bytes).
PDO_STRUCT: Final[struct.Struct] = struct.Struct("<Hi")

#: Receive-thread poll period: bounds how long ``close`` waits for the thread [s].
NOTIFIER_CYCLE_S: Final[float] = 0.1

VELOCITY_UNITS: Final[tuple[str, ...]] = ("counts_per_s", "rpm")


def default_eds_path() -> Path:
    """The shipped EDS of the wheel drive (``hw/canopen/wheel_drive.eds``)."""
    from iiwa_comanip.resources import hw_dir
    return hw_dir() / "canopen" / "wheel_drive.eds"


# ----------------------------------------------------------------------------- config


@dataclass(frozen=True)
class DriveConfig:
    """The four wheel drives and the CAN cycle. Durations [s], ramps in wheel [rad/s^2]."""

    #: CANopen node ids in wheel order FL, FR, RR, RL.
    node_ids: tuple[int, ...] = (1, 2, 3, 4)
    #: +1 / -1 per wheel: drive velocity sign for a positive (forward-rolling) wheel
    #: velocity. Left and right wheels are mounted mirrored.
    direction: tuple[int, ...] = (1, -1, -1, 1)
    #: Motor revolutions per wheel revolution.
    gear_ratio: float = 24.0
    #: Encoder increments per motor revolution (after quadrature).
    encoder_counts_per_rev: int = 4096
    #: Drive velocity unit of 0x60FF / 0x606C: "counts_per_s" or "rpm" (of the motor).
    velocity_unit: str = "counts_per_s"
    bitrate: int = 1_000_000
    cycle_hz: float = 200.0
    #: Node id of this master (its heartbeat COB-ID is 0x700 + id; the drives consume it).
    master_node_id: int = 0x7F
    master_heartbeat_period_s: float = 0.05
    #: Drives stop their wheel when the master heartbeat is missing this long (0x1016).
    master_heartbeat_timeout_s: float = 0.2
    #: Producer heartbeat period of every drive (0x1017).
    drive_heartbeat_period_s: float = 0.05
    #: The master reports a drive lost when its heartbeat is missing this long.
    drive_heartbeat_timeout_s: float = 0.2
    #: Drives stop their wheel when RPDOs stop for this long (RPDO event timer, 0x1400:5).
    rpdo_timeout_s: float = 0.1
    #: The master reports a drive whose TPDO is older than this while running.
    tpdo_timeout_s: float = 0.1
    profile_accel_rad_s2: float = 20.0
    profile_decel_rad_s2: float = 20.0
    quick_stop_decel_rad_s2: float = 40.0
    #: Commands are clamped to +- this wheel speed.
    max_wheel_rad_s: float = 40.0
    #: 0x6007 abort connection option code: 1 fault, 2 disable voltage, 3 quick stop.
    abort_connection_option: int = 3
    #: 0x605A quick stop option code: 2 = quick stop ramp then SWITCH ON DISABLED.
    quick_stop_option: int = 2
    #: Named timeouts of the blocking steps (see :class:`cia402.Timeouts`).
    bootup_timeout_s: float = 2.0
    sdo_timeout_s: float = 0.5
    transition_timeout_s: float = 0.5
    stop_timeout_s: float = 2.0
    #: Refuse to start above this worst-case bus load.
    max_bus_load: float = 0.70
    #: Quick-stop all drives on the first fault while running.
    stop_all_on_fault: bool = True
    #: EDS of the drives; ``None`` = the shipped ``hw/canopen/wheel_drive.eds``.
    eds_path: str | None = None
    #: Where this config came from (for error messages).
    source: str = field(default="<DriveConfig>", compare=False)

    def __post_init__(self) -> None:
        def bad(key: str, allowed: str) -> ConfigError:
            return ConfigError(self.source, f"drives.{key}", getattr(self, key), allowed)

        object.__setattr__(self, "node_ids", tuple(int(n) for n in self.node_ids))
        object.__setattr__(self, "direction", tuple(int(d) for d in self.direction))
        if len(self.node_ids) != 4 or len(set(self.node_ids)) != 4 or not all(1 <= n <= 127 for n in self.node_ids):
            raise bad("node_ids", "4 distinct node ids in 1..127, wheel order FL, FR, RR, RL")
        if len(self.direction) != 4 or any(d not in (1, -1) for d in self.direction):
            raise bad("direction", "4 values, each +1 or -1")
        if not 1 <= self.master_node_id <= 127 or self.master_node_id in self.node_ids:
            raise bad("master_node_id", "a node id in 1..127 not used by a drive")
        if self.velocity_unit not in VELOCITY_UNITS:
            raise bad("velocity_unit", f"one of {', '.join(VELOCITY_UNITS)}")
        if self.bitrate not in (125_000, 250_000, 500_000, 800_000, 1_000_000):
            raise bad("bitrate", "a CANopen bitrate: 125000, 250000, 500000, 800000 or 1000000")
        positive = ("gear_ratio", "encoder_counts_per_rev", "cycle_hz", "master_heartbeat_period_s",
                    "master_heartbeat_timeout_s", "drive_heartbeat_period_s", "drive_heartbeat_timeout_s",
                    "rpdo_timeout_s", "tpdo_timeout_s", "profile_accel_rad_s2", "profile_decel_rad_s2",
                    "quick_stop_decel_rad_s2", "max_wheel_rad_s", "bootup_timeout_s", "sdo_timeout_s",
                    "transition_timeout_s", "stop_timeout_s", "max_bus_load")
        for key in positive:
            value = getattr(self, key)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise bad(key, "a finite number > 0")
        for key in ("master_heartbeat_period_s", "drive_heartbeat_period_s", "master_heartbeat_timeout_s",
                    "rpdo_timeout_s"):
            if getattr(self, key) * 1000 > 65535:
                raise bad(key, "at most 65.535 s (16-bit milliseconds in the object dictionary)")
        if self.drive_heartbeat_timeout_s <= self.drive_heartbeat_period_s:
            raise bad("drive_heartbeat_timeout_s", "longer than drive_heartbeat_period_s")
        if self.master_heartbeat_timeout_s <= self.master_heartbeat_period_s:
            raise bad("master_heartbeat_timeout_s", "longer than master_heartbeat_period_s")
        if self.rpdo_timeout_s <= 1.0 / self.cycle_hz:
            raise bad("rpdo_timeout_s", "longer than one cycle (1 / cycle_hz)")
        if self.abort_connection_option not in (0, 1, 2, 3):
            raise bad("abort_connection_option", "0 (none), 1 (fault), 2 (disable voltage) or 3 (quick stop)")
        if self.quick_stop_option not in (0, 1, 2, 5, 6):
            raise bad("quick_stop_option", "0, 1, 2, 5 or 6 (CiA 402 0x605A)")
        if self.units_per_rad_s * self.max_wheel_rad_s > INT32_MAX:
            raise bad("max_wheel_rad_s", "small enough that the drive velocity fits in int32")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "<mapping>") -> DriveConfig:
        """Build from a TOML table (``[drives]``); unknown keys are a :class:`ConfigError`."""
        known = {f.name for f in fields(cls)} - {"source"}
        for key in data:
            if key not in known:
                raise ConfigError(source, f"drives.{key}", data[key], f"one of {', '.join(sorted(known))}")
        kwargs = dict(data)
        for key in ("node_ids", "direction"):
            if key in kwargs:
                kwargs[key] = tuple(kwargs[key])
        try:
            return cls(**kwargs, source=source)
        except (TypeError, ValueError) as exc:
            raise ConfigError(source, "drives", dict(data), "valid drive settings", str(exc)) from exc

    @classmethod
    def from_can_section(cls, can_section: CanSection, cycle_hz: float, source: str = "config") -> DriveConfig:
        """From ``runtime.config``'s ``[can]`` section (duck-typed) and the loop rate [Hz].

        One heartbeat period for master and drives; ``consumer_timeout_ms`` is both the drives'
        timeout on the master's heartbeat and the master's timeout on theirs.
        """
        c = can_section
        return cls(
            node_ids=tuple(c.node_ids), direction=tuple(c.directions), gear_ratio=float(c.gear_ratio),
            encoder_counts_per_rev=int(c.encoder_counts_per_rev), velocity_unit=str(c.velocity_unit),
            bitrate=int(c.bitrate), cycle_hz=float(cycle_hz),
            master_heartbeat_period_s=c.heartbeat_period_ms / 1000.0,
            drive_heartbeat_period_s=c.heartbeat_period_ms / 1000.0,
            master_heartbeat_timeout_s=c.consumer_timeout_ms / 1000.0,
            drive_heartbeat_timeout_s=c.consumer_timeout_ms / 1000.0,
            rpdo_timeout_s=c.rpdo_timeout_ms / 1000.0,
            tpdo_timeout_s=max(c.rpdo_timeout_ms / 1000.0, 2.0 / cycle_hz),
            profile_accel_rad_s2=float(c.profile_accel_rad_s2), profile_decel_rad_s2=float(c.profile_decel_rad_s2),
            quick_stop_decel_rad_s2=float(c.quick_stop_decel_rad_s2), max_bus_load=float(c.bus_load_limit),
            source=source,
        )

    @property
    def units_per_rad_s(self) -> float:
        """Drive velocity units per wheel [rad/s] (without the direction sign)."""
        motor_rev_per_rad = self.gear_ratio / (2.0 * math.pi)
        if self.velocity_unit == "rpm":
            return motor_rev_per_rad * 60.0
        return motor_rev_per_rad * self.encoder_counts_per_rev

    @property
    def timeouts(self) -> Timeouts:
        return Timeouts(bootup_s=self.bootup_timeout_s, sdo_s=self.sdo_timeout_s,
                        transition_s=self.transition_timeout_s, stop_s=self.stop_timeout_s)

    def accel_units(self, rad_s2: float) -> int:
        """A wheel acceleration [rad/s^2] in drive units per second (u32, >= 1)."""
        return max(1, min(2**32 - 1, round(rad_s2 * self.units_per_rad_s)))

    def resolved_eds_path(self) -> Path:
        return Path(self.eds_path) if self.eds_path else default_eds_path()


# ----------------------------------------------------------------------------- frames


def encode_rpdo(controlword: int, target_velocity: int) -> bytes:
    """RPDO1 payload: controlword (u16) + target velocity (i32), little endian."""
    return PDO_STRUCT.pack(controlword, target_velocity)


def decode_tpdo(data: bytes | bytearray) -> tuple[int, int]:
    """TPDO1 payload -> (statusword, velocity actual [drive units])."""
    return PDO_STRUCT.unpack_from(data)


def nmt_frame(command: int, node_id: int) -> tuple[int, bytes]:
    """(COB-ID, payload) of an NMT command; node 0 addresses all nodes."""
    return NMT_COB_ID, bytes((command, node_id))


def wheel_to_drive(wheel_rad_s: float, scale: float, limit: int) -> int:
    """Wheel velocity [rad/s] -> drive units, rounded, clamped to ``+-limit``; NaN -> 0."""
    units = wheel_rad_s * scale
    if -limit <= units <= limit:
        return round(units)
    if units != units:          # NaN
        return 0
    return limit if units > 0 else -limit


# ----------------------------------------------------------------------------- results


class FaultCode(enum.StrEnum):
    """What went wrong; the ``code`` of a :class:`DriveFault` / :class:`DriveError`."""

    EMCY = "emcy"                      # the drive sent an emergency message
    FAULT_BIT = "fault_bit"            # statusword bit 3 (FAULT / FAULT REACTION ACTIVE)
    LEFT_ENABLED = "left_enabled"      # the drive left OPERATION ENABLED on its own
    HEARTBEAT_LOST = "heartbeat_lost"  # no heartbeat within drive_heartbeat_timeout_s
    NMT_STATE = "nmt_state"            # the drive rebooted or is not OPERATIONAL
    TPDO_TIMEOUT = "tpdo_timeout"      # no TPDO within tpdo_timeout_s
    CAN_SEND = "can_send_error"        # bus.send raised can.CanError
    BUS_ERROR = "bus_error"            # error frame (bus-off, no ACK, ...) or receive failure
    BAD_COMMAND = "bad_command"        # non-finite wheel velocity command (sent as 0)
    NO_BOOTUP = "no_bootup"            # start: no boot-up message
    SDO = "sdo"                        # start: SDO configuration failed
    TRANSITION_TIMEOUT = "transition_timeout"  # start/enable: state machine stuck


@dataclass(frozen=True, slots=True)
class DriveFault:
    """One latched fault. ``node_id`` 0 = the bus itself (SYNC send, error frames)."""

    node_id: int
    code: FaultCode
    reason: str
    wheel: str = ""
    emcy_code: int | None = None
    t_s: float = 0.0

    def as_error(self) -> DriveError:
        return DriveError(self.node_id, str(self.code), self.reason)


@dataclass(frozen=True, slots=True)
class DriveFeedback:
    """What :meth:`WheelDrives.read` returns, wheel order FL, FR, RR, RL."""

    #: Wheel velocities from the latest TPDOs [rad/s] (direction sign applied).
    wheel_rad_s: tuple[float, ...]
    #: CiA 402 state of each drive (``UNKNOWN`` before the first TPDO).
    states: tuple[State, ...]
    statuswords: tuple[int, ...]
    #: Latched faults since the last ``fault_reset`` (empty when healthy).
    faults: tuple[DriveFault, ...]
    #: Every drive is in OPERATION ENABLED and the master wants it there.
    enabled: bool
    t_s: float

    @property
    def ok(self) -> bool:
        return not self.faults


_BUS_ERROR_CLASSES: Final[tuple[tuple[int, str], ...]] = (
    (0x040, "bus-off"),
    (0x020, "no ACK on transmission"),
    (0x004, "controller problem (error passive / overflow)"),
    (0x080, "bus error"),
    (0x010, "transceiver status"),
    (0x008, "protocol violation"),
    (0x001, "TX timeout"),
)


def describe_error_frame(arbitration_id: int) -> str | None:
    """SocketCAN error class bits -> reason; ``None`` for benign classes (lost arbitration, restart)."""
    reasons = [text for bit, text in _BUS_ERROR_CLASSES if arbitration_id & bit]
    return ", ".join(reasons) if reasons else None


class _BusListener(can.Listener):
    """Error frames and receive failures -> bus faults (canopen ignores error frames)."""

    def __init__(self, drives: WheelDrives) -> None:
        self._drives = drives

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            reason = describe_error_frame(msg.arbitration_id)
            if reason:
                self._drives._record(0, FaultCode.BUS_ERROR, f"CAN error frame: {reason}")

    def on_error(self, exc: Exception) -> None:
        self._drives._record(0, FaultCode.BUS_ERROR, f"CAN receive failed: {exc}")

    def stop(self) -> None:
        pass


# ----------------------------------------------------------------------------- master


class WheelDrives:
    """CANopen master of the four wheel drives.

    ``bus`` is any python-can bus; the caller owns it (``close`` does not shut it down).
    Blocking: ``start``, ``enable``, ``shutdown``, ``close``. Per cycle, never blocking and
    never raising for device faults: ``send``, ``read``; ``quick_stop`` and ``fault_reset``
    are non-blocking too.
    """

    def __init__(self, bus: can.BusABC, config: DriveConfig | None = None, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config if config is not None else DriveConfig()
        self._bus = bus
        self._clock = clock
        cfg = self.config
        n = len(cfg.node_ids)
        self._n = n
        self._network = canopen.Network(bus)
        self._network.listeners.append(_BusListener(self))  # type: ignore[arg-type]  # any can.Listener works
        eds = str(cfg.resolved_eds_path())
        self._nodes: list[canopen.RemoteNode] = []
        for i, node_id in enumerate(cfg.node_ids):
            node = canopen.RemoteNode(node_id, eds)
            node.sdo.RESPONSE_TIMEOUT = cfg.sdo_timeout_s
            self._network.add_node(node)
            node.nmt.add_heartbeat_callback(functools.partial(self._on_heartbeat, i))
            node.emcy.add_callback(functools.partial(self._on_emcy, i))
            self._nodes.append(node)
        # Latest TPDO contents and monitor times, written by the notifier thread.
        self._statusword = [0] * n
        self._velocity_units = [0] * n
        self._tpdo_t: list[float] = [0.0] * n
        self._hb_t: list[float] = [0.0] * n
        self._hb_state: list[int | None] = [None] * n
        self._bootup = [threading.Event() for _ in range(n)]
        self._last_emcy: list[str] = [""] * n
        # Per-cycle frames, preallocated.
        self._rpdo_msgs = [can.Message(arbitration_id=RPDO1_COB_BASE + nid, data=bytearray(6),
                                       is_extended_id=False) for nid in cfg.node_ids]
        self._sync_msg = can.Message(arbitration_id=SYNC_COB_ID, data=bytearray(), is_extended_id=False)
        scale = cfg.units_per_rad_s
        self._scale = [d * scale for d in cfg.direction]
        self._inv_scale = [1.0 / s for s in self._scale]
        self._limit_units = int(cfg.max_wheel_rad_s * scale)
        # Master state.
        self._goal = Goal.DISABLED
        self._fault_reset_pending = False
        self._reset_grace_until = 0.0
        self._pdo_live = False      # NMT started: TPDOs expected, monitors armed
        self._running = False       # enable() succeeded: faults quick-stop everything
        self._armed_t = 0.0
        self._faults: dict[tuple[int, FaultCode], DriveFault] = {}
        self._faults_view: tuple[DriveFault, ...] = ()
        self._faults_lock = threading.Lock()
        self._heartbeat_task: canopen.network.PeriodicMessageTask | None = None
        self._closed = False
        self._network.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
        self._network.connect()

    # ------------------------------------------------------------------ notifier thread

    def _on_heartbeat(self, i: int, nmt_state: int) -> None:
        self._hb_t[i] = self._clock()
        self._hb_state[i] = nmt_state
        if nmt_state == NMT_STATE_BOOTUP:
            self._bootup[i].set()
            if self._pdo_live:
                self._record_node(i, FaultCode.NMT_STATE, "drive rebooted (boot-up message while running)")

    def _on_emcy(self, i: int, emcy: canopen.emcy.EmcyError) -> None:
        if emcy.code & 0xFF00 == 0:       # error reset / no error
            return
        reason = f"EMCY 0x{emcy.code:04X}: {describe_emcy(emcy.code)} (error register 0x{emcy.register:02X})"
        self._last_emcy[i] = reason
        self._record_node(i, FaultCode.EMCY, reason, emcy_code=emcy.code)

    def _on_tpdo(self, i: int, pdo_map: canopen.pdo.PdoMap) -> None:
        data = pdo_map.data
        if len(data) >= 6:
            self._statusword[i], self._velocity_units[i] = PDO_STRUCT.unpack_from(data)
            self._tpdo_t[i] = self._clock()

    # ------------------------------------------------------------------ faults

    def _record(self, node_id: int, code: FaultCode, reason: str, *, emcy_code: int | None = None) -> None:
        key = (node_id, code)
        if key in self._faults:
            return
        wheel = ""
        if node_id in self.config.node_ids:
            wheel = WHEEL_NAMES[self.config.node_ids.index(node_id)]
        fault = DriveFault(node_id, code, reason, wheel, emcy_code, self._clock())
        with self._faults_lock:
            if key in self._faults:
                return
            self._faults[key] = fault
            self._faults_view = tuple(self._faults.values())
        log.warning("drive fault: node %d (%s): %s: %s", node_id, wheel or "bus", code, reason)
        if self._running and self.config.stop_all_on_fault:
            self._goal = Goal.QUICK_STOP

    def _record_node(self, i: int, code: FaultCode, reason: str, *, emcy_code: int | None = None) -> None:
        self._record(self.config.node_ids[i], code, reason, emcy_code=emcy_code)

    def _check(self, now: float, *, states: bool) -> None:
        """Time- and state-based fault checks (the loop thread; a few comparisons when healthy)."""
        cfg = self.config
        if self._pdo_live:
            # monitors count from the latest of "armed" (NMT start) and the last frame
            armed = self._armed_t
            hb_deadline = now - cfg.drive_heartbeat_timeout_s
            tpdo_deadline = now - cfg.tpdo_timeout_s
            settled = armed < hb_deadline
            hb_t, hb_state, tpdo_t = self._hb_t, self._hb_state, self._tpdo_t
            for i in range(self._n):
                if hb_t[i] < hb_deadline and armed < hb_deadline:
                    self._record_node(i, FaultCode.HEARTBEAT_LOST,
                                      f"no heartbeat for more than {cfg.drive_heartbeat_timeout_s:g} s")
                elif settled and hb_state[i] != NMT_STATE_OPERATIONAL and hb_state[i] is not None:
                    self._record_node(i, FaultCode.NMT_STATE,
                                      f"NMT state 0x{hb_state[i]:02X} instead of OPERATIONAL")
                if tpdo_t[i] < tpdo_deadline and armed < tpdo_deadline:
                    self._record_node(i, FaultCode.TPDO_TIMEOUT,
                                      f"no TPDO (statusword) for more than {cfg.tpdo_timeout_s:g} s")
            if self._heartbeat_dead():
                self._record(0, FaultCode.CAN_SEND, "master heartbeat producer stopped after a send error")
        if states and self._running:
            in_reset = now < self._reset_grace_until
            want_enabled = self._goal is Goal.OPERATION_ENABLED
            for i, sw in enumerate(self._statusword):
                if sw & cia402.SW_FAULT:
                    if in_reset:
                        continue            # the fault reset is on its way
                    state = cia402.state_of(sw)
                    self._record_node(i, FaultCode.FAULT_BIT, f"statusword 0x{sw:04X} ({state.label})"
                                      + (f"; last {self._last_emcy[i]}" if self._last_emcy[i] else ""))
                elif want_enabled and sw & 0x6F != 0x27:        # not OPERATION ENABLED
                    self._record_node(i, FaultCode.LEFT_ENABLED,
                                      f"drive left OPERATION ENABLED: now {cia402.state_of(sw).label}")

    # ------------------------------------------------------------------ per cycle

    def send(self, wheel_rad_s: Sequence[float]) -> None:
        """One cycle: the four RPDOs (controlword + target velocity) and one SYNC. Never blocks.

        Velocities [rad/s], wheel order FL, FR, RR, RL; clamped to ``max_wheel_rad_s``.
        Only drives in OPERATION ENABLED with the goal "operation enabled" get a nonzero
        target. A ``can.CanError`` becomes a :class:`DriveFault` (``can_send_error``).
        """
        if not self._pdo_live:
            return
        table = cia402.CONTROLWORD_BY_STATE[self._goal]
        move = self._goal is Goal.OPERATION_ENABLED
        reset = self._fault_reset_pending
        self._fault_reset_pending = False
        statusword = self._statusword
        scale = self._scale
        limit = self._limit_units
        send = self._bus.send
        op_enabled = State.OPERATION_ENABLED
        for i, msg in enumerate(self._rpdo_msgs):
            state = cia402.STATE_BY_LOW_BITS[statusword[i] & 0x7F]
            cw = table[state]
            if reset and state is State.FAULT:
                cw = cia402.Command.FAULT_RESET
            velocity = 0
            if move and state is op_enabled:
                velocity = wheel_to_drive(wheel_rad_s[i], scale[i], limit)
                if velocity == 0 and wheel_rad_s[i] != wheel_rad_s[i]:
                    self._record_node(i, FaultCode.BAD_COMMAND, "non-finite wheel velocity command (sent 0)")
            PDO_STRUCT.pack_into(msg.data, 0, cw, velocity)
            try:
                send(msg)
            except can.CanError as exc:
                self._record_node(i, FaultCode.CAN_SEND, f"sending RPDO 0x{msg.arbitration_id:03X}: {exc}")
        try:
            send(self._sync_msg)
        except can.CanError as exc:
            self._record(0, FaultCode.CAN_SEND, f"sending SYNC: {exc}")

    def read(self) -> DriveFeedback:
        """Wheel velocities and states from the latest TPDOs, and the latched faults. Never raises."""
        now = self._clock()
        self._check(now, states=True)
        sw = tuple(self._statusword)
        table = cia402.STATE_BY_LOW_BITS
        states = (table[sw[0] & 0x7F], table[sw[1] & 0x7F], table[sw[2] & 0x7F], table[sw[3] & 0x7F])
        vel = self._velocity_units
        inv = self._inv_scale
        wheel = (vel[0] * inv[0], vel[1] * inv[1], vel[2] * inv[2], vel[3] * inv[3])
        enabled = self._goal is Goal.OPERATION_ENABLED and states.count(State.OPERATION_ENABLED) == 4
        return DriveFeedback(wheel, states, sw, self._faults_view, enabled, now)

    def quick_stop(self) -> None:
        """Quick stop every drive now (one extra RPDO batch + SYNC) and keep them stopped.

        The drives ramp to 0 with the quick-stop deceleration; ``enable`` moves again.
        """
        self._goal = Goal.QUICK_STOP
        self.send((0.0,) * self._n)

    def fault_reset(self) -> None:
        """Clear the latched faults; the next ``send`` carries a fault reset (0x80) to drives
        in FAULT. The goal is unchanged: after a fault it is quick stop, so ``enable`` is
        needed to move again. Conditions still present are reported again by ``read``."""
        with self._faults_lock:
            self._faults.clear()
            self._faults_view = ()
        for i, node in enumerate(self._nodes):
            node.emcy.reset()
            self._last_emcy[i] = ""
        self._fault_reset_pending = True
        self._reset_grace_until = self._clock() + self.config.transition_timeout_s

    # ------------------------------------------------------------------ blocking steps

    def start(self, timeout_s: float | None = None) -> None:
        """Boot and enable all drives (blocking; NOT in the loop).

        Raises :class:`~iiwa_comanip.errors.BusLoadError` if the cycle would load the bus
        above ``max_bus_load``, :class:`~iiwa_comanip.errors.CanBusError` if sending fails,
        :class:`~iiwa_comanip.errors.DriveError` (node id, code,
        reason) if a drive does not boot, rejects its configuration or does not reach
        OPERATION ENABLED. ``timeout_s`` bounds the enable phase (default: 4 transitions).
        """
        cfg = self.config
        check_bus_load(cfg, cfg.max_bus_load)
        t = cfg.timeouts
        self._running = False
        self._pdo_live = False
        self._goal = Goal.DISABLED
        self._start_master_heartbeat()
        try:
            for event in self._bootup:
                event.clear()
            for node in self._nodes:
                self._nmt(node, NMT_RESET_COMMUNICATION)
            deadline = self._clock() + t.bootup_s
            for i, node in enumerate(self._nodes):
                if not self._bootup[i].wait(max(0.0, deadline - self._clock())):
                    raise DriveError(node_id_of(node), str(FaultCode.NO_BOOTUP),
                                     f"no boot-up message within {t.bootup_s:g} s after NMT reset "
                                     f"communication (powered? wired? node id {node.id}?)")
            for node in self._nodes:
                self._nmt(node, NMT_ENTER_PRE_OPERATIONAL)
            for i, node in enumerate(self._nodes):
                self._configure(i, node)
            now = self._clock()
            self._armed_t = now
            for i in range(self._n):
                self._statusword[i] = 0
                self._velocity_units[i] = 0
            with self._faults_lock:
                self._faults.clear()
                self._faults_view = ()
            for node in self._nodes:
                self._nmt(node, NMT_START)
            self._pdo_live = True
            self.enable(timeout_s)
        except can.CanError as exc:
            self._safe_stop_after_failure()
            raise CanBusError(str(getattr(self._bus, "channel_info", "?")), f"during start: {exc}") from exc
        except BaseException:
            self._safe_stop_after_failure()
            raise

    def enable(self, timeout_s: float | None = None) -> None:
        """Walk every drive to OPERATION ENABLED (blocking), sending zero velocity.

        Clears latched faults and pulses a fault reset first (an explicit enable is the
        operator's decision to drive again). Raises :class:`DriveError` naming the node,
        the state it is stuck in and the last EMCY if a transition takes longer than
        ``transition_timeout_s`` or communication fails.
        """
        cfg = self.config
        if not self._pdo_live:
            raise DriveError(0, "not_started", "enable() before start()")
        t = cfg.timeouts
        period = 1.0 / cfg.cycle_hz
        zeros = (0.0,) * self._n
        self._running = False
        self.fault_reset()
        self._goal = Goal.OPERATION_ENABLED
        start = self._clock()
        overall = timeout_s if timeout_s is not None else 4 * t.transition_s + 2 * cfg.tpdo_timeout_s
        last_state = [cia402.state_of(s) for s in self._statusword]
        changed_t = [start] * self._n
        while True:
            self.send(zeros)
            time.sleep(period)
            now = self._clock()
            self._check(now, states=False)
            for fault in self._faults_view:
                if fault.code in (FaultCode.HEARTBEAT_LOST, FaultCode.NMT_STATE, FaultCode.CAN_SEND,
                                  FaultCode.BUS_ERROR):
                    raise fault.as_error()
            states = [cia402.state_of(s) for s in self._statusword]
            if all(s is State.OPERATION_ENABLED for s in states):
                with self._faults_lock:          # TPDO gaps during boot do not count
                    self._faults.clear()
                    self._faults_view = ()
                self._running = True
                log.info("wheel drives %s: OPERATION ENABLED", list(cfg.node_ids))
                return
            for i, state in enumerate(states):
                if state is not last_state[i]:
                    last_state[i] = state
                    changed_t[i] = now
                elif state is not State.OPERATION_ENABLED and (now - changed_t[i] > t.transition_s
                                                               or now - start > overall):
                    # (a drive already enabled waits for the others: it is never the one to blame)
                    raise self._stuck_error(i, state, t.transition_s)

    def _stuck_error(self, i: int, state: State, limit_s: float) -> DriveError:
        node_id = self.config.node_ids[i]
        cw = cia402.controlword_toward(Goal.OPERATION_ENABLED, state)
        if state is State.UNKNOWN:
            reason = f"no statusword (TPDO 0x{TPDO1_COB_BASE + node_id:03X}) within {limit_s:g} s"
        elif state is State.FAULT:
            reason = "stays in FAULT after fault reset"
        else:
            reason = (f"stuck in {state.label} for {limit_s:g} s on the way to OPERATION ENABLED "
                      f"(controlword 0x{cw:04X} refused or ignored)")
        if self._last_emcy[i]:
            reason += f"; last {self._last_emcy[i]}"
        return DriveError(node_id, str(FaultCode.TRANSITION_TIMEOUT), reason)

    def shutdown(self, timeout_s: float | None = None) -> DriveFeedback:
        """Stop the wheels (quick stop ramp), disable, NMT stop. Blocking; never raises."""
        period = 1.0 / self.config.cycle_hz
        limit = timeout_s if timeout_s is not None else self.config.stop_timeout_s
        self._running = False
        if self._pdo_live:
            self._goal = Goal.QUICK_STOP
            zeros = (0.0,) * self._n
            done = cia402.GOAL_STATES[Goal.DISABLED]
            end = self._clock() + limit
            stale_s = self.config.tpdo_timeout_s
            while (now := self._clock()) < end:
                self.send(zeros)
                time.sleep(period)
                # a drive that no longer answers cannot be waited for (it stops by itself)
                if all(cia402.state_of(s) in done or now - t > stale_s
                       for s, t in zip(self._statusword, self._tpdo_t)):
                    break
            else:
                log.warning("wheel drives: not all stopped within %.3g s: %s", limit,
                            [cia402.state_of(s).label for s in self._statusword])
            self._goal = Goal.DISABLED
            self.send(zeros)
            self._pdo_live = False
        for node in self._nodes:
            try:
                self._nmt(node, NMT_STOP)
            except can.CanError as exc:
                self._record(node_id_of(node), FaultCode.CAN_SEND, f"sending NMT stop: {exc}")
        return self.read()

    def close(self) -> None:
        """Shut down if running, stop the heartbeat producer and the receive thread.

        The bus stays open (the caller owns it). Idempotent; never raises."""
        if self._closed:
            return
        if self._pdo_live:
            self.shutdown()
        self._stop_master_heartbeat()
        notifier = self._network.notifier
        if notifier is not None:
            notifier.stop(timeout=2.0)
        self._closed = True

    def __enter__(self) -> WheelDrives:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ helpers

    @property
    def goal(self) -> Goal:
        return self._goal

    @property
    def network(self) -> canopen.Network:
        return self._network

    def _nmt(self, node: canopen.RemoteNode, command: int) -> None:
        node.nmt.send_command(command)

    def _heartbeat_dead(self) -> bool:
        """python-can's thread-based cyclic task (interfaces without a kernel broadcast manager,
        e.g. ``virtual``) ends on the first send error; SocketCAN's BCM task does not."""
        task = self._heartbeat_task
        return task is not None and bool(getattr(task._task, "stopped", False))

    def _start_master_heartbeat(self) -> None:
        if self._heartbeat_dead():
            self._heartbeat_task = None
        if self._heartbeat_task is None:
            cfg = self.config
            self._heartbeat_task = self._network.send_periodic(
                HEARTBEAT_COB_BASE + cfg.master_node_id, bytes([NMT_STATE_OPERATIONAL]), cfg.master_heartbeat_period_s)

    def _stop_master_heartbeat(self) -> None:
        if self._heartbeat_task is not None:
            self._heartbeat_task.stop()
            self._heartbeat_task = None

    def _safe_stop_after_failure(self) -> None:
        self._running = False
        try:
            if self._pdo_live:
                self._goal = Goal.QUICK_STOP
                self.send((0.0,) * self._n)
            for node in self._nodes:
                self._nmt(node, NMT_STOP)
        except (can.CanError, OSError) as exc:
            log.warning("wheel drives: stopping after a failed start: %s", exc)
        self._pdo_live = False

    def _configure(self, i: int, node: canopen.RemoteNode) -> None:
        """SDO configuration of one drive in PRE-OPERATIONAL (see the module docstring)."""
        cfg = self.config
        ms = lambda s: int(round(s * 1000))  # noqa: E731
        steps: list[tuple[str, Callable[[], None]]] = [
            ("0x6060 modes of operation = 3 (profile velocity)",
             lambda: setattr(node.sdo[0x6060], "raw", MODE_PROFILE_VELOCITY)),
            ("0x6083 profile acceleration",
             lambda: setattr(node.sdo[0x6083], "raw", cfg.accel_units(cfg.profile_accel_rad_s2))),
            ("0x6084 profile deceleration",
             lambda: setattr(node.sdo[0x6084], "raw", cfg.accel_units(cfg.profile_decel_rad_s2))),
            ("0x6085 quick stop deceleration",
             lambda: setattr(node.sdo[0x6085], "raw", cfg.accel_units(cfg.quick_stop_decel_rad_s2))),
            ("0x605A quick stop option code",
             lambda: setattr(node.sdo[0x605A], "raw", cfg.quick_stop_option)),
            ("0x6007 abort connection option code",
             lambda: setattr(node.sdo[0x6007], "raw", cfg.abort_connection_option)),
            ("0x1017 producer heartbeat time",
             lambda: setattr(node.sdo[0x1017], "raw", ms(cfg.drive_heartbeat_period_s))),
            ("0x1016:1 consumer heartbeat time (master)",
             lambda: setattr(node.sdo[0x1016][1], "raw",
                             (cfg.master_node_id << 16) | ms(cfg.master_heartbeat_timeout_s))),
            ("RPDO1 = controlword + target velocity", lambda: self._configure_rpdo(node)),
            ("TPDO1 = statusword + velocity actual", lambda: self._configure_tpdo(i, node)),
        ]
        for what, step in steps:
            try:
                step()
            except (SdoError, KeyError, ValueError) as exc:
                raise DriveError(node_id_of(node), str(FaultCode.SDO), f"writing {what}: {exc}") from exc

    def _configure_rpdo(self, node: canopen.RemoteNode) -> None:
        _map_pdo1(node.rpdo, RPDO1_COB_BASE + node_id_of(node), (0x6040, 0x60FF),
                  event_timer_ms=int(round(self.config.rpdo_timeout_s * 1000)))

    def _configure_tpdo(self, i: int, node: canopen.RemoteNode) -> None:
        tpdo = _map_pdo1(node.tpdo, TPDO1_COB_BASE + node_id_of(node), (0x6041, 0x606C))   # save() subscribes it
        if not tpdo.callbacks:
            tpdo.add_callback(functools.partial(self._on_tpdo, i))


def node_id_of(node: canopen.RemoteNode) -> int:
    """The node id of a node the master (or the mock drives) created with one."""
    if node.id is None:
        raise DriveError(0, str(FaultCode.SDO), "CANopen node without a node id")
    return node.id


def pdo_maps(pdo: canopen.pdo.PdoBase) -> canopen.pdo.PdoMaps:
    """The PDO maps of a node's ``rpdo`` / ``tpdo`` (canopen creates them with the node)."""
    if pdo.map is None:
        raise DriveError(0, str(FaultCode.SDO), "CANopen PDO object without maps")
    return pdo.map


def _map_pdo1(maps: canopen.pdo.PdoBase, cob_id: int, objects: tuple[int, ...], *,
              event_timer_ms: int | None = None) -> canopen.pdo.PdoMap:
    """PDO 1 of ``maps`` (a node's ``rpdo`` or ``tpdo``) = ``objects``, on SYNC, at ``cob_id``;
    every other PDO of ``maps`` disabled. Written to the drive by SDO (``save``)."""
    for number, pdo_map in pdo_maps(maps).items():
        if number != 1:
            _disable_pdo(pdo_map)
    pdo = maps[1]
    pdo.clear()
    for index in objects:
        pdo.add_variable(index)
    pdo.cob_id = cob_id
    pdo.trans_type = TRANS_TYPE_SYNC
    if event_timer_ms is not None:
        pdo.event_timer = event_timer_ms
    pdo.enabled = True
    pdo.save()
    return pdo


def _disable_pdo(pdo_map: canopen.pdo.PdoMap) -> None:
    if pdo_map.cob_id is None:
        pdo_map.cob_id = pdo_map.predefined_cob_id or (int(pdo_map.com_record[1].od.default or 0) & 0x7FF)
    pdo_map.enabled = False
    pdo_map.clear()
    pdo_map.save()


# ----------------------------------------------------------------------------- CLI helper


def _main(argv: Sequence[str] | None = None) -> int:
    """``python -m iiwa_comanip.hw.drives``: start the drives, spin the wheels, print feedback."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m iiwa_comanip.hw.drives", description=_main.__doc__)
    parser.add_argument("--interface", default="socketcan")
    parser.add_argument("--channel", default="vcan0")
    parser.add_argument("--bitrate", type=int, default=None)
    parser.add_argument("--nodes", default="1,2,3,4", help="node ids FL,FR,RR,RL")
    parser.add_argument("--wheels", default="1,1,1,1", help="wheel velocities FL,FR,RR,RL [rad/s]")
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--config", default=None,
                        help="robot config TOML: node ids, directions, gear, encoder and timeouts from its [can] "
                             "section (bring-up: the wheel direction test); overrides --nodes and --bitrate")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    if args.config:
        from iiwa_comanip.runtime.config import load_config
        from iiwa_comanip.runtime.hardware import drive_config

        config = drive_config(load_config(args.config, load_paths=False))
    else:
        kwargs: dict[str, Any] = {"node_ids": tuple(int(x) for x in args.nodes.split(","))}
        if args.bitrate:
            kwargs["bitrate"] = args.bitrate
        config = DriveConfig(**kwargs)
    wheels = tuple(float(x) for x in args.wheels.split(","))
    bus = can.Bus(interface=args.interface, channel=args.channel, bitrate=config.bitrate)
    drives = WheelDrives(bus, config)
    try:
        drives.start()
        period = 1.0 / config.cycle_hz
        next_t = time.monotonic()
        end = next_t + args.seconds
        printed = 0.0
        while next_t < end:
            feedback = drives.read()
            drives.send(wheels)
            if next_t - printed >= 0.25:
                printed = next_t
                print(" ".join(f"{w:+.3f}" for w in feedback.wheel_rad_s),
                      [s.label for s in feedback.states], [f"{f.node_id}:{f.code}" for f in feedback.faults],
                      flush=True)
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        return 1 if drives.read().faults else 0
    except DriveError as exc:
        print(f"error: {exc}", flush=True)
        return 1
    finally:
        drives.close()
        bus.shutdown()


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(_main())

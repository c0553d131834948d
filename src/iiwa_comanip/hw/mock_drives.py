"""Four emulated CiA 402 wheel drives on any python-can bus.

Each :class:`MockDrive` is a ``canopen`` :class:`~canopen.LocalNode` built from the EDS in
``hw/canopen/wheel_drive.eds``: the library's SDO server answers from that object
dictionary, its NMT slave follows NMT commands and produces the heartbeat (0x1017), its
EMCY producer sends emergencies, and its PDO maps are read back from what the master
wrote (0x1400/0x1600, 0x1800/0x1A00) when the node is started. On top of it this module
emulates the drive:

* the CiA 402 state machine (:data:`iiwa_comanip.hw.cia402.TRANSITIONS`), driven by the
  controlword of the RPDO (applied on SYNC for synchronous RPDOs) or an SDO write;
* profile velocity mode: the actual velocity ramps toward 0x60FF with 0x6083 (speeding
  up) / 0x6084 (slowing down); quick stop and fault reaction ramp to 0 with 0x6085;
  outside OPERATION ENABLED / QUICK STOP ACTIVE the wheel also brakes with 0x6085;
* a TPDO (statusword + velocity actual) in answer to each SYNC;
* communication monitoring: the consumer heartbeat (0x1016:1) of the master and the RPDO
  event timer (0x1400:5), both armed by the first frame received; on a timeout the drive
  sends EMCY 0x8130 / 0x8250 and acts per 0x6007 (1 fault, 2 disable voltage, 3 quick
  stop), which stops the wheel and leaves OPERATION ENABLED;
* fault injection: :meth:`MockDrives.inject_fault` (EMCY + fault reaction -> FAULT),
  :meth:`MockDrives.silence` (no frames in or out: no heartbeat, no SDO, no TPDO),
  :meth:`MockDrives.refuse_transition` (the drive never enters a given state).

Time comes from ``clock`` (default :func:`time.monotonic`); a tick thread (period
``tick_s``) advances the ramps and checks the timeouts. With ``tick_s=None`` there is no
thread and a test calls :meth:`MockDrives.step` with its own clock.
"""

from __future__ import annotations

import functools
import logging
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable

import can
import canopen
from canopen.objectdictionary import ODVariable

from iiwa_comanip.hw import cia402
from iiwa_comanip.hw.cia402 import Command, State
from iiwa_comanip.hw.drives import (
    HEARTBEAT_COB_BASE, NMT_COB_ID, NOTIFIER_CYCLE_S, NMT_RESET_COMMUNICATION, NMT_RESET_NODE, SYNC_COB_ID, DriveConfig,
    pdo_maps,
)
from iiwa_comanip.hw.emcy import error_register_for

log = logging.getLogger(__name__)

EMCY_HEARTBEAT: int = 0x8130   # life guard error or heartbeat error
EMCY_RPDO_TIMEOUT: int = 0x8250
_I16 = struct.Struct("<h")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")

#: Objects whose value the emulation owns (SDO reads come from the drive state).
_LIVE_OBJECTS = (0x6041, 0x606C, 0x6061, 0x603F, 0x1001, 0x6040, 0x60FF)


@dataclass
class MockDrive:
    """State of one emulated drive (read it through :class:`MockDrives` methods)."""

    node_id: int
    wheel: int
    node: canopen.LocalNode
    state: State = State.NOT_READY_TO_SWITCH_ON
    controlword: int = 0
    target_units: int = 0
    velocity_units: float = 0.0
    pending: tuple[int, int] | None = None     # synchronous RPDO waiting for SYNC
    error_code: int = 0
    error_register: int = 0
    persistent_fault: bool = False
    silent: bool = False
    refused: set[State] = field(default_factory=set)
    last_master_hb_t: float | None = None      # None = consumer not armed
    last_rpdo_t: float | None = None           # None = RPDO deadline not armed
    last_t: float = 0.0
    sync_count: int = 0
    #: (time [s], event) log: "boot", "heartbeat timeout", "rpdo timeout", "fault 0x2310", ...
    events: list[tuple[float, str]] = field(default_factory=list)

    def statusword(self) -> int:
        sw = cia402.STATUSWORD_OF_STATE.get(self.state, 0) | cia402.SW_REMOTE
        if abs(self.velocity_units) < 0.5:
            sw |= cia402.SW_SPEED_ZERO
        if self.state is State.OPERATION_ENABLED and abs(self.velocity_units - self.target_units) < 0.5:
            sw |= cia402.SW_TARGET_REACHED
        return sw


class MockDrives:
    """The four emulated drives on ``bus`` (the caller owns the bus)."""

    def __init__(self, bus: can.BusABC, config: DriveConfig | None = None, eds_path: str | Path | None = None,
                 *, clock: Callable[[], float] = time.monotonic, tick_s: float | None = 0.002) -> None:
        self.config = config if config is not None else DriveConfig()
        self._bus = bus
        self._eds = str(eds_path) if eds_path is not None else str(self.config.resolved_eds_path())
        self._clock = clock
        self._tick_s = tick_s
        self._lock = threading.RLock()
        self._network = canopen.Network(bus)
        self._drives: dict[int, MockDrive] = {}
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._started = False
        self._units_per_rad_s = self.config.units_per_rad_s
        self._rpdo_monitoring = True

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> MockDrives:
        """Create the nodes, boot them (boot-up message, PRE-OPERATIONAL) and start the tick thread."""
        if self._started:
            return self
        net = self._network
        net.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
        net.connect()
        now = self._clock()
        for wheel, node_id in enumerate(self.config.node_ids):
            node = net.create_node(node_id, self._eds)
            drive = MockDrive(node_id, wheel, node, last_t=now)
            self._drives[node_id] = drive
            node.add_read_callback(lambda index, subindex, od, d=drive: self._on_sdo_read(d, index, subindex))
            node.add_write_callback(lambda index, subindex, od, data, d=drive: self._on_sdo_write(d, index, data))
            pdo_maps(node.rpdo)[1].add_callback(functools.partial(self._on_rpdo, drive))
        net.subscribe(NMT_COB_ID, self._on_nmt)    # after the NMT slaves: they update the state first
        net.subscribe(SYNC_COB_ID, self._on_sync)
        net.subscribe(HEARTBEAT_COB_BASE + self.config.master_node_id, self._on_master_heartbeat)
        for drive in self._drives.values():
            with self._lock:
                self._boot(drive, reset_application=True)
        self._started = True
        if self._tick_s is not None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="mock-drives", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the tick thread, the heartbeats and the receive thread (the bus stays open)."""
        if not self._started:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for drive in self._drives.values():
            drive.node.nmt.stop_heartbeat()
        if self._network.notifier is not None:
            self._network.notifier.stop(timeout=2.0)
        self._started = False

    def __enter__(self) -> MockDrives:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        assert self._tick_s is not None
        while not self._stop.wait(self._tick_s):
            try:
                self.step()
            except Exception:  # noqa: BLE001 - the emulation must keep running; log and go on
                log.exception("mock drives: tick failed")

    # ------------------------------------------------------------------ test API

    def drive(self, node_id: int) -> MockDrive:
        return self._drives[node_id]

    def state(self, node_id: int) -> State:
        return self._drives[node_id].state

    def velocity_units(self, node_id: int) -> float:
        """Actual velocity in drive units (0x606C, before rounding)."""
        return self._drives[node_id].velocity_units

    def velocity_rad_s(self, node_id: int) -> float:
        """Actual wheel velocity [rad/s] with the wheel's direction sign, as the master sees it."""
        drive = self._drives[node_id]
        return drive.velocity_units / (self.config.direction[drive.wheel] * self._units_per_rad_s)

    def nmt_state(self, node_id: int) -> str:
        return self._drives[node_id].node.nmt.state

    def object_value(self, node_id: int, index: int, subindex: int = 0) -> int | float | str | bytes | bytearray:
        """Value of an object as the SDO server would upload it (decoded: an int for integer objects)."""
        node = self._drives[node_id].node
        obj = node.object_dictionary[index]
        if not isinstance(obj, ODVariable):
            obj = obj[subindex]
        return obj.decode_raw(node.get_data(index, subindex))

    def events(self, node_id: int) -> list[tuple[float, str]]:
        with self._lock:
            return list(self._drives[node_id].events)

    def set_rpdo_monitoring(self, enabled: bool) -> None:
        """Enforce the RPDO event timer (0x1400:5) or not; on by default, as on a real drive.

        A simulator switches it off while the master's blocking bring-up runs on the wall clock: a
        gap there is the test machine descheduling a thread, not the master falling silent. Switching
        it back on re-arms every armed deadline from the clock's current time.
        """
        with self._lock:
            if enabled and not self._rpdo_monitoring:
                now = self._clock()
                for drive in self._drives.values():
                    if drive.last_rpdo_t is not None:
                        drive.last_rpdo_t = now
            self._rpdo_monitoring = bool(enabled)

    def inject_fault(self, node_id: int, emcy_code: int = 0x2310, *, persistent: bool = False) -> None:
        """Raise a drive fault: EMCY ``emcy_code``, FAULT REACTION ACTIVE (fault bit), ramp to 0,
        then FAULT. ``persistent``: a fault reset does not clear it."""
        with self._lock:
            drive = self._drives[node_id]
            self._fault(drive, emcy_code, f"fault 0x{emcy_code:04X} (injected)")
            drive.persistent_fault = persistent

    def silence(self, node_id: int) -> None:
        """The drive stops answering: no heartbeat, SDO, NMT, PDO or EMCY, in or out. Its wheel
        then stops by itself (it no longer hears the master)."""
        with self._lock:
            drive = self._drives[node_id]
            if drive.silent:
                return
            drive.silent = True
            drive.node.nmt.stop_heartbeat()
            self._network.unsubscribe(drive.node.sdo.rx_cobid, drive.node.sdo.on_request)
            self._network.unsubscribe(NMT_COB_ID, drive.node.nmt.on_command)
            self._log(drive, "silenced")

    def unsilence(self, node_id: int) -> None:
        with self._lock:
            drive = self._drives[node_id]
            if not drive.silent:
                return
            drive.silent = False
            self._network.subscribe(drive.node.sdo.rx_cobid, drive.node.sdo.on_request)
            # keep the NMT slave ahead of our own NMT handler
            subs = self._network.subscribers.setdefault(NMT_COB_ID, [])
            subs.insert(0, drive.node.nmt.on_command)
            drive.node.nmt.start_heartbeat(int(self.object_value(node_id, 0x1017)))
            self._log(drive, "unsilenced")

    def refuse_transition(self, node_id: int, state: State) -> None:
        """The drive ignores every command that would bring it into ``state``."""
        with self._lock:
            self._drives[node_id].refused.add(State(state))

    def allow_transition(self, node_id: int, state: State) -> None:
        with self._lock:
            self._drives[node_id].refused.discard(State(state))

    # ------------------------------------------------------------------ emulation

    def step(self, now: float | None = None) -> None:
        """Advance every drive to ``now`` (ramps, automatic transitions, timeouts)."""
        t = self._clock() if now is None else now
        with self._lock:
            for drive in self._drives.values():
                self._advance(drive, t)
                self._monitor(drive, t)

    def _log(self, drive: MockDrive, event: str) -> None:
        drive.events.append((self._clock(), event))
        log.debug("mock drive %d: %s", drive.node_id, event)

    def _obj(self, drive: MockDrive, index: int, subindex: int = 0) -> int:
        node = drive.node
        obj = node.object_dictionary[index]
        if not isinstance(obj, ODVariable):
            obj = obj[subindex]
        try:
            raw = node.data_store[index][subindex]
        except KeyError:
            return int(obj.default or 0)
        return int(obj.decode_raw(raw))

    def _boot(self, drive: MockDrive, *, reset_application: bool) -> None:
        """Power-on / NMT reset: restore the object dictionary, boot-up message, PRE-OPERATIONAL."""
        node = drive.node
        node.nmt.stop_heartbeat()
        if reset_application:
            node.data_store.clear()
            drive.state = State.NOT_READY_TO_SWITCH_ON
            drive.velocity_units = 0.0
            drive.error_code = drive.error_register = 0
            drive.persistent_fault = False
            drive.controlword = drive.target_units = 0
        else:
            for index in [i for i in node.data_store if 0x1000 <= i <= 0x1FFF]:
                del node.data_store[index]
        drive.pending = None
        drive.last_master_hb_t = None
        drive.last_rpdo_t = None
        self._log(drive, "boot")
        if drive.silent:
            node.nmt._state = 127
            return
        node.nmt.send_command(NMT_RESET_NODE)         # state INITIALISING + boot-up message
        node.nmt.send_command(0x80)                   # -> PRE-OPERATIONAL, starts heartbeat (0x1017)

    def _advance(self, drive: MockDrive, now: float) -> None:
        dt = now - drive.last_t
        drive.last_t = now
        state = drive.state
        if state is State.NOT_READY_TO_SWITCH_ON:
            drive.state = State.SWITCH_ON_DISABLED           # transition 1 (self-test done)
            return
        if dt <= 0.0:
            return
        v = drive.velocity_units
        if state is State.OPERATION_ENABLED:
            target = float(drive.target_units)
            speeding_up = abs(target) > abs(v) and (v == 0.0 or (target > 0) == (v > 0))
            rate = self._obj(drive, 0x6083 if speeding_up else 0x6084)
        else:
            target = 0.0
            rate = self._obj(drive, 0x6085)
        step = rate * dt
        if abs(target - v) <= step:
            v = target
        else:
            v += step if target > v else -step
        drive.velocity_units = v
        if v == 0.0:
            if state is State.QUICK_STOP_ACTIVE and self._obj(drive, 0x605A) in (0, 1, 2, 3, 4):
                self._enter(drive, State.SWITCH_ON_DISABLED)        # transition 12
            elif state is State.FAULT_REACTION_ACTIVE:
                drive.state = State.FAULT                           # transition 14
                self._log(drive, "FAULT")

    def _monitor(self, drive: MockDrive, now: float) -> None:
        if drive.silent:
            if drive.state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
                self._comm_lost(drive, None, "silent drive lost the master")
            return
        consumer = self._obj(drive, 0x1016, 1)
        timeout_ms = consumer & 0xFFFF
        if timeout_ms and drive.last_master_hb_t is not None:
            age = now - drive.last_master_hb_t
            if age > timeout_ms / 1000:
                drive.last_master_hb_t = None                        # re-armed by the next heartbeat
                self._comm_lost(drive, EMCY_HEARTBEAT, f"heartbeat timeout after {age * 1000:.0f} ms")
        event_ms = self._obj(drive, 0x1400, 5)
        if event_ms and drive.last_rpdo_t is not None and self._rpdo_monitoring:
            age = now - drive.last_rpdo_t
            if age > event_ms / 1000:
                drive.last_rpdo_t = None
                self._comm_lost(drive, EMCY_RPDO_TIMEOUT, f"rpdo timeout after {age * 1000:.0f} ms")

    def _comm_lost(self, drive: MockDrive, emcy_code: int | None, event: str) -> None:
        self._log(drive, event)
        if emcy_code is not None and not drive.silent:
            self._send_emcy(drive, emcy_code)
        option = self._obj(drive, 0x6007) if not drive.silent else 3
        if drive.state is not State.OPERATION_ENABLED:
            return
        if option == 1:
            self._fault(drive, emcy_code or EMCY_HEARTBEAT, "fault on communication loss", send=False)
        elif option == 2:
            self._enter(drive, State.SWITCH_ON_DISABLED)
        elif option == 3:
            self._enter(drive, State.QUICK_STOP_ACTIVE)

    def _send_emcy(self, drive: MockDrive, code: int) -> None:
        drive.error_register = error_register_for(code)
        try:
            drive.node.emcy.send(code, drive.error_register)
        except can.CanError as exc:
            log.warning("mock drive %d: EMCY not sent: %s", drive.node_id, exc)

    def _fault(self, drive: MockDrive, code: int, event: str, *, send: bool = True) -> None:
        drive.error_code = code
        self._log(drive, event)
        if send and not drive.silent:
            self._send_emcy(drive, code)
        else:
            drive.error_register = error_register_for(code)
        if drive.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            drive.state = State.FAULT_REACTION_ACTIVE                # transition 13

    def _enter(self, drive: MockDrive, state: State) -> None:
        if state is not drive.state:
            drive.state = state
            self._log(drive, state.label)

    def _apply_controlword(self, drive: MockDrive, controlword: int) -> None:
        command = cia402.decode_command(controlword, drive.controlword)
        drive.controlword = controlword
        if command is None:
            return
        if command is Command.FAULT_RESET and drive.state is State.FAULT:
            if drive.persistent_fault:
                self._log(drive, "fault reset refused (fault persists)")
                self._send_emcy(drive, drive.error_code)
                return
            drive.error_code = drive.error_register = 0
            try:
                drive.node.emcy.reset()
            except can.CanError as exc:
                log.warning("mock drive %d: EMCY reset not sent: %s", drive.node_id, exc)
        new = cia402.next_state(drive.state, command)
        if (new is State.OPERATION_ENABLED and drive.state is State.QUICK_STOP_ACTIVE
                and self._obj(drive, 0x605A) not in (5, 6, 7, 8)):
            return                                                   # transition 16 not allowed
        if new is not drive.state:
            if new in drive.refused:
                self._log(drive, f"refused {new.label}")
                return
            if new is State.OPERATION_ENABLED:
                drive.velocity_units = 0.0 if drive.state is not State.QUICK_STOP_ACTIVE else drive.velocity_units
            self._enter(drive, new)

    # ------------------------------------------------------------------ frame handlers (notifier thread)

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) < 2:
            return
        command, target = data[0], data[1]
        with self._lock:
            for drive in self._drives.values():
                if target not in (0, drive.node_id) or drive.silent:
                    continue
                if command in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
                    self._boot(drive, reset_application=command == NMT_RESET_NODE)
                elif command == 0x01:
                    self._start_pdos(drive)
                else:                                                # stop / pre-operational
                    drive.pending = None
                    drive.last_rpdo_t = None
                    if drive.state is State.OPERATION_ENABLED:
                        self._comm_lost(drive, None, f"NMT 0x{command:02X} while enabled")

    def _start_pdos(self, drive: MockDrive) -> None:
        """NMT start: take the PDO configuration the master wrote (canopen reads it back)."""
        node = drive.node
        for pdo_map in list(pdo_maps(node.rpdo).values()) + list(pdo_maps(node.tpdo).values()):
            if pdo_map.enabled and pdo_map.cob_id is not None:
                subs = self._network.subscribers.get(pdo_map.cob_id, [])
                if pdo_map.on_message in subs:
                    self._network.unsubscribe(pdo_map.cob_id, pdo_map.on_message)
            pdo_map.read()
        for pdo_map in pdo_maps(node.tpdo).values():                 # our TPDOs are sent, not received
            if pdo_map.enabled and pdo_map.on_message in self._network.subscribers.get(pdo_map.cob_id, []):
                self._network.unsubscribe(pdo_map.cob_id, pdo_map.on_message)
        self._log(drive, "OPERATIONAL")

    def _on_master_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now = self._clock()
        with self._lock:
            for drive in self._drives.values():
                if not drive.silent:
                    drive.last_master_hb_t = now

    def _on_rpdo(self, drive: MockDrive, pdo_map: canopen.pdo.PdoMap) -> None:
        if drive.silent or drive.node.nmt.state != "OPERATIONAL":
            return
        controlword, target = drive.controlword, drive.target_units
        for var in pdo_map.map:
            if var.index == 0x6040:
                controlword = int(var.raw)
            elif var.index == 0x60FF:
                target = int(var.raw)
        with self._lock:
            drive.last_rpdo_t = self._clock()
            if pdo_map.trans_type is not None and pdo_map.trans_type <= 240:
                drive.pending = (controlword, target)
            else:
                drive.target_units = target
                self._apply_controlword(drive, controlword)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now = self._clock()
        with self._lock:
            for drive in self._drives.values():
                if drive.silent or drive.node.nmt.state != "OPERATIONAL":
                    continue
                if drive.pending is not None:
                    controlword, drive.target_units = drive.pending
                    drive.pending = None
                    self._apply_controlword(drive, controlword)
                self._advance(drive, now)
                drive.sync_count += 1
                for pdo_map in pdo_maps(drive.node.tpdo).values():
                    if not pdo_map.enabled or pdo_map.trans_type is None or pdo_map.trans_type > 240:
                        continue
                    if pdo_map.trans_type and drive.sync_count % pdo_map.trans_type:
                        continue
                    for var in pdo_map.map:
                        var.raw = self._live_value(drive, var.index)
                    try:
                        pdo_map.transmit()
                    except can.CanError as exc:
                        log.warning("mock drive %d: TPDO not sent: %s", drive.node_id, exc)

    def _live_value(self, drive: MockDrive, index: int) -> int:
        if index == 0x6041:
            return drive.statusword()
        if index == 0x606C:
            return int(round(drive.velocity_units))
        if index == 0x6061:
            return self._obj(drive, 0x6060)
        if index == 0x603F:
            return drive.error_code
        if index == 0x1001:
            return drive.error_register
        if index == 0x6040:
            return drive.controlword
        if index == 0x60FF:
            return drive.target_units
        return self._obj(drive, index)

    def _on_sdo_read(self, drive: MockDrive, index: int, subindex: int) -> int | None:
        if index in _LIVE_OBJECTS:
            with self._lock:
                return self._live_value(drive, index)
        return None

    def _on_sdo_write(self, drive: MockDrive, index: int, data: bytes) -> None:
        with self._lock:
            if index == 0x6040:
                self._apply_controlword(drive, _U16.unpack_from(data)[0])
            elif index == 0x60FF:
                drive.target_units = struct.unpack_from("<i", data)[0]

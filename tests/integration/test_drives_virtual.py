"""Master (WheelDrives) + emulated drives (MockDrives) over python-can ``virtual`` in one process.

A third bus on the same channel sniffs every frame, so the tests check the bytes on the wire.
Timeouts are generous (loaded 2-core machines) and scale with ``$IIWA_COMANIP_TIMEOUT_SCALE``
(``iiwa_comanip.timescale``) where they run on the wall clock; no test asserts wall-clock durations.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Iterator

import can
import pytest

from iiwa_comanip.errors import BusLoadError, DriveError
from iiwa_comanip.hw.cia402 import Goal, State
from iiwa_comanip.hw.drives import DriveConfig, FaultCode, WheelDrives, encode_rpdo
from iiwa_comanip.hw.mock_drives import MockDrives
from iiwa_comanip.timescale import scaled, timeout_scale

S = timeout_scale()          # every wall-clock timeout of the rig (machine speed)
CFG = DriveConfig(
    drive_heartbeat_timeout_s=1.0 * S, master_heartbeat_timeout_s=0.6 * S, rpdo_timeout_s=0.6 * S,
    tpdo_timeout_s=0.8 * S, transition_timeout_s=0.8 * S, bootup_timeout_s=1.0 * S, sdo_timeout_s=1.0 * S,
    profile_accel_rad_s2=200.0, profile_decel_rad_s2=200.0, quick_stop_decel_rad_s2=400.0,
)
NODES = CFG.node_ids
PERIOD = 1.0 / CFG.cycle_hz


class Rig:
    def __init__(self, config: DriveConfig = CFG, mock_clock: Callable[[], float] | None = None,
                 tick_s: float | None = 0.002) -> None:
        channel = f"drives-{uuid.uuid4().hex}"
        self.config = config
        self.master_bus = can.Bus(interface="virtual", channel=channel)
        self.mock_bus = can.Bus(interface="virtual", channel=channel)
        self.sniffer = can.Bus(interface="virtual", channel=channel)
        kwargs = {"clock": mock_clock} if mock_clock else {}
        self.mock = MockDrives(self.mock_bus, config, tick_s=tick_s, **kwargs).start()
        self.drives = WheelDrives(self.master_bus, config)
        self.frames: list[can.Message] = []

    def sniff(self) -> list[can.Message]:
        while (msg := self.sniffer.recv(0)) is not None:
            self.frames.append(msg)
        return self.frames

    def run(self, wheels: tuple[float, ...], until: Callable[[], bool], timeout_s: float = 5.0) -> bool:
        """Cycle at 200 Hz (read + send) until ``until()`` or the timeout (scaled)."""
        end = time.monotonic() + scaled(timeout_s)
        while time.monotonic() < end:
            self.drives.read()
            self.drives.send(wheels)
            if until():
                return True
            time.sleep(PERIOD)
        return until()

    def close(self) -> None:
        self.drives.close()
        self.mock.stop()
        for bus in (self.master_bus, self.mock_bus, self.sniffer):
            bus.shutdown()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


@pytest.fixture
def started(rig: Rig) -> Rig:
    rig.drives.start()
    return rig


def wait_for(pred: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    end = time.monotonic() + scaled(timeout_s)
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def payloads(frames: list[can.Message], cob_id: int) -> list[bytes]:
    return [bytes(m.data) for m in frames if m.arbitration_id == cob_id and not m.is_error_frame]


def dedupe(seq: list) -> list:
    return [x for i, x in enumerate(seq) if i == 0 or x != seq[i - 1]]


# ------------------------------------------------------------------ bring-up


def test_bringup_frames_byte_exact(started: Rig) -> None:
    frames = started.sniff()
    nmt = payloads(frames, 0x000)
    assert nmt == ([bytes((0x82, n)) for n in NODES] + [bytes((0x80, n)) for n in NODES]
                   + [bytes((0x01, n)) for n in NODES])
    for n in NODES:
        cws = dedupe([p[:2] for p in payloads(frames, 0x200 + n)])
        assert cws[-3:] == [b"\x06\x00", b"\x07\x00", b"\x0f\x00"], cws
        assert set(cws[:-3]) <= {b"\x00\x00"}                      # waiting for the first statusword
        assert all(len(p) == 6 and p[2:] == b"\x00\x00\x00\x00" for p in payloads(frames, 0x200 + n))
        assert payloads(frames, 0x700 + n)[0] == b"\x00"             # boot-up after the reset
    syncs = [m for m in frames if m.arbitration_id == 0x080]
    assert syncs and all(m.dlc == 0 and bytes(m.data) == b"" for m in syncs)
    assert set(payloads(frames, 0x700 + CFG.master_node_id)) == {b"\x05"}   # master heartbeat
    assert all(not m.is_extended_id for m in frames)
    fb = started.drives.read()
    assert fb.states == (State.OPERATION_ENABLED,) * 4 and fb.enabled and fb.ok


def test_sdo_configuration_lands_in_the_drive(started: Rig) -> None:
    mock = started.mock
    for n in NODES:
        assert mock.nmt_state(n) == "OPERATIONAL"
        assert mock.object_value(n, 0x6060) == 3
        assert mock.object_value(n, 0x6083) == CFG.accel_units(CFG.profile_accel_rad_s2)
        assert mock.object_value(n, 0x6085) == CFG.accel_units(CFG.quick_stop_decel_rad_s2)
        assert mock.object_value(n, 0x6007) == 3
        assert mock.object_value(n, 0x1017) == 50
        assert mock.object_value(n, 0x1016, 1) == (0x7F << 16) | 600
        assert mock.object_value(n, 0x1400, 1) == 0x200 + n
        assert mock.object_value(n, 0x1400, 2) == 1
        assert mock.object_value(n, 0x1400, 5) == 600
        assert [mock.object_value(n, 0x1600, s) for s in range(3)] == [2, 0x60400010, 0x60FF0020]
        assert mock.object_value(n, 0x1800, 1) == 0x180 + n
        assert mock.object_value(n, 0x1800, 2) == 1
        assert [mock.object_value(n, 0x1A00, s) for s in range(3)] == [2, 0x60410010, 0x606C0020]
        assert mock.object_value(n, 0x1401, 1) & 0x80000000          # PDO 2 disabled
        assert mock.object_value(n, 0x1801, 1) & 0x80000000


def test_commanded_velocities_come_back_in_tpdos(started: Rig) -> None:
    wheels = (1.0, 2.0, -1.5, 0.5)
    rig = started
    assert rig.run(wheels, lambda: all(abs(rig.drives.read().wheel_rad_s[i] - w) < 1e-3
                                       for i, w in enumerate(wheels)))
    fb = rig.drives.read()
    assert fb.ok and fb.enabled
    for i, n in enumerate(NODES):
        assert rig.mock.velocity_rad_s(n) == pytest.approx(wheels[i], abs=1e-3)
    # byte-exact RPDO: FL +1 rad/s -> +15646 counts/s; FR is mirrored: 2 rad/s -> -31291
    frames = rig.sniff()
    scale = CFG.units_per_rad_s
    assert payloads(frames, 0x201)[-1] == encode_rpdo(0x0F, round(1.0 * scale)) == bytes.fromhex("0f001e3d0000")
    assert payloads(frames, 0x202)[-1] == encode_rpdo(0x0F, -round(2.0 * scale))
    assert payloads(frames, 0x203)[-1] == encode_rpdo(0x0F, round(1.5 * scale))
    # every cycle: 4 RPDOs then one SYNC, in that order
    ids = [m.arbitration_id for m in frames if m.arbitration_id in (0x80, 0x201, 0x202, 0x203, 0x204)]
    last = ids[-10:]
    assert last == [0x201, 0x202, 0x203, 0x204, 0x80] * 2


def test_quick_stop_then_shutdown_frames(started: Rig) -> None:
    rig = started
    rig.run((3.0,) * 4, lambda: abs(rig.mock.velocity_rad_s(1) - 3.0) < 1e-3)
    rig.sniff()
    n_before = len(rig.frames)
    rig.drives.quick_stop()
    assert rig.drives.goal is Goal.QUICK_STOP
    assert rig.run((3.0,) * 4, lambda: all(rig.mock.velocity_units(n) == 0 for n in NODES))
    new = rig.sniff()[n_before:]
    assert set(payloads(new, 0x201)) == {encode_rpdo(0x02, 0)}     # quick stop, target 0
    assert all(rig.mock.state(n) is not State.OPERATION_ENABLED for n in NODES)
    n_before = len(rig.frames)
    fb = rig.drives.shutdown()
    new = rig.sniff()[n_before:]
    assert payloads(new, 0x000) == [bytes((0x02, n)) for n in NODES]    # NMT stop
    assert all(s in (State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON) for s in fb.states)
    assert wait_for(lambda: all(rig.mock.nmt_state(n) == "STOPPED" for n in NODES))


def test_re_enable_after_quick_stop(started: Rig) -> None:
    rig = started
    rig.drives.quick_stop()
    rig.run((0.0,) * 4, lambda: all(rig.mock.state(n) is State.SWITCH_ON_DISABLED for n in NODES))
    rig.drives.enable()
    assert rig.drives.read().enabled
    assert rig.run((1.0,) * 4, lambda: abs(rig.drives.read().wheel_rad_s[3] - 1.0) < 1e-3)


def test_send_cycle_cost_is_reported(started: Rig) -> None:
    """Not a timing assertion: measures send+read so the report has a number."""
    rig = started
    n = 400
    t0 = time.perf_counter()
    for _ in range(n):
        rig.drives.send((1.0, 1.0, 1.0, 1.0))
    t1 = time.perf_counter()
    for _ in range(n):
        rig.drives.read()
    t2 = time.perf_counter()
    print(f"\nvirtual bus: send {1e6 * (t1 - t0) / n:.1f} us, read {1e6 * (t2 - t1) / n:.1f} us per cycle")
    assert rig.drives.read().ok


# ------------------------------------------------------------------ refusals at start


def test_silent_drive_at_boot_raises_drive_error(rig: Rig) -> None:
    rig.mock.silence(4)
    with pytest.raises(DriveError) as info:
        rig.drives.start()
    assert info.value.node_id == 4 and info.value.code == "no_bootup"
    assert "boot-up" in info.value.reason


def test_refused_transition_raises_drive_error_with_reason(rig: Rig) -> None:
    rig.mock.refuse_transition(2, State.OPERATION_ENABLED)
    with pytest.raises(DriveError) as info:
        rig.drives.start()
    err = info.value
    assert err.node_id == 2 and err.code == "transition_timeout"
    assert "SWITCHED ON" in err.reason and "0x000F" in err.reason
    # the others were put back to quick stop (no drive left enabled)
    assert wait_for(lambda: all(rig.mock.state(n) is not State.OPERATION_ENABLED for n in NODES))


def test_bus_load_refused_before_any_frame() -> None:
    r = Rig(DriveConfig(cycle_hz=1000.0, rpdo_timeout_s=0.1))
    try:
        with pytest.raises(BusLoadError):
            r.drives.start()
        time.sleep(scaled(0.05))
        assert [m for m in r.sniff() if m.arbitration_id < 0x700 or m.arbitration_id == 0x77F] == []
    finally:
        r.close()


def test_persistent_fault_fails_enable(started: Rig) -> None:
    rig = started
    rig.mock.inject_fault(3, 0x4310, persistent=True)
    assert rig.run((0.0,) * 4, lambda: rig.mock.state(3) is State.FAULT)
    with pytest.raises(DriveError) as info:
        rig.drives.enable()
    assert info.value.node_id == 3 and "stays in FAULT" in info.value.reason
    assert "excess temperature drive" in info.value.reason


# ------------------------------------------------------------------ faults while running


def test_emcy_and_fault_bit_are_typed_faults_and_stop_all(started: Rig) -> None:
    rig = started
    rig.run((2.0,) * 4, lambda: abs(rig.mock.velocity_rad_s(2) - 2.0) < 1e-3)
    rig.sniff()
    rig.mock.inject_fault(2, 0x2310)
    codes = lambda: {(f.node_id, f.code) for f in rig.drives.read().faults}  # noqa: E731
    assert rig.run((2.0,) * 4, lambda: {(2, FaultCode.EMCY), (2, FaultCode.FAULT_BIT)} <= codes())
    fb = rig.drives.read()
    emcy = next(f for f in fb.faults if f.code is FaultCode.EMCY)
    assert emcy.emcy_code == 0x2310 and emcy.wheel == "FR"
    assert "continuous over-current" in emcy.reason
    assert isinstance(emcy.as_error(), DriveError) and emcy.as_error().node_id == 2
    assert payloads(rig.sniff(), 0x082)[-1] == bytes.fromhex("1023 03 0000000000")   # EMCY frame
    # every wheel stops, not only the faulted one
    assert rig.drives.goal is Goal.QUICK_STOP
    assert rig.run((2.0,) * 4, lambda: all(rig.mock.velocity_units(n) == 0 for n in NODES))
    assert rig.mock.state(2) is State.FAULT
    # fault reset: 0x80 to the faulted drive only, then re-enable
    n_before = len(rig.sniff())
    rig.drives.fault_reset()
    assert rig.drives.read().faults == ()         # the drive is still in FAULT: reset in flight
    rig.drives.send((0.0,) * 4)
    new = rig.sniff()[n_before:]
    assert payloads(new, 0x202)[0] == encode_rpdo(0x80, 0)
    assert payloads(new, 0x201)[0] == encode_rpdo(0x02, 0)
    assert wait_for(lambda: rig.mock.state(2) is State.SWITCH_ON_DISABLED)
    rig.drives.enable()
    assert rig.run((1.0,) * 4, lambda: abs(rig.drives.read().wheel_rad_s[1] - 1.0) < 1e-3)
    assert rig.drives.read().ok


def test_silent_drive_while_running_is_heartbeat_loss_and_its_wheel_stops(started: Rig) -> None:
    rig = started
    rig.run((2.0,) * 4, lambda: abs(rig.mock.velocity_rad_s(3) - 2.0) < 1e-3)
    rig.mock.silence(3)
    codes = lambda: {(f.node_id, f.code) for f in rig.drives.read().faults}  # noqa: E731
    assert rig.run((2.0,) * 4, lambda: {(3, FaultCode.HEARTBEAT_LOST), (3, FaultCode.TPDO_TIMEOUT)} <= codes())
    assert wait_for(lambda: rig.mock.velocity_units(3) == 0)       # it stopped on its own
    assert rig.mock.state(3) is not State.OPERATION_ENABLED
    assert rig.run((2.0,) * 4, lambda: all(rig.mock.velocity_units(n) == 0 for n in NODES))


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_can_send_error_becomes_fault_record(started: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    rig = started

    def broken_send(msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("Transmit buffer full (ENOBUFS)")

    monkeypatch.setattr(rig.master_bus, "send", broken_send)
    rig.drives.send((1.0,) * 4)                                      # does not raise
    fb = rig.drives.read()
    got = {(f.node_id, f.code) for f in fb.faults}
    assert {(n, FaultCode.CAN_SEND) for n in NODES} | {(0, FaultCode.CAN_SEND)} <= got
    sync_fault = next(f for f in fb.faults if f.node_id == 0)
    assert "SYNC" in sync_fault.reason and "ENOBUFS" in sync_fault.reason
    assert rig.drives.goal is Goal.QUICK_STOP
    monkeypatch.undo()


def test_bus_off_error_frame_becomes_fault_record(started: Rig) -> None:
    rig = started
    rig.sniffer.send(can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8), is_extended_id=False))
    assert rig.run((0.0,) * 4, lambda: any(f.code is FaultCode.BUS_ERROR for f in rig.drives.read().faults))
    fault = next(f for f in rig.drives.read().faults if f.code is FaultCode.BUS_ERROR)
    assert fault.node_id == 0 and "bus-off" in fault.reason


def test_non_finite_command_is_sent_as_zero(started: Rig) -> None:
    rig = started
    rig.sniff()
    n_before = len(rig.frames)
    rig.drives.send((float("nan"), 0.0, 0.0, 0.0))
    assert payloads(rig.sniff()[n_before:], 0x201) == [encode_rpdo(0x0F, 0)]
    assert any(f.code is FaultCode.BAD_COMMAND and f.node_id == 1 for f in rig.drives.read().faults)


# ------------------------------------------------------------------ the master goes silent


def test_master_silent_mock_drives_stop(started: Rig) -> None:
    rig = started
    rig.run((2.0,) * 4, lambda: all(abs(rig.mock.velocity_rad_s(n) - 2.0) < 1e-3 for n in NODES))
    rig.drives._stop_master_heartbeat()            # as if the master process died: no heartbeat,
    n_before = len(rig.sniff())                    # no more RPDOs or SYNCs
    assert wait_for(lambda: all(rig.mock.velocity_units(n) == 0 for n in NODES), timeout_s=10.0)
    for n in NODES:
        assert rig.mock.state(n) is State.SWITCH_ON_DISABLED      # quick stop, then transition 12
        events = [e for _, e in rig.mock.events(n)]
        assert any(e.startswith("rpdo timeout") or e.startswith("heartbeat timeout") for e in events)
    emcy = {bytes(m.data[:2]) for m in rig.sniff()[n_before:] if 0x81 <= m.arbitration_id <= 0x84}
    assert emcy & {b"\x50\x82", b"\x30\x81"}                       # 0x8250 RPDO timeout / 0x8130 heartbeat


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_mock_heartbeat_consumer_timeout_is_exact_with_injected_clock() -> None:
    clock = FakeClock()
    cfg = DriveConfig(master_heartbeat_timeout_s=0.2, rpdo_timeout_s=0.5, drive_heartbeat_timeout_s=1.0,
                      tpdo_timeout_s=1.0 * S, transition_timeout_s=1.5 * S, sdo_timeout_s=1.0 * S)
    r = Rig(cfg, mock_clock=clock, tick_s=None)
    try:
        r.drives.start()
        # the consumer is armed by the first heartbeat after the NMT reset
        assert wait_for(lambda: all(r.mock.drive(n).last_master_hb_t is not None for n in NODES))
        r.drives._stop_master_heartbeat()
        time.sleep(scaled(0.3))              # the last heartbeat is delivered (stamped clock.t)
        t0 = clock.t
        clock.t = t0 + 0.199
        r.mock.step()
        assert all(r.mock.state(n) is State.OPERATION_ENABLED for n in NODES)
        clock.t = t0 + 0.201
        r.mock.step()
        assert all(r.mock.state(n) is State.QUICK_STOP_ACTIVE for n in NODES)
        assert all(any(e.startswith("heartbeat timeout") for _, e in r.mock.events(n)) for n in NODES)
        clock.t = t0 + 1.0
        r.mock.step()
        assert all(r.mock.state(n) is State.SWITCH_ON_DISABLED for n in NODES)
    finally:
        r.close()


def test_mock_rpdo_timeout_can_be_suspended_and_rearms_from_now() -> None:
    """The simulator's wall-clock bring-up switch: a gap while suspended is not a timeout; back on,
    the deadline counts from the moment it was switched on (not from the last RPDO)."""
    clock = FakeClock()
    cfg = DriveConfig(master_heartbeat_timeout_s=60.0, rpdo_timeout_s=0.2, drive_heartbeat_timeout_s=60.0,
                      tpdo_timeout_s=60.0, transition_timeout_s=1.5 * S, sdo_timeout_s=1.0 * S)
    r = Rig(cfg, mock_clock=clock, tick_s=None)
    try:
        r.drives.start()
        r.drives.send((0.0,) * 4)
        assert wait_for(lambda: all(r.mock.drive(n).last_rpdo_t == clock.t for n in NODES))
        r.mock.set_rpdo_monitoring(False)
        clock.t += 5.0                          # far beyond the 0.2 s event timer
        r.mock.step()
        assert all(r.mock.state(n) is State.OPERATION_ENABLED for n in NODES)
        r.mock.set_rpdo_monitoring(True)        # re-armed at clock.t
        clock.t += 0.199
        r.mock.step()
        assert all(r.mock.state(n) is State.OPERATION_ENABLED for n in NODES)
        clock.t += 0.002
        r.mock.step()
        assert all(r.mock.state(n) is not State.OPERATION_ENABLED for n in NODES)
        assert all(any(e.startswith("rpdo timeout") for _, e in r.mock.events(n)) for n in NODES)
    finally:
        r.drives.shutdown(timeout_s=0.2)
        r.close()


def test_mock_velocity_ramp_uses_sdo_written_acceleration() -> None:
    clock = FakeClock()
    cfg = DriveConfig(profile_accel_rad_s2=10.0, profile_decel_rad_s2=5.0, master_heartbeat_timeout_s=5.0,
                      rpdo_timeout_s=5.0, drive_heartbeat_timeout_s=5.0, tpdo_timeout_s=5.0,
                      transition_timeout_s=1.5 * S, sdo_timeout_s=1.0 * S)
    r = Rig(cfg, mock_clock=clock, tick_s=None)
    try:
        r.drives.start()
        r.drives.send((4.0,) * 4)
        assert wait_for(lambda: r.mock.drive(1).target_units != 0)
        r.mock.step()
        clock.t += 0.1
        r.mock.step()                           # 10 rad/s^2 * 0.1 s = 1 rad/s
        assert r.mock.velocity_rad_s(1) == pytest.approx(1.0, abs=1e-3)
        clock.t += 1.0
        r.mock.step()
        assert r.mock.velocity_rad_s(1) == pytest.approx(4.0, abs=1e-3)   # reached, no overshoot
        r.drives.send((0.0,) * 4)
        assert wait_for(lambda: r.mock.drive(1).target_units == 0)
        clock.t += 0.2
        r.mock.step()                           # decel 5 rad/s^2 * 0.2 s = 1 rad/s less
        assert r.mock.velocity_rad_s(1) == pytest.approx(3.0, abs=1e-3)
    finally:
        r.drives.shutdown(timeout_s=0.2)     # the frozen clock would keep the ramp from ending
        r.close()


# ------------------------------------------------------------------ the subcommand


def test_mock_drives_subcommand_runs_until_sigterm() -> None:
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-m", "iiwa_comanip", "mock-drives", "--interface", "virtual",
         "--channel", f"cli-{uuid.uuid4().hex}", "--nodes", "5,6,7,8"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("mock-drives: ready nodes=5,6,7,8 on virtual:"), line
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=scaled(20))
        assert proc.returncode == 0, err
        assert "mock-drives: stopped" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_mock_drives_subcommand_rejects_bad_nodes() -> None:
    from iiwa_comanip.cli import main

    assert main(["mock-drives", "--interface", "virtual", "--channel", "x", "--nodes", "1,2,2,3"]) == 1


# the master heartbeat's python-can thread (virtual bus) ends on the send error: expected here
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_can_send_error_during_start_is_a_can_bus_error(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    from iiwa_comanip.errors import CanBusError

    def broken_send(msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("Network is down")

    monkeypatch.setattr(rig.master_bus, "send", broken_send)
    with pytest.raises(CanBusError) as info:
        rig.drives.start()
    assert "Network is down" in info.value.reason

"""Wheel-drive master and mock CiA 402 drives in separate processes over vcan0.

The master (``iiwa_comanip.hw.drives.WheelDrives``) runs in the test process or in a peer
process; the drives (``iiwa_comanip.hw.mock_drives.MockDrives``) in a peer process or the
``iiwa-comanip mock-drives`` subcommand. Every duration is stretched by IIWA_COMANIP_TIMEOUT_SCALE.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time

import pytest
import tomli_w

from _hil import hil_drive_config, scaled, wait_until

WHEELS = (1.0, -2.0, 0.5, 3.0)   # FL, FR, RR, RL [rad/s]


@pytest.fixture
def cfg_map():
    return hil_drive_config()


@pytest.fixture
def master(can_bus, cfg_map):
    from iiwa_comanip.hw.drives import DriveConfig, WheelDrives
    drv = WheelDrives(can_bus, DriveConfig.from_mapping(cfg_map, "hil"))
    yield drv
    drv.close()


class CycleLoop:
    """Calls ``send(wheels)`` + ``read()`` at the config's cycle rate in a thread (the control loop)."""

    def __init__(self, drv, wheels) -> None:
        self.drv, self.wheels = drv, tuple(wheels)
        self.feedback = None
        self.calls: list = []          # run once on the loop thread before the next read (as the daemon's Reset)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        period = 1.0 / self.drv.config.cycle_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            while self.calls:
                self.calls.pop(0)()
            self.feedback = self.drv.read()
            self.drv.send(self.wheels)
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=scaled(2.0))


def _close(a, b, tol=0.02):
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def test_bringup_of_the_mock_drives_subcommand(spawn, master, cfg_map, tmp_path):
    from iiwa_comanip.hw.cia402 import State
    config = tmp_path / "drives.toml"
    config.write_text(tomli_w.dumps({"drives": cfg_map}))
    cli = spawn("mock-drives", argv=[sys.executable, "-m", "iiwa_comanip", "mock-drives", "--interface", "socketcan",
                                     "--channel", "vcan0", "--config", str(config),
                                     "--tick", str(0.4 / cfg_map["cycle_hz"])])
    line = cli.line(scaled(30.0))
    assert line.startswith("mock-drives: ready nodes=1,2,3,4"), line
    master.start()
    fb = master.read()
    assert fb.enabled and fb.ok
    assert fb.states == (State.OPERATION_ENABLED,) * 4
    assert fb.wheel_rad_s == (0.0, 0.0, 0.0, 0.0)
    master.shutdown()
    cli.proc.send_signal(signal.SIGTERM)
    assert cli.proc.wait(timeout=scaled(5.0)) == 0
    assert cli.line(scaled(2.0)) == "mock-drives: stopped"


def test_commanded_velocities_reach_the_drives_and_come_back(spawn, master, cfg_map):
    drives = spawn("drives", "drives", json.dumps(cfg_map))
    assert drives.json(scaled(30.0))["ready"]
    master.start()
    loop = CycleLoop(master, WHEELS)
    try:
        # ramps of 20 rad/s^2: 3 rad/s in 0.15 s (emulated time runs at the host clock)
        fb = wait_until(lambda: loop.feedback if loop.feedback and _close(loop.feedback.wheel_rad_s, WHEELS)
                        else None, scaled(3.0))
        assert fb is not None, f"TPDO feedback {loop.feedback}"
        status = drives.ask("status")
        assert status["states"] == ["OPERATION ENABLED"] * 4, status["states"]
        assert _close(status["vel_rad_s"], WHEELS), status["vel_rad_s"]
        assert fb.ok and fb.enabled
    finally:
        loop.stop()
    master.shutdown()
    status = drives.ask("status")
    assert _close(status["vel_rad_s"], (0, 0, 0, 0), 1e-6)


def test_killing_the_master_process_stops_every_drive(spawn, cfg_map):
    drives = spawn("drives", "drives", json.dumps(cfg_map))
    assert drives.json(scaled(30.0))["ready"]
    master = spawn("master", "master", json.dumps(cfg_map), json.dumps([2.0, 2.0, 2.0, 2.0]))
    assert master.json(scaled(60.0))["ready"]
    moving = wait_until(lambda: (s := drives.ask("status")) and _close(s["vel_rad_s"], (2, 2, 2, 2)) and s,
                        scaled(3.0))
    assert moving, "the drives never reached 2 rad/s"
    master.proc.kill()
    master.proc.wait()
    t_kill = time.monotonic()          # CLOCK_MONOTONIC: the same clock as the drives' event log
    stopped = wait_until(lambda: (s := drives.ask("status")) and _close(s["vel_rad_s"], (0, 0, 0, 0), 1e-6) and s,
                         scaled(3.0))
    assert stopped, f"drives still turning: {drives.ask('status')['vel_rad_s']}"
    assert all(st != "OPERATION ENABLED" for st in stopped["states"]), stopped["states"]
    # each drive detected the silence itself, within its own timeout after the kill
    limit = max(cfg_map["rpdo_timeout_s"], cfg_map["master_heartbeat_timeout_s"])
    for node, events in stopped["events"].items():
        lost = [(t, e) for t, e in events if "timeout" in e]
        assert lost, f"node {node}: no timeout event in {events[-5:]}"
        t_lost = lost[0][0]
        assert t_lost - t_kill <= limit + scaled(0.05), (node, t_lost - t_kill, lost)


def test_fault_on_one_drive_stops_all_four_with_its_reason(spawn, master, cfg_map):
    from iiwa_comanip.hw.cia402 import State
    from iiwa_comanip.hw.drives import FaultCode
    drives = spawn("drives", "drives", json.dumps(cfg_map))
    assert drives.json(scaled(30.0))["ready"]
    master.start()
    loop = CycleLoop(master, (2.0, 2.0, 2.0, 2.0))
    try:
        assert wait_until(lambda: loop.feedback and _close(loop.feedback.wheel_rad_s, (2, 2, 2, 2)), scaled(3.0))
        assert drives.ask("fault 3 0x2310") == {"ok": True}
        fb = wait_until(lambda: loop.feedback if loop.feedback.faults else None, scaled(2.0))
        assert fb is not None, "the master did not report the fault"
        (fault,) = [f for f in fb.faults if f.code is FaultCode.EMCY]
        assert (fault.node_id, fault.wheel, fault.emcy_code) == (3, "RR", 0x2310)
        assert "continuous over-current" in fault.reason
        stopped = wait_until(lambda: (s := drives.ask("status")) and _close(s["vel_rad_s"], (0, 0, 0, 0), 1e-6) and s,
                             scaled(3.0))
        assert stopped, f"drives still turning: {drives.ask('status')['vel_rad_s']}"
        assert stopped["states"][2] == "FAULT"
        assert all(st != "OPERATION ENABLED" for st in stopped["states"]), stopped["states"]
        # the master learns the drives' states from their next TPDOs: wait for them, do not race them
        seen = wait_until(lambda: (fb := loop.feedback) and not fb.enabled and fb.states[2] is State.FAULT and fb,
                          scaled(2.0))
        assert seen, f"master feedback: enabled={loop.feedback.enabled}, states={loop.feedback.states}"
        # the daemon's Reset, in the loop (#14 item 1): fault reset, then the non-blocking enable
        loop.calls.append(master.fault_reset)
        assert wait_until(lambda: not loop.calls and master.fault_reset_done, scaled(3.0))
        assert not loop.feedback.faults, loop.feedback.faults
        loop.calls.append(master.begin_enable)
        back = wait_until(lambda: (fb := loop.feedback) and fb.enabled and not fb.faults and fb, scaled(5.0))
        assert back, f"not enabled again: states={loop.feedback.states}, faults={loop.feedback.faults}"
        assert wait_until(lambda: _close(loop.feedback.wheel_rad_s, (2, 2, 2, 2)), scaled(3.0)), loop.feedback
        assert drives.ask("status")["states"] == ["OPERATION ENABLED"] * 4
    finally:
        loop.stop()

"""The daemon with its arms over KUKA FRI, as separate processes: the daemon (``Daemon.run`` of
``iiwa-comanip run --hw real``, arm link ``protocol = "fri"``; the tablet replaced by line commands,
``daemon_peer.py``), ``iiwa-comanip fri-robot`` (both Sunrise controllers) and the mock drives over vcan0.

* READY, then a co-manipulation Start once both sessions are COMMANDING_ACTIVE at
  quality GOOD or better; the part pushed by the emulated operator moves the platform (the drives turn);
* each robot fault injected at the emulator (safety stop, quality drop, session to IDLE, silence) latches
  its fault with the arm in the message and stops the drives (quick stop); then ``clear``, Reset, next.

The emulator's send period and quality window and the daemon's loop rate are scaled by IIWA_HIL_TIME_SCALE.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import tomli_w

from _hil import HERE, TIME_SCALE, Peer, hil_drive_config, scaled, wait_until
from test_daemon_hil import NotifySocket, _free_udp_port, hil_robot_config

#: how often the test asks the daemon and the drives (each question is work on their loops: under emulation
#: a 50 ms poll would take a good part of the guest's two cores)
POLL_S = scaled(0.05)
FAULTS = [("safety-stop", "FRI_SAFETY_STOP"), ("quality-drop", "FRI_QUALITY"), ("session-idle", "FRI_SESSION"),
          ("silence", "ARM_STALE")]


class Rig:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[Peer] = []
        # the notify socket in this machine's own temp directory: the logs may be on a shared file system
        # (tools/vcan-run's 9p, --basetemp in the work tree) that cannot hold a socket
        self._sock_dir = Path(tempfile.mkdtemp(prefix="fri-hil-"))
        try:
            self._start()
        except BaseException:
            self.close()
            raise

    def _start(self) -> None:
        tmp = self.tmp
        path, data = hil_robot_config(tmp, _free_udp_port())
        data["arm_link"]["protocol"] = "fri"
        data["arm_link"]["fri"].update(bind_host="127.0.0.1", left_port=_free_udp_port(),
                                       right_port=_free_udp_port(), left_robot_host="127.0.0.1",
                                       right_robot_host="127.0.0.1")
        # under software emulation the guest's cores are host threads of a shared machine: the loop may lose
        # a few periods in a row without the FRI chain being at fault (this rig is not the loop-timing test)
        data["safety"]["overrun_streak"] = max(data["safety"]["overrun_streak"], 50)
        # and a guest stall of a second or two (host load) must not read as a dead master or drive: the CAN
        # communication timeouts get three times the emulation factor (the arm-sample age stays at its 1 s cap)
        for key in ("consumer_timeout_ms", "rpdo_timeout_ms"):
            data["can"][key] = int(data["can"][key] * 3)
        path.write_text(tomli_w.dumps(data))
        self.config, self.data = path, data
        drives = hil_drive_config()
        for key in ("master_heartbeat_timeout_s", "drive_heartbeat_timeout_s", "rpdo_timeout_s", "tpdo_timeout_s"):
            drives[key] *= 3                    # as the daemon's [can] timeouts above
        self.drives = self._peer("drives", [sys.executable, str(HERE / "peer.py"), "drives", json.dumps(drives)])
        period = int(min(100, max(5, round(5 * TIME_SCALE))))
        self.robot = self._peer("fri-robot", [sys.executable, "-m", "iiwa_comanip", "fri-robot", "--config", str(path),
                                              "--send-period-ms", str(period), "--quality-window",
                                              f"{0.5 * TIME_SCALE:g}", "--answer-deadline-ms",
                                              f"{max(period, 100 * TIME_SCALE):g}", "--push", "40,0,0"])
        self.notify = NotifySocket(self._sock_dir / "notify.sock")
        # the daemon starts once the drives listen, beside fri-robot (each imports for minutes under software
        # emulation); it waits for the arms' first samples (daemon_peer.py: 30 s scaled)
        assert self.drives.json(scaled(30.0))["ready"]
        env = dict(os.environ, NOTIFY_SOCKET=str(self.notify.path), PYTHONUNBUFFERED="1",
                   IIWA_COMANIP_CAN_TIMEOUT_SCALE=f"{max(1.0, TIME_SCALE):g}")
        env.pop("WATCHDOG_USEC", None)
        self.daemon = self._peer("daemon", [sys.executable, str(HERE / "daemon_peer.py"), str(path)], env)
        line = self.robot.line(scaled(30.0))
        assert line.startswith("fri-robot: sending left,right"), line

    def _peer(self, name: str, argv: list[str], env: dict[str, str] | None = None) -> Peer:
        p = Peer(argv, self.tmp / f"{name}.stderr.log", env)
        self.procs.append(p)
        return p

    def tail(self) -> str:
        return self.daemon.stderr()

    def command(self, text: str) -> dict:
        return self.daemon.ask(text, scaled(10.0))

    def status(self) -> dict:
        return self.command("status")

    def robot_says(self, command: str) -> dict:
        return self.robot.ask(command, scaled(5.0))

    def close(self) -> None:
        proc = getattr(self, "daemon", None)
        if proc is not None and proc.proc.poll() is None:
            proc.proc.send_signal(signal.SIGTERM)
            try:
                proc.proc.wait(timeout=scaled(30.0))
            except subprocess.TimeoutExpired:
                proc.proc.kill()
                proc.proc.wait()
        notify = getattr(self, "notify", None)
        if notify is not None:
            notify.close()
        for p in self.procs:
            p.close()
        shutil.rmtree(self._sock_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    r = Rig(tmp_path_factory.mktemp("fri-hil"))
    try:
        ok = r.notify.drain_until(lambda m: any(x == "READY=1" for _, x in m) or r.daemon.proc.poll() is not None,
                                  scaled(90.0))
        assert ok and r.notify.has("READY=1"), f"no READY=1 (exit {r.daemon.proc.poll()}):\n{r.tail()}"
        yield r
    finally:
        r.close()


def _sessions_ready(rig: Rig):
    fri = rig.status().get("fri") or {}
    return len(fri) == 2 and all(s["session_state"] == "COMMANDING_ACTIVE" and s["quality"] in ("GOOD", "EXCELLENT")
                                 and s["safety_state"] == "NORMAL_OPERATION" for s in fri.values()) and fri


def _start_and_move(rig: Rig) -> None:
    st = rig.status()
    if st.get("state") == "FAULT":
        assert rig.robot_says("clear")["ok"]
        assert wait_until(lambda: _sessions_ready(rig), scaled(30.0), POLL_S), rig.status().get("fri")

        def reset_pressed() -> bool:            # the operator presses Reset until it is accepted
            rig.command("reset")
            return wait_until(lambda: rig.status().get("state") == "IDLE", scaled(2.0), POLL_S) is not None
        assert wait_until(reset_pressed, scaled(20.0), POLL_S), rig.status()
        assert wait_until(lambda: all(s == "OPERATION ENABLED" for s in rig.drives.ask("status")["states"]),
                          scaled(20.0), POLL_S)
    assert wait_until(lambda: _sessions_ready(rig), scaled(30.0), POLL_S), rig.status().get("fri")
    # straight_demo runs 7 m along +x, and the platform stays where a run ended: from its second half the
    # operator walks it back (the reverse route, pushing -x)
    pose0 = rig.status()["pose"]
    route, fx = ("reverse", -40.0) if pose0["x"] > 3.5 else ("forward", 40.0)
    assert rig.robot_says(f"push {fx:g},0,0")["ok"]
    rig.command(f"start straight_demo {route}")
    st = wait_until(lambda: (s := rig.status()).get("state") == "COMANIPULATING" and s, scaled(20.0), POLL_S)
    assert st, f"{rig.status().get('last_command_result')}\n{rig.tail()}"
    # the emulated operator pushes the part (40 N): the platform moves. Seen in the daemon's pose, which is the
    # odometry of the drives' own feedback over vcan0 (the wheels turned), so that a slow poll under emulation
    # cannot miss it (at 0.4 m/s the whole path takes some 20 s)
    seen: dict = {}

    def moved():
        seen["daemon"] = st = rig.status()
        assert st.get("state") == "COMANIPULATING", (seen, rig.robot_says("status"))
        seen["moved_m"] = math.hypot(st["pose"]["x"] - pose0["x"], st["pose"]["y"] - pose0["y"])
        return seen["moved_m"] > 0.2
    assert wait_until(moved, scaled(20.0), max(0.5, POLL_S)), (seen, rig.robot_says("status"))
    assert (seen["daemon"]["pose"]["x"] - pose0["x"]) * fx > 0, seen          # the way it is pushed


#: the module's processes start once (minutes under qemu): the tests' time limit follows the time scale
LIMIT = pytest.mark.timeout(int(600 + scaled(60.0)))


@LIMIT
def test_ready_then_start_once_quality_good_and_the_push_moves_the_platform(rig):
    fri = wait_until(lambda: _sessions_ready(rig), scaled(30.0), POLL_S)
    assert fri, rig.status().get("fri")
    _start_and_move(rig)
    robot = rig.robot_says("status")["arms"]
    assert all(robot[a]["violations"] == {} for a in ("left", "right")), robot


@LIMIT
@pytest.mark.parametrize("kind, code", FAULTS, ids=[k for k, _ in FAULTS])
def test_each_injected_robot_fault_stops_the_drives_with_its_reason(rig, kind, code):
    _start_and_move(rig)
    assert rig.robot_says(f"inject {kind} left")["ok"]
    st = wait_until(lambda: (s := rig.status()).get("state") == "FAULT" and s, scaled(20.0), POLL_S)
    assert st, rig.status()
    fault = st["faults"][0]
    assert fault["code"] == code and "left" in fault["message"], fault
    stopped = wait_until(lambda: (d := rig.drives.ask("status")) and all(v == 0.0 for v in d["vel_rad_s"]) and d,
                         scaled(20.0), POLL_S)
    assert stopped, rig.drives.ask("status")
    assert all(s != "OPERATION ENABLED" or v == 0.0 for s, v in zip(stopped["states"], stopped["vel_rad_s"]))
    assert rig.robot_says("clear")["ok"]

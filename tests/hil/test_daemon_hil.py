"""The daemon itself over vcan0: ``iiwa-comanip run --hw real`` against mock drives and simulated arms.

Three processes besides the test: the mock CiA 402 drives (``iiwa-comanip mock-drives`` or
``peer.py drives``), the simulated arms (``iiwa-comanip sim-arms``, shared by the tests of this
module) and the daemon with a HIL config (SocketCAN vcan0, loop rate and CAN timeouts of the
shipped config scaled by IIWA_HIL_TIME_SCALE, UI and recorder off, a free arm-link port) and a fake
``$NOTIFY_SOCKET``. The test process also listens on vcan0 (passively) to see what the drives say.

* READY arrives once the drives are enabled and the arm samples arrive; SIGTERM ends the daemon
  with exit 0, the drives are left disabled (their last statusword on the bus, their NMT state);
* SIGKILL of the daemon with the drives enabled: every drive stops by its own timeout.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import tomli_w

from _hil import HERE, TIME_SCALE, Peer, hil_drive_config, scaled, wait_until

INTERFACE, CHANNEL = "socketcan", "vcan0"
NODES = (1, 2, 3, 4)


# ------------------------------------------------------------------ the HIL robot config
def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def hil_robot_config(directory: Path, arm_port: int) -> tuple[Path, dict]:
    """The shipped robot.toml for the HIL: vcan0, rates and timeouts scaled, UI/recorder off; (file, data)."""
    import tomllib

    from iiwa_comanip.resources import config_dir

    shipped = config_dir()
    data = tomllib.loads((shipped / "robot.toml").read_text())
    for arm in data["robot"]["arms"].values():               # relative paths: point at the shipped files
        arm["tool"] = str(shipped / arm["tool"])
    data["paths"]["directory"] = str(shipped / data["paths"]["directory"])
    data["profiles"]["file"] = str(shipped / data["profiles"]["file"])
    can = data["can"]
    can["interface"], can["channel"] = INTERFACE, CHANNEL
    for key in ("heartbeat_period_ms", "consumer_timeout_ms", "rpdo_timeout_ms"):
        can[key] = int(round(can[key] * TIME_SCALE))
    data["loop"]["rate_hz"] = data["loop"]["rate_hz"] / TIME_SCALE
    data["loop"]["realtime"]["enabled"] = False
    data["safety"]["arm_sample_max_age_s"] = min(1.0, data["safety"]["arm_sample_max_age_s"] * TIME_SCALE)
    data["ui"]["enabled"] = False
    data["recorder"]["enabled"] = False
    data["arm_link"]["bind_host"], data["arm_link"]["port"] = "127.0.0.1", arm_port
    path = directory / "robot-hil.toml"
    path.write_text(tomli_w.dumps(data))
    return path, data


@pytest.fixture(scope="module")
def robot_config(tmp_path_factory) -> tuple[Path, dict]:
    return hil_robot_config(tmp_path_factory.mktemp("hil-config"), _free_udp_port())


class SimArms:
    """``iiwa-comanip sim-arms`` streaming to the HIL config's arm link (started early, waited for once)."""

    def __init__(self, config: Path, rate_hz: float, log: Path) -> None:
        self.peer = Peer([sys.executable, "-m", "iiwa_comanip", "sim-arms", "--config", str(config),
                          "--rate", f"{rate_hz:g}"], log)
        self.line: str | None = None

    def wait_streaming(self) -> None:
        if self.line is None:
            self.line = self.peer.line(scaled(30.0))
        assert self.line.startswith("sim-arms: streaming left,right to 127.0.0.1:"), self.line
        assert self.peer.proc.poll() is None, self.peer.stderr()

    def close(self) -> None:
        if self.peer.proc.poll() is None:
            self.peer.proc.send_signal(signal.SIGTERM)
            try:
                self.peer.proc.wait(timeout=scaled(5.0))
            except subprocess.TimeoutExpired:
                pass
        self.peer.close()


@pytest.fixture(scope="module")
def sim_arms(robot_config, tmp_path_factory):
    """Started when the first test asks for it; its start-up overlaps the mock drives' (2 CPUs in the VM)."""
    path, data = robot_config
    arms = SimArms(path, data["loop"]["rate_hz"], tmp_path_factory.mktemp("sim-arms") / "sim-arms.stderr.log")
    yield arms
    arms.close()


# ------------------------------------------------------------------ what the drives say on the bus
class BusWatch:
    """Passive listener on vcan0: every frame with the receive time (CLOCK_MONOTONIC, as the mock's events)."""

    def __init__(self) -> None:
        import can
        self.bus = can.Bus(interface=INTERFACE, channel=CHANNEL)
        self.frames: list[tuple[float, int, bytes]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.1)
            if msg is not None:
                with self._lock:
                    self.frames.append((time.monotonic(), msg.arbitration_id, bytes(msg.data)))

    def since(self, t0: float, cob_id: int) -> list[tuple[float, bytes]]:
        with self._lock:
            return [(t, d) for t, i, d in self.frames if i == cob_id and t >= t0]

    def last_state(self, node: int, t0: float = 0.0):
        """The CiA 402 state of ``node``'s last TPDO1 (statusword) after ``t0``, or None."""
        from iiwa_comanip.hw.cia402 import state_of
        from iiwa_comanip.hw.drives import TPDO1_COB_BASE
        frames = self.since(t0, TPDO1_COB_BASE + node)
        return state_of(int.from_bytes(frames[-1][1][:2], "little")) if frames else None

    def nmt_state(self, node: int, t0: float) -> int | None:
        """The NMT state byte of ``node``'s last heartbeat after ``t0``, or None."""
        from iiwa_comanip.hw.drives import HEARTBEAT_COB_BASE
        frames = self.since(t0, HEARTBEAT_COB_BASE + node)
        return frames[-1][1][0] if frames else None

    def emcy_codes(self, node: int, t0: float) -> list[tuple[float, int]]:
        from iiwa_comanip.hw.drives import EMCY_COB_BASE
        return [(t, int.from_bytes(d[:2], "little")) for t, d in self.since(t0, EMCY_COB_BASE + node) if d]

    def largest_gap_s(self, cob_id: int, t0: float, t1: float) -> float:
        """The longest silence of ``cob_id`` between its first frame after ``t0`` and ``t1`` [s]."""
        times = [t for t, _ in self.since(t0, cob_id) if t <= t1]
        return max((b - a for a, b in zip(times, times[1:])), default=float("nan"))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=scaled(2.0))
        self.bus.shutdown()


@pytest.fixture
def bus_watch():
    w = BusWatch()
    yield w
    w.close()


# ------------------------------------------------------------------ the daemon
class NotifySocket:
    """A fake ``$NOTIFY_SOCKET`` (systemd's side of sd_notify)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []

    def drain_until(self, predicate, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while True:
            try:
                data = self.sock.recv(4096)
                for line in data.decode().splitlines():
                    self.messages.append((time.monotonic(), line))
            except TimeoutError:
                pass
            if predicate(self.messages):
                return True
            if time.monotonic() > end:
                return False

    def has(self, text: str) -> bool:
        return any(m == text for _, m in self.messages)

    def close(self) -> None:
        self.sock.close()


class Daemon:
    """``iiwa-comanip run --hw real`` with the HIL config; output in a log file."""

    def __init__(self, config: Path, tmp_path: Path, watchdog_s: float) -> None:
        self.notify = NotifySocket(tmp_path / "notify.sock")
        self.log_path = tmp_path / "daemon.log"
        self._log = open(self.log_path, "wb")
        env = dict(os.environ, NOTIFY_SOCKET=str(self.notify.path), WATCHDOG_USEC=str(int(watchdog_s * 1e6)),
                   PYTHONUNBUFFERED="1", IIWA_COMANIP_CAN_TIMEOUT_SCALE=f"{max(1.0, TIME_SCALE):g}")
        env.pop("WATCHDOG_PID", None)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "iiwa_comanip", "run", "--hw", "real", "--config", str(config),
             "--no-ui", "--no-realtime"],
            env=env, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
            cwd=HERE.parent.parent)

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def tail(self) -> str:
        """The end of the daemon's log and what it told systemd, for failure messages."""
        notes = [m for _, m in self.notify.messages if not m.startswith("WATCHDOG")]
        return f"notify: {notes[-8:]}\ndaemon log:\n{self.output()[-3000:]}"

    def wait_ready(self) -> float:
        ok = self.notify.drain_until(lambda m: any(x == "READY=1" for _, x in m) or self.proc.poll() is not None,
                                     scaled(60.0))
        assert ok and self.notify.has("READY=1"), f"no READY=1 (exit {self.proc.poll()}): {self.tail()}"
        return next(t for t, m in self.notify.messages if m == "READY=1")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._log.close()
        self.notify.close()


def _ready_checks(daemon: Daemon, t_ready: float, watchdog_s: float) -> None:
    """After READY: the loop is healthy (watchdog pings: arm samples fresh, no drive fault)."""
    pings = lambda m: [t for t, x in m if x == "WATCHDOG=1" and t > t_ready]  # noqa: E731
    assert daemon.notify.drain_until(lambda m: len(pings(m)) >= 3, 6 * watchdog_s), \
        f"watchdog pings after READY: {len(pings(daemon.notify.messages))}; {daemon.tail()}"
    status = [m for _, m in daemon.notify.messages if m.startswith("STATUS=")]
    assert "STATUS=ready: IDLE" in status, status
    assert not any("FAULT" in m for m in status), status


# ------------------------------------------------------------------ the tests
def test_ready_then_sigterm_leaves_the_drives_disabled(spawn, sim_arms, robot_config, bus_watch, tmp_path):
    from iiwa_comanip.hw.cia402 import State
    from iiwa_comanip.hw.drives import NMT_STATE_STOPPED, RPDO1_COB_BASE, SYNC_COB_ID

    path, data = robot_config
    cfg_map = hil_drive_config()
    drives_toml = tmp_path / "drives.toml"
    drives_toml.write_text(tomli_w.dumps({"drives": cfg_map}))
    drives = spawn("mock-drives", argv=[sys.executable, "-m", "iiwa_comanip", "mock-drives", "--interface",
                                        INTERFACE, "--channel", CHANNEL, "--config", str(drives_toml),
                                        "--tick", str(0.4 / cfg_map["cycle_hz"])])
    daemon: Daemon | None = None
    try:
        line = drives.line(scaled(30.0))
        assert line.startswith("mock-drives: ready nodes=1,2,3,4"), line
        sim_arms.wait_streaming()

        watchdog_s = 0.2 * TIME_SCALE
        daemon = Daemon(path, tmp_path, watchdog_s)
        t_ready = daemon.wait_ready()
        # the drives are enabled: their statuswords on the bus say OPERATION ENABLED, SYNC runs
        enabled = wait_until(lambda: all(bus_watch.last_state(n, t_ready) is State.OPERATION_ENABLED
                                         for n in NODES), scaled(1.0))
        gap = lambda: bus_watch.largest_gap_s(RPDO1_COB_BASE + 1, 0.0, time.monotonic())  # noqa: E731
        assert enabled, (f"after READY: {[bus_watch.last_state(n, t_ready) for n in NODES]}; largest RPDO gap "
                         f"{gap():.3f} s (drives' timeout {data['can']['rpdo_timeout_ms']} ms)\n{daemon.tail()}")
        assert bus_watch.since(t_ready, SYNC_COB_ID)
        _ready_checks(daemon, t_ready, watchdog_s)

        t_term = time.monotonic()
        daemon.proc.send_signal(signal.SIGTERM)
        rc = daemon.proc.wait(timeout=scaled(30.0))
        out = daemon.output()
        assert rc == 0, daemon.tail()
        assert daemon.notify.drain_until(lambda m: any(x == "STOPPING=1" for _, x in m), scaled(2.0))
        assert "controlled stop (signal SIGTERM)" in out, daemon.tail()
        assert "wheel drives disabled: " + ", ".join(["SWITCH ON DISABLED"] * 4) in out, daemon.tail()
        # what the drives themselves said last: disabled, then NMT stopped (heartbeats go on)
        assert [bus_watch.last_state(n, t_term) for n in NODES] == [State.SWITCH_ON_DISABLED] * 4
        hb_period_s = data["can"]["heartbeat_period_ms"] / 1000.0
        t_exit = time.monotonic()
        stopped = wait_until(lambda: all(bus_watch.nmt_state(n, t_exit) is not None for n in NODES),
                             3 * hb_period_s + scaled(0.5))
        assert stopped, [bus_watch.nmt_state(n, t_exit) for n in NODES]
        assert [bus_watch.nmt_state(n, t_exit) for n in NODES] == [NMT_STATE_STOPPED] * 4
        # the daemon fed the drives all along, and the mock drives are alive and well
        assert gap() < data["can"]["rpdo_timeout_ms"] / 1000.0, gap()
        assert drives.proc.poll() is None, drives.stderr()
    finally:
        if daemon is not None:
            daemon.close()
        drives.proc.send_signal(signal.SIGTERM)
    assert drives.proc.wait(timeout=scaled(10.0)) == 0, drives.stderr()
    assert drives.line(scaled(2.0)) == "mock-drives: stopped"


def test_sigkill_of_the_daemon_every_drive_stops_by_its_own_timeout(spawn, sim_arms, robot_config, bus_watch,
                                                                     tmp_path):
    from iiwa_comanip.hw.mock_drives import EMCY_HEARTBEAT, EMCY_RPDO_TIMEOUT

    path, data = robot_config
    drives = spawn("drives", "drives", json.dumps(hil_drive_config()))
    assert drives.json(scaled(30.0))["ready"]
    sim_arms.wait_streaming()
    watchdog_s = 0.2 * TIME_SCALE
    daemon = Daemon(path, tmp_path, watchdog_s)
    try:
        t_ready = daemon.wait_ready()
        enabled = wait_until(lambda: (s := drives.ask("status"))["states"] == ["OPERATION ENABLED"] * 4 and s,
                             scaled(1.0))
        assert enabled, f"{drives.ask('status')}\n{daemon.tail()}"
        _ready_checks(daemon, t_ready, watchdog_s)
        daemon.proc.kill()
        daemon.proc.wait()
        t_kill = time.monotonic()          # CLOCK_MONOTONIC: the same clock as the drives' event log
    finally:
        daemon.close()
    assert daemon.proc.returncode == -signal.SIGKILL
    stopped = wait_until(lambda: (s := drives.ask("status")) and
                         all(st != "OPERATION ENABLED" for st in s["states"]) and s, scaled(3.0))
    assert stopped, f"drives still enabled: {drives.ask('status')['states']}"
    assert stopped["vel_rad_s"] == [0.0] * 4, stopped["vel_rad_s"]
    # each drive detected the silence itself: a timeout after the kill (none while the daemon lived),
    # within its own limit (the RPDO timeout, or the heartbeat-consumer timeout, both from [can])
    limit_s = max(data["can"]["rpdo_timeout_ms"], data["can"]["consumer_timeout_ms"]) / 1000.0
    for node, events in stopped["events"].items():
        lost = [(t, e) for t, e in events if "timeout" in e and t > t_ready]
        assert lost, f"node {node}: no timeout event in {events[-5:]}"
        t_lost = lost[0][0]
        assert t_lost - t_kill <= limit_s + scaled(0.05), (node, t_lost - t_kill, lost)
        assert t_lost > t_kill - data["can"]["rpdo_timeout_ms"] / 1000.0, (node, t_lost - t_kill, lost)
    # and said so on the bus with an EMCY of its own (the master is dead: nobody asked)
    for n in NODES:
        codes = {c for _, c in bus_watch.emcy_codes(n, t_kill - 1.0 * TIME_SCALE)}
        assert codes & {EMCY_RPDO_TIMEOUT, EMCY_HEARTBEAT}, (n, codes)

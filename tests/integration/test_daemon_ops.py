"""#14 problems 5 (loop statistics), 6 (signals, one instance per channel, pose source start) and 7
(stop order) against the daemon: in this process (``Daemon`` with ``--hw mock`` devices) where the test
must reach inside, else as ``iiwa-comanip run`` in a subprocess.

Durations that depend on the machine are scaled by the machine-speed factor (``iiwa_comanip.timescale``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest

from iiwa_comanip.runtime.config import Config, load_config
from iiwa_comanip.runtime.daemon import Daemon, DaemonOptions, Runtime
from iiwa_comanip.sim.mock_hardware import MockHardware
from iiwa_comanip.timescale import timeout_scale

pytestmark = pytest.mark.slow

SCALE = timeout_scale()


def mock_config(*, source: str = "odometry", ui: bool = False) -> Config:
    cfg = load_config()
    return dataclasses.replace(cfg, pose=dataclasses.replace(cfg.pose, source=source),
                               ui=dataclasses.replace(cfg.ui, enabled=ui))


class SlowStart(MockHardware):
    """``--hw mock`` whose drives take ``delay_s`` longer to start (a loaded machine, a slow bus)."""

    def __init__(self, delay_s: float) -> None:
        super().__init__()
        self.delay_s = delay_s

    def open(self, config: Config, controller: Any) -> Any:
        hw = super().open(config, controller)
        start = hw.drives.start

        def slow_start(*args: Any, **kwargs: Any) -> Any:
            time.sleep(self.delay_s)
            return start(*args, **kwargs)

        hw.drives.start = slow_start
        return hw


def run_daemon(cfg: Config, tmp_path: Path, *, hardware: Any = None, seconds: float = 2.0,
               on_cycle: Callable[[Runtime, float], None] | None = None,
               stop_when: Callable[[Runtime, float], bool] | None = None, ui_bind: str | None = None) -> Daemon:
    d = Daemon(cfg, DaemonOptions(hardware=hardware or MockHardware(), realtime=False, max_time_s=seconds,
                                  run_dir=tmp_path / "run", on_cycle=on_cycle, stop_when=stop_when,
                                  ui_bind=ui_bind))
    assert d.run() == 0
    return d


# ------------------------------------------------------------------ problem 6: the fused pose source starts clean
@pytest.mark.parametrize("source", ["fused", "external"])
def test_a_mock_daemon_with_localization_does_not_start_in_pose_stale(tmp_path: Path, source: str) -> None:
    """The mock localization was ticked by the loop only: nothing was sent while the drives started
    (blocking), so the first cycles saw a pose older than external_max_age_s (0.2 s): POSE_STALE in IDLE."""
    states: list[tuple[float, str, str]] = []
    inputs: list[dict[str, dict[str, int]]] = []

    def on_cycle(rt: Runtime, t: float) -> None:
        ctl = rt.controller
        states.append((t, ctl.state.value, ctl.fault.message if ctl.fault else ""))
        if t > 1.0 and not inputs:
            inputs.append(rt.status(t)["inputs"])

    run_daemon(mock_config(source=source), tmp_path, hardware=SlowStart(0.6), seconds=1.5, on_cycle=on_cycle)
    faults = [s for s in states if s[1] == "FAULT"]
    assert states and not faults, faults[:3]
    # #14 problem 5: the reject counters of every input, in the status (/api/status) and in summary.json
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())["inputs"]
    for seen in (inputs[0], summary):
        assert set(seen) == {"arm_link", "pose_stream", "pose_source"}, seen
        assert seen["arm_link"]["accepted"] > 0 and seen["pose_stream"]["accepted"] > 0, seen
        assert seen["pose_stream"]["rejected"] == seen["pose_stream"]["resync_pending"], seen
        assert seen["arm_link"]["bad_sender"] == seen["pose_stream"]["bad_sender"] == 0, seen
        assert all(isinstance(v, int) for counters in seen.values() for v in counters.values()), seen
    assert ("refused_gate" if source == "fused" else "refused") in summary["pose_source"]
    assert summary["pose_stream"]["accepted"] >= inputs[0]["pose_stream"]["accepted"]


# ------------------------------------------------------------------ problem 5: loop statistics on time, off the loop
class StatusPoller:
    """Reads ``/api/status`` every 0.1 s from a thread once the daemon's UI is up; keeps (time, status)."""

    def __init__(self, daemon_ref: list[Daemon]) -> None:
        self.daemon_ref = daemon_ref
        self.seen: list[tuple[float, dict[str, Any]]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        with httpx.Client(timeout=2.0) as client:
            while not self.stop.is_set():
                d = self.daemon_ref[0] if self.daemon_ref else None
                if d is not None and d.ui is not None and d.ui.url:
                    try:
                        r = client.get(d.ui.url + "/api/status")
                        if r.status_code == 200:
                            self.seen.append((time.monotonic(), r.json()))
                    except httpx.HTTPError:
                        pass
                self.stop.wait(0.1)


def test_a_loop_collapse_shows_in_api_status_and_the_statistics_are_computed_off_the_loop(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """From 1 s of loop time on, every cycle takes 50 ms more (a collapse of the 200 Hz loop to ~18 Hz):
    within the following seconds /api/status shows the overruns and skipped ticks growing (they were
    refreshed when tick.index % 200 == 0, which such a loop hardly ever hits)."""
    from iiwa_comanip.runtime.loop import RateLoop

    calls: list[tuple[bool, float]] = []              # (on the main thread = the loop's, when)
    stats = RateLoop.stats

    def recording_stats(self: RateLoop) -> Any:
        calls.append((threading.current_thread() is threading.main_thread(), time.monotonic()))
        return stats(self)

    monkeypatch.setattr(RateLoop, "stats", recording_stats)
    collapse_at_s = 1.0
    t_collapse: list[float] = []
    last_cycle: list[float] = [0.0]
    ref: list[Daemon] = []
    poller = StatusPoller(ref)

    def on_cycle(rt: Runtime, t: float) -> None:
        last_cycle[0] = time.monotonic()
        if t >= collapse_at_s:
            if not t_collapse:
                t_collapse.append(time.monotonic())
            time.sleep(0.050)

    def changes_after_collapse() -> list[tuple[float, dict[str, Any]]]:
        """(time, loop figures) each time /api/status showed new loop figures after the collapse began."""
        if not t_collapse:
            return []
        out: list[tuple[float, dict[str, Any]]] = []
        prev = None
        for t, st in list(poller.seen):
            if prev is not None and st["loop"] != prev and t > t_collapse[0] + 0.1:
                out.append((t, st["loop"]))
            prev = st["loop"]
        return out

    def stop_when(rt: Runtime, t: float) -> bool:
        return len(changes_after_collapse()) >= 4 or (bool(t_collapse)
                                                       and time.monotonic() - t_collapse[0] > 10.0 * SCALE)

    class Recording(Daemon):
        def __init__(self, *a: Any, **kw: Any) -> None:
            super().__init__(*a, **kw)
            ref.append(self)

    try:
        d = Recording(mock_config(ui=True), DaemonOptions(hardware=MockHardware(), realtime=False,
                                                          max_time_s=60.0 * SCALE, run_dir=tmp_path / "run",
                                                          on_cycle=on_cycle, stop_when=stop_when,
                                                          ui_bind="127.0.0.1:0"))
        assert d.run() == 0
    finally:
        poller.stop.set()
        poller.thread.join(5.0)
    changes = changes_after_collapse()
    loops = [(round(t - t_collapse[0], 2), f["overruns"], f["skipped"]) for t, f in changes]
    # refreshed every second of wall time while the loop crawled (a loaded machine: 2 s of slack) ...
    assert len(changes) >= 4, loops
    times = [t_collapse[0]] + [t for t, _ in changes]
    assert max(b - a for a, b in zip(times, times[1:])) < 1.0 + 2.0 * SCALE, loops
    # ... with the collapse in them: ~18 overruns and ~180 skipped ticks a second (1 and 10 per cycle)
    first, last = changes[0][1], changes[-1][1]
    assert last["overruns"] - first["overruns"] >= 10 and last["skipped"] - first["skipped"] >= 100, loops
    in_loop = [t for main, t in calls if main and t < last_cycle[0]]
    assert in_loop == [], f"{len(in_loop)} RateLoop.stats() calls on the loop thread while it ran"
    assert any(not main for main, _ in calls)


# ------------------------------------------------------------------ problem 7: a normal stop leaves no EMCY
def _stream_reader(url: str, stop: threading.Event, got: list[int]) -> None:
    """A browser on the status stream (it reads), connected until the daemon is gone."""
    from websockets.sync.client import connect

    try:
        with connect(url.replace("http://", "ws://") + "/api/stream", open_timeout=10) as ws:
            while not stop.is_set():
                try:
                    ws.recv(timeout=0.2)
                    got[0] += 1
                except TimeoutError:
                    pass
    except Exception:  # noqa: BLE001 - the daemon closing the stream ends the browser
        pass


def test_a_normal_stop_with_a_browser_connected_leaves_no_emcy(tmp_path: Path) -> None:
    """The daemon stopped the UI (seconds with a browser connected) before disabling the drives, whose RPDO
    timeout then fired: EMCYs from every drive on a normal stop. Now the drives are disabled first."""
    ref: list[Daemon] = []
    browsers: list[threading.Thread] = []
    stop = threading.Event()
    got = [0]

    def on_cycle(rt: Runtime, t: float) -> None:
        d = ref[0]
        if not browsers and d.ui is not None:
            browsers.append(threading.Thread(target=_stream_reader, args=(d.ui.url, stop, got), daemon=True))
            browsers[0].start()

    def stop_when(rt: Runtime, t: float) -> bool:
        return got[0] >= 10 or t > 30.0 * SCALE        # the browser has the stream: stop normally

    class Recording(Daemon):
        def __init__(self, *a: Any, **kw: Any) -> None:
            super().__init__(*a, **kw)
            ref.append(self)

    try:
        d = Recording(mock_config(ui=True), DaemonOptions(hardware=MockHardware(), realtime=False,
                                                          max_time_s=60.0 * SCALE, run_dir=tmp_path / "run",
                                                          on_cycle=on_cycle, stop_when=stop_when,
                                                          ui_bind="127.0.0.1:0"))
        assert d.run() == 0
    finally:
        stop.set()
        for b in browsers:
            b.join(10.0)
    assert got[0] >= 10, "the browser never had the stream"
    mock = d.hw.mock_drives                                       # type: ignore[union-attr]
    for node in (1, 2, 3, 4):
        events = [e for _, e in mock.events(node)]
        assert not [e for e in events if "timeout" in e or "fault" in e.lower()], (node, events[-8:])
        assert events[-1] in ("SWITCH ON DISABLED", "nmt stopped", "NMT STOPPED") or "DISABLED" in " ".join(
            events[-3:]), (node, events[-8:])


# ------------------------------------------------------------------ problem 6: signals and one instance per channel
class NotifySocket:
    """A fake ``$NOTIFY_SOCKET``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.1)
        self.messages: list[str] = []

    def wait_for(self, text: str, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if text in self.messages:
                return True
            try:
                self.messages += self.sock.recv(4096).decode().splitlines()
            except TimeoutError:
                pass
        return text in self.messages


def start_run(tmp_path: Path, name: str, *extra: str) -> tuple[subprocess.Popen[str], NotifySocket]:
    notify = NotifySocket(tmp_path / f"{name}.sock")
    env = dict(os.environ, NOTIFY_SOCKET=str(notify.path), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "iiwa_comanip", "run", "--hw", "mock", "--no-ui", "--no-realtime",
                             "--run-dir", str(tmp_path / f"{name}-run"), *extra],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
    return proc, notify


@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGINT, signal.SIGTERM], ids=lambda s: s.name)
def test_each_stop_signal_gives_the_controlled_stop(tmp_path: Path, sig: signal.Signals) -> None:
    """SIGHUP (the terminal or SSH session of a foreground daemon closed) killed it at once, exit 129;
    SIGINT (Ctrl-C) and SIGTERM (systemd) must give the same controlled stop: drives disabled, summary."""
    proc, notify = start_run(tmp_path, "a")
    try:
        assert notify.wait_for("READY=1", 90.0 * SCALE), notify.messages
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=30 * SCALE)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out[-3000:]
    assert f"controlled stop (signal {sig.name})" in out
    assert "wheel drives disabled: " + ", ".join(["SWITCH ON DISABLED"] * 4) in out, out[-3000:]
    summary = json.loads((tmp_path / "a-run" / "summary.json").read_text())
    assert summary["state"] == "IDLE" and summary["final"] is True and summary["errors"] == []


def test_a_second_daemon_on_the_channel_is_refused_naming_the_first(tmp_path: Path) -> None:
    first, notify = start_run(tmp_path, "first")
    try:
        assert notify.wait_for("READY=1", 90.0 * SCALE), notify.messages
        second = subprocess.run([sys.executable, "-m", "iiwa_comanip", "run", "--hw", "mock", "--no-ui",
                                 "--no-realtime", "--run-dir", str(tmp_path / "second-run")],
                                capture_output=True, text=True, timeout=120 * SCALE, cwd=tmp_path)
        assert second.returncode == 1 and "Traceback" not in second.stderr
        errors = [ln for ln in second.stderr.splitlines() if "error" in ln]
        assert len(errors) == 1, second.stderr
        assert f"pid {first.pid}" in errors[0] and "virtual:can0" in errors[0], errors[0]
        assert not (tmp_path / "second-run").exists()           # refused before it opened anything
        assert first.poll() is None                             # the first one runs on
        first.send_signal(signal.SIGTERM)
        out, _ = first.communicate(timeout=30 * SCALE)
        assert first.returncode == 0, out[-3000:]
    finally:
        if first.poll() is None:
            first.kill()
            first.communicate()
    # the lock went with the first daemon
    again = subprocess.run([sys.executable, "-m", "iiwa_comanip", "run", "--hw", "mock", "--no-ui", "--no-realtime",
                            "--max-time", "0.5", "--run-dir", str(tmp_path / "again-run")],
                           capture_output=True, text=True, timeout=120 * SCALE, cwd=tmp_path)
    assert again.returncode == 0, again.stderr[-3000:]


def test_a_real_daemon_is_refused_while_its_can_channel_is_locked(tmp_path: Path) -> None:
    """The lock is taken before the CAN bus is opened: here the bus does not even exist."""
    from iiwa_comanip.runtime.instance import InstanceLock

    with InstanceLock("socketcan", "can0"):
        res = subprocess.run([sys.executable, "-m", "iiwa_comanip", "run", "--hw", "real", "--no-ui"],
                             capture_output=True, text=True, timeout=120 * SCALE, cwd=tmp_path)
    assert res.returncode == 1 and "Traceback" not in res.stderr
    assert f"pid {os.getpid()}" in res.stderr and "socketcan:can0" in res.stderr, res.stderr

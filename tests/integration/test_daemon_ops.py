"""#14 problems 5 (loop statistics), 6 (signals, one instance per channel, pose source start) and 7
(stop order) against the daemon: in this process (``Daemon`` with ``--hw mock`` devices) where the test
must reach inside, else as ``iiwa-comanip run`` in a subprocess.

Durations that depend on the machine are scaled by ``IIWA_TEST_TIME_SCALE``.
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

pytestmark = pytest.mark.slow

SCALE = float(os.environ.get("IIWA_TEST_TIME_SCALE", "1") or 1)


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
def test_fused_mock_daemon_does_not_start_in_pose_stale(tmp_path: Path) -> None:
    """The mock localization was ticked by the loop only: nothing was sent while the drives started
    (blocking), so the first cycles saw a pose older than external_max_age_s (0.2 s): POSE_STALE in IDLE."""
    states: list[tuple[float, str, str]] = []

    def on_cycle(rt: Runtime, t: float) -> None:
        ctl = rt.controller
        states.append((t, ctl.state.value, ctl.fault.message if ctl.fault else ""))

    run_daemon(mock_config(source="fused"), tmp_path, hardware=SlowStart(0.6), seconds=1.5, on_cycle=on_cycle)
    faults = [s for s in states if s[1] == "FAULT"]
    assert states and not faults, faults[:3]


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

    def grown() -> bool:
        """A status after the collapse began whose counters grew by >= 2 s worth... (see below)."""
        if not t_collapse:
            return False
        before = [s["loop"] for t, s in poller.seen if t <= t_collapse[0]]
        after = [s["loop"] for t, s in poller.seen if t > t_collapse[0] + 0.2]
        if not before or not after:
            return False
        return (after[-1]["skipped"] - before[-1]["skipped"] >= 50
                and after[-1]["overruns"] - before[-1]["overruns"] >= 5)

    def stop_when(rt: Runtime, t: float) -> bool:
        return grown() or (bool(t_collapse) and time.monotonic() - t_collapse[0] > 10.0 * SCALE)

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
    loops = [(round(t - t_collapse[0], 2), s["loop"]["overruns"], s["loop"]["skipped"]) for t, s in poller.seen]
    assert grown(), loops[-30:]
    # refreshed every second of wall time: consecutive different figures no more than ~1 s apart
    # (2 s of slack for a loaded machine), also while the loop crawled
    changes = [t for (t, s), (_, s0) in zip(poller.seen[1:], poller.seen) if s["loop"] != s0["loop"]]
    assert len(changes) >= 2 and max(b - a for a, b in zip(changes, changes[1:])) < 1.0 + 2.0 * SCALE, loops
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

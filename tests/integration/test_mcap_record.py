"""Issue 16: the full-rate MCAP record of a run, its fault ring buffer, the live view, SIGTERM/SIGKILL.

* a simulated run's ``run.mcap`` opens with the ``mcap`` reader and holds every channel at its rate
  (loop-rate channels once per cycle at 200 Hz of simulated time, /tf at ``mcap_tf_rate_hz``, the raw
  poses of the localization at its 20 Hz);
* ``fault`` mode: the file written when an injected drive fault latches starts ``mcap_ring_s`` before it;
* the live Foxglove server: a client connecting, subscribing and disconnecting during a lock-step run
  changes nothing (byte-identical trace, same cycles, no barrier timeout) and receives the channels;
* the daemon in a subprocess: SIGTERM leaves every file complete; SIGKILL loses at most the last second.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from iiwa_comanip.inspect_run import describe, load_run, read_mcap
from iiwa_comanip.pathfile import load_paths
from iiwa_comanip.resources import config_dir
from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.sim.simulate import SimOptions, simulate
from iiwa_comanip.timescale import timeout_scale

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]

#: machine-speed timeouts scale with this one factor (loaded CI machines)
SCALE = timeout_scale()
LOOP_TOPICS = ("/arms/left/joints", "/arms/right/joints", "/forces", "/twist", "/drives", "/control",
               "/pose/estimate")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_simulated_run_mcap_holds_every_channel_at_its_rate(tmp_path: Path) -> None:
    cfg = load_config(None)
    out = tmp_path / "run"
    res = simulate(cfg, SimOptions(path="straight_demo", lane_half_width_m=0.25, seed=2, max_time_s=4.0,
                                   pose_source="fused", localization_sigma_m=0.01, localization_latency_s=0.05),
                   out)
    assert res.barrier_timeouts == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mcap"]["dropped"] == 0 and summary["mcap"]["error"] is None
    cycles = summary["mcap"]["cycles_written"]
    assert cycles == res.cycles                       # every lock-step cycle was recorded
    with (out / "run.mcap").open("rb") as f:            # the mcap library's own reader, with the summary
        reader = make_reader(f)
        s = reader.get_summary()
        assert s is not None and s.statistics is not None
        counts = {s.channels[cid].topic: n for cid, n in s.statistics.channel_message_counts.items()}
        schemas = {s.channels[cid].topic: s.schemas[s.channels[cid].schema_id].name for cid in s.channels}
        assert [a.name for a in s.attachment_indexes] == ["robot.urdf"]
        assert [m.name for m in s.metadata_indexes] == ["run"]
    for topic in LOOP_TOPICS:
        assert counts[topic] == cycles, topic
    assert schemas["/pose/estimate"] == "foxglove.PoseInFrame"
    assert schemas["/tf"] == "foxglove.FrameTransforms"
    assert schemas["/scene/path"] == "foxglove.SceneUpdate"
    assert schemas["/log"] == "foxglove.Log"
    m = read_mcap(out / "run.mcap")
    assert m.complete
    dt = 1.0 / cfg.loop.rate_hz
    assert m.rate_hz("/forces") == pytest.approx(cfg.loop.rate_hz, rel=1e-3)     # simulated time: exact
    assert m.rate_hz("/tf") == pytest.approx(cfg.recorder.mcap_tf_rate_hz, rel=0.02)
    assert m.rate_hz("/pose/measured") == pytest.approx(20.0, rel=0.05)          # the localization's rate
    gaps = {b.log_time_ns - a.log_time_ns for a, b in zip(m.topic("/twist"), m.topic("/twist")[1:])}
    assert max(gaps) - min(gaps) <= 2 and abs(min(gaps) * 1e-9 - dt) < 1e-6
    # content: the frames from Pinocchio name every arm link, the force channel carries both arms
    tf = m.topic("/tf")[-1].data
    children = {t.child_frame_id for t in tf.transforms}
    assert {"base_link", "left_tcp", "right_tcp", "left_link_7"} <= children
    forces = m.topic("/forces")[-1].data
    assert set(forces["arms"]) == {"left", "right"} and len(forces["F_e_n"]) == 3
    control = m.topic("/control")[-1].data
    assert "turn_cue" in control and control["turn_cue"] is None       # no heading band: never "turn the part"
    logs = [x.data.message for x in m.topic("/log")]
    assert logs[0] == "state IDLE" and "state IDLE -> COMANIPULATING" in logs
    assert m.topic("/robot_description")[0].data["data"].lstrip().startswith("<?xml")
    text = describe(load_run(out))
    assert "run.mcap" in text and "/pose/measured" in text and "faults: none" in text
    # the path and the lane as scene entities: the path's poses, and lane borders at d from the path
    scene = m.topic("/scene/path")[-1].data
    (entity,) = scene.entities
    assert entity.frame_id == "map" and len(entity.lines) == 2
    path_xy = np.array([(p.x, p.y) for p in entity.lines[0].points])
    taught = np.array(load_paths(config_dir() / "paths")["straight_demo"].poses)[:, :2]
    assert np.allclose(path_xy[[0, -1]], taught[[0, -1]]) and len(path_xy) >= 2
    border = np.array([(p.x, p.y) for p in entity.lines[1].points])
    assert len(border) > 2 * len(path_xy)
    _check_lane_outline(path_xy, border, 0.25)
    # the shipped Foxglove layout shows what the record holds: its 3D topics are channels, each plotted
    # path names a number (the state: a string) in the last message of its channel
    layout = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]
    assert set(panels["3D!robot"]["topics"]) <= set(counts)
    plotted = [p["value"] for panel in panels.values() for p in panel.get("paths", [])]
    assert len(plotted) >= 8
    for value in plotted:
        topic, _, field = value.partition(".")
        leaf = _resolve(m.topic(topic)[-1].data, field)
        assert isinstance(leaf, str) if field == "state" else math.isfinite(leaf), (value, leaf)


def _resolve(data: object, field: str) -> object:
    """``data["a"]["b"][0]`` for the Foxglove message path ``a.b[0]``."""
    for name, index in re.findall(r"([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?", field):
        data = data[name]                                          # type: ignore[index]
        if index:
            data = data[int(index)]                                # type: ignore[index]
    return data


def _check_lane_outline(path_xy: np.ndarray, border: np.ndarray, d: float) -> None:
    """The drawn lane (LineList point pairs) lies inside the lane, and every point of the lane's true
    border (points at distance ``d`` from the path, sampled around each pose and along each segment)
    is within the 15-degree chords' error of a drawn piece."""
    assert (np.array([_distance_to_polyline(q, path_xy) for q in border]) <= d + 1e-6).all()
    samples = [p + d * np.array([math.cos(a), math.sin(a)]) for p in path_xy for a in np.radians(np.arange(0, 360, 3))]
    for a, b in zip(path_xy, path_xy[1:]):
        n = np.array([a[1] - b[1], b[0] - a[0]]) / np.linalg.norm(b - a) * d
        samples += [a + t * (b - a) + s * n for t in np.linspace(0, 1, 9) for s in (-1, 1)]
    true_border = [q for q in samples if _distance_to_polyline(q, path_xy) >= d - 1e-9]
    pieces = border.reshape(-1, 2, 2)
    tol = d * (1 - math.cos(math.radians(7.5))) + 1e-6
    for q in true_border:
        gap = min(_distance_to_polyline(q, piece) for piece in pieces)
        assert gap <= tol, (q, gap)


def _distance_to_polyline(q: np.ndarray, xy: np.ndarray) -> float:
    """Distance [m] from ``q`` to the polyline through ``xy`` (a hand computation, segment by segment)."""
    best = math.inf
    for a, b in zip(xy, xy[1:]):
        ab = b - a
        t = 0.0 if not ab.any() else float(np.clip(np.dot(q - a, ab) / np.dot(ab, ab), 0.0, 1.0))
        best = min(best, float(np.linalg.norm(q - (a + t * ab))))
    return best


def test_fault_mode_writes_the_seconds_before_an_injected_fault(tmp_path: Path) -> None:
    from iiwa_comanip.runtime.daemon import Daemon, DaemonOptions
    from iiwa_comanip.sim.mock_hardware import Injector, MockHardware

    cfg = load_config(None)
    cfg = dataclasses.replace(cfg, recorder=dataclasses.replace(cfg.recorder, mcap="fault", mcap_ring_s=2.0,
                                                                mcap_after_fault_s=1.0))
    run_dir = tmp_path / "run"
    captured: list[tuple[float, bool]] = []          # (t_s, fault latched) of every cycle the loop captured

    class Watched(Daemon):
        def _start_recorder(self, *a, **kw):  # type: ignore[no-untyped-def]
            super()._start_recorder(*a, **kw)
            capture = self.mcap.capture               # type: ignore[union-attr]

            def watched(t_s, *rest):  # type: ignore[no-untyped-def]
                captured.append((t_s, rest[5] is not None))
                capture(t_s, *rest)
            self.mcap.capture = watched               # type: ignore[union-attr,method-assign]

    daemon = Watched(cfg, DaemonOptions(hardware=MockHardware(), ui=False, realtime=False, max_time_s=6.0,
                                        run_dir=run_dir, on_cycle=Injector((("drive-fault", 3.5),))))
    assert daemon.run() == 0
    files = sorted(p.name for p in run_dir.glob("*.mcap"))
    assert files == ["fault-1-DRIVE_FAULT.mcap"]
    m = read_mcap(run_dir / files[0])
    assert m.complete
    faults = [x for x in m.topic("/log") if x.data.message.startswith("fault DRIVE_FAULT")]
    assert len(faults) == 1
    t_fault = faults[0].log_time_ns
    first = m.topic("/control")[0].log_time_ns
    last = m.topic("/control")[-1].log_time_ns
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["mcap"]["files"] == files and summary["fault_counts"] == {"DRIVE_FAULT": 1}
    # the file holds exactly the cycles of the 2 s before the fault latched and the 1 s after it, as the loop
    # ran them (the oracle: the times the loop passed to capture; a loaded machine stalls the loop, and
    # can stall the mock drives into a TPDO-timeout fault before the injected one: whichever came first)
    assert summary["mcap"]["dropped"] == 0
    t0 = captured[0][0]
    t_f = next(t for t, latched in captured if latched)
    want = [t - t0 for t, _ in captured if t_f - 2.0 - 1e-9 <= t <= t_f + 1.0 + 1e-9]
    got = [(x.log_time_ns - summary["mcap"]["start_ns"]) * 1e-9 for x in m.topic("/control")]
    assert len(got) == len(want) and max(abs(a - b) for a, b in zip(got, want)) < 1e-6, (len(got), len(want))
    assert (t_fault - summary["mcap"]["start_ns"]) * 1e-9 == pytest.approx(t_f - t0, abs=1e-6)
    assert (t_fault - first) * 1e-9 <= 2.0 + 1e-6 and (last - t_fault) * 1e-9 <= 1.0 + 1e-6
    before = [x for x in m.topic("/control") if x.log_time_ns < t_fault]
    assert before and all(x.data["state"] != "FAULT" for x in before)
    text = describe(load_run(run_dir))
    assert "fault DRIVE_FAULT" in text and "-1.50" in text and "+0.00" in text   # the seconds before it


def test_log_times_start_at_the_first_cycle_not_at_the_recorder_start(tmp_path: Path) -> None:
    """The record's clock: ``log_time`` of a cycle is the wall clock of the loop's first cycle plus the
    loop time since. It was the recorder's construction time, which comes before the drives are enabled
    (seconds on a loaded machine): every message was stamped that much too early, and a SIGKILL seemed to
    lose those seconds. Ordered, no threshold: enabling began before the first message, which is not
    later than the first cycle's return."""
    from iiwa_comanip.runtime.daemon import Daemon, DaemonOptions
    from iiwa_comanip.sim.mock_hardware import MockHardware

    marks: dict[str, int] = {}

    class SlowEnable(Daemon):
        def _enable_drives(self, *a, **kw):  # type: ignore[no-untyped-def]
            time.sleep(0.3)                                   # the recorder exists; the loop has not begun
            marks["enable"] = time.time_ns()
            return super()._enable_drives(*a, **kw)

    def first_cycle(rt: object, t: float) -> None:
        marks.setdefault("first_cycle", time.time_ns())

    cfg = load_config(None)
    cfg = dataclasses.replace(cfg, recorder=dataclasses.replace(cfg.recorder, mcap="always"))
    run_dir = tmp_path / "run"
    assert SlowEnable(cfg, DaemonOptions(hardware=MockHardware(), ui=False, realtime=False, max_time_s=0.5,
                                         run_dir=run_dir, on_cycle=first_cycle)).run() == 0
    m = read_mcap(run_dir / "run.mcap")
    first = m.topic("/control")[0].log_time_ns
    assert marks["enable"] < first <= marks["first_cycle"], (marks, first)
    assert json.loads((run_dir / "summary.json").read_text())["mcap"]["start_ns"] == first


class _LiveClient(threading.Thread):
    """A Foxglove WebSocket client: connects, subscribes to every channel, reads, disconnects, again."""

    def __init__(self, port: int, sessions: int = 2) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.sessions = sessions
        self.messages = 0
        self.topics: set[str] = set()
        self.connected = 0
        self.stop = threading.Event()

    def run(self) -> None:
        from websockets.exceptions import WebSocketException
        from websockets.sync.client import connect

        deadline = time.monotonic() + 60 * SCALE
        while self.connected < self.sessions and time.monotonic() < deadline and not self.stop.is_set():
            try:
                with connect(f"ws://127.0.0.1:{self.port}", subprotocols=["foxglove.sdk.v1"],
                             open_timeout=2) as ws:
                    self.connected += 1
                    n0 = self.messages
                    subs: list[dict[str, int]] = []
                    end = time.monotonic() + 10 * SCALE
                    while time.monotonic() < end and self.messages - n0 < 300 and not self.stop.is_set():
                        try:
                            frame = ws.recv(timeout=0.5)
                        except TimeoutError:
                            continue
                        if isinstance(frame, str):
                            msg = json.loads(frame)
                            if msg.get("op") == "advertise":
                                new = [{"id": 1000 + c["id"], "channelId": c["id"]} for c in msg["channels"]]
                                self.topics |= {c["topic"] for c in msg["channels"]}
                                subs += new
                                ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                        elif frame[:1] == b"\x01":
                            self.messages += 1
            except (OSError, WebSocketException):
                time.sleep(0.05)


def test_live_view_client_changes_nothing_in_a_lockstep_run(tmp_path: Path) -> None:
    cfg = load_config(None)
    base = SimOptions(path="straight_demo", lane_half_width_m=0.25, seed=5, max_time_s=4.0, mcap="off")
    plain = simulate(cfg, base, tmp_path / "plain")
    port = _free_port()
    client = _LiveClient(port)
    client.start()
    live = simulate(cfg, dataclasses.replace(base, foxglove=f"127.0.0.1:{port}"), tmp_path / "live")
    client.stop.set()
    client.join(10)
    assert client.connected >= 1 and client.messages > 0
    assert {"/forces", "/tf", "/pose/estimate", "/control"} <= client.topics
    assert (live.cycles, live.barrier_timeouts, live.end_state) == (plain.cycles, 0, plain.end_state)
    assert (tmp_path / "live" / "trace.csv").read_bytes() == (tmp_path / "plain" / "trace.csv").read_bytes()
    assert live.max_deviation_m == plain.max_deviation_m


# ------------------------------------------------------------------------------------ daemon subprocess
def _daemon(tmp_path: Path, *extra: str) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    for k in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "JOURNAL_STREAM"):
        env.pop(k, None)
    return subprocess.Popen([sys.executable, "-m", "iiwa_comanip", "run", "--hw", "mock", "--no-ui", "--no-realtime",
                             "--mcap", "always", "--run-dir", str(tmp_path / "run"), *extra],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path)


def _wait_recording(run_dir: Path, proc: subprocess.Popen[str], seconds: float) -> None:
    """Until the run has been recording for ``seconds`` (the provisional summary says how long)."""
    deadline = time.monotonic() + (30 + seconds) * SCALE
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
        try:
            s = json.loads((run_dir / "summary.json").read_text())
            if s.get("duration_s", 0) >= seconds:
                return
        except (OSError, ValueError):
            pass
        time.sleep(0.1)
    pytest.fail("the daemon did not record")


def test_sigterm_leaves_every_file_complete(tmp_path: Path) -> None:
    proc = _daemon(tmp_path)
    run_dir = tmp_path / "run"
    try:
        _wait_recording(run_dir, proc, 2.0)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30 * SCALE)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["final"] is True and summary["errors"] == [] and summary["mcap"]["dropped"] == 0
    m = read_mcap(run_dir / "run.mcap")
    assert m.complete                                     # footer and summary section written
    assert len(m.topic("/control")) == summary["mcap"]["cycles_written"]
    rows = (run_dir / "trace.csv").read_text().splitlines()
    assert len(rows) - 1 == summary["samples"]
    assert not list(run_dir.glob("*.tmp"))


def test_sigkill_loses_at_most_the_last_second(tmp_path: Path) -> None:
    proc = _daemon(tmp_path)
    run_dir = tmp_path / "run"
    try:
        _wait_recording(run_dir, proc, 3.0)
        killed_ns = time.time_ns()
        proc.kill()
        proc.communicate(timeout=10 * SCALE)
    finally:
        if proc.poll() is None:
            proc.kill()
    m = read_mcap(run_dir / "run.mcap")
    assert not m.complete                               # no footer: the writer was killed
    start_ns, end_ns = m.start_ns, m.end_ns
    assert start_ns is not None and end_ns is not None
    assert (killed_ns - end_ns) * 1e-9 <= 1.0
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["final"] is False                    # the provisional one
    assert (killed_ns - start_ns) * 1e-9 - summary["duration_s"] <= 1.0
    last_row = (run_dir / "trace.csv").read_text().splitlines()[-1]
    assert (killed_ns - start_ns) * 1e-9 - float(last_row.split(",")[0]) <= 1.0
    assert "provisional summary" in describe(load_run(run_dir))

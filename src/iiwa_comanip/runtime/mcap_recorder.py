"""Full-rate MCAP record of a run, and the live Foxglove view, written off the loop thread.

The loop thread calls :meth:`McapRecorder.capture` once per cycle with references to what the cycle
read and computed (the arm samples, the drives' feedback, the pose estimate and a new raw pose
measurement, the controller's :class:`~iiwa_comanip.runtime.controller.CycleOutputs`, its fault and
mission). Those objects are fresh every cycle and never changed afterwards, so keeping references is
a snapshot: ``capture`` is one ``deque.append`` of a tuple (O(1), no lock, no copy, never raises).
A full queue drops the cycle and counts it (``dropped``, in the summary): ``queue_s`` (0.75 s) plus the
flush interval (0.25 s) bound how far the file can lag behind the loop, hence what a SIGKILL can lose.

A writer thread (SCHED_OTHER) turns each cycle into messages on the channels below with
`foxglove-sdk <https://docs.foxglove.dev/docs/sdk>`_, whose sinks are an MCAP file and, with
``live=HOST:PORT``, Foxglove's WebSocket server (its threads are Rust threads: a client that
connects, reads slowly or disconnects never touches the loop). The writer handles one cycle at a
time and sleeps in between, so it holds the interpreter lock for about one cycle's encoding at a time.

Modes (``[recorder] mcap``): ``"always"`` writes the whole run to ``run.mcap``; ``"fault"`` keeps the
last ``ring_s`` seconds of cycles in memory and, when a fault latches, writes them and the following
``after_fault_s`` seconds to ``fault-<n>.mcap``; ``"off"`` writes nothing (the live view may still run).

Channels (topic: schema; ``log_time`` = ``epoch_ns`` at the first cycle + the caller's time since it):

======================== =========================== ===================================================
``/arms/<arm>/joints``   JSON ``iiwa_comanip.ArmJoints``   q [rad], tau [Nm] as received (each cycle)
``/forces``              JSON ``iiwa_comanip.Forces``      per arm: TCP wrench (TCP frame) and F_e (base);
                                                           fused F_e [N], T_e [Nm] (eq. 1-6)
``/twist``               JSON ``iiwa_comanip.Twists``      V (eq. 7-10), V_f (eq. 11), V_p (eq. 27), limiter output
``/drives``              JSON ``iiwa_comanip.Drives``      wheel commands and feedback [rad/s], CiA 402 states
``/control``             JSON ``iiwa_comanip.Control``     state, progress, deviation, arrow (eq. 28), LEDs, pose
                                                           source's age / correction / faults, turn cue
``/pose/estimate``       ``foxglove.PoseInFrame``          the pose source's estimate (frame ``map``)
``/pose/measured``       ``foxglove.PoseInFrame``          each new raw external pose (frame ``map``)
``/log``                 ``foxglove.Log``                  state changes (info) and faults (error)
``/tf``                  ``foxglove.FrameTransforms``      map -> base_link and every URDF joint, from
                                                           Pinocchio at ``tf_rate_hz``
``/scene/forces``        ``foxglove.SceneUpdate``          force arrows at the TCPs, the guidance arrow
                                                           (``tf_rate_hz``)
``/scene/path``          ``foxglove.SceneUpdate``          the path and the lane borders (at each Start)
``/robot_description``   JSON ``std_msgs/String``          the URDF (once; every 2 s to live clients)
======================== =========================== ===================================================

The URDF is also an attachment (``robot.urdf``), and the run's facts are MCAP metadata (``run``).
Chunks are finished and flushed every ``flush_interval_s`` (wall time; of the caller's time when an
``epoch_ns`` is given, as the simulator does, so the same cycles give the same bytes): a process killed with
SIGKILL leaves a file whose chunks up to then are readable (no summary section;
:func:`iiwa_comanip.inspect_run.read_mcap` reads such a file).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
import xml.etree.ElementTree as ET
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import foxglove

    from iiwa_comanip.runtime.config import Config

log = logging.getLogger(__name__)

__all__ = ["MCAP_MODES", "McapRecorder", "McapStats", "RobotFrames", "TOPICS", "open_mcap_recorder",
           "parse_live_bind"]

MCAP_MODES = ("off", "fault", "always")
#: every topic a full run writes (``/pose/measured`` only with an external pose source)
TOPICS = ("/arms/{arm}/joints", "/forces", "/twist", "/drives", "/control", "/pose/estimate", "/pose/measured",
          "/log", "/tf", "/scene/forces", "/scene/path", "/robot_description")

# JSON schemas: one type per field and explicit properties (Foxglove's JSON-schema reader takes no type
# lists such as ["number", "null"] and no bare additionalProperties); a missing value is sent as null.
_NUM = {"type": "number"}
_V3 = {"type": "array", "items": _NUM}
_TWIST = {"type": "object", "properties": {"vx": {"type": "number", "description": "[m/s]"},
                                           "vy": {"type": "number", "description": "[m/s]"},
                                           "wz": {"type": "number", "description": "[rad/s]"}}}
_ARM_FORCE = {"type": "object", "properties": {"tcp_force_n": _V3, "tcp_torque_nm": _V3, "F_e_n": _V3}}
_SCHEMAS: dict[str, dict[str, Any]] = {
    "ArmJoints": {"title": "iiwa_comanip.ArmJoints", "type": "object", "properties": {
        "q": {"type": "array", "items": _NUM, "description": "joint positions [rad]"},
        "tau": {"type": "array", "items": _NUM, "description": "measured joint torques [Nm]"}}},
    "Twists": {"title": "iiwa_comanip.Twists", "type": "object", "properties": {
        "V": _TWIST, "V_f": _TWIST, "V_p": _TWIST, "cmd": _TWIST, "speed_m_s": _NUM}},
    "Drives": {"title": "iiwa_comanip.Drives", "type": "object", "properties": {
        "command_rad_s": {"type": "array", "items": _NUM}, "feedback_rad_s": {"type": "array", "items": _NUM},
        "states": {"type": "array", "items": {"type": "string"}}, "enabled": {"type": "boolean"}}},
    "Control": {"title": "iiwa_comanip.Control", "type": "object", "properties": {
        "state": {"type": "string"}, "progress_pct": _NUM, "deviation_m": _NUM, "next_index": {"type": "integer"},
        "lane_half_width_m": _NUM,
        "arrow": {"type": "object", "properties": {"angle_rad": _NUM, "distance_m": _NUM}},
        "leds": {"type": "object", "properties": {k: {"type": "boolean"} for k in ("front", "rear", "left", "right")}},
        "turn_cue": {"type": ["string", "null"],
                     "description": "turn the part (the heading band holds the platform at a bend)"},
        "pose": {"type": "object", "properties": {"x": _NUM, "y": _NUM, "yaw": _NUM}},
        "pose_external_age_s": _NUM, "pose_correction_m": _NUM,
        "pose_faults": {"type": "array", "items": {"type": "string"}},
        "fault": {"type": "object", "properties": {"code": {"type": "string"}, "message": {"type": "string"},
                                                   "t_s": _NUM}}}},
    "String": {"title": "std_msgs/String", "type": "object", "properties": {"data": {"type": "string"}}},
}


def forces_schema(arms: Sequence[str]) -> dict[str, Any]:
    """``iiwa_comanip.Forces`` for these arm names (each arm a property of ``arms``)."""
    return {"title": "iiwa_comanip.Forces", "type": "object", "properties": {
        "arms": {"type": "object", "properties": {a: _ARM_FORCE for a in arms}},
        "F_e_n": _V3, "T_e_nm": _V3, "force_norm_n": _NUM}}


_WHEELS = ("FL", "FR", "RR", "RL")


def parse_live_bind(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT`` or ``PORT`` -> ``(host, port)``; the host defaults to loopback.

    Raises ``ValueError`` for anything else (port outside 0..65535)."""
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host, port_text = "", text
    host = host.strip("[]") or "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"{text!r}: expected HOST:PORT, :PORT or PORT") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"{text!r}: port outside 0..65535")
    return host, port


def _finite(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _l3(v: Sequence[float]) -> list[float | None]:
    return [_finite(float(v[0])), _finite(float(v[1])), _finite(float(v[2]))]


def _twist(v: Sequence[float]) -> dict[str, float | None]:
    return {"vx": _finite(float(v[0])), "vy": _finite(float(v[1])), "wz": _finite(float(v[2]))}


def _yaw_quat(yaw: float) -> tuple[float, float]:
    return math.sin(0.5 * yaw), math.cos(0.5 * yaw)


# ---------------------------------------------------------------------------------------------- frames
class RobotFrames:
    """Transforms of every URDF joint (parent link -> child link) from Pinocchio forward kinematics.

    Built from the URDF file (the full model: platform and both arms); ``arm_joints`` maps each arm
    to its joint names in the order of the arm samples' ``q``. :meth:`transforms` takes the latest
    ``q`` per arm and returns ``(parent, child, (x, y, z), (qx, qy, qz, qw))`` per joint. Not
    thread-safe: one owner (the recorder's writer thread).
    """

    def __init__(self, urdf: Path, arm_joints: Mapping[str, Sequence[str]]) -> None:
        import pinocchio as pin

        self._pin = pin
        self.model = pin.buildModelFromUrdf(str(urdf))
        self.data = self.model.createData()
        self.root = ""
        self.pairs: list[tuple[str, str]] = []
        tree = ET.parse(str(urdf)).getroot()
        children: set[str] = set()
        for j in tree.iter("joint"):
            p_el, c_el = j.find("parent"), j.find("child")
            if p_el is not None and c_el is not None:
                self.pairs.append((p_el.get("link", ""), c_el.get("link", "")))
                children.add(c_el.get("link", ""))
        roots = [link.get("name", "") for link in tree.iter("link") if link.get("name") not in children]
        self.root = roots[0] if roots else "base_link"
        self._fid: dict[str, int] = {}
        for parent, child in self.pairs:
            for name in (parent, child):
                if name not in self._fid and self.model.existFrame(name):
                    self._fid[name] = self.model.getFrameId(name)
        self.pairs = [(p, c) for p, c in self.pairs if p in self._fid and c in self._fid]
        self._q = pin.neutral(self.model)
        self._idx: dict[str, list[int]] = {}
        for arm, names in arm_joints.items():
            idx = []
            for n in names:
                jid = self.model.getJointId(n) if self.model.existJointName(n) else len(self.model.joints)
                idx.append(self.model.joints[jid].idx_q if jid < len(self.model.joints) else -1)
            self._idx[arm] = idx
        self.urdf_text = Path(urdf).read_text(encoding="utf-8")

    def transforms(self, q_by_arm: Mapping[str, np.ndarray | None]) -> list[tuple[str, str, tuple[float, float, float],
                                                                                  tuple[float, float, float, float]]]:
        pin = self._pin
        q = self._q
        for arm, qa in q_by_arm.items():
            if qa is None:
                continue
            for i, k in enumerate(self._idx.get(arm, ())):
                if k >= 0 and i < len(qa):
                    q[k] = qa[i]
        pin.framesForwardKinematics(self.model, self.data, q)
        omf = self.data.oMf
        out = []
        for parent, child in self.pairs:
            rel = omf[self._fid[parent]].actInv(omf[self._fid[child]])
            quat = pin.Quaternion(rel.rotation)
            t = rel.translation
            out.append((parent, child, (float(t[0]), float(t[1]), float(t[2])),
                        (float(quat.x), float(quat.y), float(quat.z), float(quat.w))))
        return out

    def position(self, frame: str) -> tuple[float, float, float] | None:
        """Position of ``frame`` in the root frame after the last :meth:`transforms` [m]."""
        if not self.model.existFrame(frame):
            return None
        t = self.data.oMf[self.model.getFrameId(frame)].translation
        return float(t[0]), float(t[1]), float(t[2])


# ---------------------------------------------------------------------------------------------- stats
@dataclass
class McapStats:
    """What the recorder reports into ``summary.json`` (key ``mcap``)."""

    mode: str
    files: list[str] = field(default_factory=list)
    cycles_captured: int = 0
    cycles_written: int = 0
    dropped: int = 0
    messages: dict[str, int] = field(default_factory=dict)
    write_errors: int = 0
    error: str | None = None
    live: str | None = None
    #: log time of the run's first cycle [ns since the epoch] (every message's log time counts from it)
    start_ns: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {"mode": self.mode, "start_ns": self.start_ns, "files": list(self.files),
                "cycles_captured": self.cycles_captured, "cycles_written": self.cycles_written,
                "dropped": self.dropped, "messages": dict(self.messages),
                "write_errors": self.write_errors, "error": self.error, "live": self.live}


# ---------------------------------------------------------------------------------------------- channels
class _Channels:
    """The channel set of one foxglove context (one file, or the live server)."""

    def __init__(self, fg: Any, context: foxglove.Context, arms: Sequence[str], counts: dict[str, int]) -> None:
        from foxglove import Channel
        from foxglove.channels import FrameTransformsChannel, LogChannel, PoseInFrameChannel, SceneUpdateChannel

        self.fg = fg
        self.counts = counts
        self.context = context          # the channels close when their context is garbage-collected
        self.arm_joints = {a: Channel(f"/arms/{a}/joints", schema=_SCHEMAS["ArmJoints"], context=context)
                           for a in arms}
        self.forces = Channel("/forces", schema=forces_schema(arms), context=context)
        self.twist = Channel("/twist", schema=_SCHEMAS["Twists"], context=context)
        self.drives = Channel("/drives", schema=_SCHEMAS["Drives"], context=context)
        self.control = Channel("/control", schema=_SCHEMAS["Control"], context=context)
        self.robot_description = Channel("/robot_description", schema=_SCHEMAS["String"], context=context)
        self.pose = PoseInFrameChannel("/pose/estimate", context=context)
        self.measured = PoseInFrameChannel("/pose/measured", context=context)
        self.log = LogChannel("/log", context=context)
        self.tf = FrameTransformsChannel("/tf", context=context)
        self.scene_forces = SceneUpdateChannel("/scene/forces", context=context)
        self.scene_path = SceneUpdateChannel("/scene/path", context=context)
        self.state: str | None = None
        self.fault: object | None = None
        self.mission: object | None = None
        self.next_static_s = -math.inf

    def json(self, ch: Any, obj: dict[str, Any], ns: int) -> None:
        ch.log(json.dumps(obj, separators=(",", ":")).encode(), log_time=ns)
        topic = ch.topic()
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def msg(self, ch: Any, m: Any, ns: int) -> None:
        ch.log(m, log_time=ns)
        topic = ch.topic()
        self.counts[topic] = self.counts.get(topic, 0) + 1


# ---------------------------------------------------------------------------------------------- recorder
class McapRecorder:
    """See the module docstring.

    ``run_dir``: where ``run.mcap`` / ``fault-<n>.mcap`` go (created); ``mode``: one of :data:`MCAP_MODES`;
    ``arms``: arm names in sample order; ``rate_hz``: the loop rate (sizes the queue and the ring);
    ``frames``: a :class:`RobotFrames` for ``/tf`` and the TCP arrows (None: map -> base_link only);
    ``tcp_frames``: arm -> TCP frame name; ``live``: ``(host, port)`` of the WebSocket server or None;
    ``queue_s`` / ``ring_s`` / ``after_fault_s`` / ``tf_rate_hz`` / ``flush_interval_s`` [s, Hz];
    ``backpressure``: ``capture`` waits for room instead of dropping (lock-step simulation only, never
    in a real-time loop); ``metadata``: strings written as the MCAP metadata record ``run``.

    Everything slow (model, files, server) happens here, before the loop starts; :meth:`close` (not
    from the loop thread) stops the writer, which writes what is queued, and returns the stats.
    """

    def __init__(self, run_dir: str | Path, mode: str, arms: Sequence[str], rate_hz: float, *,
                 frames: RobotFrames | None = None, tcp_frames: Mapping[str, str] | None = None,
                 live: tuple[str, int] | None = None, queue_s: float = 0.75, ring_s: float = 10.0,
                 after_fault_s: float = 5.0, tf_rate_hz: float = 20.0, flush_interval_s: float = 0.25,
                 backpressure: bool = False, metadata: Mapping[str, str] | None = None,
                 epoch_ns: int | None = None) -> None:
        import foxglove

        if mode not in MCAP_MODES:
            raise ValueError(f"mcap mode {mode!r}: one of {', '.join(MCAP_MODES)}")
        self.fg = foxglove
        self.run_dir = Path(run_dir)
        self.mode = mode
        self.arms = tuple(arms)
        self.rate_hz = float(rate_hz)
        self.frames = frames
        self.tcp_frames = dict(tcp_frames or {})
        self.queue_size = max(16, int(queue_s * rate_hz))
        self.ring_s = float(ring_s)
        self.after_fault_s = float(after_fault_s)
        self.tf_period_s = 1.0 / tf_rate_hz if tf_rate_hz > 0 else math.inf
        self.flush_interval_s = float(flush_interval_s)
        self.backpressure = backpressure
        self.metadata = dict(metadata or {})
        # log_time's origin: the wall clock at the first captured cycle (set by capture; until then the
        # construction's, which comes seconds before the loop's first cycle when the drives start)
        self.epoch_ns = time.time_ns() if epoch_ns is None else int(epoch_ns)
        self._epoch_at_first_cycle = epoch_ns is None
        self._wall_epoch = epoch_ns is None     # attachments stamped now (wall) or at the given epoch
        self.stats = McapStats(mode=mode, start_ns=self.epoch_ns)
        self._queue: deque[tuple[Any, ...]] = deque()
        self._ring: deque[tuple[Any, ...]] = deque()     # the cycles of the last ring_s (caller's time)
        self._t0: float | None = None
        self._closed = False
        self._stop = threading.Event()
        self._busy = False                  # the writer is handling a cycle it took off the queue
        self.paused = False                 #: the writer leaves the queue alone while True (the bench)
        self._writer: Any = None           # foxglove MCAPWriter of the open file
        self._file_ch: _Channels | None = None
        self._file_until_s = math.inf       # fault mode: stop writing the file after this time
        self._faults_written = 0
        self._last_flush = time.monotonic()
        self._t_rel = 0.0                   # caller's time of the last cycle handled [s] (writer thread)
        self._last_flush_rel = 0.0
        self._next_tf_s = -math.inf
        self._last_fault: object | None = None
        self._live_server: Any = None
        self._live_ch: _Channels | None = None
        self.live_port: int | None = None
        if mode == "always":
            self._open_file("run.mcap")
        if live is not None:
            ctx = foxglove.Context()                  # kept alive by self._live_ch.context
            self._live_server = foxglove.start_server(name="iiwa-comanip", host=live[0], port=live[1], context=ctx)
            self.live_port = int(self._live_server.port)
            self._live_ch = _Channels(foxglove, ctx, self.arms, {})
            self.stats.live = f"ws://{live[0]}:{self.live_port}"
            log.info("live Foxglove view: ws://%s:%d (open it in Foxglove with docs/foxglove-layout.json)",
                     live[0], self.live_port)
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    # -- loop side ---------------------------------------------------------------------------------------
    def capture(self, t_s: float, samples: Mapping[str, Any], feedback: Any, estimate: Any, measurement: Any,
                out: Any, fault: Any, mission: Any) -> None:
        """Queue this cycle (references only; see the module docstring). O(1), never blocks, never raises
        (with ``backpressure`` it waits for room: lock-step simulation only)."""
        if self._closed:
            return
        if self._epoch_at_first_cycle:
            self._epoch_at_first_cycle = False
            self.epoch_ns = self.stats.start_ns = time.time_ns()
        q = self._queue
        if len(q) >= self.queue_size:
            if not self.backpressure:
                self.stats.dropped += 1
                return
            while len(q) >= self.queue_size and self._thread.is_alive():
                time.sleep(0.0005)
        q.append((t_s, samples, feedback, estimate, measurement, out, fault, mission))
        self.stats.cycles_captured += 1

    # -- writer thread -----------------------------------------------------------------------------------
    def wait_idle(self, timeout_s: float = 10.0) -> bool:
        """Wait until the writer has handled every queued cycle (tests, the bench; polls: the loop side
        takes no lock). Resumes a paused writer."""
        self.paused = False
        end = time.monotonic() + timeout_s
        while self._queue or self._busy:
            if time.monotonic() > end or not self._thread.is_alive():
                return False
            time.sleep(0.002)
        return True

    @property
    def ok(self) -> bool:
        return self.stats.error is None

    def _open_file(self, name: str) -> None:
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            path = self.run_dir / name
            ctx = self.fg.Context()
            opts = MCAPWriteOptions(compression=MCAPCompression.Lz4, chunk_size=512 * 1024, compression_threads=0)
            self._writer = self.fg.open_mcap(str(path), allow_overwrite=True, context=ctx, writer_options=opts)
            self._file_ch = _Channels(self.fg, ctx, self.arms, self.stats.messages)
            self.stats.files.append(name)
            now = time.time_ns() if self._wall_epoch else self.epoch_ns
            if self.frames is not None:
                self._writer.attach(log_time=now, create_time=now, name="robot.urdf", media_type="application/xml",
                                    data=self.frames.urdf_text.encode())
            meta = dict(self.metadata, mcap_mode=self.mode, rate_hz=f"{self.rate_hz:g}", arms=",".join(self.arms))
            self._writer.write_metadata("run", meta)
        except (OSError, RuntimeError, ValueError) as exc:   # foxglove raises its own errors as RuntimeError
            self._fail(f"opening {self.run_dir / name}", exc)

    def _close_file(self) -> None:
        w, self._writer, self._file_ch = self._writer, None, None
        if w is not None:
            try:
                w.close()
            except (OSError, RuntimeError) as exc:
                self._fail("closing the MCAP file", exc)

    def _fail(self, what: str, exc: BaseException) -> None:
        self.stats.write_errors += 1
        if self.stats.error is None:
            self.stats.error = f"{what} failed: {exc}"
            log.error("recorder: %s failed: %s (the run continues without its MCAP record)", what, exc)
        w, self._writer, self._file_ch = self._writer, None, None
        if w is not None:
            try:
                w.close()
            except (OSError, RuntimeError):
                pass

    def _run(self) -> None:
        from iiwa_comanip.runtime.rt import demote_current_thread

        demote_current_thread()
        q = self._queue
        while True:
            n = len(q) if not (self.paused and not self._stop.is_set()) else 0
            if n == 0:
                if self._stop.is_set() and not q:
                    break
                self._maybe_flush()
                self._stop.wait(0.005)
                continue
            # one cycle per hold of the interpreter lock, then a real sleep: a loop thread waiting for the
            # lock gets it within one cycle's encoding (~0.1 ms); a backlog (a starved writer on a loaded
            # machine) is drained a few cycles per hold
            for _ in range(1 if n < 20 else min(8, n // 20)):
                self._busy = True
                try:
                    self._handle(q.popleft())
                except (OSError, RuntimeError) as exc:
                    self._fail("writing the MCAP file", exc)
                except Exception:  # noqa: BLE001 - a bad cycle must not end the record
                    self.stats.write_errors += 1
                    log.exception("recorder: could not record a cycle")
                finally:
                    self._busy = False
                self._maybe_flush()
            time.sleep(0.0002)
        self._close_file()

    def _maybe_flush(self) -> None:
        """Flush every ``flush_interval_s`` of wall time, or of the caller's time (after a cycle) when the
        epoch was given (module docstring)."""
        if self._wall_epoch:
            now = time.monotonic()
            due = now - self._last_flush >= self.flush_interval_s
        else:
            now = self._t_rel
            due = now - self._last_flush_rel >= self.flush_interval_s
        if due:
            if self._wall_epoch:
                self._last_flush = now
            else:
                self._last_flush_rel = now
            if self._writer is not None:
                try:
                    self._writer.flush()
                except (OSError, RuntimeError) as exc:
                    self._fail("flushing the MCAP file", exc)

    def _handle(self, rec: tuple[Any, ...]) -> None:
        t_s = rec[0]
        if self._t0 is None:
            self._t0 = t_s
        t_rel = t_s - self._t0
        self._t_rel = t_rel
        if self.mode == "fault":
            fault = rec[6]
            if self._writer is None and fault is not None and fault is not self._last_fault:
                self._faults_written += 1
                code = getattr(getattr(fault, "code", None), "value", "fault")
                self._open_file(f"fault-{self._faults_written}-{code}.mcap")
                self._file_until_s = t_rel + self.after_fault_s
                ring = self._ring               # the last ring_s before this cycle (a stalled loop: fewer)
                while ring and ring[0][0] < t_s - self.ring_s - 1e-9:
                    ring.popleft()
                if self._file_ch is not None:
                    for old in ring:
                        self._encode(old, old[0] - self._t0, self._file_ch, tf_due=True)
                self._ring.clear()
            self._last_fault = fault
            if self._writer is not None and t_rel > self._file_until_s:
                self._close_file()
            if self._writer is None:
                ring = self._ring
                ring.append(rec)
                while ring and ring[0][0] < t_s - self.ring_s - 1e-9:
                    ring.popleft()
        tf_due = t_rel >= self._next_tf_s - 1e-9
        if tf_due:                      # on the grid k / tf_rate_hz from the first cycle (no drift)
            self._next_tf_s = (math.floor(t_rel / self.tf_period_s + 1e-9) + 1) * self.tf_period_s
        if self._file_ch is not None:
            self._encode(rec, t_rel, self._file_ch, tf_due)
            self.stats.cycles_written += 1
        live = self._live_ch
        if live is not None and live.pose.has_sinks():
            self._encode(rec, t_rel, live, tf_due, repeat_static=True)

    def _encode(self, rec: tuple[Any, ...], t_rel: float, ch: _Channels, tf_due: bool,
                repeat_static: bool = False) -> None:
        from foxglove.messages import (
            FrameTransform, FrameTransforms, Log, LogLevel, Pose, PoseInFrame, Quaternion, Timestamp, Vector3)

        t_s, samples, fb, est, meas, out, fault, mission = rec
        ns = self.epoch_ns + int(round(t_rel * 1e9))
        stamp = Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)
        # once per file (and at each new mission) / every 2 s live: the robot description and the path scene
        if t_rel >= ch.next_static_s or ch.mission is not mission:
            if self.frames is not None:
                ch.json(ch.robot_description, {"data": self.frames.urdf_text}, ns)
            self._scene_path(ch, mission, ns, stamp)
            ch.mission = mission
            ch.next_static_s = t_rel + 2.0 if repeat_static else math.inf
        for arm in self.arms:
            s = samples.get(arm)
            if s is not None:
                ch.json(ch.arm_joints[arm], {"q": s.q.tolist(), "tau": s.tau.tolist()}, ns)
        arms_f: dict[str, Any] = {}
        for arm in self.arms:
            w = out.tcp_wrenches.get(arm) if hasattr(out, "tcp_wrenches") else None
            f = out.forces_n.get(arm)
            arms_f[arm] = {"tcp_force_n": _l3(w[:3]) if w is not None else None,
                           "tcp_torque_nm": _l3(w[3:6]) if w is not None else None,
                           "F_e_n": _l3(f) if f is not None else None}
        F = getattr(out, "F_e", (0.0, 0.0, 0.0))
        T = getattr(out, "T_e", (0.0, 0.0, 0.0))
        ch.json(ch.forces, {"arms": arms_f, "F_e_n": _l3(F), "T_e_nm": _l3(T),
                            "force_norm_n": _finite(math.hypot(F[0], F[1], F[2]))}, ns)
        cmd = out.twist_cmd
        ch.json(ch.twist, {"V": _twist(out.V), "V_f": _twist(out.V_f), "V_p": _twist(out.V_p), "cmd": _twist(cmd),
                           "speed_m_s": _finite(math.hypot(cmd[0], cmd[1]))}, ns)
        ch.json(ch.drives, {"command_rad_s": [float(v) for v in out.wheel_rad_s],
                            "feedback_rad_s": [float(v) for v in fb.wheel_rad_s] if fb is not None else None,
                            "states": [getattr(s, "name", str(s)) for s in fb.states] if fb is not None else None,
                            "enabled": bool(fb.enabled) if fb is not None else None}, ns)
        arrow = out.arrow
        leds = out.leds
        ch.json(ch.control, {
            "state": out.state.value, "progress_pct": 100.0 * out.progress, "deviation_m": out.deviation_m,
            "next_index": out.next_index,
            "lane_half_width_m": getattr(mission, "lane_half_width_m", None),
            "arrow": {"angle_rad": arrow.angle_rad, "distance_m": arrow.distance_m} if arrow is not None else None,
            "leds": {"front": bool(leds.front), "rear": bool(leds.rear), "left": bool(leds.left),
                     "right": bool(leds.right)},
            "turn_cue": getattr(out, "turn_cue", None),
            "pose": {"x": _finite(est.x), "y": _finite(est.y), "yaw": _finite(est.yaw)},
            "pose_external_age_s": _finite(est.external_age_s), "pose_correction_m": est.correction_m,
            "pose_faults": list(est.faults),
            "fault": fault.as_dict() if fault is not None else None}, ns)
        x, y, yaw = est.x, est.y, est.yaw
        pose_ok = math.isfinite(x) and math.isfinite(y) and math.isfinite(yaw)
        if pose_ok:
            qz, qw = _yaw_quat(yaw)
            ch.msg(ch.pose, PoseInFrame(timestamp=stamp, frame_id="map", pose=Pose(
                position=Vector3(x=x, y=y, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=qz, w=qw))), ns)
        if meas is not None:
            mz, mw = _yaw_quat(meas.yaw)
            ch.msg(ch.measured, PoseInFrame(timestamp=stamp, frame_id="map", pose=Pose(
                position=Vector3(x=meas.x, y=meas.y, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=mz, w=mw))), ns)
        # state changes and faults
        state = out.state.value
        if fault is not None and fault is not ch.fault:
            ch.msg(ch.log, Log(timestamp=stamp, level=LogLevel.Error, name="iiwa_comanip.supervisor",
                               message=f"fault {fault.code.value}: {fault.message}"), ns)
        if state != ch.state:
            text = f"state {state}" if ch.state is None else f"state {ch.state} -> {state}"
            ch.msg(ch.log, Log(timestamp=stamp, level=LogLevel.Info, name="iiwa_comanip.controller", message=text), ns)
        ch.state, ch.fault = state, fault
        if tf_due:
            root = self.frames.root if self.frames is not None else "base_link"
            tfs = []
            if pose_ok:
                qz, qw = _yaw_quat(yaw)
                tfs.append(FrameTransform(timestamp=stamp, parent_frame_id="map", child_frame_id=root,
                                          translation=Vector3(x=x, y=y, z=0.0),
                                          rotation=Quaternion(x=0.0, y=0.0, z=qz, w=qw)))
            if self.frames is not None:
                qs = {a: (samples[a].q if samples.get(a) is not None else None) for a in self.arms}
                for parent, child, t, r in self.frames.transforms(qs):
                    tfs.append(FrameTransform(timestamp=stamp, parent_frame_id=parent, child_frame_id=child,
                                              translation=Vector3(x=t[0], y=t[1], z=t[2]),
                                              rotation=Quaternion(x=r[0], y=r[1], z=r[2], w=r[3])))
            ch.msg(ch.tf, FrameTransforms(transforms=tfs), ns)
            self._scene_forces(ch, out, root, ns, stamp)

    def _scene_forces(self, ch: _Channels, out: Any, root: str, ns: int, stamp: Any) -> None:
        """Arrows: the tool-compensated push in the floor plane at each TCP (1 cm per N, at most 1 m) and the
        guidance arrow (eq. 28) at the platform centre."""
        from foxglove.messages import ArrowPrimitive, Color, Pose, Quaternion, SceneEntity, SceneUpdate, Vector3

        entities = []
        for arm in self.arms:
            f = out.forces_n.get(arm)
            p = self.frames.position(self.tcp_frames.get(arm, "")) if self.frames is not None else None
            if f is None or p is None or not all(math.isfinite(v) for v in f):
                continue
            norm = math.hypot(f[0], f[1])           # the push in the floor plane (f_z carries the part's weight)
            length = min(1.0, 0.01 * norm)
            if length < 1e-3:
                continue
            qv = _quat_from_x((f[0], f[1], 0.0))
            entities.append(SceneEntity(timestamp=stamp, frame_id=root, id=f"force_{arm}", arrows=[ArrowPrimitive(
                pose=Pose(position=Vector3(x=p[0], y=p[1], z=p[2]), orientation=Quaternion(
                    x=qv[0], y=qv[1], z=qv[2], w=qv[3])),
                shaft_length=0.8 * length, shaft_diameter=0.02, head_length=0.2 * length + 0.02,
                head_diameter=0.05, color=Color(r=1.0, g=0.3, b=0.1, a=1.0))]))
        arrow = out.arrow
        if arrow is not None and math.isfinite(arrow.angle_rad):
            qz, qw = _yaw_quat(arrow.angle_rad)
            entities.append(SceneEntity(timestamp=stamp, frame_id=root, id="guidance", arrows=[ArrowPrimitive(
                pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.05), orientation=Quaternion(x=0.0, y=0.0, z=qz, w=qw)),
                shaft_length=0.6, shaft_diameter=0.05, head_length=0.25, head_diameter=0.15,
                color=Color(r=1.0, g=0.85, b=0.0, a=1.0))]))
        ch.msg(ch.scene_forces, SceneUpdate(entities=entities), ns)

    def _scene_path(self, ch: _Channels, mission: Any, ns: int, stamp: Any) -> None:
        """The mission's path (white) and its lane borders at ``lane_half_width_m`` (blue), frame ``map``."""
        from foxglove.messages import Color, LinePrimitive, LinePrimitiveLineType, Point3, SceneEntity, SceneUpdate

        if mission is None:
            ch.msg(ch.scene_path, SceneUpdate(entities=[]), ns)
            return
        poses = np.asarray(mission.path.poses, dtype=float)
        d = float(mission.lane_half_width_m)
        path_pts = [Point3(x=float(p[0]), y=float(p[1]), z=0.01) for p in poses]
        border = _lane_border(poses[:, :2], d)
        lines = [LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.03, points=path_pts,
                               color=Color(r=1.0, g=1.0, b=1.0, a=1.0))]
        lines += [LinePrimitive(type=LinePrimitiveLineType.LineList, thickness=0.02,
                                points=[Point3(x=a, y=b, z=0.01) for a, b in border],
                                color=Color(r=0.2, g=0.6, b=1.0, a=1.0))]
        ch.msg(ch.scene_path, SceneUpdate(entities=[SceneEntity(
            timestamp=stamp, frame_id="map", id="path", lines=lines)]), ns)

    # -- end of run --------------------------------------------------------------------------------------
    def close(self, timeout_s: float = 10.0) -> McapStats:
        """Stop the writer after it has written the queued cycles (at most ``timeout_s``), close the file
        and the live server; returns the stats. Not for the loop thread."""
        if not self._closed:
            self._closed = True
            self._stop.set()
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                self.stats.error = self.stats.error or f"the MCAP writer did not finish within {timeout_s:g} s"
                log.error("recorder: %s", self.stats.error)
            if self._live_server is not None:
                try:
                    self._live_server.stop()
                except RuntimeError as exc:
                    log.warning("live Foxglove view: stopping the server: %s", exc)
        return self.stats


def _quat_from_x(v: Sequence[float]) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) rotating the x axis onto ``v``."""
    n = math.hypot(v[0], v[1], v[2])
    if n < 1e-12:
        return 0.0, 0.0, 0.0, 1.0
    ux, uy, uz = v[0] / n, v[1] / n, v[2] / n
    # rotation axis x × u = (0, -uz, uy), angle acos(ux)
    w = 1.0 + ux
    if w < 1e-9:
        return 0.0, 0.0, 1.0, 0.0       # u = -x: half turn about z
    qx, qy, qz = 0.0, -uz, uy
    s = math.sqrt(w * w + qy * qy + qz * qz)
    return qx / s, qy / s, qz / s, w / s


def _lane_border(xy: np.ndarray, d: float, arc_step_rad: float = math.radians(15)) -> list[tuple[float, float]]:
    """Segment pairs (LineList) outlining the lane (the union of capsules of half-width ``d`` around the
    path's segments): both offset lines of every segment, the arc of radius ``d`` on the outer side of
    every turn (from one segment's normal to the next one's) and a circle around each end. On the inner
    side of a turn the offset lines cross and run on inside the lane by ``d tan(turn / 2)``."""
    pts: list[tuple[float, float]] = []

    def arc(x: float, y: float, a0: float, sweep: float) -> None:
        n = max(1, math.ceil(abs(sweep) / arc_step_rad))
        for i in range(n):
            b0, b1 = a0 + sweep * i / n, a0 + sweep * (i + 1) / n
            pts.extend([(x + d * math.cos(b0), y + d * math.sin(b0)), (x + d * math.cos(b1), y + d * math.sin(b1))])

    heading_in: float | None = None
    for k in range(len(xy) - 1):
        (x0, y0), (x1, y1) = xy[k], xy[k + 1]
        L = math.hypot(x1 - x0, y1 - y0)
        if L < 1e-9:
            continue
        h = math.atan2(y1 - y0, x1 - x0)
        if heading_in is not None:                 # the turn at (x0, y0): its outer side is an arc
            turn = math.remainder(h - heading_in, 2 * math.pi)
            if abs(turn) > 1e-9:
                arc(float(x0), float(y0), heading_in - math.copysign(math.pi / 2, turn), turn)
        heading_in = h
        nx, ny = -(y1 - y0) / L * d, (x1 - x0) / L * d
        pts += [(x0 + nx, y0 + ny), (x1 + nx, y1 + ny), (x0 - nx, y0 - ny), (x1 - nx, y1 - ny)]
    for x, y in (xy[0], xy[-1]):
        arc(float(x), float(y), 0.0, 2 * math.pi)
    return [(float(a), float(b)) for a, b in pts]


def open_mcap_recorder(config: Config, run_dir: str | Path, arms: Sequence[str], *, mode: str | None = None,
                       live: tuple[str, int] | None = None, backpressure: bool = False,
                       metadata: Mapping[str, str] | None = None, epoch_ns: int | None = None) -> McapRecorder:
    """A :class:`McapRecorder` as ``[recorder]`` says (``mode`` overrides ``recorder.mcap``), with the robot's
    frames from its URDF (the shipped one unless ``robot.urdf`` names another); ``epoch_ns``: see
    :class:`McapRecorder` (the simulator's fixed epoch makes its record reproducible)."""
    from iiwa_comanip import __version__, resources

    rec = config.recorder
    urdf = config.robot.urdf or resources.urdf_path()
    frames = RobotFrames(urdf, {a: tuple(config.robot.arms[a].joints) for a in arms if a in config.robot.arms})
    tcp = {a: config.robot.arms[a].tcp_frame for a in arms if a in config.robot.arms}
    meta = {"iiwa_comanip_version": __version__, "config": str(config.file), "urdf": str(urdf),
            "loop_rate_hz": f"{config.loop.rate_hz:g}"}
    meta.update(metadata or {})
    return McapRecorder(run_dir, mode or rec.mcap, arms, config.loop.rate_hz, frames=frames, tcp_frames=tcp,
                        live=live, queue_s=rec.mcap_queue_s, ring_s=rec.mcap_ring_s,
                        after_fault_s=rec.mcap_after_fault_s, tf_rate_hz=rec.mcap_tf_rate_hz,
                        flush_interval_s=rec.flush_interval_s, backpressure=backpressure, metadata=meta,
                        epoch_ns=epoch_ns)

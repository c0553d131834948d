"""Reading a run directory back: ``summary.json``, ``trace.csv``, the MCAP records; CSV-only runs to MCAP.

Used by ``iiwa-comanip inspect RUN_DIR`` (:mod:`iiwa_comanip.commands.inspect`) and by the tests.
MCAP files are read with the ``mcap`` reader, record by record without the summary section, so a
file whose writer was killed (no footer, a cut last chunk) gives every message of its complete
chunks; JSON channels are decoded with :mod:`json`, ``foxglove.*`` protobuf channels with
``mcap-protobuf-support`` from the schema stored in the file.
"""

from __future__ import annotations

import csv
import json
import math
import struct
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from iiwa_comanip.errors import not_utf8_detail

__all__ = ["McapMessage", "McapRead", "RunInfo", "csv_to_mcap", "describe", "load_run", "read_mcap"]


@dataclass(frozen=True, slots=True)
class McapMessage:
    """One message: ``log_time_ns`` [ns since the epoch], the decoded object (dict for JSON, protobuf
    message otherwise)."""

    topic: str
    log_time_ns: int
    schema: str
    data: Any


@dataclass
class McapRead:
    """What :func:`read_mcap` found: messages by topic, the metadata and attachment names, and whether
    the file was complete (``complete`` False: no summary section / cut short, e.g. after SIGKILL)."""

    path: Path
    messages: dict[str, list[McapMessage]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[str] = field(default_factory=list)
    complete: bool = True
    error: str | None = None

    def topic(self, name: str) -> list[McapMessage]:
        return self.messages.get(name, [])

    @property
    def start_ns(self) -> int | None:
        times = [m[0].log_time_ns for m in self.messages.values() if m]
        return min(times) if times else None

    @property
    def end_ns(self) -> int | None:
        times = [m[-1].log_time_ns for m in self.messages.values() if m]
        return max(times) if times else None

    def rate_hz(self, name: str) -> float:
        """Mean message rate of a topic over its own first-to-last span [Hz] (0 with < 2 messages)."""
        msgs = self.topic(name)
        if len(msgs) < 2:
            return 0.0
        span = (msgs[-1].log_time_ns - msgs[0].log_time_ns) * 1e-9
        return (len(msgs) - 1) / span if span > 0 else math.inf


def read_mcap(path: str | Path, topics: set[str] | None = None) -> McapRead:
    """Every message of ``path`` (only ``topics`` if given), decoded, in one pass over the records; never
    raises for a file cut short (``complete`` False and ``error`` say so)."""
    from mcap.exceptions import McapError
    from mcap.records import Attachment, Channel, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap_protobuf.decoder import DecoderFactory

    p = Path(path)
    out = McapRead(p, complete=False)
    factory = DecoderFactory()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    decoders: dict[int, Any] = {}
    try:
        with p.open("rb") as f:
            for rec in StreamReader(f, validate_crcs=False).records:
                if isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None or (topics is not None and ch.topic not in topics):
                        continue
                    if ch.id not in decoders:
                        sch = schemas.get(ch.schema_id)
                        decoders[ch.id] = (json.loads if ch.message_encoding == "json"
                                           else factory.decoder_for(ch.message_encoding, sch))
                    dec = decoders[ch.id]
                    sch = schemas.get(ch.schema_id)
                    out.messages.setdefault(ch.topic, []).append(McapMessage(
                        ch.topic, rec.log_time, sch.name if sch else "", dec(rec.data) if dec else rec.data))
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Metadata):
                    out.metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Attachment):
                    out.attachments.append(rec.name)
                elif isinstance(rec, Footer):
                    out.complete = True
    except (McapError, EOFError, ValueError, OSError, struct.error) as exc:   # a cut file ends mid-record
        out.error = f"{type(exc).__name__}: {exc}"
    if not out.complete and out.error is None:
        out.error = "no footer"
    for msgs in out.messages.values():
        msgs.sort(key=lambda m: m.log_time_ns)
    return out


# ---------------------------------------------------------------------------------------------- runs
@dataclass
class RunInfo:
    """A run directory as found on disk."""

    run_dir: Path
    summary: dict[str, Any] | None
    trace: list[dict[str, str]]
    mcaps: list[Path]
    summary_error: str | None = None
    trace_error: str | None = None      #: why trace.csv could not be read (None: read, or absent)


def load_run(run_dir: str | Path) -> RunInfo:
    """``summary.json`` (None if missing/unreadable, with the reason), ``trace.csv`` rows, the ``*.mcap`` files."""
    d = Path(run_dir)
    summary = None
    err = None
    try:
        summary = json.loads((d / "summary.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        err = "no summary.json"
    except (OSError, ValueError) as exc:
        err = f"summary.json unreadable: {exc}"
    rows: list[dict[str, str]] = []
    trace_err = None
    try:
        with (d / "trace.csv").open(newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except FileNotFoundError:
        pass
    except UnicodeDecodeError as exc:
        trace_err = f"not UTF-8 text: {not_utf8_detail(exc)}"
    except (OSError, csv.Error) as exc:
        trace_err = str(exc)
    return RunInfo(d, summary, rows, sorted(d.glob("*.mcap")), err, trace_err)


def _f(v: Any, fmt: str = ".3f") -> str:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return "-"
    return format(x, fmt) if math.isfinite(x) else "-"


def _at(msgs: list[McapMessage], t_ns: int) -> McapMessage | None:
    """The last message at or before ``t_ns`` (binary search)."""
    lo, hi = 0, len(msgs)
    while lo < hi:
        mid = (lo + hi) // 2
        if msgs[mid].log_time_ns <= t_ns:
            lo = mid + 1
        else:
            hi = mid
    return msgs[lo - 1] if lo else None


def _fault_window(m: McapRead, fault_ns: int, before_s: float, step_s: float) -> list[str]:
    """A table of the ``before_s`` seconds before a fault, every ``step_s``: state, speed, forces, deviation,
    wheels."""
    ctl, tw, fo, dr = m.topic("/control"), m.topic("/twist"), m.topic("/forces"), m.topic("/drives")
    lines = ["      t [s]  state            speed [m/s]  push L/R [N]   dev [m]  wheel cmd/fb max [rad/s]  drives"]
    n = int(round(before_s / step_s))
    start = m.start_ns or fault_ns
    for k in range(n, -1, -1):
        t = fault_ns - int(k * step_s * 1e9)
        if t < start:
            continue
        c, w, f, d = _at(ctl, t), _at(tw, t), _at(fo, t), _at(dr, t)
        state = c.data.get("state", "-") if c else "-"
        dev = c.data.get("deviation_m") if c else None
        speed = w.data.get("speed_m_s") if w else None
        pushes = []
        if f:
            for arm in sorted(f.data.get("arms", {})):
                fe = f.data["arms"][arm].get("F_e_n") or [math.nan, math.nan]
                pushes.append(_f(math.hypot(fe[0] or 0.0, fe[1] or 0.0), ".1f"))
        wheels = "-"
        drives = "-"
        if d:
            cmd = max((abs(v) for v in d.data.get("command_rad_s") or []), default=math.nan)
            fb = max((abs(v) for v in d.data.get("feedback_rad_s") or []), default=math.nan)
            wheels = f"{_f(cmd, '.2f')}/{_f(fb, '.2f')}"
            drives = ",".join(s[:6] for s in d.data.get("states") or [])
        lines.append(f"    {(t - fault_ns) * 1e-9:+7.2f}  {state:<16s} {_f(speed, '.3f'):>11s}  "
                     f"{'/'.join(pushes) or '-':>12s}  {_f(dev):>8s}  {wheels:>24s}  {drives}")
    return lines


def describe(run: RunInfo, *, before_s: float = 3.0, step_s: float = 0.5) -> str:
    """The text ``inspect`` prints: summary, files, faults with the seconds before each."""
    out = [f"run {run.run_dir}"]
    s = run.summary
    if s is None:
        out.append(f"  summary: {run.summary_error}")
    else:
        final = s.get("final", True)
        out.append(f"  started {s.get('started_utc', '?')}, {_f(s.get('duration_s'), '.2f')} s, "
                   f"state {s.get('state', s.get('end_state', '?'))}, completed {s.get('completed', '?')}"
                   + ("" if final else "  [provisional summary: the process did not stop normally]"))
        if "max_deviation_m" in s or s.get("deviation_max_m") is not None:
            out.append(f"  deviation max {_f(s.get('max_deviation_m', s.get('deviation_max_m')))} m, mean "
                       f"{_f(s.get('mean_deviation_m', s.get('deviation_mean_m')))} m, progress "
                       f"{_f(s.get('progress_final_pct'), '.1f')} %")
        for e in s.get("errors") or []:
            out.append(f"  RECORD ERROR: {e}")
        mc = s.get("mcap")
        if isinstance(mc, dict):
            out.append(f"  MCAP: mode {mc.get('mode')}, {mc.get('cycles_written')} of {mc.get('cycles_captured')} "
                       f"cycles written, {mc.get('dropped')} dropped")
    if run.trace:
        out.append(f"  trace.csv: {len(run.trace)} rows")
    elif run.trace_error is not None:
        out.append(f"  trace.csv: unreadable: {run.trace_error}")
    reads = []
    for p in run.mcaps:
        m = read_mcap(p)
        reads.append(m)
        span = ((m.end_ns or 0) - (m.start_ns or 0)) * 1e-9
        out.append(f"  {p.name}: {p.stat().st_size / 1e6:.2f} MB, {span:.2f} s"
                   + ("" if m.complete else f" (cut short: {m.error or 'no summary section'}; complete chunks read)"))
        for topic in sorted(m.messages):
            out.append(f"    {topic:<22s} {len(m.messages[topic]):7d} msgs  {m.rate_hz(topic):8.1f} Hz")
    faults_shown = False
    for m in reads:
        for msg in m.topic("/log"):
            level = getattr(msg.data, "level", 0)
            text = getattr(msg.data, "message", "")
            if level >= 4 and text.startswith("fault"):
                if not faults_shown:
                    out.append("faults:")
                    faults_shown = True
                t_rel = (msg.log_time_ns - (m.start_ns or msg.log_time_ns)) * 1e-9
                out.append(f"  {m.path.name} at {t_rel:.2f} s: {text}")
                out += _fault_window(m, msg.log_time_ns, before_s, step_s)
    if not faults_shown and s is not None and s.get("faults"):
        out.append("faults (from summary.json; no MCAP record of them):")
        for fd in s["faults"]:
            out.append(f"  {fd.get('code')}: {fd.get('message')} (t = {fd.get('t_s')} s)")
        rows = [r for r in run.trace if r.get("state") == "FAULT"]
        if rows and run.trace:
            t_fault = float(rows[0]["t_s"])
            out.append("      t [s]  state            speed [m/s]  dev [m]   (trace.csv, 15 Hz)")
            for r in run.trace:
                t = float(r["t_s"])
                if t_fault - before_s <= t <= t_fault:
                    speed = math.hypot(float(r.get("vp_vx_m_s", "nan")), float(r.get("vp_vy_m_s", "nan")))
                    out.append(f"    {t - t_fault:+7.2f}  {r.get('state', '-'):<16s} {_f(speed):>11s}  "
                               f"{_f(r.get('deviation_m')):>7s}")
    elif not faults_shown:
        out.append("faults: none")
    return "\n".join(out)


# ---------------------------------------------------------------------------------------------- CSV -> MCAP
def csv_to_mcap(run_dir: str | Path, out_name: str = "run.mcap") -> Path:
    """Write ``run_dir/out_name`` from a CSV-only run (older versions): ``/pose/estimate`` (PoseInFrame),
    ``/twist`` (V, V_f, V_p), ``/forces`` (each arm's F_e), ``/control`` (state, progress, deviation),
    ``/log`` (state changes) at the trace's 15 Hz; ``summary.json`` as metadata. Raises ``FileNotFoundError``
    without ``trace.csv``, ``FileExistsError`` if the output exists."""
    import foxglove
    from foxglove import Channel
    from foxglove.channels import LogChannel, PoseInFrameChannel
    from foxglove.messages import Log, LogLevel, Pose, PoseInFrame, Quaternion, Timestamp, Vector3

    from iiwa_comanip.runtime.mcap_recorder import _SCHEMAS, forces_schema

    d = Path(run_dir)
    run = load_run(d)
    if not (d / "trace.csv").is_file():
        raise FileNotFoundError(f"{d / 'trace.csv'}: no trace to convert")
    target = d / out_name
    if target.exists():
        raise FileExistsError(f"{target} exists")
    epoch_ns = 0
    if run.summary and run.summary.get("started_utc"):
        try:
            epoch_ns = int(datetime.fromisoformat(run.summary["started_utc"]).timestamp() * 1e9)
        except ValueError:
            epoch_ns = 0
    arms = sorted({k.split("_")[1] for k in (run.trace[0].keys() if run.trace else []) if k.startswith("f_")})
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(str(target), context=ctx)
    try:
        pose_ch = PoseInFrameChannel("/pose/estimate", context=ctx)
        twist_ch = Channel("/twist", schema=_SCHEMAS["Twists"], context=ctx)
        forces_ch = Channel("/forces", schema=forces_schema(arms), context=ctx)
        control_ch = Channel("/control", schema=_SCHEMAS["Control"], context=ctx)
        log_ch = LogChannel("/log", context=ctx)
        meta = {"converted_from": "trace.csv", "rate": "15 Hz (the trace's rate, not the loop's)"}
        if run.summary:
            meta.update({k: json.dumps(v) for k, v in run.summary.items()})
        writer.write_metadata("run", meta)
        last_state = None

        def fl(r: dict[str, str], k: str) -> float:
            try:
                return float(r[k])
            except (KeyError, ValueError):
                return math.nan

        for r in run.trace:
            ns = epoch_ns + int(round(fl(r, "t_s") * 1e9))
            stamp = Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)
            x, y, yaw = fl(r, "x_m"), fl(r, "y_m"), fl(r, "yaw_rad")
            pose_ch.log(PoseInFrame(timestamp=stamp, frame_id="map", pose=Pose(
                position=Vector3(x=x, y=y, z=0.0),
                orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))), log_time=ns)
            tw: dict[str, Any] = {}
            for key, prefix in (("V", "v"), ("V_f", "vf"), ("V_p", "vp")):
                tw[key] = {"vx": fl(r, f"{prefix}_vx_m_s"), "vy": fl(r, f"{prefix}_vy_m_s"),
                           "wz": fl(r, f"{prefix}_wz_rad_s")}
            tw["speed_m_s"] = math.hypot(tw["V_p"]["vx"], tw["V_p"]["vy"])
            twist_ch.log(json.dumps(tw).encode(), log_time=ns)
            forces_ch.log(json.dumps({"arms": {a: {"F_e_n": [fl(r, f"f_{a}_x_n"), fl(r, f"f_{a}_y_n"),
                                                           fl(r, f"f_{a}_z_n")]} for a in arms}}).encode(),
                          log_time=ns)
            state = r.get("state", "")
            control_ch.log(json.dumps({"state": state, "progress_pct": fl(r, "progress_pct"),
                                       "deviation_m": fl(r, "deviation_m"),
                                       "pose": {"x": x, "y": y, "yaw": yaw}}).encode(), log_time=ns)
            if state != last_state:
                level = LogLevel.Error if state == "FAULT" else LogLevel.Info
                text = "fault (from trace.csv; reason in summary.json)" if state == "FAULT" else f"state {state}"
                log_ch.log(Log(timestamp=stamp, level=level, name="iiwa_comanip.trace", message=text), log_time=ns)
                last_state = state
    finally:
        writer.close()
    return target

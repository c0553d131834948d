"""Per-run trace at 15 Hz and a summary, written by a background thread, never by the loop.

The paper records "the percentage of the covered trajectory and the deviation from the nominal path ...
with a frequency of 15 Hz" (Sec. 5, Fig. 8) and summarises each run by its time and the max / mean /
standard deviation of the deviation (Tables 1-2). :class:`Recorder` does that for every run:

* ``run_dir/trace.csv``: one :class:`TraceRow` per 1/15 s of the caller's time, columns :func:`trace_columns`;
* ``run_dir/summary.json``: :class:`Summary` (duration, samples, deviation statistics, dropped rows, plus
  the caller's fields such as ``completed`` and ``faults``).

Decimation is on the caller's clock (``t_s`` passed to :meth:`Recorder.offer`, which is simulated time in
the simulator), so the same run gives the same trace: row ``n`` is the first offer with
``t_s >= t_first + n / rate_hz``; after a gap the next offer is kept once and the grid stays anchored
at ``t_first`` (no burst of rows). The deviation statistics use every kept row, dropped or not; the
standard deviation is the population one (``ddof = 0``).

Hot path: :meth:`Recorder.offer` is O(1) and never blocks nor raises: a kept row goes into a bounded
deque (``deque.append`` is atomic in CPython, no lock is taken); when the deque is full the row is dropped
and counted. The writer thread drains the deque every ``flush_interval_s``, formats and writes the rows;
a disk error is logged once, counted, and the remaining rows are discarded so the deque never fills.

Nothing is lost silently: the first error's reason is :attr:`Recorder.error` (the daemon reports it in
its status as ``healthy: false`` and exits non-zero at the end); the writer rewrites a provisional
``summary.json`` (``final: false``) every ``summary_interval_s``, so a killed process leaves one at most
that old; if ``summary.json`` cannot be written into ``run_dir``, it goes to
``fallback_dir/<run_dir name>/summary.json`` (logged, and named in the summary's ``summary_file``).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import tempfile
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from datetime import datetime, UTC
from pathlib import Path
from typing import Any
from collections.abc import Sequence

__all__ = ["Recorder", "Summary", "TraceRow", "make_run_dir", "trace_columns"]

log = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]


def trace_columns(arms: Sequence[str] = ("left", "right")) -> tuple[str, ...]:
    """The CSV header for the given arm names, in :meth:`TraceRow.values` order.

    ``t_s`` [s] caller time; ``x_m, y_m, yaw_rad`` platform pose in the map frame; ``progress_pct`` [%]
    covered path; ``deviation_m`` [m] distance to the path polyline; ``v_*`` the force layer's twist V,
    ``vf_*`` the filtered twist V_f (eq. 11), ``vp_*`` the lane-limited twist V_p (eq. 12-27), each
    ``(vx [m/s], vy [m/s], wz [rad/s])`` in the base frame; ``f_<arm>_x/y/z_n`` [N] the tool-compensated
    operator force at each arm (eq. 1-4), in the base frame; ``state`` the controller state.
    """
    cols = ["t_s", "x_m", "y_m", "yaw_rad", "progress_pct", "deviation_m"]
    for prefix in ("v", "vf", "vp"):
        cols += [f"{prefix}_vx_m_s", f"{prefix}_vy_m_s", f"{prefix}_wz_rad_s"]
    for arm in arms:
        cols += [f"f_{arm}_x_n", f"f_{arm}_y_n", f"f_{arm}_z_n"]
    cols.append("state")
    return tuple(cols)


@dataclass(frozen=True, slots=True)
class TraceRow:
    """One trace sample (see :func:`trace_columns` for units and frames).

    ``forces`` holds one ``(fx, fy, fz)`` per arm, in the recorder's arm order.
    """

    t_s: float
    pose: Vec3
    progress_pct: float
    deviation_m: float
    v: Vec3
    v_f: Vec3
    v_p: Vec3
    forces: tuple[Vec3, ...]
    state: str

    def values(self) -> tuple[float | str, ...]:
        """The row flattened in :func:`trace_columns` order."""
        out: list[float | str] = [self.t_s, *self.pose, self.progress_pct, self.deviation_m,
                                  *self.v, *self.v_f, *self.v_p]
        for f in self.forces:
            out.extend(f)
        out.append(self.state)
        return tuple(out)


@dataclass(frozen=True)
class Summary:
    """End-of-run summary, written as ``summary.json``.

    ``duration_s`` [s] from the first to the last offered time; ``samples`` kept rows; ``deviation_*_m`` [m]
    over the kept rows (``None`` without rows); ``dropped`` rows lost to a full queue; ``write_errors``
    failed disk operations; ``extra`` the caller's fields (merged at the top level of the JSON).
    """

    run_dir: str
    started_utc: str
    duration_s: float
    samples: int
    deviation_max_m: float | None
    deviation_mean_m: float | None
    deviation_std_m: float | None
    progress_final_pct: float | None
    dropped: int
    write_errors: int
    rate_hz: float
    extra: dict[str, Any] = field(default_factory=dict)
    #: False in the provisional summaries written during the run
    final: bool = True
    #: the reasons of the record's failures (first of each kind), empty when everything was written
    errors: list[str] = field(default_factory=list)
    #: where this summary was written (``run_dir/summary.json``, or the fallback)
    summary_file: str | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        extra = d.pop("extra")
        d.update(extra)
        return d


def default_runs_dir() -> Path:
    """``$STATE_DIRECTORY/runs`` under systemd (``StateDirectory=``), else ``./runs``."""
    state = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(state) / "runs" if state else Path.cwd() / "runs"


def default_fallback_dir() -> Path:
    """``iiwa-comanip-runs`` in the system's temporary directory (``$TMPDIR``, else ``/tmp``)."""
    return Path(tempfile.gettempdir()) / "iiwa-comanip-runs"


def make_run_dir(base_dir: str | Path, label: str = "run", now: datetime | None = None) -> Path:
    """A fresh run directory path ``base_dir/<UTC date-time>-<label>[-n]`` (not created; the recorder does)."""
    now = now or datetime.now(UTC)
    base = Path(base_dir)
    stem = f"{now.strftime('%Y%m%dT%H%M%SZ')}-{label}"
    candidate = base / stem
    n = 1
    while candidate.exists():
        n += 1
        candidate = base / f"{stem}-{n}"
    return candidate


def _fmt(v: float | str) -> str:
    if isinstance(v, str):
        return v
    return format(v, ".6g")


class Recorder:
    """Trace and summary of one run in ``run_dir`` (created by the writer thread).

    ``rate_hz`` trace rate [Hz] on the caller's clock; ``arms`` names the force columns; ``queue_size``
    bounds the rows waiting for the writer; ``flush_interval_s`` [s] is how often the writer wakes;
    ``summary_interval_s`` [s] how often it rewrites the provisional summary (``None``: never);
    ``fallback_dir``: where the summary goes if ``run_dir`` cannot take it (``None``:
    :func:`default_fallback_dir`). ``started_utc``: the start stamp written in the summary (``None``: now, on
    the wall clock; the simulator passes its simulated epoch); ``relative_paths``: the summary names
    ``run_dir`` as ``"."`` and ``summary_file`` relative to it (a simulated run's summary is then the same
    bytes wherever it is written).
    """

    def __init__(self, run_dir: str | Path, rate_hz: float = 15.0, arms: Sequence[str] = ("left", "right"),
                 queue_size: int = 1024, flush_interval_s: float = 0.2, summary_interval_s: float | None = 0.5,
                 fallback_dir: str | Path | None = None, started_utc: str | None = None,
                 relative_paths: bool = False) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.run_dir = Path(run_dir)
        self.rate_hz = float(rate_hz)
        self.arms = tuple(arms)
        self.columns = trace_columns(self.arms)
        self.trace_path = self.run_dir / "trace.csv"
        self.summary_path = self.run_dir / "summary.json"
        self._queue: deque[TraceRow] = deque()
        self._queue_size = int(queue_size)
        self._flush_interval_s = float(flush_interval_s)
        self._summary_interval_s = summary_interval_s
        self.fallback_dir = Path(fallback_dir) if fallback_dir is not None else default_fallback_dir()
        self.errors: list[str] = []
        self._error_kinds: set[str] = set()
        self.summary_file: Path | None = None
        self._started_utc = started_utc or datetime.now(UTC).isoformat(timespec="seconds")
        self._relative_paths = bool(relative_paths)
        # decimation and statistics (loop thread only)
        self._t_first: float | None = None
        self._t_last = 0.0
        self._next_n = 0
        self.samples = 0
        self.dropped = 0
        self._dev_max = -math.inf
        self._dev_mean = 0.0
        self._dev_m2 = 0.0
        self._progress_last: float | None = None
        # writer thread
        self.write_errors = 0
        self.rows_written = 0
        self._logged_error = False
        self._stop = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()

    # -- loop side --------------------------------------------------------------------------------------
    def due(self, t_s: float) -> bool:
        """Whether an offer at ``t_s`` would be kept (lets the caller skip building the row)."""
        if self._t_first is None:
            return True
        return (t_s - self._t_first) * self.rate_hz >= self._next_n - 1e-9

    def offer(self, t_s: float, row: TraceRow) -> bool:
        """Keep ``row`` if a trace sample is due at ``t_s`` [s]; returns whether it was kept. O(1), never
        blocks, never raises for disk trouble."""
        if self._closed:
            return False
        if self._t_first is None:
            self._t_first = t_s
            self._next_n = 1
        else:
            phase = (t_s - self._t_first) * self.rate_hz
            if phase < self._next_n - 1e-9:
                self._t_last = t_s
                return False
            self._next_n = int(phase + 1e-9) + 1
        self._t_last = t_s
        self.samples += 1
        d = row.deviation_m
        if d > self._dev_max:
            self._dev_max = d
        delta = d - self._dev_mean
        self._dev_mean += delta / self.samples
        self._dev_m2 += delta * (d - self._dev_mean)
        self._progress_last = row.progress_pct
        if len(self._queue) >= self._queue_size:
            self.dropped += 1
        else:
            self._queue.append(row)
        return True

    def note_time(self, t_s: float) -> None:
        """Extend the run's duration to ``t_s`` without offering a row."""
        if self._t_first is None:
            self._t_first = t_s
            self._next_n = 0
        self._t_last = t_s

    @property
    def error(self) -> str | None:
        """The first failure's reason (None while everything is written)."""
        return self.errors[0] if self.errors else None

    def note_error(self, reason: str) -> None:
        """Record a failure of another part of the run's record (the MCAP writer) in this summary."""
        if reason not in self.errors:
            self.errors.append(reason)

    # -- writer thread ----------------------------------------------------------------------------------
    def _error(self, what: str, exc: OSError, kind: str = "trace") -> None:
        self.write_errors += 1
        if kind not in self._error_kinds:
            self._error_kinds.add(kind)
            self.errors.append(f"{what} failed: {exc}")
        if not self._logged_error:
            self._logged_error = True
            log.error("recorder: %s failed: %s (the run continues without a trace; further errors counted)",
                      what, exc)

    def _run(self) -> None:
        from iiwa_comanip.runtime.rt import demote_current_thread
        demote_current_thread()
        fh = None
        writer = None
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            fh = open(self.trace_path, "w", newline="", encoding="utf-8")  # noqa: SIM115 - closed below
            writer = csv.writer(fh)
            writer.writerow(self.columns)
        except OSError as exc:
            self._error(f"opening {self.trace_path}", exc)
            fh = writer = None
        next_summary = time.monotonic()
        try:
            while True:
                stopping = self._stop.wait(self._flush_interval_s)
                writer = self._drain(fh, writer)
                if stopping:
                    break
                if self._summary_interval_s is not None and time.monotonic() >= next_summary:
                    next_summary = time.monotonic() + self._summary_interval_s
                    self._write_summary(self.summary(final=False), provisional=True)
        finally:
            if fh is not None:
                try:
                    fh.close()
                except OSError as exc:
                    self._error("closing the trace", exc)

    def _drain(self, fh: Any, writer: Any) -> Any:
        q = self._queue
        if not q:
            return writer
        rows = []
        while q:
            rows.append(q.popleft())
        if writer is None:
            return None                           # disk unusable: discard
        try:
            writer.writerows([_fmt(v) for v in r.values()] for r in rows)
            fh.flush()
            self.rows_written += len(rows)
        except OSError as exc:
            self._error(f"writing {self.trace_path}", exc)
            return None
        return writer

    # -- end of run -------------------------------------------------------------------------------------
    def summary(self, final: bool = True, **extra: Any) -> Summary:
        """The summary so far (does not write anything)."""
        n = self.samples
        duration = (self._t_last - self._t_first) if self._t_first is not None else 0.0
        return Summary(
            run_dir="." if self._relative_paths else str(self.run_dir), started_utc=self._started_utc,
            duration_s=duration, samples=n,
            deviation_max_m=self._dev_max if n else None, deviation_mean_m=self._dev_mean if n else None,
            deviation_std_m=math.sqrt(self._dev_m2 / n) if n else None,
            progress_final_pct=self._progress_last, dropped=self.dropped, write_errors=self.write_errors,
            rate_hz=self.rate_hz, extra=dict(extra), final=final, errors=list(self.errors),
            summary_file=self._path_text(self.summary_file) if self.summary_file is not None else None)

    def _path_text(self, target: Path) -> str:
        """``target`` as the summary names it (relative to ``run_dir`` with ``relative_paths``, when inside it)."""
        if self._relative_paths and target.parent == self.run_dir:
            return target.name
        return str(target)

    def _write_summary(self, summary: Summary, provisional: bool = False) -> Summary:
        """``summary.json`` in ``run_dir``, else in the fallback directory (each failure logged and kept)."""
        targets = [self.summary_path, self.fallback_dir / self.run_dir.name / "summary.json"]
        if provisional and self.summary_file is not None:
            targets = [self.summary_file]
        for target in targets:
            try:
                target.parent.mkdir(parents=True, exist_ok=True)
                d = summary.to_dict()
                d["summary_file"] = self._path_text(target)
                tmp = target.with_suffix(".json.tmp")
                tmp.write_text(json.dumps(d, indent=2, default=str) + "\n", encoding="utf-8")
                tmp.replace(target)
                if target != self.summary_path and self.summary_file != target:
                    log.error("recorder: %s could not be written; the summary is in %s instead",
                              self.summary_path, target)
                self.summary_file = target
                return summary
            except OSError as exc:
                self._error(f"writing {target}", exc, kind=f"summary {target}")
        self.summary_file = None
        return summary

    def close(self, timeout_s: float = 5.0, **extra: Any) -> Summary:
        """Stop the writer (it writes the remaining rows), write ``summary.json`` and return the summary.

        ``extra`` fields (JSON-serialisable, e.g. ``completed=True, faults=[...]``) are added to the summary.
        Not for the loop thread: it joins the writer. Disk errors are logged and counted, never raised.
        """
        if not self._closed:
            self._closed = True
            self._stop.set()
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("recorder: writer thread did not stop within %.1f s", timeout_s)
        self.summary_file = None            # the final summary tries run_dir first again
        self._write_summary(self.summary(**extra))
        return self.summary(**extra)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

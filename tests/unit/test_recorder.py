"""Recorder: deterministic 15 Hz decimation on the caller's clock, trace and summary files, no blocking."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from iiwa_comanip.runtime.recorder import Recorder, TraceRow, make_run_dir, trace_columns
from datetime import UTC


def row(t: float, dev: float = 0.0, progress: float = 0.0, state: str = "COMANIPULATING") -> TraceRow:
    return TraceRow(t_s=t, pose=(1.0, 2.0, 0.5), progress_pct=progress, deviation_m=dev,
                    v=(0.1, 0.0, 0.0), v_f=(0.09, 0.0, 0.0), v_p=(0.08, 0.0, 0.0),
                    forces=((10.0, 0.0, -1.0), (11.0, 0.5, -1.5)), state=state)


def test_columns_and_row_values_line_up() -> None:
    cols = trace_columns()
    assert len(cols) == len(row(0.0).values()) == 22
    assert cols[:6] == ("t_s", "x_m", "y_m", "yaw_rad", "progress_pct", "deviation_m")
    assert cols[-1] == "state" and "f_right_z_n" in cols and "vp_wz_rad_s" in cols


def test_200hz_offers_give_15hz_trace_and_summary(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "run", rate_hz=15.0, flush_interval_s=0.01)
    devs = []
    kept = 0
    for k in range(2001):                  # 10 s at 200 Hz of simulated time
        t = k * 0.005
        d = 0.1 * math.sin(t)
        if rec.offer(t, row(t, dev=d, progress=k / 20.0)):
            kept += 1
            devs.append(d)
    s = rec.close(completed=True, faults=[])
    assert kept == s.samples == 151        # rows at n/15 s for n = 0..150
    assert s.duration_s == pytest.approx(10.0)
    assert s.deviation_max_m == pytest.approx(max(devs))
    assert s.deviation_mean_m == pytest.approx(sum(devs) / len(devs))
    mean = sum(devs) / len(devs)
    assert s.deviation_std_m == pytest.approx(math.sqrt(sum((d - mean) ** 2 for d in devs) / len(devs)))
    assert s.progress_final_pct == pytest.approx(100.0) and s.dropped == 0 and s.write_errors == 0

    with open(tmp_path / "run" / "trace.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == trace_columns()
    assert len(rows) == 1 + 151
    times = [float(r[0]) for r in rows[1:]]
    # each kept time is the first 200 Hz tick at or after n / 15 s
    assert all(t >= n / 15.0 - 1e-9 and t - n / 15.0 < 0.005 for n, t in enumerate(times))
    assert rows[1][-1] == "COMANIPULATING"
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["samples"] == 151 and summary["completed"] is True and summary["faults"] == []
    assert summary["deviation_max_m"] == pytest.approx(s.deviation_max_m)


@settings(max_examples=30, deadline=None)
@given(dts=st.lists(st.floats(min_value=1e-4, max_value=0.5), min_size=1, max_size=200))
def test_decimation_is_deterministic_and_never_bursts(tmp_path_factory: pytest.TempPathFactory,
                                                      dts: list[float]) -> None:
    def run() -> tuple[list[float], list[float]]:
        rec = Recorder(tmp_path_factory.mktemp("r"), rate_hz=15.0)
        t, kept, offered = 3.0, [], []
        for dt in dts:
            offered.append(t)
            if rec.offer(t, row(t)):
                kept.append(t)
            t += dt
        rec.close()
        return kept, offered

    kept, offered = run()
    assert run()[0] == kept                                     # same caller times -> same rows

    def cell(t: float) -> int:
        return math.floor((t - 3.0) * 15.0 + 1e-9)

    cells = [cell(t) for t in kept]
    assert cells == sorted(set(cells))                          # at most one row per 1/15 s cell: no burst
    assert set(cells) == {cell(t) for t in offered}             # the first offer in every cell is kept


def test_full_queue_drops_and_counts(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "run", rate_hz=1000.0, queue_size=5, flush_interval_s=60.0)
    for k in range(20):
        rec.offer(k * 0.001, row(k * 0.001, dev=0.01 * k))
    assert rec.dropped == 15
    s = rec.close()
    assert s.samples == 20 and s.dropped == 15
    assert s.deviation_max_m == pytest.approx(0.19)            # statistics include dropped rows
    lines = (tmp_path / "run" / "trace.csv").read_text().splitlines()
    assert len(lines) == 1 + 5


def test_disk_error_never_raises(tmp_path: Path) -> None:
    """The run directory path is a regular file: open and summary fail, offer and close still return."""
    blocker = tmp_path / "blocker"
    blocker.write_text("not a directory")
    rec = Recorder(blocker / "run", flush_interval_s=0.01)
    for k in range(30):
        rec.offer(k * 0.1, row(k * 0.1, dev=0.2))
    s = rec.close(completed=False)
    assert s.samples == 30 and s.write_errors >= 2 and s.deviation_max_m == pytest.approx(0.2)
    assert s.extra == {"completed": False}


def test_due_predicts_offer(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "run", rate_hz=10.0)
    assert rec.due(0.0) and rec.offer(0.0, row(0.0))
    assert not rec.due(0.05) and not rec.offer(0.05, row(0.05))
    assert rec.due(0.1) and rec.offer(0.1, row(0.1))
    rec.note_time(0.3)
    assert rec.close().duration_s == pytest.approx(0.3)


def test_empty_run_summary(tmp_path: Path) -> None:
    s = Recorder(tmp_path / "run").close()
    assert s.samples == 0 and s.deviation_max_m is None and s.duration_s == 0.0
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["deviation_mean_m"] is None


def test_make_run_dir_is_unique(tmp_path: Path) -> None:
    from datetime import datetime
    now = datetime(2024, 5, 1, 12, 0, 0, tzinfo=UTC)
    a = make_run_dir(tmp_path, "demo", now=now)
    assert a.name == "20240501T120000Z-demo"
    a.mkdir()
    assert make_run_dir(tmp_path, "demo", now=now).name == "20240501T120000Z-demo-2"

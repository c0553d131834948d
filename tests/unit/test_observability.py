"""Issue 16 items 3-6 and #14 problem 5 (the recorder's part): journald priorities, -v/-q, /metrics,
inspect and the CSV-only conversion, the recorder's failures (status, fallback summary, exit code)."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from hypothesis import given
from hypothesis import strategies as st
from prometheus_client.parser import text_string_to_metric_families

from iiwa_comanip.cli import build_parser, main
from iiwa_comanip.inspect_run import csv_to_mcap, load_run, read_mcap
from iiwa_comanip.logsetup import configure_logging, level_for, stderr_is_journal, syslog_priority
from iiwa_comanip.runtime.mcap_recorder import parse_live_bind
from iiwa_comanip.runtime.metrics import FaultCounts, LatenessHistogram
from iiwa_comanip.runtime.recorder import Recorder, TraceRow
from iiwa_comanip.ui.bridge import StatusSlot, UiConfig, encode_status
from iiwa_comanip.ui.server import ServerCore, create_app


# ------------------------------------------------------------------------------------------ journald
def _journal_env(f: object) -> dict[str, str]:
    st_ = os.fstat(f.fileno())  # type: ignore[attr-defined]
    return {"JOURNAL_STREAM": f"{st_.st_dev}:{st_.st_ino}"}


def test_journal_lines_carry_their_syslog_priority(tmp_path: Path) -> None:
    with (tmp_path / "stderr").open("w+") as f:
        env = _journal_env(f)
        assert stderr_is_journal(f, env)
        handler = configure_logging(1, 0, stream=f, env=env)      # -v: debug
        try:
            log = logging.getLogger("iiwa_comanip.test")
            log.critical("c")
            log.error("e")
            log.warning("w")
            log.info("i")
            log.debug("d")
            try:
                raise ValueError("boom")
            except ValueError:
                log.exception("failed")
            handler.flush()
        finally:
            logging.getLogger().removeHandler(handler)
        f.seek(0)
        lines = f.read().splitlines()
    assert lines[:5] == ["<2>iiwa_comanip.test: c", "<3>iiwa_comanip.test: e", "<4>iiwa_comanip.test: w",
                         "<6>iiwa_comanip.test: i", "<7>iiwa_comanip.test: d"]
    tb = lines[5:]
    assert len(tb) > 3 and all(line.startswith("<3>") for line in tb)    # every traceback line is an error
    assert tb[-1] == "<3>ValueError: boom"


def test_no_prefix_when_stderr_is_not_the_journal(tmp_path: Path) -> None:
    with (tmp_path / "a").open("w+") as a, (tmp_path / "b").open("w+") as b:
        assert not stderr_is_journal(a, _journal_env(b))              # another stream's inode
        assert not stderr_is_journal(a, {})
        assert not stderr_is_journal(a, {"JOURNAL_STREAM": "garbage"})
        handler = configure_logging(0, 0, stream=a, env=_journal_env(b))
        logging.getLogger("x").warning("plain")
        handler.flush()
        logging.getLogger().removeHandler(handler)
        a.seek(0)
        text = a.read()
    assert " WARNING x: plain" in text and not text.startswith("<")


def test_priority_table_and_levels() -> None:
    assert [syslog_priority(v) for v in (50, 40, 30, 20, 10, 5)] == [2, 3, 4, 6, 7, 7]
    assert level_for() == logging.INFO
    assert (level_for(1), level_for(0, 1), level_for(0, 2), level_for(3), level_for(0, 9)) == (
        logging.DEBUG, logging.WARNING, logging.ERROR, logging.DEBUG, logging.CRITICAL)


@pytest.mark.parametrize("argv", [["-q", "inspect", "x"], ["inspect", "-q", "x"], ["inspect", "x", "--quiet"]])
def test_quiet_and_verbose_work_before_and_after_every_command(argv: list[str]) -> None:
    args = build_parser().parse_args(argv)
    assert args.quiet == 1 and args.verbose == 0


def test_every_command_takes_v_and_q() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, p in sub.choices.items():           # type: ignore[union-attr]
        opts = {o for a in p._actions for o in a.option_strings}
        assert {"-v", "-q", "--verbose", "--quiet"} <= opts, name


def test_cli_under_journald_prefixes_its_errors(tmp_path: Path) -> None:
    """The console script itself: stderr redirected to a file whose dev:inode is $JOURNAL_STREAM."""
    err = tmp_path / "stderr"
    with err.open("w") as f:
        env = dict(os.environ, **_journal_env(f))
        proc = subprocess.run([sys.executable, "-m", "iiwa_comanip", "-v", "inspect", str(tmp_path / "missing")],
                              stderr=f, stdout=subprocess.PIPE, env=env, timeout=120, check=False)
    assert proc.returncode == 1
    text = err.read_text()
    assert "RUN_DIR" in text                       # the one-line error (printed, not logged)


# ------------------------------------------------------------------------------------------ /metrics
def _status() -> dict[str, object]:
    h = LatenessHistogram((100.0, 1000.0))
    for us in (0, 50, 100, 101, 999, 5000):           # by hand: <=100: 3, <=1000: 5, all: 6
        h.observe(us * 1e-6)
    fc = FaultCounts()
    code = type("C", (), {"value": "DRIVE_FAULT"})()
    a, b = (type("F", (), {"code": code})() for _ in range(2))
    for fault in (None, a, a, None, b, b):            # a new fault object = a new latch: 2
        fc.update(fault)
    return {"state": "FAULT", "healthy": False, "loop": {"overruns": 4, "skipped": 9, "rate_hz": 200.0},
            "metrics": {"lateness": h.as_dict(), "faults_by_code": fc.by_code},
            "faults": [{"code": "DRIVE_FAULT", "message": "x"}],
            "inputs": {"arm_link": {"received": 12, "accepted": 10, "bad_crc": 2}, "pose_stream": {"stale": 1}},
            "drives": {"states": ["OPERATION_ENABLED", "FAULT", "QUICK_STOP_ACTIVE", "OPERATION_ENABLED"],
                       "enabled": False},
            "recorder": {"ok": True, "error": None, "dropped": 3}}


def _metrics_client(status: dict[str, object] | None) -> tuple[TestClient, StatusSlot]:
    cfg = UiConfig(token="t0ken")
    slot = StatusSlot(bytearray(cfg.slot_bytes), threading.Lock())
    if status is not None:
        assert slot.try_write(encode_status(status))
    core = ServerCore(cfg, ["p"], ["normal"], slot.read, lambda item: None)
    return TestClient(create_app(core)), slot


def _families(text: str) -> dict[str, object]:
    return {f.name: f for f in text_string_to_metric_families(text)}


def test_metrics_parse_and_carry_the_status() -> None:
    client, _slot = _metrics_client(_status())
    with client:
        r = client.get("/metrics")                 # no token
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    fam = _families(r.text)
    samples = {(s.name, tuple(sorted(s.labels.items()))): s.value for f in fam.values() for s in f.samples}
    assert samples[("iiwa_comanip_loop_lateness_seconds_bucket", (("le", "0.0001"),))] == 3
    assert samples[("iiwa_comanip_loop_lateness_seconds_bucket", (("le", "0.001"),))] == 5
    assert samples[("iiwa_comanip_loop_lateness_seconds_bucket", (("le", "+Inf"),))] == 6
    assert samples[("iiwa_comanip_loop_lateness_seconds_count", ())] == 6
    assert samples[("iiwa_comanip_loop_lateness_seconds_sum", ())] == pytest.approx(6250e-6)
    assert samples[("iiwa_comanip_loop_overruns_total", ())] == 4
    assert samples[("iiwa_comanip_loop_skipped_ticks_total", ())] == 9
    assert samples[("iiwa_comanip_faults_total", (("code", "DRIVE_FAULT"),))] == 2
    assert samples[("iiwa_comanip_fault_active", (("code", "DRIVE_FAULT"),))] == 1
    assert samples[("iiwa_comanip_input_total", (("counter", "bad_crc"), ("input", "arm_link")))] == 2
    assert samples[("iiwa_comanip_input_total", (("counter", "stale"), ("input", "pose_stream")))] == 1
    key = ("iiwa_comanip_drive_state", (("iiwa_comanip_drive_state", "FAULT"), ("wheel", "FR")))
    assert samples[key] == 1
    assert samples[("iiwa_comanip_drive_state", (("iiwa_comanip_drive_state", "FAULT"), ("wheel", "FL")))] == 0
    assert samples[("iiwa_comanip_drives_enabled", ())] == 0
    assert samples[("iiwa_comanip_controller_state", (("iiwa_comanip_controller_state", "FAULT"),))] == 1
    assert samples[("iiwa_comanip_healthy", ())] == 0
    assert samples[("iiwa_comanip_record_dropped_total", ())] == 3


def test_metrics_before_the_first_status_and_read_only() -> None:
    client, _slot = _metrics_client(None)
    with client:
        r = client.get("/metrics")
        post = client.post("/metrics", headers={"Authorization": "Bearer t0ken"})
    assert r.status_code == 200
    fam = _families(r.text)
    assert fam["iiwa_comanip_status_available"].samples[0].value == 0     # type: ignore[attr-defined]
    assert post.status_code == 405


@given(st.dictionaries(st.sampled_from(["state", "loop", "metrics", "faults", "inputs", "drives", "healthy",
                                        "recorder"]),
                       st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
                                    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=5), c,
                                                                                        max_size=3), max_leaves=8)))
def test_metrics_never_fail_on_odd_statuses(status: dict[str, object]) -> None:
    from iiwa_comanip.ui.metrics import render_metrics

    text = render_metrics(json.dumps(status), 0.0).decode()
    list(text_string_to_metric_families(text))        # parses


# ------------------------------------------------------------------------------------------ inspect
def _csv_run(d: Path, n: int = 30) -> None:
    rec = Recorder(d, rate_hz=15.0, summary_interval_s=None)
    for k in range(n):
        state = "COMANIPULATING" if k < 20 else "FAULT"
        rec.offer(k / 15.0, TraceRow(k / 15.0, (0.1 * k, 0.0, 0.0), 3.0 * k, 0.01 * k, (0.1, 0, 0), (0.1, 0, 0),
                                     (0.1, 0, 0), ((1.0, 2.0, 3.0), (4.0, 5.0, 6.0)), state))
    rec.close(faults=[{"code": "DRIVE_FAULT", "message": "node 2", "t_s": 1.33}], state="FAULT")


def test_inspect_converts_a_csv_only_run_to_mcap(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _csv_run(tmp_path)
    assert main(["inspect", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "converted trace.csv to run.mcap" in out
    assert "/pose/estimate" in out and "fault" in out
    m = read_mcap(tmp_path / "run.mcap")
    assert m.complete
    assert len(m.topic("/pose/estimate")) == 30 and len(m.topic("/control")) == 30
    assert m.topic("/pose/estimate")[-1].data.pose.position.x == pytest.approx(2.9)
    assert m.topic("/forces")[3].data["arms"]["right"]["F_e_n"] == [4.0, 5.0, 6.0]
    assert [x.data.message for x in m.topic("/log")][-1].startswith("fault")
    assert m.metadata["run"]["converted_from"] == "trace.csv"
    assert m.rate_hz("/control") == pytest.approx(15.0, rel=1e-4)          # trace times are 6 digits
    with pytest.raises(FileExistsError):
        csv_to_mcap(tmp_path)
    assert main(["inspect", str(tmp_path)]) == 0          # second time: reads the converted record
    assert "converted" not in capsys.readouterr().out


def test_inspect_no_convert_and_bad_dir(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _csv_run(tmp_path)
    assert main(["inspect", "--no-convert", str(tmp_path)]) == 0
    assert not (tmp_path / "run.mcap").exists()
    out = capsys.readouterr().out
    assert "faults (from summary.json" in out and "DRIVE_FAULT" in out
    assert main(["inspect", str(tmp_path / "nope")]) == 1
    assert load_run(tmp_path / "nope").summary is None


def test_a_cut_mcap_file_reads_up_to_its_last_complete_chunk(tmp_path: Path) -> None:
    _csv_run(tmp_path, n=300)
    full = read_mcap(csv_to_mcap(tmp_path))
    data = (tmp_path / "run.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) * 2 // 3])
    cut = read_mcap(tmp_path / "cut.mcap")
    assert not cut.complete and cut.error
    assert 0 <= len(cut.topic("/control")) <= len(full.topic("/control"))


@pytest.mark.parametrize(("text", "expected"), [("8765", ("127.0.0.1", 8765)), (":9000", ("127.0.0.1", 9000)),
                                                ("0.0.0.0:1", ("0.0.0.0", 1)), ("[::1]:5", ("::1", 5))])
def test_live_bind(text: str, expected: tuple[str, int]) -> None:
    assert parse_live_bind(text) == expected


@pytest.mark.parametrize("text", ["x", "host:", "1:70000", "h:-1"])
def test_live_bind_refused(text: str) -> None:
    with pytest.raises(ValueError):
        parse_live_bind(text)


# ------------------------------------------------------------------------------------------ recorder failures
def test_summary_goes_to_the_fallback_when_the_run_dir_cannot_be_written(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    rec = Recorder(blocker / "run", fallback_dir=tmp_path / "fallback", summary_interval_s=None)
    rec.offer(0.0, TraceRow(0.0, (0, 0, 0), 0, 0, (0, 0, 0), (0, 0, 0), (0, 0, 0), ((0, 0, 0), (0, 0, 0)), "IDLE"))
    summary = rec.close(completed=True)
    fallback = tmp_path / "fallback" / "run" / "summary.json"
    assert fallback.is_file()
    d = json.loads(fallback.read_text())
    assert d["summary_file"] == str(fallback) and d["completed"] is True
    assert rec.error is not None and "trace.csv" in rec.error
    assert any("summary.json" in e for e in summary.errors)


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_a_full_disk_is_an_error_with_its_reason(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "trace.csv").symlink_to("/dev/full")            # every write: ENOSPC
    rec = Recorder(run, summary_interval_s=None, flush_interval_s=0.05)
    rec.offer(0.0, TraceRow(0.0, (0, 0, 0), 0, 0, (0, 0, 0), (0, 0, 0), (0, 0, 0), ((0, 0, 0), (0, 0, 0)), "IDLE"))
    summary = rec.close()
    assert rec.error is not None and "No space left" in rec.error
    assert summary.errors == [rec.error] and summary.write_errors >= 1
    assert json.loads((run / "summary.json").read_text())["errors"] == [rec.error]


def test_daemon_run_whose_record_fails_is_unhealthy_and_exits_non_zero(tmp_path: Path) -> None:
    from iiwa_comanip.runtime.config import load_config
    from iiwa_comanip.runtime.daemon import EXIT_RECORD_FAILED, Daemon, DaemonOptions
    from iiwa_comanip.sim.mock_hardware import MockHardware

    blocker = tmp_path / "file"
    blocker.write_text("x")
    cfg = load_config(None)
    cfg = dataclasses.replace(cfg, recorder=dataclasses.replace(cfg.recorder, mcap="off",
                                                                fallback_directory=tmp_path / "fb"))
    seen: list[dict[str, object]] = []

    def watch(runtime: object, t: float) -> None:
        if t > 1.0 and not seen:
            seen.append(runtime.status(t))          # type: ignore[attr-defined]

    daemon = Daemon(cfg, DaemonOptions(hardware=MockHardware(), ui=False, realtime=False, max_time_s=2.0,
                                       run_dir=blocker / "run", on_cycle=watch))
    assert daemon.run() == EXIT_RECORD_FAILED
    st_ = seen[0]
    assert st_["healthy"] is False and st_["recorder"]["ok"] is False          # type: ignore[index]
    assert "trace.csv" in st_["recorder"]["error"]                              # type: ignore[index]
    assert st_["state"] == "IDLE" and st_["faults"] == []                       # fault-free run
    assert (tmp_path / "fb" / "run" / "summary.json").is_file()


# ------------------------------------------------------------------------------------------ MCAP queue bound
def test_a_full_mcap_queue_drops_and_counts_and_never_blocks_the_loop(tmp_path: Path) -> None:
    """#16 item 1: the loop's capture into a full queue (a writer that cannot keep up; here paused) drops
    the cycle and counts it, without waiting; the count is in the stats the summary and status report."""
    from iiwa_comanip.runtime.mcap_recorder import McapRecorder

    rec = McapRecorder(tmp_path, "always", ("left", "right"), rate_hz=200.0, queue_s=0.05)
    try:
        assert rec.queue_size == 16                       # max(16, 0.05 s x 200 Hz)
        rec.paused = True
        for k in range(40):                               # (a capture that waited would hang here)
            rec.capture(k * 0.005, {}, None, None, None, None, None, None)
        assert (rec.stats.cycles_captured, rec.stats.dropped) == (16, 24)
        assert rec.stats.as_dict()["dropped"] == 24
        rec._queue.clear()                                # placeholders: nothing for the writer to encode
    finally:
        stats = rec.close()
    assert stats.dropped == 24 and stats.error is None

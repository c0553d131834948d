"""#14 problem 1 as the operator met it: `run --hw mock --inject drive-fault@3`, then Reset over the
HTTP API. Reset used to be refused for ever ("fault condition still present"); now it clears the drive
fault and Start works. The reject counters are in /api/status and in summary.json.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from iiwa_comanip.timescale import timeout_scale

pytestmark = pytest.mark.slow

TOKEN = "reset-test-token-1234"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SCALE = timeout_scale()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(url: str, predicate, timeout_s: float) -> dict:
    end = time.monotonic() + timeout_s * SCALE
    st: dict = {}
    while time.monotonic() < end:
        try:
            r = httpx.get(url + "/api/status", timeout=2.0)
            if r.status_code == 200:
                st = r.json()
                if predicate(st):
                    return st
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise AssertionError(f"timed out; last status: {json.dumps(st)[:1500]}")


def test_reset_after_an_injected_drive_fault_and_start_works(tmp_path: Path) -> None:
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "IIWA_COMANIP_UI_TOKEN": TOKEN, "PYTHONUNBUFFERED": "1"}
    err = open(tmp_path / "stderr.log", "w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "iiwa_comanip", "run", "--hw", "mock", "--no-realtime", "--ui-bind",
         f"127.0.0.1:{port}", "--inject", "drive-fault@3", "--max-time", "120", "--run-dir", str(tmp_path / "run")],
        env=env, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=err)
    try:
        _wait(url, lambda st: "state" in st, 90.0)
        log = tmp_path / "stderr.log"
        end = time.monotonic() + 30.0 * SCALE
        while "mock fault injection: drive-fault" not in log.read_text() and time.monotonic() < end:
            time.sleep(0.1)
        st = _wait(url, lambda st: st["state"] == "FAULT", 10.0)
        time.sleep(0.5)
        text = log.read_text()
        assert "emcy: EMCY 0x2310" in text, text[-2000:]
        assert httpx.post(url + "/api/reset", headers=AUTH, timeout=5.0).status_code == 202
        st = _wait(url, lambda st: st["state"] == "IDLE", 10.0)
        assert st["last_command_result"]["accepted"] is True, st["last_command_result"]
        r = httpx.post(url + "/api/start", headers=AUTH, json={"path": "paper_route", "route": "forward"}, timeout=5.0)
        assert r.status_code == 202, r.text
        st = _wait(url, lambda st: st["state"] == "COMANIPULATING", 10.0)
        arm = st["inputs"]["arm_link"]
        assert arm["accepted"] > 0 and arm["rejected"] == arm["resync_pending"] and arm["bad_sender"] == 0
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30 * SCALE) == 0, log.read_text()[-3000:]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        err.close()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["inputs"]["arm_link"]["accepted"] > 0

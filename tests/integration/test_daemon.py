"""The daemon in a subprocess with a fake systemd notify socket.

READY arrives once the drives are enabled and arm samples arrive; WATCHDOG pings while the loop is
healthy and stop when the arm link is cut; SIGTERM ends it with exit 0 and the drives disabled.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow


class NotifySocket:
    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, str]] = []

    def drain_until(self, predicate, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            for line in data.decode().splitlines():
                self.messages.append((time.monotonic(), line))
            if predicate(self.messages):
                return True
        return predicate(self.messages)

    def times(self, key: str) -> list[float]:
        return [t for t, m in self.messages if m == key]


def start_daemon(tmp_path: Path, *extra: str) -> tuple[subprocess.Popen, NotifySocket]:
    notify = NotifySocket(tmp_path / "notify.sock")
    env = dict(os.environ, NOTIFY_SOCKET=str(tmp_path / "notify.sock"), WATCHDOG_USEC="200000",
               PYTHONUNBUFFERED="1")
    env.pop("WATCHDOG_PID", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "iiwa_comanip", "run", "--hw", "mock", "--no-ui", "--no-realtime",
         "--run-dir", str(tmp_path / "run"), *extra],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
    return proc, notify


def test_ready_watchdog_cut_and_sigterm(tmp_path: Path) -> None:
    proc, notify = start_daemon(tmp_path, "--inject", "arm-link-cut@3.0")
    try:
        assert notify.drain_until(lambda m: any(x == "READY=1" for _, x in m), 90.0), notify.messages
        t_ready = notify.times("READY=1")[0]
        # healthy: WATCHDOG=1 every ~100 ms (half of WATCHDOG_USEC)
        notify.drain_until(lambda m: False, 2.5)
        pings = [t for t in notify.times("WATCHDOG=1") if t > t_ready]
        assert len(pings) >= 10, len(pings)
        # the arm link is cut 3 s after READY: pings stop (allow the stale limit and a ping in flight)
        notify.drain_until(lambda m: False, 3.0)
        after = [t for t in notify.times("WATCHDOG=1") if t > t_ready + 3.6]
        assert after == [], f"{len(after)} watchdog pings after the arm link was cut"
        assert any(m.startswith("STATUS=FAULT") and "ARM_STALE" in m for _, m in notify.messages)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out[-3000:]
    assert notify.drain_until(lambda m: any(x == "STOPPING=1" for _, x in m), 2.0)
    assert "wheel drives disabled: " + ", ".join(["SWITCH ON DISABLED"] * 4) in out, out[-3000:]
    assert "controlled stop (signal SIGTERM)" in out
    assert (tmp_path / "run" / "summary.json").is_file()


def test_sigint_while_moving_stops_and_exits_zero(tmp_path: Path) -> None:
    proc, notify = start_daemon(tmp_path)
    try:
        assert notify.drain_until(lambda m: any(x == "READY=1" for _, x in m), 90.0)
        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out[-3000:]
    assert "controlled stop (signal SIGINT)" in out


def test_bad_config_is_one_line_without_traceback(tmp_path: Path) -> None:
    cfg = tmp_path / "robot.toml"
    from iiwa_comanip.resources import config_dir

    text = (config_dir() / "robot.toml").read_text().replace("rate_hz = 200.0", "rate_hx = 200.0")
    text = text.replace('directory = "paths"', f'directory = "{config_dir() / "paths"}"')
    text = text.replace('file = "profiles.toml"', f'file = "{config_dir() / "profiles.toml"}"')
    text = text.replace('tool = "tools/', f'tool = "{config_dir()}/tools/')
    cfg.write_text(text)
    res = subprocess.run([sys.executable, "-m", "iiwa_comanip", "run", "--hw", "mock", "--config", str(cfg)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 1
    assert "Traceback" not in res.stderr
    assert "rate_hx" in res.stderr and str(cfg) in res.stderr


@pytest.mark.parametrize("source", ["fused", "external"])
def test_localization_sources_come_up_without_a_pose_fault(tmp_path: Path, source: str) -> None:
    import shutil

    from iiwa_comanip.resources import config_dir

    cfg_dir = tmp_path / "config"
    shutil.copytree(config_dir(), cfg_dir, ignore=shutil.ignore_patterns("runs"))
    cfg = cfg_dir / "robot.toml"
    text = cfg.read_text().replace('source = "odometry"', f'source = "{source}"', 1)
    # a localization system with 100 ms of latency: its first poses are older than the fused source's
    # first cycle, so a source started with the loop would report POSE_STALE before any Start
    text = re.sub(r"^external_latency_s = .*$", "external_latency_s = 0.1", text, count=1, flags=re.M)
    # ... and room for a loaded machine's stalls on top of the 100 ms (0.2 s is meant for the robot)
    text = re.sub(r"^external_max_age_s = .*$", "external_max_age_s = 0.5", text, count=1, flags=re.M)
    cfg.write_text(text)
    proc, notify = start_daemon(tmp_path, "--config", str(cfg), "--max-time", "3")
    try:
        assert notify.drain_until(lambda m: any(x == "READY=1" for _, x in m), 90.0), notify.messages
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out[-3000:]
    assert "POSE_" not in out and "FAULT" not in out, out[-3000:]

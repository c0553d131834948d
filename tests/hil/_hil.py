"""Helpers of the HIL tests (imported by conftest.py and the tests)."""

from __future__ import annotations

import json
import queue
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

from iiwa_comanip.timescale import timeout_scale

HERE = Path(__file__).resolve().parent
#: the machine-speed factor (iiwa_comanip.timescale; tools/vcan-run: x20 under qemu software emulation)
TIME_SCALE = timeout_scale()


def scaled(seconds: float) -> float:
    """A duration [s] stretched for the emulation speed."""
    return seconds * TIME_SCALE


def hil_drive_config() -> dict[str, Any]:
    """A ``DriveConfig`` mapping with every duration stretched by the time scale (ratios kept)."""
    from iiwa_comanip.hw.drives import DriveConfig
    base = DriveConfig()
    keys = ("master_heartbeat_period_s", "master_heartbeat_timeout_s", "drive_heartbeat_period_s",
            "drive_heartbeat_timeout_s", "rpdo_timeout_s", "tpdo_timeout_s", "bootup_timeout_s",
            "sdo_timeout_s", "transition_timeout_s", "stop_timeout_s")
    data: dict[str, Any] = {k: getattr(base, k) * TIME_SCALE for k in keys}
    data["cycle_hz"] = base.cycle_hz / TIME_SCALE
    return data


class Peer:
    """A child process speaking JSON lines on stdout (see peer.py); stderr goes to a log file."""

    def __init__(self, argv: list[str], log_path: Path, env: dict[str, str] | None = None) -> None:
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log,
                                     text=True, bufsize=1, cwd=HERE.parent.parent, env=env)
        self._lines: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._lines.put(line.rstrip("\n"))
        self._lines.put(None)

    def line(self, timeout_s: float) -> str:
        try:
            line = self._lines.get(timeout=timeout_s)
        except queue.Empty:
            raise AssertionError(f"no output within {timeout_s:g} s; stderr: {self.stderr()}") from None
        if line is None:
            raise AssertionError(f"process ended (exit {self.proc.wait()}); stderr: {self.stderr()}")
        return line

    def json(self, timeout_s: float) -> dict:
        while True:
            line = self.line(timeout_s)
            if line.startswith("{"):
                return json.loads(line)

    def ask(self, command: str, timeout_s: float | None = None) -> dict:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return self.json(timeout_s if timeout_s is not None else scaled(5.0))

    def stderr(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")[-3000:]

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                if self.proc.stdin:
                    self.proc.stdin.write("quit\n")
                    self.proc.stdin.flush()
            except (BrokenPipeError, OSError):
                pass
            try:
                self.proc.wait(timeout=scaled(3.0))
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()


def wait_until(predicate, timeout_s: float, poll_s: float = 0.05):
    """Poll ``predicate()`` until it returns a truthy value (returned) or ``timeout_s`` passes (None)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            return None
        time.sleep(poll_s)

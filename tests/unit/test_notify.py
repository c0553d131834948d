"""Notifier against a real AF_UNIX datagram socket standing in for systemd."""

from __future__ import annotations

import logging
import os
import socket
from pathlib import Path
from collections.abc import Iterator

import pytest

from iiwa_comanip.runtime.notify import Notifier, WatchdogPinger, watchdog_period_s


@pytest.fixture
def systemd(tmp_path: Path) -> Iterator[tuple[str, socket.socket]]:
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(1.0)
    yield path, sock
    sock.close()


def recv(sock: socket.socket) -> str:
    return sock.recv(4096).decode()


def test_protocol_messages_arrive(systemd: tuple[str, socket.socket]) -> None:
    path, sock = systemd
    n = Notifier(env={"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready("drives enabled")
    assert recv(sock) == "READY=1\nSTATUS=drives enabled"
    n.status("line one\nline two")
    assert recv(sock) == "STATUS=line one line two"
    n.watchdog()
    assert recv(sock) == "WATCHDOG=1"
    n.extend_timeout(2.5)
    assert recv(sock) == "EXTEND_TIMEOUT_USEC=2500000"
    n.stopping()
    assert recv(sock) == "STOPPING=1"
    assert (n.sent, n.errors) == (5, 0)
    n.close()


def test_abstract_namespace_address() -> None:
    name = f"iiwa-comanip-test-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(1.0)
    try:
        n = Notifier(env={"NOTIFY_SOCKET": "@" + name})
        assert n.watchdog()
        assert recv(sock) == "WATCHDOG=1"
    finally:
        sock.close()


def test_without_notify_socket_everything_is_a_noop() -> None:
    n = Notifier(env={})
    assert not n.enabled
    assert n.ready() is False and n.watchdog() is False
    assert (n.sent, n.errors) == (0, 0)


def test_missing_socket_is_counted_and_logged_once(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    n = Notifier(env={"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    with caplog.at_level(logging.WARNING, logger="iiwa_comanip.runtime.notify"):
        results = [n.watchdog() for _ in range(5)]
    assert results == [False] * 5
    assert n.errors == 5 and n.sent == 0
    assert len(caplog.records) == 1 and "gone.sock" in caplog.records[0].getMessage()


def test_full_receiver_never_blocks(systemd: tuple[str, socket.socket]) -> None:
    """Nobody reads the socket: sends fail with EAGAIN once the queue is full instead of blocking."""
    path, sock = systemd
    n = Notifier(env={"NOTIFY_SOCKET": path})
    payload = "STATUS=" + "x" * 2000
    for _ in range(5000):
        if not n.send(payload):
            break
    assert n.errors >= 1 and n.sent > 0


def test_watchdog_period_from_environment() -> None:
    assert watchdog_period_s({"WATCHDOG_USEC": "3000000"}) == 3.0
    assert watchdog_period_s({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid())}) == 3.0
    assert watchdog_period_s({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "1"}, pid=42) is None
    assert watchdog_period_s({}) is None
    assert watchdog_period_s({"WATCHDOG_USEC": "abc"}) is None
    assert watchdog_period_s({"WATCHDOG_USEC": "0"}) is None


def test_watchdog_pinger_pings_at_half_period_only_while_healthy(systemd: tuple[str, socket.socket]) -> None:
    path, sock = systemd
    n = Notifier(env={"NOTIFY_SOCKET": path})
    p = WatchdogPinger(n, period_s=2.0)
    assert p.interval_s == 1.0 and p.active
    pinged = []
    for i in range(600):                 # 200 Hz for 3 s, healthy
        if p.update(i * 0.005, healthy=True):
            pinged.append(i)
    assert pinged == [0, 200, 400]
    assert not any(p.update(3.0 + 0.005 * i, healthy=False) for i in range(400))   # unhealthy: silence
    assert p.update(5.0, healthy=True)
    assert p.pings == 4
    msgs = [recv(sock) for _ in range(4)]
    assert msgs == ["WATCHDOG=1"] * 4

"""A minimal client of the systemd notify protocol (``sd_notify(3)``) over ``$NOTIFY_SOCKET``.

The protocol: newline-separated ``KEY=VALUE`` assignments in one datagram on the AF_UNIX socket named by
``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace). We use ``READY=1`` (start-up done:
drives enabled and arm samples arriving), ``STATUS=<text>`` (shown by ``systemctl status``),
``WATCHDOG=1`` (keep-alive, only while the loop is healthy), ``STOPPING=1`` and
``EXTEND_TIMEOUT_USEC=<us>`` (a slow start-up step).

Without ``$NOTIFY_SOCKET`` (run in the foreground, tests) every call is a no-op. Sends are non-blocking:
if the socket is full or gone the message is dropped, the error counted and logged once; nothing here
ever blocks or raises into the control loop.

``$WATCHDOG_USEC`` gives the watchdog period; it applies to us only if ``$WATCHDOG_PID`` is unset or our
pid. systemd recommends pinging at half the period: :class:`WatchdogPinger` does that from the loop.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

__all__ = ["Notifier", "WatchdogPinger", "watchdog_period_s"]

log = logging.getLogger(__name__)


def _address(raw: str) -> str | bytes:
    """``@name`` -> the abstract socket ``\\0name``; anything else is a filesystem path."""
    if raw.startswith("@"):
        return b"\0" + raw[1:].encode()
    return raw


def watchdog_period_s(env: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """The service watchdog period [s] from ``$WATCHDOG_USEC``, or ``None`` if there is none for this process."""
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC", "")
    if not usec:
        return None
    wpid = env.get("WATCHDOG_PID", "")
    if wpid:
        try:
            if int(wpid) != (os.getpid() if pid is None else pid):
                return None
        except ValueError:
            return None
    try:
        value = int(usec)
    except ValueError:
        log.warning("ignoring malformed WATCHDOG_USEC=%r", usec)
        return None
    return value / 1e6 if value > 0 else None


class Notifier:
    """Send notify messages to systemd; a no-op when ``$NOTIFY_SOCKET`` is unset.

    ``socket_path`` overrides ``$NOTIFY_SOCKET`` (tests). ``sent`` and ``errors`` count datagrams.
    """

    def __init__(self, socket_path: str | None = None, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        raw = socket_path if socket_path is not None else env.get("NOTIFY_SOCKET", "")
        self.socket_path = raw or None
        self._address = _address(raw) if raw else None
        self._sock: socket.socket | None = None
        self._logged_error = False
        self.sent = 0
        self.errors = 0
        if self._address is not None:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            except OSError as exc:
                self._error(exc)

    @property
    def enabled(self) -> bool:
        """Whether messages go anywhere (``$NOTIFY_SOCKET`` set and the socket created)."""
        return self._sock is not None

    def send(self, *assignments: str) -> bool:
        """Send ``KEY=VALUE`` assignments in one datagram; returns whether it was sent. Never raises."""
        if self._sock is None or self._address is None:
            return False
        try:
            self._sock.sendto("\n".join(assignments).encode("utf-8", "replace"), self._address)
        except OSError as exc:               # EAGAIN (queue full), ENOENT/ECONNREFUSED (systemd gone), ...
            self._error(exc)
            return False
        self.sent += 1
        return True

    def _error(self, exc: OSError) -> None:
        self.errors += 1
        if not self._logged_error:
            self._logged_error = True
            log.warning("systemd notify to %s failed: %s (further failures are only counted)",
                        self.socket_path, exc)

    # -- protocol -------------------------------------------------------------------------------------------
    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (and a status text): start-up is complete."""
        return self.send("READY=1", *(() if status is None else (_status(status),)))

    def status(self, text: str) -> bool:
        """``STATUS=<text>`` (one line; newlines become spaces)."""
        return self.send(_status(text))

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: the service is alive. Send only while the loop is healthy."""
        return self.send("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1``: shutdown has begun."""
        return self.send("STOPPING=1", *(() if status is None else (_status(status),)))

    def extend_timeout(self, seconds: float) -> bool:
        """``EXTEND_TIMEOUT_USEC``: a start-up or stop step needs ``seconds`` more."""
        return self.send(f"EXTEND_TIMEOUT_USEC={max(0, int(seconds * 1e6))}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _status(text: str) -> str:
    return "STATUS=" + text.replace("\r", " ").replace("\n", " ")


class WatchdogPinger:
    """Rate-limit ``WATCHDOG=1`` to once per ``interval_s`` (default: half the watchdog period).

    The loop calls :meth:`update` every cycle with its time and health; a ping goes out only when healthy
    and due, so a stalled or faulted loop stops pinging and systemd restarts the service. O(1), no
    allocation unless a ping is sent.
    """

    def __init__(self, notifier: Notifier, period_s: float | None = None, interval_s: float | None = None) -> None:
        self.notifier = notifier
        self.period_s = watchdog_period_s() if period_s is None and interval_s is None else period_s
        if interval_s is None:
            interval_s = self.period_s / 2.0 if self.period_s else None
        self.interval_s = interval_s
        self._next_s: float | None = None
        self.pings = 0

    @property
    def active(self) -> bool:
        return self.interval_s is not None and self.notifier.enabled

    def update(self, now_s: float, healthy: bool) -> bool:
        """Ping if healthy and at least ``interval_s`` since the last ping; returns whether it pinged."""
        if not healthy or self.interval_s is None:
            return False
        if self._next_s is not None and now_s < self._next_s:
            return False
        self._next_s = now_s + self.interval_s
        if self.notifier.watchdog():
            self.pings += 1
            return True
        return False

"""UDP datagram plumbing shared by the arm link (:mod:`~iiwa_comanip.hw.armlink`) and the pose
stream (:mod:`~iiwa_comanip.hw.pose_stream`): the non-blocking sender and receiver sockets, the
sequence-number order, the reject reasons both protocols share, and the clock-offset estimate."""

from __future__ import annotations

import math
import socket
from typing import Self
from collections.abc import Callable

from iiwa_comanip.errors import HardwareError

#: sequence numbers are uint32 and wrap around
SEQ_MOD = 1 << 32
_SEQ_HALF = 1 << 31

# Reject reasons common to both protocols (also the names of their stats counters).
BAD_SIZE = "bad_size"
BAD_MAGIC = "bad_magic"
BAD_VERSION = "bad_version"
BAD_CRC = "bad_crc"
NON_FINITE = "non_finite"


def seq_newer(seq: int, last: int) -> bool:
    """Serial-number order (RFC 1982) on uint32: ``seq`` is newer than ``last``.

    ``(seq - last) mod 2**32`` in ``[1, 2**31)``; so 0 follows 2**32 - 1.
    """
    d = (seq - last) % SEQ_MOD
    return 0 < d < _SEQ_HALF


class ClockOffset:
    """``receiver clock - sender clock`` of the fastest datagram seen (NTP-style minimum) [s].

    The clocks are not synchronized; the minimum of ``raw = recv_s - stamp_s`` over the datagrams
    is the offset plus the smallest transit delay. So that drift between the two computers'
    clocks is followed, the estimate relaxes upward by ``drift_rate`` s per s between updates:
    ``offset_k = min(raw_k, offset_{k-1} + drift_rate * (t_k - t_{k-1}))``. ``inf`` until the first
    datagram and after :meth:`reset` (a sender restart).
    """

    __slots__ = ("drift_rate", "offset_s", "_t_s")

    def __init__(self, drift_rate: float = 1e-3) -> None:
        self.drift_rate = float(drift_rate)
        self.offset_s = math.inf
        self._t_s = 0.0

    def reset(self) -> None:
        self.offset_s = math.inf

    def update(self, now_s: float, raw_offset_s: float) -> float:
        """Take one datagram's ``recv_s - stamp_s`` at receiver time ``now_s``; the new estimate."""
        if self.offset_s != math.inf:
            self.offset_s += self.drift_rate * max(0.0, now_s - self._t_s)
        self._t_s = now_s
        if raw_offset_s < self.offset_s:
            self.offset_s = raw_offset_s
        return self.offset_s


class DatagramSender:
    """Sends datagrams to one address without ever blocking or raising on a full buffer.

    ``send_raw`` counts a failed datagram in :attr:`send_errors` and returns False; tests use it
    for malformed datagrams. ``error`` builds the exception raised when the socket cannot be opened.
    """

    def __init__(self, host: str, port: int, what: str,
                 error: Callable[[str], HardwareError] = HardwareError) -> None:
        self._addr = (host, int(port))
        self.sent = 0
        self.send_errors = 0
        try:
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._sock.setblocking(False)
        except OSError as exc:
            raise error(f"{what}: cannot open a UDP socket to {host}:{port}: {exc}") from exc

    def send_raw(self, datagram: bytes) -> bool:
        """Send any bytes; False (and counted) if the socket refused them."""
        try:
            self._sock.sendto(datagram, self._addr)
        except OSError:
            self.send_errors += 1
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class DatagramReceiver:
    """A non-blocking UDP socket bound to ``bind_host:port`` (``port=0`` picks a free one).

    Subclasses drain ``self._sock`` in their ``poll``. ``error`` builds the exception raised when
    the socket cannot be bound; ``rcvbuf_bytes`` sets ``SO_RCVBUF`` when given.
    """

    def __init__(self, bind_host: str, port: int, what: str,
                 error: Callable[[str], HardwareError] = HardwareError, *,
                 rcvbuf_bytes: int | None = None) -> None:
        try:
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            if rcvbuf_bytes:
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(rcvbuf_bytes))
            self._sock.bind((bind_host, int(port)))
            self._sock.setblocking(False)
        except OSError as exc:
            raise error(f"{what}: cannot bind UDP {bind_host}:{port}: {exc}") from exc

    @property
    def port(self) -> int:
        """The bound UDP port."""
        return int(self._sock.getsockname()[1])

    def fileno(self) -> int:
        return self._sock.fileno()

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

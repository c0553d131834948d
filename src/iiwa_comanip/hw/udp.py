"""A non-blocking UDP datagram sender shared by the arm link and the pose stream senders."""

from __future__ import annotations

import socket
from typing import Callable

from iiwa_comanip.errors import HardwareError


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

    def __enter__(self) -> DatagramSender:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

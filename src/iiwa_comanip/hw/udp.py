"""UDP datagram plumbing shared by the arm link (:mod:`~iiwa_comanip.hw.armlink`) and the pose
stream (:mod:`~iiwa_comanip.hw.pose_stream`): the non-blocking sender and receiver sockets, the
checks that make an input authentic (sender address, HMAC-SHA256 tag, sequence continuity, stamp
plausibility), the reject reasons both protocols share, and the clock-offset estimate.

The checks of one stream, in the order a receiver applies them (each reject is counted, none raises):

1. :class:`SenderFilter` -- the datagram's source address is one the config accepts (``bad_sender``);
2. with a key (:func:`load_key_file`), the datagram carries a valid HMAC-SHA256 tag (``bad_auth``);
   every other property is only looked at once the sender is proven to hold the key;
3. the protocol's own format checks (size, magic, version, CRC-32, finite values, ...);
4. :class:`StreamGuard` -- the sequence number continues the stream (``reordered``, ``seq_jump``,
   ``resync_pending``) and the stamp is plausible on the receiver's clock (``bad_stamp``, ``stale``).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import logging
import math
import os
import socket
import stat
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Protocol, Self

from iiwa_comanip.errors import HardwareError, KeyFileError

log = logging.getLogger(__name__)

#: sequence numbers are uint32 and wrap around
SEQ_MOD = 1 << 32
_SEQ_HALF = 1 << 31

# Reject reasons common to both protocols (also the names of their stats counters).
BAD_SIZE = "bad_size"
BAD_MAGIC = "bad_magic"
BAD_VERSION = "bad_version"
BAD_CRC = "bad_crc"
NON_FINITE = "non_finite"
BAD_SENDER = "bad_sender"          #: source address not in the accepted senders
BAD_AUTH = "bad_auth"              #: HMAC tag missing, wrong, or present without a configured key
REORDERED = "reordered"            #: sequence number not newer than the last accepted one (duplicate, late)
SEQ_JUMP = "seq_jump"              #: sequence number further ahead than max_jump while the stream is live
RESYNC_PENDING = "resync_pending"  #: held back while a new sequence position proves its continuity
BAD_STAMP = "bad_stamp"            #: stamp in the future of the receiver's clock estimate
STALE = "stale"                    #: transit delay above the stream's limit
#: returned by :meth:`StreamGuard.admit` for a datagram accepted at a new sequence position
RESYNCED = "resyncs"

#: HMAC-SHA256 tag length [bytes]
TAG_SIZE = 32
#: shortest accepted key [bytes] (RFC 2104: at least the hash output is recommended, 32 for SHA-256)
MIN_KEY_BYTES = 16


class InputStats(Protocol):
    """What every input's counters offer the daemon's status and the run summary."""

    def as_dict(self) -> dict[str, int]: ...


def seq_newer(seq: int, last: int) -> bool:
    """Serial-number order (RFC 1982) on uint32: ``seq`` is newer than ``last``.

    ``(seq - last) mod 2**32`` in ``[1, 2**31)``; so 0 follows 2**32 - 1.
    """
    d = (seq - last) % SEQ_MOD
    return 0 < d < _SEQ_HALF


# ------------------------------------------------------------------------------------------ senders
class SenderFilter:
    """The source addresses a receiver accepts: IPv4/IPv6 addresses or networks (``"10.0.0.0/24"``).

    ``allows`` is called per datagram; verdicts are cached per address string (the cache is cleared
    when it holds 256 entries, so a flood from many addresses cannot grow it).
    """

    __slots__ = ("networks", "_cache")

    def __init__(self, allowed: Sequence[str]) -> None:
        if isinstance(allowed, str):
            raise TypeError("SenderFilter takes a sequence of addresses, not one string")
        nets = []
        for text in allowed:
            try:
                nets.append(ipaddress.ip_network(str(text).strip(), strict=False))
            except ValueError as exc:
                raise ValueError(f"{text!r} is not an IP address or network ({exc})") from None
        if not nets:
            raise ValueError("at least one accepted sender address (\"0.0.0.0/0\" accepts any IPv4 sender)")
        self.networks: tuple[ipaddress.IPv4Network | ipaddress.IPv6Network, ...] = tuple(nets)
        self._cache: dict[str, bool] = {}

    def allows(self, host: str) -> bool:
        """True if ``host`` (the address part of ``recvfrom``) is accepted."""
        verdict = self._cache.get(host)
        if verdict is None:
            try:
                addr = ipaddress.ip_address(host.split("%", 1)[0])
            except ValueError:
                verdict = False
            else:
                verdict = any(addr.version == n.version and addr in n for n in self.networks)
            if len(self._cache) >= 256:
                self._cache.clear()
            self._cache[host] = verdict
        return verdict

    def __repr__(self) -> str:
        return f"SenderFilter({[str(n) for n in self.networks]!r})"


# ------------------------------------------------------------------------------------------ keys
def load_key_file(path: str | os.PathLike[str]) -> bytes:
    """The HMAC key in ``path``: hexadecimal text (whitespace and ``#`` comment lines ignored), at
    least :data:`MIN_KEY_BYTES` bytes. The file must not be readable or writable by group or others
    (``chmod 600``). Raises :class:`~iiwa_comanip.errors.KeyFileError` naming the file and the problem.

    Make one with ``python3 -c "import secrets; print(secrets.token_hex(32))" > FILE && chmod 600 FILE``.
    """
    p = Path(path)
    try:
        st = p.stat()
        if not stat.S_ISREG(st.st_mode):
            raise KeyFileError(str(p), "not a regular file")
        if st.st_mode & 0o077:
            raise KeyFileError(str(p), f"mode {stat.S_IMODE(st.st_mode):04o} lets group or others read or "
                               "write the key (chmod 600)")
        text = p.read_text(encoding="ascii")
    except OSError as exc:
        raise KeyFileError(str(p), exc.strerror or str(exc)) from None
    except UnicodeDecodeError:
        raise KeyFileError(str(p), "not ASCII text: the key is written in hexadecimal") from None
    digits = "".join(line.split("#", 1)[0].strip() for line in text.splitlines()).replace(" ", "")
    try:
        key = bytes.fromhex(digits)
    except ValueError:
        raise KeyFileError(str(p), "not hexadecimal (two hex digits per key byte)") from None
    if len(key) < MIN_KEY_BYTES:
        raise KeyFileError(str(p), f"{len(key)}-byte key: at least {MIN_KEY_BYTES} bytes "
                           f"({2 * MIN_KEY_BYTES} hex digits) are needed")
    return key


def tag(key: bytes, data: bytes | bytearray | memoryview) -> bytes:
    """HMAC-SHA256 of ``data`` with ``key`` (:data:`TAG_SIZE` bytes)."""
    return hmac.digest(key, data, hashlib.sha256)


def tag_ok(key: bytes, data: bytes | bytearray | memoryview, received: bytes | bytearray | memoryview) -> bool:
    """``received`` is the HMAC-SHA256 tag of ``data`` (constant-time comparison)."""
    return hmac.compare_digest(hmac.digest(key, data, hashlib.sha256), received)


# ------------------------------------------------------------------------------------------ clock
class ClockOffset:
    """``receiver clock - sender clock`` plus the smallest transit delay [s], robust to outliers.

    The clocks are not synchronized: a datagram's ``raw = recv_s - stamp_s`` is the offset plus its
    transit delay, so the fastest datagrams give the offset (NTP-style minimum). A plain minimum is
    dragged by one datagram stamped in the future and stays there. Here the estimate is an order
    statistic that needs ``agree`` samples: of the last ``window`` raw offsets (``n`` of them so far),
    the ``r``-th smallest with ``r = min(agree, ceil(n / 2))`` (the median while few have arrived),

        q_k = r-th smallest of {raw_(k-window+1) .. raw_k},
        offset_k = min(q_k, offset_(k-1) + drift_rate * (t_k - t_(k-1)))   once n > 2 agree - 1
                   (offset_k = q_k before: the estimate is not established yet),

    so fewer than ``agree`` far-off stamps within a window move nothing (from the third datagram
    on, one outlier of either sign does not). It falls with ``agree`` agreeing samples and rises at
    most ``drift_rate`` s per s (clock drift between the computers is followed; a stream that
    becomes uniformly late shows its extra delay). :meth:`relearn` forgets that rate limit and
    takes ``q_k`` (after a second of late datagrams, see :class:`StreamGuard`); ``inf`` before the
    first datagram and after :meth:`reset` without a seed.
    """

    __slots__ = ("drift_rate", "agree", "offset_s", "_t_s", "_window")

    def __init__(self, drift_rate: float = 1e-3, *, window: int = 16, agree: int = 3) -> None:
        if not 1 <= agree <= window:
            raise ValueError(f"ClockOffset: agree = {agree} must be in 1..window = {window}")
        self.drift_rate = float(drift_rate)
        self.agree = int(agree)
        self.offset_s = math.inf
        self._t_s = 0.0
        self._window: deque[float] = deque(maxlen=int(window))

    @property
    def window(self) -> int:
        return self._window.maxlen or 0

    def _quantile(self) -> float:
        w = self._window
        n = len(w)
        if not n:
            return math.inf
        return sorted(w)[min(self.agree, (n + 1) // 2) - 1]

    def reset(self, now_s: float = 0.0, seed: Sequence[float] = ()) -> None:
        """Forget everything (a new sender clock); with ``seed`` raw offsets, start from them."""
        self._window.clear()
        self._window.extend(seed)
        self._t_s = now_s
        self.offset_s = self._quantile()

    def update(self, now_s: float, raw_offset_s: float) -> float:
        """Take one datagram's ``recv_s - stamp_s`` at receiver time ``now_s``; the new estimate."""
        established = len(self._window) >= 2 * self.agree - 1
        self._window.append(raw_offset_s)
        q = self._quantile()
        if established:
            relaxed = self.offset_s + self.drift_rate * max(0.0, now_s - self._t_s)
            q = min(q, relaxed)
        self._t_s = now_s
        self.offset_s = q
        return q

    def relearn(self) -> float:
        """Take the window's order statistic as the estimate, without the rise limit."""
        self.offset_s = self._quantile()
        return self.offset_s


# ------------------------------------------------------------------------------------------ one stream
class StreamGuard:
    """Sequence continuity and stamp plausibility of one datagram stream (one arm, the pose stream).

    **Sequence** (uint32, RFC 1982 order). With ``d = (seq - last) mod 2**32``, a datagram is
    accepted on the current position if ``1 <= d <= max_jump``. Otherwise it is refused
    (``reordered`` if it is not newer, ``seq_jump`` if it is further ahead) and becomes a resync
    candidate: a new position is adopted only when (a) nothing was accepted on the current one for
    ``resync_after_s`` (the sender stopped or restarted) and (b) ``resync_count`` consecutive
    candidates arrived in order, each 1..``max_jump`` ahead of the previous one, with no datagram
    accepted on the current position in between. A forger jumping ahead while the genuine stream
    is alive never gets there: every genuine datagram breaks its chain. The first position of a
    stream is adopted the same way (without condition a). While (a) holds, candidates are counted
    as ``resync_pending``.

    **Stamp**: ``delay = (now_s - stamp_s) - offset`` with the robust :class:`ClockOffset` (the
    datagram's raw offset enters the estimate first). ``delay < -max_early_s`` (stamped in the
    future) is refused as ``bad_stamp``; ``delay > max_delay_s`` as ``stale`` when ``reject_stale``
    (the arm link), else accepted (the pose stream: the pose source judges age). When every datagram
    on the current position for ``relearn_after_s`` (and at least ``window`` of them) was later than
    ``max_delay_s``, the estimate is relearnt (:meth:`ClockOffset.relearn`, counted in
    :attr:`relearns`): the way back from an estimate dragged by ``agree`` or more forged stamps. A
    resync restarts the clock estimate from the candidates' raw offsets (a restarted sender may
    have a new clock).

    :meth:`admit` returns ``None`` (accepted), :data:`RESYNCED` (accepted at a new position) or a
    reject reason; state changes only for accepted datagrams, candidates and the clock window.
    """

    __slots__ = ("max_jump", "resync_count", "resync_after_s", "max_early_s", "max_delay_s", "reject_stale",
                 "relearn_after_s", "clock", "last_seq", "last_t_s", "relearns", "_cand_seq", "_cand_raw",
                 "_late_n", "_late_t0")

    def __init__(self, *, max_jump: int = 100, resync_count: int = 3, resync_after_s: float = 0.05,
                 max_early_s: float = 0.05, max_delay_s: float = 0.05, reject_stale: bool = True,
                 relearn_after_s: float = 1.0, drift_rate: float = 1e-3, window: int = 16,
                 agree: int = 3) -> None:
        if not 1 <= max_jump < _SEQ_HALF:
            raise ValueError(f"max_jump = {max_jump}: in 1..2**31 - 1")
        if not 1 <= resync_count <= window:
            raise ValueError(f"resync_count = {resync_count}: in 1..window = {window}")
        for name, v in (("resync_after_s", resync_after_s), ("max_early_s", max_early_s),
                        ("max_delay_s", max_delay_s), ("relearn_after_s", relearn_after_s)):
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} = {v!r}: a finite number > 0")
        self.max_jump = int(max_jump)
        self.resync_count = int(resync_count)
        self.resync_after_s = float(resync_after_s)
        self.max_early_s = float(max_early_s)
        self.max_delay_s = float(max_delay_s)
        self.reject_stale = bool(reject_stale)
        self.relearn_after_s = float(relearn_after_s)
        self.clock = ClockOffset(drift_rate, window=window, agree=agree)
        self.last_seq = -1                  #: -1: no position yet
        self.last_t_s = -math.inf           #: receiver time of the last accepted datagram [s]
        self.relearns = 0
        self._cand_seq = -1
        self._cand_raw: deque[float] = deque(maxlen=window)   # raw offsets of the candidates in a row (last window)
        self._late_n = 0
        self._late_t0 = 0.0

    @property
    def synced(self) -> bool:
        """A position has been adopted (the stream delivered ``resync_count`` datagrams in order)."""
        return self.last_seq >= 0

    def admit(self, seq: int, now_s: float, raw_offset_s: float) -> str | None:
        """Judge one well-formed, authentic datagram (see the class docstring)."""
        last = self.last_seq
        d = 0
        if last >= 0:
            d = (seq - last) % SEQ_MOD
            if 1 <= d <= self.max_jump:
                return self._judge_stamp(seq, now_s, raw_offset_s, resync=False)
        # a resync candidate
        cand = self._cand_seq
        if not (cand >= 0 and 1 <= (seq - cand) % SEQ_MOD <= self.max_jump):
            self._cand_raw.clear()
        self._cand_raw.append(raw_offset_s)
        self._cand_seq = seq
        quiet = last < 0 or now_s - self.last_t_s >= self.resync_after_s
        if quiet and len(self._cand_raw) >= self.resync_count:
            self.clock.reset(now_s, self._cand_raw)
            self._late_n = 0
            return self._judge_stamp(seq, now_s, raw_offset_s, resync=True, seeded=True)
        if quiet:
            return RESYNC_PENDING
        return REORDERED if d == 0 or d >= _SEQ_HALF else SEQ_JUMP

    def _judge_stamp(self, seq: int, now_s: float, raw: float, *, resync: bool, seeded: bool = False) -> str | None:
        clock = self.clock
        offset = clock.offset_s if seeded else clock.update(now_s, raw)
        delay = raw - offset
        if delay > self.max_delay_s:
            if self._late_n == 0:
                self._late_t0 = now_s
            self._late_n += 1
            if self._late_n >= clock.window and now_s - self._late_t0 >= self.relearn_after_s:
                self._late_n = 0
                self.relearns += 1
                delay = raw - clock.relearn()
        else:
            self._late_n = 0
        if delay < -self.max_early_s:
            return BAD_STAMP
        if delay > self.max_delay_s and self.reject_stale:
            return STALE
        first = self.last_seq < 0
        self.last_seq = seq
        self.last_t_s = now_s
        self._cand_seq = -1
        self._cand_raw.clear()
        return RESYNCED if resync and not first else None

    def forget(self) -> None:
        """Back to the start: no position, no clock estimate."""
        self.last_seq = -1
        self.last_t_s = -math.inf
        self._cand_seq = -1
        self._cand_raw.clear()
        self._late_n = 0
        self.clock.reset()


# ------------------------------------------------------------------------------------------ sockets
class DatagramSender:
    """Sends datagrams to one address without ever blocking or raising on a full buffer.

    ``send_raw`` counts a failed datagram in :attr:`send_errors` and returns False; tests use it
    for malformed datagrams. ``error`` builds the exception raised when the socket cannot be opened.
    ``source_host`` binds the sending socket to that local address (a host with several addresses).
    """

    def __init__(self, host: str, port: int, what: str,
                 error: Callable[[str], HardwareError] = HardwareError, *, source_host: str | None = None) -> None:
        self._addr = (host, int(port))
        self.sent = 0
        self.send_errors = 0
        try:
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            if source_host is not None:
                self._sock.bind((source_host, 0))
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


class ReceiveCounters(Protocol):
    """The counters :meth:`DatagramReceiver._datagrams` keeps (a receiver's stats dataclass)."""

    received: int
    bad_sender: int
    socket_errors: int


class DatagramReceiver:
    """A non-blocking UDP socket bound to ``bind_host:port`` (``port=0`` picks a free one).

    Subclasses drain it in their ``poll`` through :meth:`_datagrams`, which reads every pending
    datagram and drops those from senders ``senders`` does not allow. ``error`` builds the exception
    raised when the socket cannot be bound; ``rcvbuf_bytes`` sets ``SO_RCVBUF`` when given;
    ``senders_key`` is the config key named in the log line about the first refused sender.
    """

    def __init__(self, bind_host: str, port: int, what: str,
                 error: Callable[[str], HardwareError] = HardwareError, *,
                 rcvbuf_bytes: int | None = None, senders: SenderFilter | None = None,
                 senders_key: str = "allowed_senders") -> None:
        self.senders = senders if senders is not None else SenderFilter(["0.0.0.0/0", "::/0"])
        self._what = what
        self._senders_key = senders_key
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

    def _datagrams(self, buf: bytearray, stats: ReceiveCounters, max_n: int) -> Iterator[int]:
        """The length of each pending datagram (at most ``max_n``) from an accepted sender, read into
        ``buf``; never blocks, never raises (socket errors and refused senders are counted)."""
        recvfrom_into = self._sock.recvfrom_into
        allows = self.senders.allows
        for _ in range(max_n):
            try:
                n, addr = recvfrom_into(buf)
            except BlockingIOError:
                return
            except OSError:
                stats.socket_errors += 1
                return
            stats.received += 1
            if not allows(addr[0]):
                if not stats.bad_sender:
                    log.warning("%s: datagram from %s refused: not in the accepted senders (config %s); further "
                                "ones are only counted (bad_sender)", self._what, addr[0], self._senders_key)
                stats.bad_sender += 1
                continue
            yield n

    def fileno(self) -> int:
        return self._sock.fileno()

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

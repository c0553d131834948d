"""UDP external pose stream: the workshop's localization system tells the robot where it is.

The localization system (laser localization, motion capture, markers) sends one datagram per
pose estimate (typically 10-50 Hz) to the robot computer. Fixed, little-endian format,
documented in ``hw/pose_stream.md``::

    offset size  type        field
    0      4     char[4]     magic  b"IPOS"
    4      1     uint8       version (1)
    5      1     uint8       flags: bit 0 = localized (the pose is valid); other bits 0
    6      2     uint16      reserved, 0
    8      4     uint32      sequence number (wraps around at 2**32)
    12     8     float64     stamp [s]: when the pose was valid (measurement time), sender's clock
    20     8     float64     age [s]: send time - stamp, as the sender knows it (>= 0; 0 if unknown)
    28     8     float64     x [m]       map_H_base, map (workshop) frame, REP-103
    36     8     float64     y [m]
    44     8     float64     yaw [rad]   counter-clockwise, any range (wrapped by the receiver)
    52     8     float64     var_xx [m^2]  covariance of (x, y), map frame
    60     8     float64     var_xy [m^2]
    68     8     float64     var_yy [m^2]
    76     8     float64     var_yaw [rad^2]
    84     4     float32     quality in [0, 1] (1 = best; informative, logged)
    88     4     uint32      CRC-32 (zlib.crc32, IEEE 802.3) of bytes 0..87
    = 92 bytes; ``struct`` format ``PACKET_FORMAT = "<4sBBHI9dfI"``

Time: the clocks of the two computers are not synchronized. The receiver estimates the offset
between them from the fastest datagram, NTP-style (as :mod:`iiwa_comanip.hw.armlink` does):
``offset = min(recv_s - (stamp_s + age_s))``, allowed to rise by ``drift_rate`` s per s, and
puts the measurement on its own clock at ``t_s = stamp_s + offset - extra_latency_s``.
``extra_latency_s`` covers a sender that stamps at sending time and cannot measure its own
latency (configure it from the system's datasheet).

:func:`encode_pose` / :func:`decode_pose` are pure functions. :class:`PoseStreamReceiver`
drains a non-blocking socket in :meth:`PoseStreamReceiver.poll` and keeps the newest accepted
pose; every rejected datagram is counted in :class:`PoseStreamStats`, none raises.
:class:`PoseStreamSender` is the simulator's (and a Python bridge's) side.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

from iiwa_comanip.errors import PoseStreamError, PosePacketError
from iiwa_comanip.hw.udp import (BAD_CRC, BAD_MAGIC, BAD_SIZE, BAD_VERSION, NON_FINITE, SEQ_MOD, ClockOffset,
                                 DatagramReceiver, DatagramSender, seq_newer)

__all__ = [
    "PACKET_FORMAT", "PACKET_SIZE", "MAGIC", "VERSION", "FLAG_LOCALIZED",
    "PoseSample", "PoseStreamStats", "PoseStreamReceiver", "PoseStreamSender",
    "encode_pose", "decode_pose",
]

#: ``struct`` format of one datagram (little-endian, no padding).
PACKET_FORMAT = "<4sBBHI9dfI"
PACKET_SIZE = struct.calcsize(PACKET_FORMAT)  # 92
MAGIC = b"IPOS"
VERSION = 1
FLAG_LOCALIZED = 0x01

_PACKET = struct.Struct(PACKET_FORMAT)
_BODY = struct.Struct("<4sBBHI9df")
_CRC_OFFSET = PACKET_SIZE - 4

# Reject reasons (also the names of the PoseStreamStats counters): those of hw.udp, and
BAD_COVARIANCE = "bad_covariance"
NOT_LOCALIZED = "not_localized"


@dataclass(frozen=True, slots=True)
class PoseSample:
    """One accepted external pose.

    ``stamp_s`` / ``age_s``: as sent (sender's clock) [s]; ``t_s``: the measurement time on the
    receiver's clock [s] (NaN outside a receiver); ``recv_s``: receiver time of arrival [s].
    ``cov`` = (var_xx, var_xy, var_yy, var_yaw) [m^2, m^2, m^2, rad^2]; ``yaw`` wrapped to [-pi, pi].
    """

    seq: int
    stamp_s: float
    age_s: float
    x: float
    y: float
    yaw: float
    cov: tuple[float, float, float, float]
    quality: float
    localized: bool = True
    t_s: float = math.nan
    recv_s: float = math.nan


@dataclass(slots=True)
class PoseStreamStats:
    """Counters of a :class:`PoseStreamReceiver` (datagrams, since creation)."""

    received: int = 0
    accepted: int = 0
    bad_size: int = 0
    bad_magic: int = 0
    bad_version: int = 0
    bad_crc: int = 0
    non_finite: int = 0
    bad_covariance: int = 0
    not_localized: int = 0   # well formed, flag "localized" clear: the system is lost
    reordered: int = 0       # seq not newer than the last accepted one
    resyncs: int = 0         # sequence restarted after the stream was silent for resync_after_s
    socket_errors: int = 0

    @property
    def rejected(self) -> int:
        return (self.bad_size + self.bad_magic + self.bad_version + self.bad_crc + self.non_finite
                + self.bad_covariance + self.not_localized + self.reordered)


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def encode_pose(seq: int, stamp_s: float, x: float, y: float, yaw: float,
                cov: tuple[float, float, float, float] = (4e-4, 0.0, 4e-4, 3e-4), quality: float = 1.0, *,
                age_s: float = 0.0, localized: bool = True) -> bytes:
    """One datagram; ``seq`` is taken modulo 2**32. Pure function (no validation of the values:
    tests build malformed datagrams with it; the receiver validates)."""
    flags = FLAG_LOCALIZED if localized else 0
    body = _BODY.pack(MAGIC, VERSION, flags, 0, seq % SEQ_MOD, float(stamp_s), float(age_s),
                      float(x), float(y), float(yaw), *(float(c) for c in cov), float(quality))
    return body + struct.pack("<I", zlib.crc32(body))


def _check(buf: bytes | bytearray, n: int) -> tuple[str | None, tuple]:
    """(reason, fields): reason is None for a usable datagram of ``n`` bytes in ``buf``."""
    if n != PACKET_SIZE:
        return BAD_SIZE, ()
    fields = _PACKET.unpack_from(buf, 0)
    if fields[0] != MAGIC:
        return BAD_MAGIC, fields
    if fields[1] != VERSION:
        return BAD_VERSION, fields
    if zlib.crc32(memoryview(buf)[:_CRC_OFFSET]) != fields[-1]:
        return BAD_CRC, fields
    values = fields[5:15]
    if not all(math.isfinite(v) for v in values):
        return NON_FINITE, fields
    age, vxx, vxy, vyy, vyaw, quality = fields[6], fields[10], fields[11], fields[12], fields[13], fields[14]
    if vxx < 0.0 or vyy < 0.0 or vyaw < 0.0 or vxy * vxy > vxx * vyy or age < 0.0 or not 0.0 <= quality <= 1.0:
        return BAD_COVARIANCE, fields
    if not fields[2] & FLAG_LOCALIZED:
        return NOT_LOCALIZED, fields
    return None, fields


def _sample(fields: tuple, t_s: float = math.nan, recv_s: float = math.nan) -> PoseSample:
    (_m, _v, flags, _r, seq, stamp, age, x, y, yaw, vxx, vxy, vyy, vyaw, quality, _crc) = fields
    return PoseSample(seq, stamp, age, x, y, _wrap(yaw), (vxx, vxy, vyy, vyaw), quality,
                      bool(flags & FLAG_LOCALIZED), t_s, recv_s)


def decode_pose(data: bytes) -> PoseSample:
    """Decode and validate one datagram; raises :class:`PosePacketError` naming the reason.

    A well-formed datagram with the "localized" flag clear is returned (``localized=False``),
    not refused: it is a state of the localization system, not a malformed packet.
    """
    reason, fields = _check(data, len(data))
    if reason is not None and reason != NOT_LOCALIZED:
        raise PosePacketError(reason, f"{len(data)}-byte datagram")
    return _sample(fields)


class PoseStreamReceiver(DatagramReceiver):
    """Receives the external pose stream on a non-blocking UDP socket.

    :meth:`poll` reads every pending datagram (at most ``max_per_poll``) and keeps the newest
    accepted one (:meth:`latest`, :attr:`new` tells whether it arrived in the last poll). Rejected
    and counted in :attr:`stats`: malformed (size, magic, version, CRC, non-finite value, negative or
    non-PSD covariance, negative age, quality outside [0, 1]), not localized, reordered (RFC 1982 on
    ``seq``; after ``resync_after_s`` of silence any ``seq`` is accepted again: a sender restart).
    Staleness is the pose source's business (:mod:`iiwa_comanip.runtime.pose`): it needs ``t_s``.

    ``port=0`` picks a free port (see :attr:`port`).
    """

    def __init__(self, bind_host: str = "0.0.0.0", port: int = 30300, *, extra_latency_s: float = 0.0,
                 resync_after_s: float = 1.0, max_per_poll: int = 100, drift_rate: float = 1e-3) -> None:
        if not (math.isfinite(extra_latency_s) and extra_latency_s >= 0.0):
            raise PoseStreamError(f"pose stream: extra_latency_s = {extra_latency_s!r}: must be >= 0")
        self.extra_latency_s = float(extra_latency_s)
        self.resync_after_s = float(resync_after_s)
        self.max_per_poll = int(max_per_poll)
        self.drift_rate = float(drift_rate)
        self.stats = PoseStreamStats()
        self.new = False
        self._latest: PoseSample | None = None
        self._last_seq = -1
        self._last_recv_s = -math.inf
        self._clock = ClockOffset(self.drift_rate)
        self._buf = bytearray(PACKET_SIZE + 1)   # one spare byte: an oversized datagram shows as n > size
        super().__init__(bind_host, port, "pose stream", PoseStreamError)

    @property
    def clock_offset_s(self) -> float:
        """Current estimate of ``receiver clock - sender clock - transit`` [s] (inf before the first pose)."""
        return self._clock.offset_s

    def poll(self, now_s: float) -> int:
        """Read every pending datagram without blocking; returns how many were accepted.

        ``now_s`` is the receiver's clock [s] (the loop's).
        """
        recv_into = self._sock.recv_into
        buf, stats = self._buf, self.stats
        accepted = 0
        newest: tuple | None = None
        for _ in range(self.max_per_poll):
            try:
                n = recv_into(buf)
            except BlockingIOError:
                break
            except OSError:
                stats.socket_errors += 1
                break
            stats.received += 1
            reason, fields = _check(buf, n)
            if reason is not None:
                setattr(stats, reason, getattr(stats, reason) + 1)
                continue
            seq, stamp, age = fields[4], fields[5], fields[6]
            if self._last_seq >= 0 and not seq_newer(seq, self._last_seq):
                if now_s - self._last_recv_s <= self.resync_after_s:
                    stats.reordered += 1
                    continue
                stats.resyncs += 1
                self._clock.reset()
            self._clock.update(now_s, now_s - (stamp + age))
            self._last_seq = seq
            self._last_recv_s = now_s
            newest = fields
            stats.accepted += 1
            accepted += 1
        self.new = newest is not None
        if newest is not None:
            self._latest = _sample(newest, newest[5] + self._clock.offset_s - self.extra_latency_s, now_s)
        return accepted

    def latest(self) -> PoseSample | None:
        """The newest accepted pose (``t_s`` on the receiver's clock), or None before the first."""
        return self._latest


class PoseStreamSender(DatagramSender):
    """Sends external poses (the simulator, HIL tests, a localization bridge written in Python).

    ``send`` never raises on a full socket buffer or an unreachable port: it counts the datagram
    in :attr:`send_errors` and returns False. ``seq`` is kept by the sender.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 30300) -> None:
        self.seq = 0
        super().__init__(host, port, "pose stream", PoseStreamError)

    def send(self, stamp_s: float, x: float, y: float, yaw: float,
             cov: tuple[float, float, float, float] = (4e-4, 0.0, 4e-4, 3e-4), quality: float = 1.0, *,
             age_s: float = 0.0, localized: bool = True) -> bool:
        """Send one pose stamped ``stamp_s`` (sender's clock) with the next sequence number."""
        ok = self.send_raw(encode_pose(self.seq, stamp_s, x, y, yaw, cov, quality, age_s=age_s,
                                       localized=localized))
        self.seq = (self.seq + 1) % SEQ_MOD
        return ok

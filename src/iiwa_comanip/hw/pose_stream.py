"""UDP external pose stream: the workshop's localization system tells the robot where it is.

The localization system (laser localization, motion capture, markers) sends one datagram per
pose estimate (typically 10-50 Hz) to the robot computer. Fixed, little-endian format,
documented in ``hw/pose_stream.md``::

    offset size  type        field
    0      4     char[4]     magic  b"IPOS"
    4      1     uint8       version: 1 = plain, 2 = authenticated (an HMAC-SHA256 tag follows the CRC)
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
    version 2 only:
    92     32    uint8[32]   HMAC-SHA256 of bytes 0..91 with the shared key
    = 124 bytes (``AUTH_PACKET_SIZE``)

Time: the clocks of the two computers are not synchronized. The receiver estimates the offset
between them from the fastest datagrams, NTP-style (as :mod:`iiwa_comanip.hw.armlink` does):
``offset`` = the robust minimum of ``recv_s - (stamp_s + age_s)`` (:class:`~iiwa_comanip.hw.udp.ClockOffset`:
a few far-off stamps move nothing), allowed to rise by ``drift_rate`` s per s, and
puts the measurement on its own clock at ``t_s = stamp_s + offset - extra_latency_s``.
``extra_latency_s`` covers a sender that stamps at sending time and cannot measure its own
latency (configure it from the system's datasheet).

:func:`encode_pose` / :func:`decode_pose` are pure functions. :class:`PoseStreamReceiver`
drains a non-blocking socket in :meth:`PoseStreamReceiver.poll` and keeps the newest accepted
pose; every rejected datagram is counted in :class:`PoseStreamStats`, none raises.
Authenticity (sender address, key, sequence continuity, stamp): :mod:`iiwa_comanip.hw.udp`.
:class:`PoseStreamSender` is the simulator's (and a Python bridge's) side.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from dataclasses import fields as _dc_fields

from iiwa_comanip.errors import PoseStreamError, PosePacketError
from iiwa_comanip.hw.udp import (BAD_AUTH, BAD_CRC, BAD_MAGIC, BAD_SIZE, BAD_VERSION, NON_FINITE, RESYNCED, SEQ_MOD,
                                 TAG_SIZE, DatagramReceiver, DatagramSender, SenderFilter, StreamGuard, tag, tag_ok)

__all__ = [
    "PACKET_FORMAT", "PACKET_SIZE", "AUTH_PACKET_SIZE", "MAGIC", "VERSION", "VERSION_AUTH", "FLAG_LOCALIZED",
    "PoseSample", "PoseStreamStats", "PoseStreamReceiver", "PoseStreamSender",
    "encode_pose", "decode_pose",
]

#: ``struct`` format of one datagram (little-endian, no padding).
PACKET_FORMAT = "<4sBBHI9dfI"
PACKET_SIZE = struct.calcsize(PACKET_FORMAT)  # 92
AUTH_PACKET_SIZE = PACKET_SIZE + TAG_SIZE     # 124
MAGIC = b"IPOS"
VERSION = 1
VERSION_AUTH = 2
FLAG_LOCALIZED = 0x01
#: accepted senders of a receiver built without ``allowed_senders``
DEFAULT_SENDERS: tuple[str, ...] = ("127.0.0.1",)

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
    bad_sender: int = 0      # source address not in allowed_senders
    bad_auth: int = 0        # with a key: not exactly one authenticated datagram with a valid tag
    bad_size: int = 0
    bad_magic: int = 0
    bad_version: int = 0
    bad_crc: int = 0
    non_finite: int = 0
    bad_covariance: int = 0
    not_localized: int = 0   # well formed, flag "localized" clear: the system is lost
    reordered: int = 0       # seq not newer than the last accepted one
    seq_jump: int = 0        # seq further ahead than max_seq_jump while the stream is live
    resync_pending: int = 0  # held back while a new sequence position proves its continuity
    bad_stamp: int = 0       # stamped in the future of the receiver's clock estimate
    resyncs: int = 0         # a new sequence position adopted after the stream was silent for resync_after_s
    clock_relearns: int = 0  # clock-offset estimate relearnt after a second of late datagrams
    socket_errors: int = 0

    @property
    def malformed(self) -> int:
        """Rejected as malformed: size, magic, version, CRC, non-finite value, covariance."""
        return (self.bad_size + self.bad_magic + self.bad_version + self.bad_crc + self.non_finite
                + self.bad_covariance)

    @property
    def rejected(self) -> int:
        return (self.malformed + self.bad_sender + self.bad_auth + self.not_localized + self.reordered
                + self.seq_jump + self.resync_pending + self.bad_stamp)

    def as_dict(self) -> dict[str, int]:
        """Every counter by name, with ``malformed`` and ``rejected``."""
        out = {f.name: getattr(self, f.name) for f in _dc_fields(self)}
        out["malformed"] = self.malformed
        out["rejected"] = self.rejected
        return out


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def encode_pose(seq: int, stamp_s: float, x: float, y: float, yaw: float,
                cov: tuple[float, float, float, float] = (4e-4, 0.0, 4e-4, 3e-4), quality: float = 1.0, *,
                age_s: float = 0.0, localized: bool = True, key: bytes | None = None) -> bytes:
    """One datagram; ``seq`` is taken modulo 2**32; with ``key`` the authenticated version 2
    (HMAC-SHA256 tag appended). Pure function (no validation of the values: tests build malformed
    datagrams with it; the receiver validates)."""
    flags = FLAG_LOCALIZED if localized else 0
    body = _BODY.pack(MAGIC, VERSION if key is None else VERSION_AUTH, flags, 0, seq % SEQ_MOD, float(stamp_s),
                      float(age_s), float(x), float(y), float(yaw), *(float(c) for c in cov), float(quality))
    data = body + struct.pack("<I", zlib.crc32(body))
    return data if key is None else data + tag(key, data)


def _check(buf: bytes | bytearray, n: int, key: bytes | None = None) -> tuple[str | None, tuple]:
    """(reason, fields): reason is None for a usable datagram of ``n`` bytes in ``buf``."""
    view = memoryview(buf)
    if key is not None:
        # nothing is looked at before the tag proves who sent the datagram
        if n != AUTH_PACKET_SIZE or not tag_ok(key, view[:PACKET_SIZE], view[PACKET_SIZE:AUTH_PACKET_SIZE]):
            return BAD_AUTH, ()
        expected_version = VERSION_AUTH
    else:
        if n == AUTH_PACKET_SIZE and buf[4] == VERSION_AUTH:
            return BAD_AUTH, ()                # authenticated, but this receiver has no key to check it
        if n != PACKET_SIZE:
            return BAD_SIZE, ()
        expected_version = VERSION
    fields = _PACKET.unpack_from(buf, 0)
    if fields[0] != MAGIC:
        return BAD_MAGIC, fields
    if fields[1] != expected_version:
        return BAD_VERSION, fields
    if zlib.crc32(view[:_CRC_OFFSET]) != fields[-1]:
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


def decode_pose(data: bytes, key: bytes | None = None) -> PoseSample:
    """Decode and validate one datagram (authenticated with ``key`` if given); raises
    :class:`PosePacketError` naming the reason.

    A well-formed datagram with the "localized" flag clear is returned (``localized=False``),
    not refused: it is a state of the localization system, not a malformed packet.
    """
    reason, fields = _check(data, len(data), key)
    if reason is not None and reason != NOT_LOCALIZED:
        raise PosePacketError(reason, f"{len(data)}-byte datagram")
    return _sample(fields)


class PoseStreamReceiver(DatagramReceiver):
    """Receives the external pose stream on a non-blocking UDP socket.

    :meth:`poll` reads every pending datagram (at most ``max_per_poll``) and keeps the newest
    accepted one (:meth:`latest`, :attr:`new` tells whether it arrived in the last poll). Rejected
    and counted in :attr:`stats`: ``bad_sender`` (source address not in ``allowed_senders``),
    ``bad_auth`` (with ``key``: anything but a version-2 datagram with a valid HMAC-SHA256 tag,
    checked first; without a key: a version-2 datagram), malformed (size, magic, version, CRC,
    non-finite value, negative or non-PSD covariance, negative age, quality outside [0, 1]), not
    localized, and by a :class:`~iiwa_comanip.hw.udp.StreamGuard`: ``reordered`` / ``seq_jump``
    (not 1..``max_seq_jump`` ahead of the last accepted ``seq``; a new position -- a sender restart --
    is adopted after ``resync_after_s`` of silence and ``resync_count`` datagrams in order:
    ``resync_pending`` meanwhile, then ``resyncs``), ``bad_stamp`` (stamped more than
    ``max_early_s`` in the future of the clock estimate). Staleness is the pose source's business
    (:mod:`iiwa_comanip.runtime.pose`): it needs ``t_s``; ``max_delay_s`` only tells the clock
    estimate when a stream is late (relearnt after a second of late datagrams).

    ``port=0`` picks a free port (see :attr:`port`).
    """

    def __init__(self, bind_host: str = "0.0.0.0", port: int = 30300, *, extra_latency_s: float = 0.0,
                 resync_after_s: float = 1.0, allowed_senders: Sequence[str] = DEFAULT_SENDERS,
                 key: bytes | None = None, max_seq_jump: int = 100, resync_count: int = 3,
                 max_early_s: float = 0.1, max_delay_s: float = 0.2, max_per_poll: int = 100,
                 drift_rate: float = 1e-3) -> None:
        if not (math.isfinite(extra_latency_s) and extra_latency_s >= 0.0):
            raise PoseStreamError(f"pose stream: extra_latency_s = {extra_latency_s!r}: must be >= 0")
        try:
            senders = SenderFilter(allowed_senders)
            self._guard = StreamGuard(max_jump=max_seq_jump, resync_count=resync_count,
                                      resync_after_s=resync_after_s, max_early_s=max_early_s,
                                      max_delay_s=max_delay_s, reject_stale=False, drift_rate=drift_rate)
        except (ValueError, TypeError) as exc:
            raise PoseStreamError(f"pose stream: {exc}") from None
        self.extra_latency_s = float(extra_latency_s)
        self.resync_after_s = float(resync_after_s)
        self.max_per_poll = int(max_per_poll)
        self.drift_rate = float(drift_rate)
        self.authenticated = key is not None
        self._key = key
        self.stats = PoseStreamStats()
        self.new = False
        self._latest: PoseSample | None = None
        self._buf = bytearray(AUTH_PACKET_SIZE + 1)   # one spare byte: an oversized datagram shows as n > size
        super().__init__(bind_host, port, "pose stream", PoseStreamError, senders=senders,
                         senders_key="pose.stream_allowed_senders")

    @property
    def clock_offset_s(self) -> float:
        """Current estimate of ``receiver clock - sender clock - transit`` [s] (inf before the first pose)."""
        return self._guard.clock.offset_s

    def poll(self, now_s: float) -> int:
        """Read every pending datagram without blocking; returns how many were accepted.

        ``now_s`` is the receiver's clock [s] (the loop's).
        """
        buf, stats, key, guard = self._buf, self.stats, self._key, self._guard
        accepted = 0
        newest: tuple | None = None
        for n in self._datagrams(buf, stats, self.max_per_poll):
            reason, fields = _check(buf, n, key)
            if reason is not None:
                setattr(stats, reason, getattr(stats, reason) + 1)
                continue
            seq, stamp, age = fields[4], fields[5], fields[6]
            relearns = guard.relearns
            verdict = guard.admit(seq, now_s, now_s - (stamp + age))
            stats.clock_relearns += guard.relearns - relearns
            if verdict is not None:
                if verdict is not RESYNCED:
                    setattr(stats, verdict, getattr(stats, verdict) + 1)
                    continue
                stats.resyncs += 1
            newest = fields
            stats.accepted += 1
            accepted += 1
        self.new = newest is not None
        if newest is not None:
            self._latest = _sample(newest, newest[5] + guard.clock.offset_s - self.extra_latency_s, now_s)
        return accepted

    def latest(self) -> PoseSample | None:
        """The newest accepted pose (``t_s`` on the receiver's clock), or None before the first."""
        return self._latest


class PoseStreamSender(DatagramSender):
    """Sends external poses (the simulator, HIL tests, a localization bridge written in Python).

    ``send`` never raises on a full socket buffer or an unreachable port: it counts the datagram
    in :attr:`send_errors` and returns False. ``seq`` is kept by the sender. With ``key`` every
    datagram is the authenticated version 2; ``source_host`` binds the socket to that local address.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 30300, *, key: bytes | None = None,
                 source_host: str | None = None) -> None:
        self.seq = 0
        self._key = key
        super().__init__(host, port, "pose stream", PoseStreamError, source_host=source_host)

    def send(self, stamp_s: float, x: float, y: float, yaw: float,
             cov: tuple[float, float, float, float] = (4e-4, 0.0, 4e-4, 3e-4), quality: float = 1.0, *,
             age_s: float = 0.0, localized: bool = True) -> bool:
        """Send one pose stamped ``stamp_s`` (sender's clock) with the next sequence number."""
        ok = self.send_raw(encode_pose(self.seq, stamp_s, x, y, yaw, cov, quality, age_s=age_s,
                                       localized=localized, key=self._key))
        self.seq = (self.seq + 1) % SEQ_MOD
        return ok

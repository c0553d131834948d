"""UDP arm link: one datagram per arm per sample with the joint positions and torques.

Each iiwa controller sends, every control period (default 5 ms), one datagram to the
robot computer. The format is fixed, little-endian, and documented in ``hw/armlink.md``::

    offset size  type        field
    0      4     char[4]     magic  b"IIWA"
    4      1     uint8       version (1)
    5      1     uint8       arm id (index in the receiver's ``arms``: 0 = left, 1 = right)
    6      2     uint16      reserved, 0
    8      4     uint32      sequence number (wraps around at 2**32)
    12     8     float64     stamp [s], the sender's clock (any epoch, monotonic)
    20     56    float64[7]  q [rad], joints A1..A7
    76     56    float64[7]  tau [Nm], joints A1..A7, the torque the joint applies (see below)
    132    4     uint32      CRC-32 (zlib.crc32, IEEE 802.3) of bytes 0..131
    = 136 bytes; ``struct`` format ``PACKET_FORMAT = "<4sBBHId7d7dI"``

Sign of tau (DESIGN.md): ``tau = g(q) - J^T W_ext`` at rest, the torque the joint applies
(Pinocchio's ``rnea`` sign). A sender whose controller reports the other sign negates it
before sending; the receiver never guesses.

:func:`encode_sample` / :func:`decode_sample` are pure functions. :class:`ArmLinkReceiver`
drains a non-blocking socket in :meth:`ArmLinkReceiver.poll` and keeps the latest accepted
sample per arm; every rejected datagram is counted in :class:`ArmLinkStats`, none raises.
The receive path reuses one buffer and one numpy view over it, and builds one
:class:`ArmSample` per arm per poll (not per datagram).
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from iiwa_comanip.errors import ArmLinkError, ArmPacketError
from iiwa_comanip.hw.udp import (BAD_CRC, BAD_MAGIC, BAD_SIZE, BAD_VERSION, NON_FINITE, SEQ_MOD, ClockOffset,
                                 DatagramReceiver, DatagramSender, seq_newer)

#: ``struct`` format of one datagram (little-endian, no padding).
PACKET_FORMAT = "<4sBBHId7d7dI"
PACKET_SIZE = struct.calcsize(PACKET_FORMAT)  # 136
MAGIC = b"IIWA"
VERSION = 1
N_JOINTS = 7
DEFAULT_ARMS: tuple[str, ...] = ("left", "right")

_PACKET = struct.Struct(PACKET_FORMAT)
_HEADER = struct.Struct("<IBBHI")              # magic as uint32, version, arm id, reserved, seq
_MAGIC_U32 = struct.unpack("<I", MAGIC)[0]
_FLOATS_OFFSET = 12                            # stamp, q[7], tau[7]
_N_FLOATS = 1 + 2 * N_JOINTS
_CRC_OFFSET = PACKET_SIZE - 4

# Reject reasons (also the names of the ArmLinkStats counters): those of hw.udp, and
UNKNOWN_ARM = "unknown_arm"


@dataclass(frozen=True, slots=True)
class ArmSample:
    """One accepted arm sample.

    ``q`` [rad] and ``tau`` [Nm] are read-only (7,) float64 arrays; ``stamp_s`` is the
    sender's clock [s]; ``recv_s`` the receiver's clock when the datagram was polled [s]
    (NaN for a sample decoded outside a receiver).
    """

    arm: str
    arm_id: int
    seq: int
    stamp_s: float
    q: np.ndarray
    tau: np.ndarray
    recv_s: float = math.nan


@dataclass(slots=True)
class ArmLinkStats:
    """Counters of an :class:`ArmLinkReceiver` (datagrams, since creation)."""

    received: int = 0
    accepted: int = 0
    bad_size: int = 0
    bad_magic: int = 0
    bad_version: int = 0
    bad_crc: int = 0
    non_finite: int = 0
    unknown_arm: int = 0
    reordered: int = 0      # seq not newer than the last accepted one (duplicate or late)
    stale: int = 0          # transit delay above max_age_s (see ArmLinkReceiver)
    resyncs: int = 0        # sequence restarted after the link was silent for max_age_s
    socket_errors: int = 0
    accepted_by_arm: dict[str, int] = field(default_factory=dict)

    @property
    def malformed(self) -> int:
        """Rejected as malformed: size, magic, version, CRC, non-finite value, unknown arm."""
        return (self.bad_size + self.bad_magic + self.bad_version + self.bad_crc + self.non_finite
                + self.unknown_arm)

    @property
    def rejected(self) -> int:
        return self.malformed + self.reordered + self.stale


def encode_sample(arm_id: int, seq: int, stamp_s: float, q: Sequence[float] | np.ndarray,
                  tau: Sequence[float] | np.ndarray) -> bytes:
    """One datagram for arm ``arm_id``; ``seq`` is taken modulo 2**32. Pure function."""
    if not 0 <= arm_id <= 255:
        raise ArmPacketError("arm_id", f"arm id {arm_id} not in 0..255")
    if len(q) != N_JOINTS or len(tau) != N_JOINTS:
        raise ArmPacketError("size", f"q and tau need {N_JOINTS} values, got {len(q)} and {len(tau)}")
    body = _PACKET.pack(MAGIC, VERSION, arm_id, 0, seq % SEQ_MOD, float(stamp_s),
                        *map(float, q), *map(float, tau), 0)
    crc = zlib.crc32(memoryview(body)[:_CRC_OFFSET])
    return body[:_CRC_OFFSET] + struct.pack("<I", crc)


def _check(buf: bytes | bytearray, n: int, n_arms: int, floats: np.ndarray | None = None,
           finite_out: np.ndarray | None = None) -> str | None:
    """Reason a datagram of ``n`` bytes in ``buf`` is malformed, or None if it is well formed.

    ``floats`` (a float64 view of ``buf`` at the float offset) and ``finite_out`` let the
    receiver check without allocating.
    """
    if n != PACKET_SIZE:
        return BAD_SIZE
    magic, version, arm_id, _reserved, _seq = _HEADER.unpack_from(buf, 0)
    if magic != _MAGIC_U32:
        return BAD_MAGIC
    if version != VERSION:
        return BAD_VERSION
    (crc,) = struct.unpack_from("<I", buf, _CRC_OFFSET)
    if zlib.crc32(memoryview(buf)[:_CRC_OFFSET]) != crc:
        return BAD_CRC
    if floats is None:
        floats = np.frombuffer(buf, dtype="<f8", count=_N_FLOATS, offset=_FLOATS_OFFSET)
    if not np.isfinite(floats, out=finite_out).all():
        return NON_FINITE
    if arm_id >= n_arms:
        return UNKNOWN_ARM
    return None


def decode_sample(data: bytes, arms: Sequence[str] = DEFAULT_ARMS, recv_s: float = math.nan) -> ArmSample:
    """Decode and validate one datagram; raises :class:`ArmPacketError` naming the reason."""
    reason = _check(data, len(data), len(arms), None)
    if reason is not None:
        raise ArmPacketError(reason, f"{len(data)}-byte datagram")
    return _sample_from(data, arms, recv_s)


def _sample_from(buf: bytes | bytearray, arms: Sequence[str], recv_s: float) -> ArmSample:
    _magic, _version, arm_id, _reserved, seq = _HEADER.unpack_from(buf, 0)
    floats = np.frombuffer(buf, dtype="<f8", count=_N_FLOATS, offset=_FLOATS_OFFSET).astype(np.float64)
    floats.setflags(write=False)
    q = floats[1:1 + N_JOINTS]
    tau = floats[1 + N_JOINTS:]
    return ArmSample(arms[arm_id], arm_id, seq, float(floats[0]), q, tau, recv_s)


class _ArmState:
    """Per-arm receive state (no allocation per datagram: the raw bytes are copied in place)."""

    __slots__ = ("last_seq", "last_recv_s", "raw", "raw_view", "pending", "clock", "sample")

    def __init__(self, drift_rate: float) -> None:
        self.last_seq = -1                 # -1: nothing accepted yet
        self.last_recv_s = -math.inf
        self.raw = bytearray(PACKET_SIZE)  # last accepted datagram, decoded at the end of poll
        self.raw_view = memoryview(self.raw)
        self.pending = False
        self.clock = ClockOffset(drift_rate)   # min(recv - stamp) [s]
        self.sample: ArmSample | None = None


class ArmLinkReceiver(DatagramReceiver):
    """Receives the arm stream on a non-blocking UDP socket.

    :meth:`poll` reads every pending datagram (at most ``max_per_poll``), keeps per arm the
    newest valid one and rejects, counting each in :attr:`stats`:

    - malformed: wrong size, magic, version, CRC, non-finite value, arm id not in ``arms``;
    - reordered: ``seq`` not newer than the last accepted (RFC 1982 order, wraps at 2**32);
      after the arm was silent for ``max_age_s`` any ``seq`` is accepted again (sender restart: a resync);
    - stale: transit delay above ``max_age_s``. The clocks are not synchronized, so the delay is
      measured against the smallest ``recv_s - stamp_s`` seen (the fastest datagram, NTP-style):
      ``delay = (recv_s - stamp_s) - offset``, with ``offset`` allowed to rise by
      ``drift_rate`` s per s so that clock drift between the computers is followed.

    ``bind_port=0`` picks a free port (see :attr:`port`).
    """

    def __init__(self, bind_host: str = "0.0.0.0", port: int = 30300, arms: Sequence[str] = DEFAULT_ARMS,
                 max_age_s: float = 0.05, *, max_per_poll: int = 1000, drift_rate: float = 1e-3,
                 rcvbuf_bytes: int | None = 1 << 18) -> None:
        if max_age_s <= 0:
            raise ArmLinkError(f"arm link: max_age_s = {max_age_s!r}: must be > 0")
        if len(arms) == 0 or len(arms) > 256 or len(set(arms)) != len(arms):
            raise ArmLinkError(f"arm link: arms = {tuple(arms)!r}: 1..256 distinct names")
        self.arms: tuple[str, ...] = tuple(arms)
        self.max_age_s = float(max_age_s)
        self.max_per_poll = int(max_per_poll)
        self.drift_rate = float(drift_rate)
        self.stats = ArmLinkStats(accepted_by_arm={a: 0 for a in self.arms})
        self._state = [_ArmState(self.drift_rate) for _ in self.arms]
        self._index = {a: i for i, a in enumerate(self.arms)}
        self._buf = bytearray(PACKET_SIZE + 1)   # one spare byte: an oversized datagram shows as n > size
        self._view = memoryview(self._buf)
        self._floats = np.frombuffer(self._buf, dtype="<f8", count=_N_FLOATS, offset=_FLOATS_OFFSET)
        self._finite = np.empty(_N_FLOATS, dtype=bool)
        super().__init__(bind_host, port, "arm link", ArmLinkError, rcvbuf_bytes=rcvbuf_bytes)

    def poll(self, now_s: float) -> int:
        """Read every pending datagram without blocking; returns how many were accepted.

        ``now_s`` is the receiver's clock [s] (the loop's), stored as the receive time.
        """
        recv_into = self._sock.recv_into
        buf, view, stats = self._buf, self._view, self.stats
        n_arms = len(self.arms)
        by_arm = stats.accepted_by_arm
        accepted = 0
        for _ in range(self.max_per_poll):
            try:
                n = recv_into(buf)
            except BlockingIOError:
                break
            except OSError:
                stats.socket_errors += 1
                break
            stats.received += 1
            reason = _check(buf, n, n_arms, self._floats, self._finite)
            if reason is not None:
                setattr(stats, reason, getattr(stats, reason) + 1)
                continue
            _magic, _version, arm_id, _reserved, seq = _HEADER.unpack_from(buf, 0)
            st = self._state[arm_id]
            stamp_s = self._floats[0]
            silent = now_s - st.last_recv_s > self.max_age_s
            if st.last_seq >= 0 and not seq_newer(seq, st.last_seq):
                if not silent:
                    stats.reordered += 1
                    continue
                stats.resyncs += 1
                st.clock.reset()
            # transit delay against the best offset seen (hw.udp.ClockOffset)
            raw_offset = now_s - stamp_s
            if raw_offset - st.clock.update(now_s, raw_offset) > self.max_age_s:
                stats.stale += 1
                continue
            st.last_seq = seq
            st.last_recv_s = now_s
            st.raw_view[:] = view[:PACKET_SIZE]
            st.pending = True
            stats.accepted += 1
            by_arm[self.arms[arm_id]] += 1
            accepted += 1
        if accepted:
            for st in self._state:
                if st.pending:
                    st.pending = False
                    st.sample = _sample_from(st.raw, self.arms, st.last_recv_s)
        return accepted

    def latest(self, arm: str) -> ArmSample | None:
        """The newest accepted sample of ``arm`` (with its ``recv_s``), or None before the first."""
        return self._state[self._arm_index(arm)].sample

    def age_s(self, arm: str, now_s: float) -> float:
        """Receiver time since the newest accepted sample of ``arm`` [s]; ``inf`` before the first."""
        st = self._state[self._arm_index(arm)]
        return now_s - st.last_recv_s if st.sample is not None else math.inf

    def _arm_index(self, arm: str) -> int:
        try:
            return self._index[arm]
        except KeyError:
            raise ArmLinkError(f"arm link: unknown arm {arm!r}; configured: {self.arms!r}") from None


class ArmLinkSender(DatagramSender):
    """Sends arm samples (the simulator, HIL tests, or a robot-side bridge written in Python).

    ``send`` never raises on a full socket buffer or an unreachable port: it counts the
    datagram in :attr:`send_errors` and returns False.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 30300, arms: Sequence[str] = DEFAULT_ARMS) -> None:
        self.arms: tuple[str, ...] = tuple(arms)
        self._index = {a: i for i, a in enumerate(self.arms)}
        super().__init__(host, port, "arm link", ArmLinkError)

    def send(self, arm: str | int, seq: int, stamp_s: float, q: Sequence[float] | np.ndarray,
             tau: Sequence[float] | np.ndarray) -> bool:
        """Send one sample; ``arm`` is a name in ``arms`` or an arm id."""
        arm_id = arm if isinstance(arm, int) else self._index.get(arm)
        if arm_id is None:
            raise ArmLinkError(f"arm link: unknown arm {arm!r}; configured: {self.arms!r}")
        return self.send_raw(encode_sample(arm_id, seq, stamp_s, q, tau))

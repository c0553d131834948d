"""UDP arm link: one datagram per arm per sample with the joint positions and torques.

Each iiwa controller sends, every control period (default 5 ms), one datagram to the
robot computer. The format is fixed, little-endian, and documented in ``hw/armlink.md``::

    offset size  type        field
    0      4     char[4]     magic  b"IIWA"
    4      1     uint8       version: 1 = plain, 2 = authenticated (an HMAC-SHA256 tag follows the CRC)
    5      1     uint8       arm id (index in the receiver's ``arms``: 0 = left, 1 = right)
    6      2     uint16      reserved, 0
    8      4     uint32      sequence number (wraps around at 2**32)
    12     8     float64     stamp [s], the sender's clock (any epoch, monotonic)
    20     56    float64[7]  q [rad], joints A1..A7
    76     56    float64[7]  tau [Nm], joints A1..A7, the torque the joint applies (see below)
    132    4     uint32      CRC-32 (zlib.crc32, IEEE 802.3) of bytes 0..131
    = 136 bytes; ``struct`` format ``PACKET_FORMAT = "<4sBBHId7d7dI"``
    version 2 only:
    136    32    uint8[32]   HMAC-SHA256 of bytes 0..135 with the shared key
    = 168 bytes (``AUTH_PACKET_SIZE``)

Sign of tau (``docs/design.md``): ``tau = g(q) - J^T W_ext`` at rest, the torque the joint applies
(Pinocchio's ``rnea`` sign). A sender whose controller reports the other sign negates it
before sending; the receiver never guesses.

:func:`encode_sample` / :func:`decode_sample` are pure functions. :class:`ArmLinkReceiver`
drains a non-blocking socket in :meth:`ArmLinkReceiver.poll` and keeps the latest accepted
sample per arm; every rejected datagram is counted in :class:`ArmLinkStats`, none raises.
Authenticity (sender address, key, sequence continuity, stamp): :mod:`iiwa_comanip.hw.udp`.
The receive path reuses one buffer and one numpy view over it, and builds one
:class:`ArmSample` per arm per poll (not per datagram).
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from iiwa_comanip.errors import ArmLinkError, ArmPacketError
from iiwa_comanip.hw.udp import (BAD_AUTH, BAD_CRC, BAD_MAGIC, BAD_SIZE, BAD_VERSION, NON_FINITE,
                                 RESYNCED, SEQ_MOD, TAG_SIZE, DatagramReceiver, DatagramSender, SenderFilter,
                                 StreamGuard, seq_newer, tag, tag_ok)

__all__ = [
    "PACKET_FORMAT", "PACKET_SIZE", "AUTH_PACKET_SIZE", "MAGIC", "VERSION", "VERSION_AUTH", "N_JOINTS",
    "DEFAULT_ARMS", "ArmSample", "ArmLinkStats", "ArmLinkReceiver", "ArmLinkSender", "encode_sample",
    "decode_sample", "seq_newer",
]

#: ``struct`` format of one datagram (little-endian, no padding).
PACKET_FORMAT = "<4sBBHId7d7dI"
PACKET_SIZE = struct.calcsize(PACKET_FORMAT)  # 136
AUTH_PACKET_SIZE = PACKET_SIZE + TAG_SIZE     # 168
MAGIC = b"IIWA"
VERSION = 1
VERSION_AUTH = 2
N_JOINTS = 7
DEFAULT_ARMS: tuple[str, ...] = ("left", "right")
#: accepted senders of a receiver built without ``allowed_senders``
DEFAULT_SENDERS: tuple[str, ...] = ("127.0.0.1",)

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
    bad_sender: int = 0     # source address not in allowed_senders
    bad_auth: int = 0       # with a key: not exactly one authenticated datagram with a valid tag
    bad_size: int = 0
    bad_magic: int = 0
    bad_version: int = 0
    bad_crc: int = 0
    non_finite: int = 0
    unknown_arm: int = 0
    reordered: int = 0      # seq not newer than the last accepted one (duplicate or late)
    seq_jump: int = 0       # seq further ahead than max_seq_jump while the arm's stream is live
    resync_pending: int = 0  # held back while a new sequence position proves its continuity
    bad_stamp: int = 0      # stamped in the future of the receiver's clock estimate
    stale: int = 0          # transit delay above max_age_s (see ArmLinkReceiver)
    resyncs: int = 0        # a new sequence position adopted after the arm was silent
    clock_relearns: int = 0  # clock-offset estimate relearnt after a second of late datagrams
    socket_errors: int = 0
    accepted_by_arm: dict[str, int] = field(default_factory=dict)

    @property
    def malformed(self) -> int:
        """Rejected as malformed: size, magic, version, CRC, non-finite value, unknown arm (with a key:
        only datagrams whose tag is valid can be malformed)."""
        return (self.bad_size + self.bad_magic + self.bad_version + self.bad_crc + self.non_finite
                + self.unknown_arm)

    @property
    def rejected(self) -> int:
        return (self.malformed + self.bad_sender + self.bad_auth + self.reordered + self.seq_jump
                + self.resync_pending + self.bad_stamp + self.stale)

    def as_dict(self) -> dict[str, int]:
        """Every counter by name (``accepted_<arm>`` per arm), with ``malformed`` and ``rejected``."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "accepted_by_arm"}
        out.update({f"accepted_{arm}": n for arm, n in self.accepted_by_arm.items()})
        out["malformed"] = self.malformed
        out["rejected"] = self.rejected
        return out


def encode_sample(arm_id: int, seq: int, stamp_s: float, q: Sequence[float] | np.ndarray,
                  tau: Sequence[float] | np.ndarray, key: bytes | None = None) -> bytes:
    """One datagram for arm ``arm_id``; ``seq`` is taken modulo 2**32; with ``key`` the authenticated
    version 2 (HMAC-SHA256 tag appended). Pure function."""
    if not 0 <= arm_id <= 255:
        raise ArmPacketError("arm_id", f"arm id {arm_id} not in 0..255")
    if len(q) != N_JOINTS or len(tau) != N_JOINTS:
        raise ArmPacketError("size", f"q and tau need {N_JOINTS} values, got {len(q)} and {len(tau)}")
    version = VERSION if key is None else VERSION_AUTH
    body = _PACKET.pack(MAGIC, version, arm_id, 0, seq % SEQ_MOD, float(stamp_s),
                        *map(float, q), *map(float, tau), 0)
    crc = zlib.crc32(memoryview(body)[:_CRC_OFFSET])
    data = body[:_CRC_OFFSET] + struct.pack("<I", crc)
    return data if key is None else data + tag(key, data)


def _check(buf: bytes | bytearray, n: int, n_arms: int, key: bytes | None = None,
           floats: np.ndarray | None = None, finite_out: np.ndarray | None = None) -> str | None:
    """Reason a datagram of ``n`` bytes in ``buf`` is refused (format and authentication), or None.

    ``floats`` (a float64 view of ``buf`` at the float offset) and ``finite_out`` let the
    receiver check without allocating.
    """
    view = memoryview(buf)
    if key is not None:
        # nothing is looked at before the tag proves who sent the datagram
        if n != AUTH_PACKET_SIZE or not tag_ok(key, view[:PACKET_SIZE], view[PACKET_SIZE:AUTH_PACKET_SIZE]):
            return BAD_AUTH
        expected_version = VERSION_AUTH
    else:
        if n == AUTH_PACKET_SIZE and buf[4] == VERSION_AUTH:
            return BAD_AUTH                    # authenticated, but this receiver has no key to check it
        if n != PACKET_SIZE:
            return BAD_SIZE
        expected_version = VERSION
    magic, version, arm_id, _reserved, _seq = _HEADER.unpack_from(buf, 0)
    if magic != _MAGIC_U32:
        return BAD_MAGIC
    if version != expected_version:
        return BAD_VERSION
    (crc,) = struct.unpack_from("<I", buf, _CRC_OFFSET)
    if zlib.crc32(view[:_CRC_OFFSET]) != crc:
        return BAD_CRC
    if floats is None:
        floats = np.frombuffer(buf, dtype="<f8", count=_N_FLOATS, offset=_FLOATS_OFFSET)
    if not np.isfinite(floats, out=finite_out).all():
        return NON_FINITE
    if arm_id >= n_arms:
        return UNKNOWN_ARM
    return None


def decode_sample(data: bytes, arms: Sequence[str] = DEFAULT_ARMS, recv_s: float = math.nan,
                  key: bytes | None = None) -> ArmSample:
    """Decode and validate one datagram (authenticated with ``key`` if given); raises
    :class:`ArmPacketError` naming the reason."""
    reason = _check(data, len(data), len(arms), key)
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

    __slots__ = ("guard", "raw", "raw_view", "pending", "sample")

    def __init__(self, guard: StreamGuard) -> None:
        self.guard = guard
        self.raw = bytearray(PACKET_SIZE)  # last accepted datagram (without a tag), decoded at the end of poll
        self.raw_view = memoryview(self.raw)
        self.pending = False
        self.sample: ArmSample | None = None


class ArmLinkReceiver(DatagramReceiver):
    """Receives the arm stream on a non-blocking UDP socket.

    :meth:`poll` reads every pending datagram (at most ``max_per_poll``), keeps per arm the
    newest valid one and rejects, counting each in :attr:`stats`:

    - ``bad_sender``: the source address is not in ``allowed_senders`` (addresses or networks);
    - ``bad_auth``: with ``key``, anything but a version-2 datagram with a valid HMAC-SHA256 tag
      (checked before anything else is read); without a key, a version-2 datagram;
    - malformed: wrong size, magic, version, CRC, non-finite value, arm id not in ``arms``;
    - per arm, a :class:`~iiwa_comanip.hw.udp.StreamGuard`: ``reordered`` / ``seq_jump`` (not
      1..``max_seq_jump`` ahead of the last accepted ``seq``); a new position (sender restart) is
      adopted once the arm was silent for ``max_age_s`` and ``resync_count`` datagrams came in
      order (``resync_pending`` meanwhile, then ``resyncs``); ``bad_stamp``: stamped more than
      ``max_age_s`` in the future of the clock estimate; ``stale``: transit delay above
      ``max_age_s``. The clocks are not synchronized: the delay is measured against the robust
      minimum of ``recv_s - stamp_s`` (:class:`~iiwa_comanip.hw.udp.ClockOffset`, allowed to rise
      by ``drift_rate`` s per s so that clock drift between the computers is followed).

    ``bind_port=0`` picks a free port (see :attr:`port`).
    """

    def __init__(self, bind_host: str = "0.0.0.0", port: int = 30300, arms: Sequence[str] = DEFAULT_ARMS,
                 max_age_s: float = 0.05, *, allowed_senders: Sequence[str] = DEFAULT_SENDERS,
                 key: bytes | None = None, max_seq_jump: int = 100, resync_count: int = 3,
                 max_per_poll: int = 1000, drift_rate: float = 1e-3,
                 rcvbuf_bytes: int | None = 1 << 18) -> None:
        if not (math.isfinite(max_age_s) and max_age_s > 0):
            raise ArmLinkError(f"arm link: max_age_s = {max_age_s!r}: must be > 0")
        if len(arms) == 0 or len(arms) > 256 or len(set(arms)) != len(arms):
            raise ArmLinkError(f"arm link: arms = {tuple(arms)!r}: 1..256 distinct names")
        try:
            senders = SenderFilter(allowed_senders)
            guards = [StreamGuard(max_jump=max_seq_jump, resync_count=resync_count, resync_after_s=max_age_s,
                                  max_early_s=max_age_s, max_delay_s=max_age_s, reject_stale=True,
                                  drift_rate=drift_rate) for _ in arms]
        except (ValueError, TypeError) as exc:
            raise ArmLinkError(f"arm link: {exc}") from None
        self.arms: tuple[str, ...] = tuple(arms)
        self.max_age_s = float(max_age_s)
        self.max_per_poll = int(max_per_poll)
        self.drift_rate = float(drift_rate)
        self.authenticated = key is not None
        self._key = key
        self.stats = ArmLinkStats(accepted_by_arm={a: 0 for a in self.arms})
        self._state = [_ArmState(g) for g in guards]
        self._index = {a: i for i, a in enumerate(self.arms)}
        self._buf = bytearray(AUTH_PACKET_SIZE + 1)   # one spare byte: an oversized datagram shows as n > size
        self._view = memoryview(self._buf)
        self._floats = np.frombuffer(self._buf, dtype="<f8", count=_N_FLOATS, offset=_FLOATS_OFFSET)
        self._finite = np.empty(_N_FLOATS, dtype=bool)
        super().__init__(bind_host, port, "arm link", ArmLinkError, rcvbuf_bytes=rcvbuf_bytes, senders=senders,
                         senders_key="arm_link.allowed_senders")

    def poll(self, now_s: float) -> int:
        """Read every pending datagram without blocking; returns how many were accepted.

        ``now_s`` is the receiver's clock [s] (the loop's), stored as the receive time.
        """
        buf, view, stats, key = self._buf, self._view, self.stats, self._key
        n_arms = len(self.arms)
        by_arm = stats.accepted_by_arm
        accepted = 0
        for n in self._datagrams(buf, stats, self.max_per_poll):
            reason = _check(buf, n, n_arms, key, self._floats, self._finite)
            if reason is not None:
                setattr(stats, reason, getattr(stats, reason) + 1)
                continue
            _magic, _version, arm_id, _reserved, seq = _HEADER.unpack_from(buf, 0)
            st = self._state[arm_id]
            guard = st.guard
            relearns = guard.relearns
            verdict = guard.admit(seq, now_s, now_s - float(self._floats[0]))
            stats.clock_relearns += guard.relearns - relearns
            if verdict is not None:
                if verdict is not RESYNCED:
                    setattr(stats, verdict, getattr(stats, verdict) + 1)
                    continue
                stats.resyncs += 1
            st.raw_view[:] = view[:PACKET_SIZE]
            st.pending = True
            stats.accepted += 1
            by_arm[self.arms[arm_id]] += 1
            accepted += 1
        if accepted:
            for st in self._state:
                if st.pending:
                    st.pending = False
                    st.sample = _sample_from(st.raw, self.arms, st.guard.last_t_s)
        return accepted

    def latest(self, arm: str) -> ArmSample | None:
        """The newest accepted sample of ``arm`` (with its ``recv_s``), or None before the first."""
        return self._state[self._arm_index(arm)].sample

    def age_s(self, arm: str, now_s: float) -> float:
        """Receiver time since the newest accepted sample of ``arm`` [s]; ``inf`` before the first."""
        st = self._state[self._arm_index(arm)]
        return now_s - st.guard.last_t_s if st.sample is not None else math.inf

    def clock_offset_s(self, arm: str) -> float:
        """The clock-offset estimate of ``arm``'s stream [s] (``inf`` before the first datagram)."""
        return self._state[self._arm_index(arm)].guard.clock.offset_s

    def _arm_index(self, arm: str) -> int:
        try:
            return self._index[arm]
        except KeyError:
            raise ArmLinkError(f"arm link: unknown arm {arm!r}; configured: {self.arms!r}") from None


class ArmLinkSender(DatagramSender):
    """Sends arm samples (the simulator, HIL tests, or a robot-side bridge written in Python).

    With ``key`` every datagram is the authenticated version 2. ``send`` never raises on a full
    socket buffer or an unreachable port: it counts the datagram in :attr:`send_errors` and
    returns False. ``source_host`` binds the socket to that local address.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 30300, arms: Sequence[str] = DEFAULT_ARMS, *,
                 key: bytes | None = None, source_host: str | None = None) -> None:
        self.arms: tuple[str, ...] = tuple(arms)
        self._index = {a: i for i, a in enumerate(self.arms)}
        self._key = key
        super().__init__(host, port, "arm link", ArmLinkError, source_host=source_host)

    def send(self, arm: str | int, seq: int, stamp_s: float, q: Sequence[float] | np.ndarray,
             tau: Sequence[float] | np.ndarray) -> bool:
        """Send one sample; ``arm`` is a name in ``arms`` or an arm id."""
        arm_id = arm if isinstance(arm, int) else self._index.get(arm)
        if arm_id is None:
            raise ArmLinkError(f"arm link: unknown arm {arm!r}; configured: {self.arms!r}")
        return self.send_raw(encode_sample(arm_id, seq, stamp_s, q, tau, self._key))

"""KUKA FRI arm link: one FRI client session per arm, answered from its own process, polled by the loop.

The robot sends a monitoring message every send period (1-10 ms) and expects the client's command
before the next one; the control loop runs at 200 Hz and must never wait. So the client is split:

* :class:`FriSession` (pure, one per arm) decides what to do with each datagram: accept it only from
  the configured robot host, decode it (:mod:`iiwa_comanip.hw.fri`), count every rejection by reason,
  and build the answer: every ``receiveMultiplier``-th accepted message, never in IDLE, the header
  alone while monitoring, the **hold** command while commanding (``jointPosition`` = the robot's
  interpolator position ``ipoData.jointPosition``; plus zero ``jointTorque`` in TORQUE mode, a zero
  wrench in WRENCH mode). It never commands motion of its own.
* The responder process (:func:`_responder_main`, started by :class:`FriLink`) owns the two sockets,
  runs the sessions and sends each answer as soon as the monitoring message is read, then publishes the
  message's fields and the counters into shared memory (one block per arm behind a lock that the loop
  only ever *tries* to take). It exits when the daemon closes it or dies (its pipe closes).
* :class:`FriLink` is what the loop polls, with the interface of
  :class:`~iiwa_comanip.hw.armlink.ArmLinkReceiver`: :meth:`~FriLink.poll`, :meth:`~FriLink.latest`,
  :meth:`~FriLink.age_s`, :attr:`~FriLink.stats`, :attr:`~FriLink.max_age_s`, :attr:`~FriLink.port`;
  plus :meth:`~FriLink.session_status` (per arm: session state, quality, safety state, and what was seen
  *since the previous poll*, so a one-message safety stop between two cycles is not missed) for the
  supervisor's FRI rules, and :meth:`~FriLink.inputs` (per-arm counters with ``as_dict()``).

Samples are ``(q, tau)`` in our sign convention (``tau = g(q) - J^T W``, ``docs/architecture.md``),
formed by a :class:`TorqueSource`: ``tau = sign * measuredTorque`` (default sign -1: the iiwa reports
the measured torque negated), or ``tau = g(q) - externalTorque`` with ``g = g_arm`` (Sunrise load
"none") or ``g = g_arm+tool`` (Sunrise load "tool"), see ``hw/fri.md``.

Reply latency (monitoring message received by the kernel -> ``sendto`` returned) is kept per arm in a
ring of the last :data:`LATENCY_RING` answers (:meth:`FriLink.reply_latencies_us`, the ``bench``).
"""

from __future__ import annotations

import gc
import logging
import math
import multiprocessing as mp
import os
import selectors
import socket
import struct
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from multiprocessing.connection import Connection
from typing import Any, Protocol

import numpy as np

from iiwa_comanip.errors import FriDecodeError, FriError
from iiwa_comanip.hw import fri
from iiwa_comanip.hw.fri import (ClientCommandMode, ControlMode, FriMonitoring, Quality, SafetyState, SessionState,
                                 encode_command)
from iiwa_comanip.hw.udp import seq_newer
from iiwa_comanip.timescale import scaled

log = logging.getLogger(__name__)

__all__ = ["FriArmConfig", "FriArmStatus", "FriLink", "FriLinkStats", "FriSample", "FriSession",
           "FriSessionStats", "TorqueSource", "kernel_rx_ns", "torque_sources"]

N = fri.N_JOINTS
LATENCY_RING = 16384
_ZEROS7 = (0.0,) * N
_ZEROS6 = (0.0,) * 6
#: Linux ``SO_TIMESTAMPNS`` (asm-generic; x86, arm, arm64, riscv): kernel receive time of each datagram
_SO_TIMESTAMPNS = 35
_KERNEL_STAMPS = sys.platform == "linux" and os.uname().machine in ("x86_64", "aarch64", "armv7l", "riscv64")


# ============================================================================ counters
@dataclass(slots=True)
class FriSessionStats:
    """Counters of one arm's FRI session (datagrams since the link opened). ``as_dict()`` for the status."""

    received: int = 0            #: datagrams read on this arm's port
    accepted: int = 0            #: monitoring messages accepted
    answered: int = 0            #: command messages sent
    bad_sender: int = 0      #: from another address than the configured robot host: dropped, never answered
    oversize: int = 0
    bad_encoding: int = 0
    missing_required: int = 0
    bad_identifier: int = 0
    bad_joint_count: int = 0
    non_finite: int = 0
    reordered: int = 0           #: sequence counter not newer than the last accepted one
    resyncs: int = 0             #: sequence restarted after max_age_s of silence (a new session)
    no_joint_data: int = 0       #: accepted, but without measured positions or the configured torque: no sample
    no_ipo: int = 0              #: commanding without an ipo position: answered with the header only
    malformed_streaks: int = 0   #: times ``malformed_streak`` malformed datagrams came in a row
    send_errors: int = 0
    socket_errors: int = 0

    @property
    def malformed(self) -> int:
        """Rejected as malformed (the decode reasons); foreign and reordered datagrams are not malformed."""
        return (self.oversize + self.bad_encoding + self.missing_required + self.bad_identifier
                + self.bad_joint_count + self.non_finite)

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


_STAT_NAMES: tuple[str, ...] = tuple(f.name for f in fields(FriSessionStats))
# "seen" counters: accepted messages per session state, per quality, per safety state (+ absent)
_SEEN = 5 + 4 + 5
_SAFETY_ABSENT = 4


@dataclass(slots=True)
class FriLinkStats:
    """Both arms' counters: totals like :class:`~iiwa_comanip.hw.armlink.ArmLinkStats`, and ``by_arm``."""

    by_arm: dict[str, FriSessionStats] = field(default_factory=dict)

    def _sum(self, name: str) -> int:
        return sum(getattr(s, name) for s in self.by_arm.values())

    @property
    def received(self) -> int:
        return self._sum("received")

    @property
    def accepted(self) -> int:
        return self._sum("accepted")

    @property
    def malformed(self) -> int:
        return sum(s.malformed for s in self.by_arm.values())

    @property
    def accepted_by_arm(self) -> dict[str, int]:
        return {a: s.accepted for a, s in self.by_arm.items()}

    def as_dict(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for arm, s in self.by_arm.items():
            out.update({f"{arm}_{k}": v for k, v in s.as_dict().items()})
        return out


# ============================================================================ the session (pure)
class FriSession:
    """One arm's FRI client session: what to do with each datagram (see the module docstring).

    ``robot_host``: the only source address accepted (None: any, for tests); ``max_age_s``: silence
    after which a sequence counter that is not newer is accepted as a new session (a resync);
    ``malformed_streak``: this many malformed datagrams in a row count one ``malformed_streaks``;
    ``torque``: ``"measured"`` or ``"external"``, the torque a sample needs (else ``no_joint_data``).
    """

    def __init__(self, arm: str, robot_host: str | None, *, max_age_s: float = 0.05, malformed_streak: int = 3,
                 torque: str = "measured") -> None:
        if torque not in ("measured", "external"):
            raise FriError(f"FRI {arm}: torque = {torque!r}: 'measured' or 'external'")
        self.arm = arm
        self.robot_host = robot_host
        self.max_age_s = float(max_age_s)
        self.malformed_streak = max(1, int(malformed_streak))
        self.torque = torque
        self.stats = FriSessionStats()
        self.seen = [0] * _SEEN              #: accepted messages per state (0-4), quality (5-8), safety (9-13)
        self.last: FriMonitoring | None = None
        self.last_recv_s = -math.inf
        self.last_malformed = ""             #: reason of the latest malformed datagram
        self.command_counter = 0             #: the client's own sequence counter (next command's)
        self._streak = 0
        self._since_idle = 0                 #: accepted non-IDLE messages of this session (receive multiplier)

    @property
    def in_malformed_streak(self) -> bool:
        """The latest ``malformed_streak`` (or more) datagrams from the robot were all malformed: the cause of
        FRI_MALFORMED persists until a valid message comes (foreign and reordered datagrams do not count)."""
        return self._streak >= self.malformed_streak

    def on_datagram(self, data: bytes, host: str, now_s: float) -> bytes | None:
        """Take one datagram from ``host`` at ``now_s`` [s]; the command to send back to its sender, or None."""
        st = self.stats
        st.received += 1
        if self.robot_host is not None and host != self.robot_host:
            st.bad_sender += 1
            return None
        try:
            m = fri.decode_monitoring(data)
        except FriDecodeError as exc:
            setattr(st, exc.reason, getattr(st, exc.reason) + 1)
            self.last_malformed = exc.reason
            self._streak += 1
            if self._streak == self.malformed_streak:
                st.malformed_streaks += 1
            return None
        self._streak = 0
        last = self.last
        if last is not None and not seq_newer(m.sequence_counter, last.sequence_counter):
            if now_s - self.last_recv_s <= self.max_age_s:
                st.reordered += 1
                return None
            st.resyncs += 1
            self._since_idle = 0
        st.accepted += 1
        self.last = m
        self.last_recv_s = now_s
        seen = self.seen
        seen[int(m.session_state)] += 1
        seen[5 + int(m.quality)] += 1
        seen[9 + (int(m.safety_state) if m.safety_state is not None else _SAFETY_ABSENT)] += 1
        torque = m.measured_torque if self.torque == "measured" else m.external_torque
        if m.measured_q is None or torque is None:
            st.no_joint_data += 1
        if m.session_state is SessionState.IDLE:
            self._since_idle = 0
            return None                                  # never answer in IDLE
        self._since_idle += 1
        mult = m.receive_multiplier if m.receive_multiplier and m.receive_multiplier > 0 else 1
        if self._since_idle % mult:
            return None
        reply = self._command(m)
        self.command_counter = (self.command_counter + 1) % (1 << 32)
        st.answered += 1
        return reply

    def _command(self, m: FriMonitoring) -> bytes:
        seq, refl = self.command_counter, m.sequence_counter
        if m.session_state in (SessionState.MONITORING_WAIT, SessionState.MONITORING_READY):
            return encode_command(seq, refl)
        if m.ipo_q is None:                               # cannot hold without the robot's position
            self.stats.no_ipo += 1
            return encode_command(seq, refl)
        mode = m.client_command_mode
        if mode is ClientCommandMode.TORQUE:
            return encode_command(seq, refl, joint_position=m.ipo_q, joint_torque=_ZEROS7)
        if mode is ClientCommandMode.WRENCH:
            return encode_command(seq, refl, joint_position=m.ipo_q, wrench=_ZEROS6)
        return encode_command(seq, refl, joint_position=m.ipo_q)


# ============================================================================ torques -> our tau
class ArmGravityModel(Protocol):
    """What :func:`torque_sources` needs of :class:`iiwa_comanip.model.ArmModel`."""

    def gravity_torques(self, q: object) -> np.ndarray: ...
    def joint_torques(self, q: object, tcp_wrench: object) -> np.ndarray: ...
    def tcp_rotation(self, q: object) -> np.ndarray: ...


class ToolLike(Protocol):
    """What :func:`tool_gravity` needs of a tool (:class:`~iiwa_comanip.layers.force.ToolParams`), read-only."""

    @property
    def mass_kg(self) -> float: ...
    @property
    def com_m(self) -> Sequence[float]: ...


class TorqueSource:
    """Turns one monitoring message's torques into our ``tau`` [Nm] (``hw/fri.md``).

    ``kind = "measured"``: ``tau = measured_sign * measuredTorque``; ``kind = "external"``:
    ``tau = gravity(q) - externalTorque`` (``gravity`` required: g_arm or g_arm+tool of our model).
    """

    def __init__(self, kind: str = "measured", measured_sign: int = -1,
                 gravity: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        if kind not in ("measured", "external"):
            raise FriError(f"FRI torque source {kind!r}: 'measured' or 'external'")
        if measured_sign not in (-1, 1):
            raise FriError(f"FRI measured_torque_sign {measured_sign!r}: -1 or 1")
        if kind == "external" and gravity is None:
            raise FriError("FRI torque source 'external' needs the model's gravity torques")
        self.kind = kind
        self.measured_sign = float(measured_sign)
        self.gravity = gravity

    def tau(self, q: np.ndarray, measured: np.ndarray | None, external: np.ndarray | None) -> np.ndarray | None:
        """``tau`` (7,) [Nm], or None without the torque this source uses."""
        if self.kind == "measured":
            return None if measured is None else self.measured_sign * measured
        if external is None or self.gravity is None:
            return None
        return np.asarray(self.gravity(q), dtype=float) - external


def tool_gravity(arm_model: ArmGravityModel, tool: ToolLike | None,
                 gravity_m_s2: float = 9.81) -> Callable[[np.ndarray], np.ndarray]:
    """``q -> g_arm+tool(q) = g_arm(q) - J(q)^T W_tool(q)`` [Nm]: the arm's gravity torques with the tool
    as part of the arm; ``W_tool = [m tcp_R_base G; c x (m tcp_R_base G)]`` in the TCP frame, as the force
    layer's tool compensation (eq. 1-4) takes it off again. ``tool`` None or massless: ``g_arm``."""
    if tool is None or tool.mass_kg == 0.0:
        return arm_model.gravity_torques
    G = np.array((0.0, 0.0, -float(gravity_m_s2)))
    m = float(tool.mass_kg)
    c = np.array(tool.com_m, dtype=float)

    def g(q: np.ndarray) -> np.ndarray:
        f = m * (np.asarray(arm_model.tcp_rotation(q)).T @ G)
        return np.asarray(arm_model.joint_torques(q, np.concatenate((f, np.cross(c, f)))), dtype=float)

    return g


def torque_sources(model: Any, tools: Mapping[str, ToolLike], arms: Sequence[str], *, torque: str = "measured",
                   measured_sign: int = -1, sunrise_load: str = "none") -> dict[str, TorqueSource]:
    """One :class:`TorqueSource` per arm from ``[arm_link.fri]`` (``model``: a :class:`~iiwa_comanip.model.RobotModel`).

    ``sunrise_load``: the load data configured on the Sunrise side, which KUKA's external torque
    already accounts for: ``"none"`` -> ``tau = g_arm(q) - externalTorque``; ``"tool"`` ->
    ``tau = g_arm+tool(q) - externalTorque`` with each arm's configured tool (:func:`tool_gravity`).
    """
    if sunrise_load not in ("none", "tool"):
        raise FriError(f"FRI sunrise_load {sunrise_load!r}: 'none' or 'tool'")
    out = {}
    for arm in arms:
        gravity = None
        if torque == "external":
            am = model.arm(arm)
            gravity = tool_gravity(am, tools.get(arm)) if sunrise_load == "tool" else am.gravity_torques
        out[arm] = TorqueSource(torque, measured_sign, gravity)
    return out


# ============================================================================ shared memory layout
# ints (int64): the latest message's scalars, then the stats counters, the seen counters, the latency index
_I_SEQ, _I_STATE, _I_QUALITY, _I_SAFETY, _I_CONTROL, _I_CMDMODE, _I_OPMODE, _I_PERIOD, _I_MULT = range(9)
_I_HAS_Q, _I_HAS_TM, _I_HAS_TE, _I_HAS_IPO, _I_MALFORMED_REASON, _I_IN_STREAK = range(9, 15)
_I_STATS = 15
_I_SEEN = _I_STATS + len(_STAT_NAMES)
_I_LAT = _I_SEEN + _SEEN
_N_INTS = _I_LAT + 1
# floats (float64): receive time [s, CLOCK_MONOTONIC], robot time stamp [s], q, measured, external, ipo
_F_RECV, _F_STAMP = 0, 1
_F_Q, _F_TM, _F_TE, _F_IPO = 2, 2 + N, 2 + 2 * N, 2 + 3 * N
_N_FLOATS = 2 + 4 * N
_REASON_CODES = ("",) + fri.REJECT_REASONS
_ABSENT = -1


class _Block:
    """One arm's shared block: ints, floats, the reply-latency ring [us], and the lock around them."""

    def __init__(self, ctx: Any) -> None:
        self.ints = ctx.RawArray("q", _N_INTS)
        self.floats = ctx.RawArray("d", _N_FLOATS)
        self.latency = ctx.RawArray("d", LATENCY_RING)
        self.lock = ctx.Lock()


def _publish(block: _Block, s: FriSession, latency_us: float | None) -> None:
    """Child side: the session's latest message and counters into the block (under its lock)."""
    m = s.last
    ints, floats = block.ints, block.floats
    with block.lock:
        if m is not None:
            ints[_I_SEQ] = m.sequence_counter
            ints[_I_STATE] = int(m.session_state)
            ints[_I_QUALITY] = int(m.quality)
            for i, v in ((_I_SAFETY, m.safety_state), (_I_CONTROL, m.control_mode),
                         (_I_CMDMODE, m.client_command_mode), (_I_OPMODE, m.operation_mode),
                         (_I_PERIOD, m.send_period_ms), (_I_MULT, m.receive_multiplier)):
                ints[i] = _ABSENT if v is None else int(v)
            floats[_F_RECV] = s.last_recv_s
            floats[_F_STAMP] = math.nan if m.timestamp_s is None else m.timestamp_s
            for i_has, i_f, values in ((_I_HAS_Q, _F_Q, m.measured_q), (_I_HAS_TM, _F_TM, m.measured_torque),
                                       (_I_HAS_TE, _F_TE, m.external_torque), (_I_HAS_IPO, _F_IPO, m.ipo_q)):
                if values is None:
                    ints[i_has] = 0
                else:
                    ints[i_has] = 1
                    floats[i_f:i_f + N] = values
        ints[_I_MALFORMED_REASON] = _REASON_CODES.index(s.last_malformed)
        ints[_I_IN_STREAK] = int(s.in_malformed_streak)
        st = s.stats
        for k, name in enumerate(_STAT_NAMES):
            ints[_I_STATS + k] = getattr(st, name)
        ints[_I_SEEN:_I_SEEN + _SEEN] = s.seen
        if latency_us is not None:
            k = ints[_I_LAT]
            block.latency[k % LATENCY_RING] = latency_us
            ints[_I_LAT] = k + 1


# ============================================================================ the responder process
@dataclass(frozen=True, slots=True)
class FriArmConfig:
    """One arm's FRI endpoint: where the daemon listens and which robot it accepts."""

    arm: str
    bind_host: str
    port: int
    robot_host: str | None


def kernel_rx_ns(ancdata: list[tuple[int, int, bytes]]) -> int | None:
    """The ``SO_TIMESTAMPNS`` receive time [ns, CLOCK_REALTIME] in ``recvmsg``'s ancillary data, if any."""
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = struct.unpack_from("@qq", data)
            return sec * 1_000_000_000 + nsec
    return None


def _responder_main(arms: Sequence[FriArmConfig], blocks: Sequence[_Block], conn: Connection, max_age_s: float,
                    malformed_streak: int, torque: str, rt_priority: int | None) -> None:
    """The responder process: bind, say ready, answer every monitoring message at once until told to stop.

    Arms with the same ``(bind_host, port)`` (and different robot hosts) share one socket: a datagram goes
    to the session of the arm whose robot host sent it (LBRServer unchanged sends every arm to port 30200).
    """
    groups: dict[tuple[str, int], list[int]] = {}
    for i, a in enumerate(arms):
        where = (a.bind_host, a.port) if a.port else (a.bind_host, -i - 1)   # port 0: one free port per arm
        groups.setdefault(where, []).append(i)
    socks: list[socket.socket] = []
    members: list[list[int]] = []
    try:
        for (host, port), idx in groups.items():
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            members.append(idx)
            s.bind((host, max(0, port)))
            s.setblocking(False)
            if _KERNEL_STAMPS:
                try:
                    s.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                except OSError:
                    pass
    except OSError as exc:
        names = " and ".join(arms[i].arm for i in idx)
        conn.send(("error", f"cannot bind UDP {host}:{max(0, port)} for the {names} arm: {exc}"))
        for s in socks:
            s.close()
        return
    by_host = [{arms[i].robot_host: i for i in idx} for idx in members]
    rt = "not requested"
    if rt_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
            rt = f"SCHED_FIFO {rt_priority}"
        except (OSError, AttributeError) as exc:
            rt = f"refused: {exc}"
    sessions = [FriSession(a.arm, a.robot_host, max_age_s=max_age_s, malformed_streak=malformed_streak,
                           torque=torque) for a in arms]
    # warm the codec up (first calls allocate and import lazily): the first answer is as fast as the rest
    warm = FriSession("warm-up", None)
    warm.on_datagram(fri.encode_monitoring(0, SessionState.COMMANDING_ACTIVE, Quality.GOOD, measured_q=_ZEROS7,
                                           measured_torque=_ZEROS7, external_torque=_ZEROS7, ipo_q=_ZEROS7,
                                           client_command_mode=ClientCommandMode.TORQUE,
                                           safety_state=SafetyState.NORMAL_OPERATION, timestamp_s=0.0), "", 0.0)
    ports = [0] * len(arms)
    for s, idx in zip(socks, members):
        for i in idx:
            ports[i] = s.getsockname()[1]
    conn.send(("ready", ports, rt))
    gc.collect()
    gc.freeze()
    sel = selectors.DefaultSelector()
    for i, s in enumerate(socks):
        sel.register(s, selectors.EVENT_READ, i)
    sel.register(conn, selectors.EVENT_READ, -1)
    bufsize = fri.MAX_DATAGRAM_BYTES + 1          # one spare byte: an oversized datagram shows as such
    ancsize = socket.CMSG_SPACE(16)
    monotonic, time_ns = time.monotonic, time.time_ns
    try:
        while True:
            for ready, _ in sel.select():
                i = ready.data
                if i < 0:
                    try:
                        if conn.recv() == "stop":
                            return
                    except (EOFError, OSError):
                        return                       # the daemon is gone
                    continue
                sock, hosts, first = socks[i], by_host[i], members[i][0]
                while True:
                    try:
                        data, anc, flags, addr = sock.recvmsg(bufsize, ancsize)
                    except BlockingIOError:
                        break
                    except OSError:
                        sessions[first].stats.socket_errors += 1
                        break
                    rx_ns = kernel_rx_ns(anc) if anc else None
                    if rx_ns is None:
                        rx_ns = time_ns()
                    if flags & socket.MSG_TRUNC:
                        data = data + b"\0"          # more than the buffer: oversize
                    k = hosts.get(addr[0], hosts.get(None, first))   # unknown sender: the first arm counts it
                    session, block = sessions[k], blocks[k]
                    reply = session.on_datagram(data, addr[0], monotonic())
                    latency = None
                    if reply is not None:
                        try:
                            sock.sendto(reply, addr)
                            latency = (time_ns() - rx_ns) / 1000.0
                        except OSError:
                            session.stats.send_errors += 1
                    _publish(block, session, latency)
    finally:
        for s in socks:
            s.close()


# ============================================================================ what the loop polls
@dataclass(frozen=True, slots=True)
class FriSample:
    """One arm sample from FRI: ``q`` [rad] and ``tau`` [Nm] (our sign) as read-only (7,) arrays.

    ``seq``: the monitoring message's sequence counter; ``stamp_s``: the robot's time stamp (Unix [s],
    NaN if absent); ``recv_s``: when the responder read it (CLOCK_MONOTONIC [s]); the raw torques as sent.
    """

    arm: str
    seq: int
    stamp_s: float
    q: np.ndarray
    tau: np.ndarray
    recv_s: float
    measured_torque: np.ndarray | None
    external_torque: np.ndarray | None


@dataclass(frozen=True, slots=True)
class FriArmStatus:
    """One arm's FRI session as the supervisor sees it after a poll.

    The latest message's ``session_state``, ``quality``, ``safety_state`` (None: not reported) and modes;
    and over the messages accepted *since the previous poll*: the lowest session state and quality seen,
    the safety states other than NORMAL_OPERATION seen (``"absent"`` when a message did not report one),
    and how many malformed streaks began (``malformed_streaks_new``, last reason ``malformed_reason``);
    ``in_malformed_streak``: the streak still lasts (no valid message since, :attr:`FriSession.in_malformed_streak`).
    ``messages``: accepted messages in all.
    """

    arm: str
    messages: int
    session_state: SessionState | None
    quality: Quality | None
    safety_state: SafetyState | None
    control_mode: ControlMode | None = None
    client_command_mode: ClientCommandMode | None = None
    send_period_ms: int | None = None
    receive_multiplier: int | None = None
    lowest_state_seen: SessionState | None = None
    lowest_quality_seen: Quality | None = None
    unsafe_seen: tuple[str, ...] = ()
    malformed_streaks_new: int = 0
    malformed_reason: str = ""
    in_malformed_streak: bool = False

    def as_dict(self) -> dict[str, Any]:
        def name(v: Any) -> Any:
            return v.name if v is not None else None
        return {"session_state": name(self.session_state), "quality": name(self.quality),
                "safety_state": name(self.safety_state), "control_mode": name(self.control_mode),
                "client_command_mode": name(self.client_command_mode), "send_period_ms": self.send_period_ms,
                "receive_multiplier": self.receive_multiplier, "messages": self.messages}


def _enum_or_none(cls: Any, v: int) -> Any:
    if v < 0:
        return None
    try:
        return cls(v)
    except ValueError:
        return None


class _ArmView:
    """Parent side of one arm: copies of the block, the sample, and the counters at the previous poll."""

    def __init__(self, arm: str, block: _Block) -> None:
        self.arm = arm
        self.block = block
        self.ints = np.zeros(_N_INTS, dtype=np.int64)
        self.floats = np.zeros(_N_FLOATS)
        self._ints_src = np.frombuffer(block.ints, dtype=np.int64)
        self._floats_src = np.frombuffer(block.floats, dtype=np.float64)
        self.accepted_seen = 0
        self.seen_prev = np.zeros(_SEEN, dtype=np.int64)
        self.streaks_prev = 0
        self.stats = FriSessionStats()
        self.sample: FriSample | None = None
        self.status = FriArmStatus(arm, 0, None, None, None)
        self.busy = 0

    def read(self, wait_s: float) -> bool:
        lock = self.block.lock
        if not lock.acquire(False):
            if not lock.acquire(True, wait_s):
                self.busy += 1
                return False
        try:
            self.ints[:] = self._ints_src
            self.floats[:] = self._floats_src
        finally:
            lock.release()
        return True


class FriLink:
    """Both arms over FRI, for the loop (see the module docstring); a context manager.

    Starts the responder process and waits until it has bound the ports (``start_timeout_s``, times the
    machine-speed factor of :mod:`iiwa_comanip.timescale`: a fresh interpreter imports numpy and protobuf); a bind
    error or a process that does not come up is a :class:`~iiwa_comanip.errors.FriError`. ``port=0`` in an
    :class:`FriArmConfig` picks a free port (see :attr:`ports`). ``sources``: each arm's
    :class:`TorqueSource` (default: measured torque, sign -1). ``rt_priority``: SCHED_FIFO priority of
    the responder (None: normal scheduling; refused: a warning).
    """

    def __init__(self, arms: Sequence[FriArmConfig], *, sources: Mapping[str, TorqueSource] | None = None,
                 max_age_s: float = 0.05, malformed_streak: int = 3, rt_priority: int | None = None,
                 start_timeout_s: float = 120.0, lock_wait_s: float = 2e-4) -> None:
        start_timeout_s = scaled(start_timeout_s)          # a process start: the machine's speed
        if not arms or len({a.arm for a in arms}) != len(arms):
            raise FriError(f"FRI link: arms {[a.arm for a in arms]!r}: at least one, distinct names")
        if not max_age_s > 0:
            raise FriError(f"FRI link: max_age_s = {max_age_s!r}: must be > 0")
        self.arms: tuple[str, ...] = tuple(a.arm for a in arms)
        self.max_age_s = float(max_age_s)
        self.lock_wait_s = float(lock_wait_s)
        self.sources = dict(sources) if sources is not None else {a: TorqueSource() for a in self.arms}
        kinds = {s.kind for s in self.sources.values()}
        if set(self.sources) != set(self.arms) or len(kinds) != 1:
            raise FriError("FRI link: one torque source per arm, all of the same kind")
        self.stats = FriLinkStats()
        ctx = mp.get_context("spawn")
        blocks = [_Block(ctx) for _ in arms]
        self._views = {a.arm: _ArmView(a.arm, b) for a, b in zip(arms, blocks)}
        for v in self._views.values():
            self.stats.by_arm[v.arm] = v.stats
        parent, child = ctx.Pipe()
        self._conn = parent
        self._proc = ctx.Process(target=_responder_main, name="iiwa-comanip-fri",
                                 args=(tuple(arms), blocks, child, self.max_age_s, malformed_streak,
                                       kinds.pop(), rt_priority), daemon=True)
        self._proc.start()
        child.close()
        try:
            if not parent.poll(start_timeout_s):
                raise FriError(f"FRI link: the responder process did not start within {start_timeout_s:g} s")
            msg = parent.recv()
        except (EOFError, OSError) as exc:
            self._kill()
            raise FriError(f"FRI link: the responder process died while starting ({exc})") from None
        except FriError:
            self._kill()
            raise
        if msg[0] != "ready":
            self._kill()
            raise FriError(f"FRI link: {msg[1]}")
        self.ports: dict[str, int] = dict(zip(self.arms, msg[1]))
        self.realtime = msg[2]
        self.endpoints = tuple(FriArmConfig(a.arm, a.bind_host, self.ports[a.arm], a.robot_host) for a in arms)

    # ------------------------------------------------------------------ the ArmLinkReceiver interface
    @property
    def port(self) -> int:
        """The first arm's UDP port (all of them: :attr:`ports`)."""
        return self.ports[self.arms[0]]

    def describe(self) -> str:
        """Where the link listens and whom it accepts, for messages to people."""
        return "; ".join(f"FRI {e.arm}: UDP {e.bind_host}:{e.port} from {e.robot_host or 'any host'}"
                         for e in self.endpoints)

    def poll(self, now_s: float) -> int:
        """Read each arm's latest message and counters; returns the new accepted messages. Never blocks
        longer than ``lock_wait_s`` per arm, never raises for what the robot sends."""
        new = 0
        for view in self._views.values():
            if not view.read(self.lock_wait_s):
                continue
            ints, floats = view.ints, view.floats
            st = view.stats
            for k, name in enumerate(_STAT_NAMES):
                setattr(st, name, int(ints[_I_STATS + k]))
            accepted = st.accepted
            fresh = accepted - view.accepted_seen
            view.accepted_seen = accepted
            seen = ints[_I_SEEN:_I_SEEN + _SEEN]
            d = seen - view.seen_prev
            view.seen_prev = seen.copy()
            streaks = st.malformed_streaks - view.streaks_prev
            view.streaks_prev = st.malformed_streaks
            if accepted == 0:
                view.status = FriArmStatus(view.arm, 0, None, None, None, malformed_streaks_new=streaks,
                                           malformed_reason=_REASON_CODES[int(ints[_I_MALFORMED_REASON])],
                                           in_malformed_streak=bool(ints[_I_IN_STREAK]))
                continue
            states = [i for i in range(5) if d[i] > 0]
            qualities = [i for i in range(4) if d[5 + i] > 0]
            unsafe = tuple(("absent" if i == _SAFETY_ABSENT else SafetyState(i).name)
                           for i in range(1, 5) if d[9 + i] > 0)
            view.status = FriArmStatus(
                arm=view.arm, messages=accepted,
                session_state=_enum_or_none(SessionState, int(ints[_I_STATE])),
                quality=_enum_or_none(Quality, int(ints[_I_QUALITY])),
                safety_state=_enum_or_none(SafetyState, int(ints[_I_SAFETY])),
                control_mode=_enum_or_none(ControlMode, int(ints[_I_CONTROL])),
                client_command_mode=_enum_or_none(ClientCommandMode, int(ints[_I_CMDMODE])),
                send_period_ms=None if ints[_I_PERIOD] < 0 else int(ints[_I_PERIOD]),
                receive_multiplier=None if ints[_I_MULT] < 0 else int(ints[_I_MULT]),
                lowest_state_seen=SessionState(min(states)) if states else None,
                lowest_quality_seen=Quality(min(qualities)) if qualities else None,
                unsafe_seen=unsafe, malformed_streaks_new=streaks,
                malformed_reason=_REASON_CODES[int(ints[_I_MALFORMED_REASON])],
                in_malformed_streak=bool(ints[_I_IN_STREAK]))
            if fresh <= 0:
                continue
            new += fresh
            source = self.sources[view.arm]
            needed = _I_HAS_TM if source.kind == "measured" else _I_HAS_TE
            if not (ints[_I_HAS_Q] and ints[needed]):
                continue
            q = floats[_F_Q:_F_Q + N].copy()
            tm = floats[_F_TM:_F_TM + N].copy() if ints[_I_HAS_TM] else None
            te = floats[_F_TE:_F_TE + N].copy() if ints[_I_HAS_TE] else None
            tau = source.tau(q, tm, te)
            if tau is None:
                continue
            tau = np.asarray(tau, dtype=np.float64)
            for a in (q, tau, tm, te):
                if a is not None:
                    a.setflags(write=False)
            view.sample = FriSample(view.arm, int(ints[_I_SEQ]), float(floats[_F_STAMP]), q, tau,
                                    float(floats[_F_RECV]), tm, te)
        return new

    def latest(self, arm: str) -> FriSample | None:
        """The newest sample of ``arm`` (with joint positions and the configured torque), or None."""
        return self._view(arm).sample

    def age_s(self, arm: str, now_s: float) -> float:
        """Time since the newest sample of ``arm`` was received [s]; ``inf`` before the first."""
        s = self._view(arm).sample
        return now_s - s.recv_s if s is not None else math.inf

    # ------------------------------------------------------------------ FRI specifics
    def session_status(self) -> dict[str, FriArmStatus]:
        """Per arm, the session as of the last :meth:`poll` (see :class:`FriArmStatus`)."""
        return {a: v.status for a, v in self._views.items()}

    def inputs(self) -> dict[str, FriSessionStats]:
        """Per-arm counters for the daemon's ``status["inputs"]``: ``{"fri_left": stats, ...}``."""
        return {f"fri_{a}": v.stats for a, v in self._views.items()}

    def peek_counters(self, arm: str) -> FriSessionStats:
        """The responder's counters of ``arm`` as they are now, without a :meth:`poll` (what the next poll
        reports as new is left untouched; test rigs wait on them)."""
        view = self._view(arm)
        with view.block.lock:
            ints = np.frombuffer(view.block.ints, dtype=np.int64)[_I_STATS:_I_STATS + len(_STAT_NAMES)].copy()
        return FriSessionStats(**{name: int(v) for name, v in zip(_STAT_NAMES, ints)})

    def reply_latencies_us(self, arm: str) -> np.ndarray:
        """The last (up to :data:`LATENCY_RING`) reply latencies of ``arm`` [us], oldest first."""
        view = self._view(arm)
        with view.block.lock:
            n = int(view.block.ints[_I_LAT])
            ring = np.frombuffer(view.block.latency, dtype=np.float64).copy()
        if n <= LATENCY_RING:
            return ring[:n]
        k = n % LATENCY_RING
        return np.concatenate((ring[k:], ring[:k]))

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    def close(self) -> None:
        """Stop the responder process (it stops answering: the robot's sessions will end)."""
        if self._proc.is_alive():
            try:
                self._conn.send("stop")
            except (OSError, ValueError):
                pass
            self._proc.join(timeout=scaled(2.0))
        self._kill()
        self._conn.close()

    def _kill(self) -> None:
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=scaled(2.0))

    def _view(self, arm: str) -> _ArmView:
        try:
            return self._views[arm]
        except KeyError:
            raise FriError(f"FRI link: unknown arm {arm!r}; configured: {self.arms!r}") from None

    def __enter__(self) -> FriLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

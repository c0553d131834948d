"""The FRI robot emulator: two Sunrise controllers playing KUKA's side of FRI from the simulated arms.

Each :class:`EmulatedController` is one iiwa's controller running an FRI application in the manner of
LBR-Stack's LBRServer (``hw/sunrise/``): it sends a monitoring message every send period, checks
every command of the client, computes the connection quality from the client's answers and runs the
session states. :class:`FriRobot` puts two of them on UDP with one time base and the arms' physics of
``sim-arms`` (:class:`~iiwa_comanip.sim.arms.SimulatedArms`: the holding pose, the config's tools, the
part, a settable push on it, torque noise and bias).

What each monitoring message carries (``hw/fri.md``), ``tau`` being the simulated actuator torque
``g(q) - J^T W_tcp + d`` (``d``: bias + noise)::

    measuredJointPosition = ipoData.jointPosition = commandedJointPosition = q    (the arm holds)
    measuredTorque = -tau                           (the iiwa's sign, Drake's notes)
    externalTorque = J^T W_ext - d                  (natural sign; KUKA's residual of its model)
        W_ext = W_tcp            with sunrise_load = "none"   (the tool's weight is external)
        W_ext = W_tcp - W_tool   with sunrise_load = "tool"   (the robot's load data hold the tool)

Quality (:meth:`EmulatedController.quality`): an answer is due after every ``receive_multiplier``-th
message and is on time if it arrives (kernel receive time) before ``receive_multiplier`` send periods
have passed since the message left (``answer_deadline_ms`` instead, if set); over the dues of the last
``quality_window_s``: >= 95 % on time EXCELLENT, >= 80 % GOOD, >= 50 % FAIR, else POOR (no resolved due
yet: POOR; a window with nothing to judge, because the emulator itself sent nothing, keeps the quality it
had). Only the client is judged, not the emulator's own scheduling: the deadline runs from the
``sendto`` (:meth:`EmulatedController.sent_at`), and a due is missed only once every answer that reached
the socket before its deadline has been read (:attr:`EmulatedController.read_until_ns`). The kernel's
receive stamps (``SO_TIMESTAMPNS``) are on only after Linux has run its deferred work for the first
socket of the machine that asks for them; until then a datagram is stamped when it is read, so an
answer that came in time but was read late would count as late: the emulator waits at construction
until a probe datagram to itself comes back stamped before its read (:func:`_wait_for_kernel_stamps`).

Session states: MONITORING_WAIT until the quality is GOOD -> MONITORING_READY -> after
``commanding_after_s`` the application starts its motion: COMMANDING_WAIT -> after
``active_after_commands`` valid hold commands COMMANDING_ACTIVE. Quality below GOOD while ready or
commanding -> MONITORING_WAIT (the motion aborts); POOR after the session was ready -> IDLE (the session
ends; messages go on in IDLE).

A valid command (counted in ``violations`` otherwise, by kind): a protobuf command message with every
required field and identifier 0x34001; its own sequence counter +1 per command; reflecting a monitoring
message that was sent; none for a message sent in IDLE; for a message sent while commanding, the
``jointPosition`` equal to that message's ipo position (hold: anything else is ``moved``), plus 7 zero
``jointTorque`` in TORQUE mode or a zero wrench in WRENCH mode.

Fault injection (:data:`INJECTIONS`): ``safety-stop`` (safetyState SAFETY_STOP_LEVEL_1), ``quality-drop``
(quality capped at FAIR), ``silence`` (no more messages), ``session-idle`` (the session ends: IDLE);
:meth:`EmulatedController.clear` lifts them (after ``session-idle`` or ``silence`` a new session starts).
"""

from __future__ import annotations

import math
import selectors
import socket
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from google.protobuf.message import DecodeError

from iiwa_comanip.errors import ConfigError
from iiwa_comanip.hw import fri
from iiwa_comanip.hw import fri_pb2 as pb
from iiwa_comanip.hw.fri import ClientCommandMode, ControlMode, Quality, SafetyState, SessionState
from iiwa_comanip.hw.fri_link import kernel_rx_ns

__all__ = ["EmulatedController", "FriRobot", "FriRobotParams", "INJECTIONS"]

INJECTIONS = ("safety-stop", "quality-drop", "silence", "session-idle")
_SO_TIMESTAMPNS = 35
_KERNEL_STAMPS = sys.platform == "linux"
_COMMANDING = (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)


@dataclass(frozen=True, slots=True)
class FriRobotParams:
    """What the Sunrise application is set to (LBRServer's smartPAD choices) and the emulator's rules."""

    send_period_ms: int = 5
    receive_multiplier: int = 1
    control_mode: ControlMode = ControlMode.JOINT_IMPEDANCE
    client_command_mode: ClientCommandMode = ClientCommandMode.POSITION
    sunrise_load: str = "none"
    quality_window_s: float = 0.25
    commanding_after_s: float = 0.1
    active_after_commands: int = 10
    #: how late an answer may arrive [ms] (None: ``receive_multiplier`` send periods, as the robot); test rigs
    #: under software emulation allow more
    answer_deadline_ms: float | None = None

    def __post_init__(self) -> None:
        src = "<fri-robot>"
        if not 1 <= self.send_period_ms <= 100:
            raise ConfigError(src, "send_period_ms", self.send_period_ms, "an integer in [1, 100] [ms]")
        if not 1 <= self.receive_multiplier <= 100:
            raise ConfigError(src, "receive_multiplier", self.receive_multiplier, "an integer in [1, 100]")
        if self.sunrise_load not in ("none", "tool"):
            raise ConfigError(src, "sunrise_load", self.sunrise_load, "'none' or 'tool'")
        if not (self.quality_window_s > 0 and self.commanding_after_s >= 0 and self.active_after_commands >= 1):
            raise ConfigError(src, "quality_window_s/commanding_after_s/active_after_commands",
                              (self.quality_window_s, self.commanding_after_s, self.active_after_commands),
                              "> 0, >= 0, >= 1")

    @property
    def period_s(self) -> float:
        return self.send_period_ms / 1000.0


@dataclass(slots=True)
class _Sent:
    state: SessionState
    ipo: tuple[float, ...]
    t_ns: int                     #: CLOCK_REALTIME when sent


@dataclass(slots=True)
class _Due:
    first: int                    #: sequence counters [first, last] the answer may reflect
    last: int
    deadline_ns: int
    answered: bool = False


@dataclass(slots=True)
class Injected:
    safety_stop: bool = False
    quality_drop: bool = False
    silence: bool = False
    idle: bool = False


def _wait_for_kernel_stamps(sock: socket.socket, timeout_s: float = 2.0, gap_s: float = 0.002) -> bool:
    """Wait until ``sock`` (non-blocking, ``SO_TIMESTAMPNS`` set) gets receive stamps from the kernel.

    Linux turns receive stamping on through deferred work when the first socket of the machine asks for it;
    until then a datagram is stamped when it is read. A probe sent to the socket itself and read ``gap_s``
    later carries a stamp before the read once stamping is on. Returns whether it is (False after
    ``timeout_s``: the stamps are read times, answers read late count as late). Other datagrams read here
    are dropped (none is expected before the first monitoring message is sent)."""
    probe = b"iiwa-comanip fri-robot stamp probe"
    end = time.monotonic() + timeout_s
    while True:
        try:
            sock.sendto(probe, sock.getsockname())
        except OSError:
            return False
        time.sleep(gap_s)
        before_read = time.time_ns()
        stamp = None
        while True:
            try:
                data, anc, _flags, _addr = sock.recvmsg(64, socket.CMSG_SPACE(16))
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                return False
            if data == probe:
                stamp = kernel_rx_ns(anc)
        if stamp is not None and stamp < before_read:
            return True
        if time.monotonic() >= end:
            return False


class EmulatedController:
    """One arm's Sunrise controller (see the module docstring). No sockets: bytes in, bytes out.

    ``physics()`` returns ``(q, tau, disturbance, w_tcp)`` for this cycle ([rad], [N·m], [N·m], TCP wrench
    [N, N·m]); ``jacobian``: ``q -> (6, 7)`` TCP Jacobian (LOCAL) of the arm; ``tool_wrench``: the tool's
    weight at the TCP (6,), taken out of the external wrench with ``sunrise_load = "tool"``.
    """

    def __init__(self, arm: str, params: FriRobotParams,
                 physics: Callable[[], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                 jacobian: Callable[[np.ndarray], np.ndarray], tool_wrench: np.ndarray) -> None:
        self.arm = arm
        self.params = params
        self.physics = physics
        self.jacobian = jacobian
        self.tool_wrench = np.asarray(tool_wrench, dtype=float)
        self.injected = Injected()
        self.sequence_counter = 0                  #: the robot's counter of monitoring messages
        self.last_command_counter: int | None = None
        self.state = SessionState.MONITORING_WAIT
        self.sent_messages = 0
        self.commands = 0
        self.valid_commands = 0
        self.on_time = 0
        self.late = 0
        self.missed = 0
        self.violations: dict[str, int] = {}
        self.truth: deque[tuple[int, np.ndarray, np.ndarray]] = deque(maxlen=20_000)   #: (seq, q, tau)
        #: every command that reached the socket before this time (CLOCK_REALTIME [ns]) has been handed to
        #: :meth:`on_command` (set by :class:`FriRobot` after each drain; None: all of them, as in the tests):
        #: an answer still unread is never judged missed because the *emulator* was not scheduled in time
        self.read_until_ns: int | None = None
        self._new_session(0)

    # ------------------------------------------------------------------ session
    def _new_session(self, now_ns: int) -> None:
        self.state = SessionState.MONITORING_WAIT
        self._was_ready = False
        self._t_ready_ns = 0
        self._valid_in_wait = 0
        self._n_in_session = 0
        self._dues: deque[_Due] = deque()
        self._resolved: deque[tuple[int, bool]] = deque()     # (deadline_ns, on time)
        self._quality = Quality.POOR                           # the client's, before an injected cap
        self._sent: dict[int, _Sent] = {}
        self._sent_order: deque[int] = deque()

    def inject(self, kind: str) -> None:
        if kind == "safety-stop":
            self.injected.safety_stop = True
        elif kind == "quality-drop":
            self.injected.quality_drop = True
        elif kind == "silence":
            self.injected.silence = True
        elif kind == "session-idle":
            self.injected.idle = True
            self.state = SessionState.IDLE
        else:
            raise ConfigError("<fri-robot>", "inject", kind, ", ".join(INJECTIONS))

    def clear(self, now_ns: int | None = None) -> None:
        """Lift every injection; a session that had ended (or gone silent) starts again."""
        restart = self.state is SessionState.IDLE or self.injected.silence
        self.injected = Injected()
        if restart:
            self._new_session(time.time_ns() if now_ns is None else now_ns)

    def quality(self, now_ns: int) -> Quality:
        """The connection quality from the answers of the last ``quality_window_s`` (module docstring)."""
        self._resolve(now_ns)
        window_ns = int(self.params.quality_window_s * 1e9)
        res = self._resolved
        while res and res[0][0] < now_ns - window_ns:
            res.popleft()
        if not res:                  # nothing judged in the window: POOR at first, then as it was (the
            q = self._quality        # emulator itself sent nothing for a window: not the client's doing)
        else:
            ratio = sum(ok for _, ok in res) / len(res)
            q = (Quality.EXCELLENT if ratio >= 0.95 else Quality.GOOD if ratio >= 0.8
                 else Quality.FAIR if ratio >= 0.5 else Quality.POOR)
        self._quality = q
        if self.injected.quality_drop:
            q = min(q, Quality.FAIR)
        return q

    def _resolve(self, now_ns: int) -> None:
        if self.read_until_ns is not None:
            now_ns = min(now_ns, self.read_until_ns)
        dues = self._dues
        while dues and (dues[0].answered or dues[0].deadline_ns < now_ns):
            d = dues.popleft()
            if not d.answered:
                self.missed += 1
                self._resolved.append((d.deadline_ns, False))

    def _advance(self, now_ns: int, quality: Quality) -> None:
        if self.injected.idle:
            self.state = SessionState.IDLE
            return
        s = self.state
        if s is SessionState.IDLE:
            return
        if quality is Quality.POOR and self._was_ready:
            self.state = SessionState.IDLE
        elif s is SessionState.MONITORING_WAIT:
            if quality >= Quality.GOOD:
                self.state = SessionState.MONITORING_READY
                self._was_ready = True
                self._t_ready_ns = now_ns
        elif quality < Quality.GOOD:
            self.state = SessionState.MONITORING_WAIT
            self._valid_in_wait = 0
        elif s is SessionState.MONITORING_READY:
            if now_ns - self._t_ready_ns >= self.params.commanding_after_s * 1e9:
                self.state = SessionState.COMMANDING_WAIT
                self._valid_in_wait = 0
        elif s is SessionState.COMMANDING_WAIT and self._valid_in_wait >= self.params.active_after_commands:
            self.state = SessionState.COMMANDING_ACTIVE

    # ------------------------------------------------------------------ robot -> client
    def monitoring(self, now_ns: int) -> bytes | None:
        """This send period's monitoring message (None while silenced)."""
        quality = self.quality(now_ns)
        self._advance(now_ns, quality)
        q, tau, dist, w_tcp = self.physics()
        if self.injected.silence:
            return None
        p = self.params
        w_ext = w_tcp - self.tool_wrench if p.sunrise_load == "tool" else w_tcp
        external = np.asarray(self.jacobian(q), dtype=float).T @ w_ext - dist
        seq = self.sequence_counter
        self.sequence_counter = (seq + 1) % (1 << 32)
        q_t = tuple(float(v) for v in q)
        data = fri.encode_monitoring(
            seq, self.state, quality,
            reflected_sequence_counter=self.last_command_counter or 0, send_period_ms=p.send_period_ms,
            receive_multiplier=p.receive_multiplier,
            safety_state=SafetyState.SAFETY_STOP_LEVEL_1 if self.injected.safety_stop else SafetyState.NORMAL_OPERATION,
            operation_mode=fri.OperationMode.AUT, control_mode=p.control_mode,
            drive_state=(fri.DriveState.ACTIVE,) * fri.N_JOINTS, client_command_mode=p.client_command_mode,
            overlay_type=fri.OverlayType.JOINT, tracking_performance=1.0, measured_q=q_t,
            measured_torque=(-tau).tolist(), commanded_q=q_t, external_torque=external.tolist(), ipo_q=q_t,
            timestamp_s=now_ns * 1e-9)
        self.truth.append((seq, np.array(q, dtype=float), np.array(tau, dtype=float)))
        self.sent_messages += 1
        self._sent[seq] = _Sent(self.state, q_t, now_ns)
        self._sent_order.append(seq)
        while len(self._sent_order) > 4096:
            self._sent.pop(self._sent_order.popleft(), None)
        if self.state is not SessionState.IDLE:
            self._n_in_session += 1
            m = p.receive_multiplier
            if self._n_in_session % m == 0:
                self._dues.append(_Due((seq - m + 1) % (1 << 32), seq, now_ns + self._allowed_ns()))
        return data

    def sent_at(self, t_ns: int) -> None:
        """The message :meth:`monitoring` just returned left at ``t_ns`` (CLOCK_REALTIME [ns]): the answer's
        deadline counts from then, not from when the message was built (the emulator may wait in between)."""
        seq = (self.sequence_counter - 1) % (1 << 32)
        due = self._dues[-1] if self._dues else None
        if due is not None and due.last == seq and not due.answered:
            due.deadline_ns = max(due.deadline_ns, t_ns + self._allowed_ns())

    def _allowed_ns(self) -> int:
        """How long after a due message its answer may arrive [ns] (module docstring, ``answer_deadline_ms``)."""
        p = self.params
        allowed_s = p.receive_multiplier * p.period_s if p.answer_deadline_ms is None else p.answer_deadline_ms / 1e3
        return int(allowed_s * 1e9)

    # ------------------------------------------------------------------ client -> robot
    def _violation(self, kind: str) -> None:
        self.violations[kind] = self.violations.get(kind, 0) + 1

    def on_command(self, data: bytes, rx_ns: int) -> None:
        """Check one command message received at ``rx_ns`` (CLOCK_REALTIME [ns])."""
        self.commands += 1
        msg = pb.CommandMessage()
        try:
            msg.ParseFromString(data)
        except DecodeError:
            self._violation("undecodable")
            return
        if not msg.IsInitialized():
            self._violation("missing_required")
            return
        head = msg.header
        if head.messageIdentifier != fri.COMMAND_MESSAGE_ID:
            self._violation("bad_identifier")
            return
        last = self.last_command_counter
        if last is not None and head.sequenceCounter != (last + 1) % (1 << 32):
            self._violation("sequence_gap")
        self.last_command_counter = head.sequenceCounter
        refl = head.reflectedSequenceCounter
        sent = self._sent.get(refl)
        if sent is None:
            self._violation("bad_reflected")
            return
        if sent.state is SessionState.IDLE:
            self._violation("answered_idle")
            return
        for d in self._dues:
            if not d.answered and _in_window(refl, d.first, d.last):
                d.answered = True
                ok = rx_ns <= d.deadline_ns
                self.on_time += ok
                self.late += not ok
                self._resolved.append((d.deadline_ns, ok))
                break
        cd = msg.commandData
        if sent.state in _COMMANDING:
            if not cd.HasField("jointPosition") or len(cd.jointPosition.value) != fri.N_JOINTS:
                self._violation("no_joint_position")
                return
            if tuple(cd.jointPosition.value) != sent.ipo:
                self._violation("moved")
                return
            mode = self.params.client_command_mode
            if mode is ClientCommandMode.TORQUE:
                if not cd.HasField("jointTorque") or tuple(cd.jointTorque.value) != (0.0,) * fri.N_JOINTS:
                    self._violation("torque_not_zero")
                    return
            elif mode is ClientCommandMode.WRENCH:
                w = cd.cartesianWrenchFeedForward
                if not cd.HasField("cartesianWrenchFeedForward") or tuple(w.element) != (0.0,) * 6:
                    self._violation("wrench_not_zero")
                    return
            if self.state is SessionState.COMMANDING_WAIT:
                self._valid_in_wait += 1
        elif cd.HasField("jointTorque") or cd.HasField("cartesianWrenchFeedForward"):
            self._violation("command_while_monitoring")
            return
        self.valid_commands += 1

    def status(self) -> dict[str, Any]:
        now = time.time_ns()
        return {"arm": self.arm, "state": self.state.name, "quality": self.quality(now).name,
                "safety": "SAFETY_STOP_LEVEL_1" if self.injected.safety_stop else "NORMAL_OPERATION",
                "sent": self.sent_messages, "commands": self.commands, "valid": self.valid_commands,
                "on_time": self.on_time, "late": self.late, "missed": self.missed,
                "violations": dict(self.violations),
                "injected": [k for k, v in (("safety-stop", self.injected.safety_stop),
                                            ("quality-drop", self.injected.quality_drop),
                                            ("silence", self.injected.silence),
                                            ("session-idle", self.injected.idle)) if v]}


def _in_window(seq: int, first: int, last: int) -> bool:
    return (seq - first) % (1 << 32) <= (last - first) % (1 << 32)


@dataclass(frozen=True, slots=True)
class Endpoint:
    """One emulated controller on the network: its own address, and where the client listens."""

    arm: str
    robot_host: str
    client_host: str
    client_port: int


class FriRobot:
    """Both controllers on UDP, driven by one clock (see the module docstring).

    ``arms``: a :class:`~iiwa_comanip.sim.arms.SimulatedArms`; ``model``: the
    :class:`~iiwa_comanip.model.RobotModel` (TCP Jacobians); ``push``: the operator's wrench on the part
    ``(fx, fy, tz)`` [N, N, N·m] (settable, :attr:`push`). :meth:`run` until ``stop()`` or the end time.
    """

    def __init__(self, arms: Any, model: Any, endpoints: Sequence[Endpoint], params: FriRobotParams | None = None,
                 *, push: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        self.params = params or FriRobotParams()
        self.arms = arms
        self.push: tuple[float, ...] = tuple(float(v) for v in push)
        self._cycle: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        self.controllers: dict[str, EmulatedController] = {}
        self.socks: dict[str, socket.socket] = {}
        self.dest: dict[str, tuple[str, int]] = {}
        self._stop = False
        self.ticks = 0
        self.skipped = 0
        try:
            for e in endpoints:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self.socks[e.arm] = s
                try:
                    s.bind((e.robot_host, 0))
                except OSError as exc:
                    raise ConfigError("<fri-robot>", f"{e.arm}_robot_host", e.robot_host,
                                      "an address of this machine to send from (the daemon accepts only "
                                      "its configured robot host; 127.0.0.1 for an emulator on this machine)",
                                      str(exc)) from None
                s.setblocking(False)
                if _KERNEL_STAMPS:
                    try:
                        s.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                    except OSError:
                        pass
                self.dest[e.arm] = (e.client_host, e.client_port)
                tool_w = arms.tool_wrench(e.arm)
                self.controllers[e.arm] = EmulatedController(
                    e.arm, self.params, self._physics_of(e.arm), self._jacobian_of(model, e.arm), tool_w)
        except BaseException:
            self.close()
            raise
        if _KERNEL_STAMPS:
            for s in self.socks.values():
                _wait_for_kernel_stamps(s)
        self._sel = selectors.DefaultSelector()
        for arm, s in self.socks.items():
            self._sel.register(s, selectors.EVENT_READ, arm)

    def _physics_of(self, arm: str) -> Callable[[], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        def physics() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
            return self._cycle[arm]
        return physics

    @staticmethod
    def _jacobian_of(model: Any, arm: str) -> Callable[[np.ndarray], np.ndarray]:
        def jacobian(q: np.ndarray) -> np.ndarray:
            return np.asarray(model.tcp_jacobian(arm, q), dtype=float)
        return jacobian

    def _step_physics(self) -> None:
        samples = self.arms.sample_with_disturbance(self.push)
        w_tcp = self.arms.tcp_wrenches(self.push)
        self._cycle = {a: (q, tau, d, w_tcp[a]) for a, (q, tau, d) in samples.items()}

    def tick(self) -> None:
        """One send period: read the answers already here, the physics, then each controller's monitoring
        message (the answers first, so that quality never counts an answer as missed that came in time
        while this process waited for the CPU)."""
        self.receive(0.0)
        self._step_physics()
        for arm, c in self.controllers.items():
            data = c.monitoring(time.time_ns())
            if data is not None:
                try:
                    self.socks[arm].sendto(data, self.dest[arm])
                except OSError:
                    c._violation("send_error")
                else:
                    c.sent_at(time.time_ns())
        self.ticks += 1

    def receive(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for the client's commands, then read every one that has arrived on any
        socket; each controller's :attr:`~EmulatedController.read_until_ns` says up to when."""
        self._sel.select(max(0.0, timeout_s))
        cutoff = time.time_ns()                      # what reached a socket before this is read below
        for arm, s in self.socks.items():
            c = self.controllers[arm]
            while True:
                try:
                    data, anc, _flags, _addr = s.recvmsg(fri.MAX_DATAGRAM_BYTES + 1, socket.CMSG_SPACE(16))
                except BlockingIOError:
                    break
                except OSError:
                    break
                rx = kernel_rx_ns(anc)
                c.on_command(data, rx if rx is not None else time.time_ns())
            c.read_until_ns = cutoff

    def run(self, duration_s: float = math.inf, *, injections: Sequence[tuple[str, float, str]] = (),
            on_idle: Callable[[FriRobot], None] | None = None, on_start: Callable[[FriRobot], None] | None = None
            ) -> None:
        """Send every period (absolute schedule, no catch-up burst) until :meth:`stop` or ``duration_s``.

        ``injections``: ``(kind, seconds after the start, arm)``; ``on_idle`` is called between periods
        (the command's stdin control), ``on_start`` after the first period.
        """
        period = self.params.period_s
        pending = sorted(injections, key=lambda k: k[1])
        t0 = time.monotonic()
        next_t = t0
        started = False
        while not self._stop:
            now = time.monotonic()
            if now - t0 >= duration_s:
                break
            while pending and now - t0 >= pending[0][1]:
                kind, _t, arm = pending.pop(0)
                self.controllers[arm].inject(kind)
            if now >= next_t:
                self.tick()
                next_t += period
                if now - next_t > period:                    # late by more than a period: skip ahead
                    n = int((now - next_t) / period)
                    self.skipped += n
                    next_t += n * period
                if not started and on_start is not None:
                    on_start(self)
                started = True
                continue
            self.receive(next_t - now)
            if on_idle is not None:
                on_idle(self)

    def stop(self) -> None:
        self._stop = True

    def status(self) -> dict[str, Any]:
        return {"ticks": self.ticks, "skipped": self.skipped, "push": list(self.push),
                "arms": {a: c.status() for a, c in self.controllers.items()}}

    def truth(self, arm: str) -> Mapping[int, tuple[np.ndarray, np.ndarray]]:
        """``seq -> (q, tau)`` of the monitoring messages still remembered (our sign of tau)."""
        return {s: (q, t) for s, q, t in self.controllers[arm].truth}

    def close(self) -> None:
        for s in self.socks.values():
            s.close()


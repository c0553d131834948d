"""KUKA Sunrise FRI client codec: monitoring messages in, command messages out.

The wire format is standard protobuf (proto2); the messages are described by ``hw/fri.proto``
(written by this project from the wire facts in ``hw/fri.md``, compiled to ``hw/fri_pb2.py`` by
``tools/gen_fri_pb2``) and encoded and decoded by the ``protobuf`` package. This module adds what
the protobuf schema cannot say:

* the message identifiers (monitoring ``0x245142``, command ``0x34001``);
* the limits of a datagram (at most :data:`MAX_DATAGRAM_BYTES` = 1500 bytes);
* exactly :data:`N_JOINTS` = 7 values in every joint array, all finite;
* the enums as Python :class:`~enum.IntEnum` named as in the protocol.

:func:`decode_monitoring` raises :class:`~iiwa_comanip.errors.FriDecodeError` whose ``reason`` is
one of :data:`REJECT_REASONS` (the session counts them; nothing raises in the loop):

=====================  ===============================================================
``oversize``           more than 1500 bytes
``bad_encoding``       not a complete protobuf message (cut short, garbage, bad wire type)
``missing_required``   a required field is absent (header, connectionInfo and its state
                       and quality, a time stamp's fields, ...)
``bad_identifier``     ``messageIdentifier`` is not the monitoring message's
``bad_joint_count``    a joint array (or ``numberOfJoints``) does not hold 7 values
``non_finite``         NaN or infinity in a joint array or the tracking performance
=====================  ===============================================================

Repeated doubles are accepted packed and unpacked (protobuf parsers accept both); unknown fields
are skipped. :func:`encode_command` emits every required field (the header's three counters, even
when 0) and writes joint arrays unpacked, as the robot does, and the wrench packed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

from google.protobuf.message import DecodeError, Message

from iiwa_comanip.errors import FriDecodeError, FriEncodeError
from iiwa_comanip.hw import fri_pb2 as pb

__all__ = [
    "COMMAND_MESSAGE_ID", "ClientCommandMode", "ControlMode", "DriveState", "FriMonitoring", "MAX_DATAGRAM_BYTES",
    "MONITORING_MESSAGE_ID", "N_JOINTS", "OperationMode", "OverlayType", "Quality", "REJECT_REASONS",
    "SafetyState", "SessionState", "decode_monitoring", "encode_command", "encode_monitoring",
]

MONITORING_MESSAGE_ID = 0x245142     # 2380098
COMMAND_MESSAGE_ID = 0x34001         # 212993
MAX_DATAGRAM_BYTES = 1500
N_JOINTS = 7
_U32 = 1 << 32

OVERSIZE = "oversize"
BAD_ENCODING = "bad_encoding"
MISSING_REQUIRED = "missing_required"
BAD_IDENTIFIER = "bad_identifier"
BAD_JOINT_COUNT = "bad_joint_count"
NON_FINITE = "non_finite"
#: the ``reason`` of a :class:`FriDecodeError`, also the names of the session's counters
REJECT_REASONS: tuple[str, ...] = (OVERSIZE, BAD_ENCODING, MISSING_REQUIRED, BAD_IDENTIFIER, BAD_JOINT_COUNT,
                                   NON_FINITE)


class SessionState(IntEnum):
    """``ConnectionInfo.sessionState``."""

    IDLE = 0
    MONITORING_WAIT = 1
    MONITORING_READY = 2
    COMMANDING_WAIT = 3
    COMMANDING_ACTIVE = 4


class Quality(IntEnum):
    """``ConnectionInfo.quality``: commanding needs GOOD or better."""

    POOR = 0
    FAIR = 1
    GOOD = 2
    EXCELLENT = 3


class SafetyState(IntEnum):
    """``RobotInfo.safetyState``."""

    NORMAL_OPERATION = 0
    SAFETY_STOP_LEVEL_0 = 1
    SAFETY_STOP_LEVEL_1 = 2
    SAFETY_STOP_LEVEL_2 = 3


class OperationMode(IntEnum):
    T1 = 0
    T2 = 1
    AUT = 2


class DriveState(IntEnum):
    OFF = 0
    TRANSITIONING = 1
    ACTIVE = 2


class ControlMode(IntEnum):
    """``RobotInfo.controlMode``: the robot application's controller."""

    POSITION = 0
    CARTESIAN_IMPEDANCE = 1
    JOINT_IMPEDANCE = 2
    NO_CONTROLMODE = 3


class ClientCommandMode(IntEnum):
    """``MessageIpoData.clientCommandMode``: what the robot expects in a command while commanding."""

    NO_COMMAND_MODE = 0
    POSITION = 1
    WRENCH = 2
    TORQUE = 3


class OverlayType(IntEnum):
    NO_OVERLAY = 0
    JOINT = 1
    CARTESIAN = 2


Joints = tuple[float, float, float, float, float, float, float]


@dataclass(frozen=True, slots=True)
class FriMonitoring:
    """One decoded monitoring message (robot -> client).

    Joint arrays are 7-tuples of floats ([rad] for positions, [Nm] for torques), ``None`` when the
    robot left them out; so are the optional enums and numbers. ``timestamp_s`` is the robot's
    Unix time [s] (``sec + nanosec * 1e-9``).
    """

    sequence_counter: int
    reflected_sequence_counter: int
    session_state: SessionState
    quality: Quality
    send_period_ms: int | None
    receive_multiplier: int | None
    safety_state: SafetyState | None
    operation_mode: OperationMode | None
    control_mode: ControlMode | None
    drive_state: tuple[DriveState, ...]
    client_command_mode: ClientCommandMode | None
    overlay_type: OverlayType | None
    tracking_performance: float | None
    measured_q: Joints | None
    measured_torque: Joints | None
    commanded_q: Joints | None
    commanded_torque: Joints | None
    external_torque: Joints | None
    ipo_q: Joints | None
    timestamp_s: float | None


def _joints(parent: Message, name: str, what: str) -> Joints | None:
    if not parent.HasField(name):
        return None
    values = getattr(parent, name).value
    if len(values) != N_JOINTS:
        raise FriDecodeError(BAD_JOINT_COUNT, f"{what}: {len(values)} values, {N_JOINTS} expected")
    out = tuple(values)
    if not all(math.isfinite(v) for v in out):
        raise FriDecodeError(NON_FINITE, f"{what}: {out}")
    return out  # type: ignore[return-value,unused-ignore]  # a 7-tuple: checked above


def _enum(parent: Message, name: str, cls: type[IntEnum]) -> IntEnum | None:
    # proto2 enums are closed: a value the schema does not know is kept as an unknown field and the
    # field reads as absent, so an unknown safety state shows as None (never as NORMAL_OPERATION)
    if not parent.HasField(name):
        return None
    return cls(getattr(parent, name))


def decode_monitoring(data: bytes) -> FriMonitoring:
    """Decode and validate one monitoring datagram; :class:`FriDecodeError` (``reason``, ``detail``) if unusable."""
    if len(data) > MAX_DATAGRAM_BYTES:
        raise FriDecodeError(OVERSIZE, f"{len(data)} bytes > {MAX_DATAGRAM_BYTES}")
    msg = pb.MonitoringMessage()
    try:
        msg.ParseFromString(data)
    except DecodeError as exc:
        raise FriDecodeError(BAD_ENCODING, f"{len(data)} bytes: {exc}") from None
    if not msg.IsInitialized():
        raise FriDecodeError(MISSING_REQUIRED, ", ".join(msg.FindInitializationErrors()))
    head = msg.header
    if head.messageIdentifier != MONITORING_MESSAGE_ID:
        raise FriDecodeError(BAD_IDENTIFIER, f"0x{head.messageIdentifier:X}, expected 0x{MONITORING_MESSAGE_ID:X}")
    if not msg.HasField("connectionInfo"):
        raise FriDecodeError(MISSING_REQUIRED, "connectionInfo")
    ci = msg.connectionInfo
    ri = msg.robotInfo
    if ri.HasField("numberOfJoints") and ri.numberOfJoints != N_JOINTS:
        raise FriDecodeError(BAD_JOINT_COUNT, f"robotInfo.numberOfJoints = {ri.numberOfJoints}")
    md = msg.monitorData
    ipo = msg.ipoData
    tracking = ipo.trackingPerformance if ipo.HasField("trackingPerformance") else None
    if tracking is not None and not math.isfinite(tracking):
        raise FriDecodeError(NON_FINITE, f"ipoData.trackingPerformance = {tracking}")
    stamp = None
    if md.HasField("timestamp"):
        stamp = md.timestamp.sec + md.timestamp.nanosec * 1e-9
    return FriMonitoring(
        sequence_counter=head.sequenceCounter,
        reflected_sequence_counter=head.reflectedSequenceCounter,
        session_state=SessionState(ci.sessionState),
        quality=Quality(ci.quality),
        send_period_ms=ci.sendPeriod if ci.HasField("sendPeriod") else None,
        receive_multiplier=ci.receiveMultiplier if ci.HasField("receiveMultiplier") else None,
        safety_state=_enum(ri, "safetyState", SafetyState),  # type: ignore[arg-type]
        operation_mode=_enum(ri, "operationMode", OperationMode),  # type: ignore[arg-type]
        control_mode=_enum(ri, "controlMode", ControlMode),  # type: ignore[arg-type]
        drive_state=tuple(DriveState(v) for v in ri.driveState),
        client_command_mode=_enum(ipo, "clientCommandMode", ClientCommandMode),  # type: ignore[arg-type]
        overlay_type=_enum(ipo, "overlayType", OverlayType),  # type: ignore[arg-type]
        tracking_performance=tracking,
        measured_q=_joints(md, "measuredJointPosition", "measuredJointPosition"),
        measured_torque=_joints(md, "measuredTorque", "measuredTorque"),
        commanded_q=_joints(md, "commandedJointPosition", "commandedJointPosition"),
        commanded_torque=_joints(md, "commandedTorque", "commandedTorque"),
        external_torque=_joints(md, "externalTorque", "externalTorque"),
        ipo_q=_joints(ipo, "jointPosition", "ipoData.jointPosition"),
        timestamp_s=stamp,
    )


def _counter(value: int, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise FriEncodeError(name, value, "an integer (uint32, taken modulo 2**32)")
    return value % _U32


def _values(values: Sequence[float], n: int, name: str) -> list[float]:
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        raise FriEncodeError(name, values, f"{n} finite numbers") from None
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise FriEncodeError(name, values, f"{n} finite numbers")
    return out


def encode_command(sequence_counter: int, reflected_sequence_counter: int,
                   joint_position: Sequence[float] | None = None, joint_torque: Sequence[float] | None = None,
                   wrench: Sequence[float] | None = None) -> bytes:
    """One command message (client -> robot). Pure function.

    ``sequence_counter``: the client's own counter (from 0, +1 per command sent);
    ``reflected_sequence_counter``: the ``sequenceCounter`` of the monitoring message answered (both
    uint32, taken modulo 2**32). ``joint_position`` [rad] and ``joint_torque`` [Nm]: 7 values each;
    ``wrench``: Fx, Fy, Fz [N], Tx, Ty, Tz [Nm]. With all three ``None`` the message is the header
    only (valid while monitoring). Bad values raise :class:`~iiwa_comanip.errors.FriEncodeError`.
    """
    msg = pb.CommandMessage()
    head = msg.header
    head.messageIdentifier = COMMAND_MESSAGE_ID
    head.sequenceCounter = _counter(sequence_counter, "sequence_counter")
    head.reflectedSequenceCounter = _counter(reflected_sequence_counter, "reflected_sequence_counter")
    if joint_position is not None:
        msg.commandData.jointPosition.value.extend(_values(joint_position, N_JOINTS, "joint_position"))
    if joint_torque is not None:
        msg.commandData.jointTorque.value.extend(_values(joint_torque, N_JOINTS, "joint_torque"))
    if wrench is not None:
        msg.commandData.cartesianWrenchFeedForward.element.extend(_values(wrench, 6, "wrench"))
    return msg.SerializeToString()


def encode_monitoring(sequence_counter: int, session_state: SessionState, quality: Quality, *,
                      reflected_sequence_counter: int = 0, send_period_ms: int | None = None,
                      receive_multiplier: int | None = None, safety_state: SafetyState | None = None,
                      operation_mode: OperationMode | None = None, control_mode: ControlMode | None = None,
                      drive_state: Sequence[DriveState] = (), client_command_mode: ClientCommandMode | None = None,
                      overlay_type: OverlayType | None = None, tracking_performance: float | None = None,
                      measured_q: Sequence[float] | None = None, measured_torque: Sequence[float] | None = None,
                      commanded_q: Sequence[float] | None = None, commanded_torque: Sequence[float] | None = None,
                      external_torque: Sequence[float] | None = None, ipo_q: Sequence[float] | None = None,
                      timestamp_s: float | None = None, number_of_joints: int | None = N_JOINTS) -> bytes:
    """A monitoring message as a Sunrise controller sends it (the robot emulator of ``sim.fri_robot``).

    The counterpart of :func:`decode_monitoring` (same field names); joint arrays are written
    unpacked, as KUKA's side does. Not used by the client.
    """
    msg = pb.MonitoringMessage()
    head = msg.header
    head.messageIdentifier = MONITORING_MESSAGE_ID
    head.sequenceCounter = _counter(sequence_counter, "sequence_counter")
    head.reflectedSequenceCounter = _counter(reflected_sequence_counter, "reflected_sequence_counter")
    ci = msg.connectionInfo
    ci.sessionState = pb.ConnectionInfo.SessionState.Value(SessionState(session_state).name)
    ci.quality = pb.ConnectionInfo.Quality.Value(Quality(quality).name)
    if send_period_ms is not None:
        ci.sendPeriod = int(send_period_ms)
    if receive_multiplier is not None:
        ci.receiveMultiplier = int(receive_multiplier)
    ri = msg.robotInfo
    if number_of_joints is not None:
        ri.numberOfJoints = int(number_of_joints)
    if safety_state is not None:
        ri.safetyState = pb.RobotInfo.SafetyState.Value(SafetyState(safety_state).name)
    if operation_mode is not None:
        ri.operationMode = pb.RobotInfo.OperationMode.Value(OperationMode(operation_mode).name)
    if control_mode is not None:
        ri.controlMode = pb.RobotInfo.ControlMode.Value(ControlMode(control_mode).name)
    ri.driveState.extend(pb.RobotInfo.DriveState.Value(DriveState(d).name) for d in drive_state)
    md = msg.monitorData
    for field, values in (("measuredJointPosition", measured_q), ("measuredTorque", measured_torque),
                          ("commandedJointPosition", commanded_q), ("commandedTorque", commanded_torque),
                          ("externalTorque", external_torque)):
        if values is not None:
            getattr(md, field).value.extend(float(v) for v in values)
    if timestamp_s is not None:
        sec = math.floor(timestamp_s)
        md.timestamp.sec = int(sec) % _U32
        md.timestamp.nanosec = min(999_999_999, int(round((timestamp_s - sec) * 1e9)))
    ipo = msg.ipoData
    if ipo_q is not None:
        ipo.jointPosition.value.extend(float(v) for v in ipo_q)
    if client_command_mode is not None:
        ipo.clientCommandMode = pb.MessageIpoData.ClientCommandMode.Value(
            ClientCommandMode(client_command_mode).name)
    if overlay_type is not None:
        ipo.overlayType = pb.MessageIpoData.OverlayType.Value(OverlayType(overlay_type).name)
    if tracking_performance is not None:
        ipo.trackingPerformance = float(tracking_performance)
    return msg.SerializeToString()

from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class JointValues(_message.Message):
    __slots__ = ("value",)
    VALUE_FIELD_NUMBER: _ClassVar[int]
    value: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, value: _Optional[_Iterable[float]] = ...) -> None: ...

class TimeStamp(_message.Message):
    __slots__ = ("sec", "nanosec")
    SEC_FIELD_NUMBER: _ClassVar[int]
    NANOSEC_FIELD_NUMBER: _ClassVar[int]
    sec: int
    nanosec: int
    def __init__(self, sec: _Optional[int] = ..., nanosec: _Optional[int] = ...) -> None: ...

class CartesianVector(_message.Message):
    __slots__ = ("element",)
    ELEMENT_FIELD_NUMBER: _ClassVar[int]
    element: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, element: _Optional[_Iterable[float]] = ...) -> None: ...

class Checksum(_message.Message):
    __slots__ = ("crc32",)
    CRC32_FIELD_NUMBER: _ClassVar[int]
    crc32: int
    def __init__(self, crc32: _Optional[int] = ...) -> None: ...

class Transformation(_message.Message):
    __slots__ = ("name", "matrix", "timestamp")
    NAME_FIELD_NUMBER: _ClassVar[int]
    MATRIX_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    name: str
    matrix: _containers.RepeatedScalarFieldContainer[float]
    timestamp: TimeStamp
    def __init__(self, name: _Optional[str] = ..., matrix: _Optional[_Iterable[float]] = ..., timestamp: _Optional[_Union[TimeStamp, _Mapping]] = ...) -> None: ...

class FriIOValue(_message.Message):
    __slots__ = ("name", "type", "direction", "digitalValue", "analogValue")
    class IOType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        BOOLEAN: _ClassVar[FriIOValue.IOType]
        DIGITAL: _ClassVar[FriIOValue.IOType]
        ANALOG: _ClassVar[FriIOValue.IOType]
    BOOLEAN: FriIOValue.IOType
    DIGITAL: FriIOValue.IOType
    ANALOG: FriIOValue.IOType
    class IODirection(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        INPUT: _ClassVar[FriIOValue.IODirection]
        OUTPUT: _ClassVar[FriIOValue.IODirection]
    INPUT: FriIOValue.IODirection
    OUTPUT: FriIOValue.IODirection
    NAME_FIELD_NUMBER: _ClassVar[int]
    TYPE_FIELD_NUMBER: _ClassVar[int]
    DIRECTION_FIELD_NUMBER: _ClassVar[int]
    DIGITALVALUE_FIELD_NUMBER: _ClassVar[int]
    ANALOGVALUE_FIELD_NUMBER: _ClassVar[int]
    name: str
    type: FriIOValue.IOType
    direction: FriIOValue.IODirection
    digitalValue: int
    analogValue: float
    def __init__(self, name: _Optional[str] = ..., type: _Optional[_Union[FriIOValue.IOType, str]] = ..., direction: _Optional[_Union[FriIOValue.IODirection, str]] = ..., digitalValue: _Optional[int] = ..., analogValue: _Optional[float] = ...) -> None: ...

class MessageHeader(_message.Message):
    __slots__ = ("messageIdentifier", "sequenceCounter", "reflectedSequenceCounter")
    MESSAGEIDENTIFIER_FIELD_NUMBER: _ClassVar[int]
    SEQUENCECOUNTER_FIELD_NUMBER: _ClassVar[int]
    REFLECTEDSEQUENCECOUNTER_FIELD_NUMBER: _ClassVar[int]
    messageIdentifier: int
    sequenceCounter: int
    reflectedSequenceCounter: int
    def __init__(self, messageIdentifier: _Optional[int] = ..., sequenceCounter: _Optional[int] = ..., reflectedSequenceCounter: _Optional[int] = ...) -> None: ...

class ConnectionInfo(_message.Message):
    __slots__ = ("sessionState", "quality", "sendPeriod", "receiveMultiplier")
    class SessionState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        IDLE: _ClassVar[ConnectionInfo.SessionState]
        MONITORING_WAIT: _ClassVar[ConnectionInfo.SessionState]
        MONITORING_READY: _ClassVar[ConnectionInfo.SessionState]
        COMMANDING_WAIT: _ClassVar[ConnectionInfo.SessionState]
        COMMANDING_ACTIVE: _ClassVar[ConnectionInfo.SessionState]
    IDLE: ConnectionInfo.SessionState
    MONITORING_WAIT: ConnectionInfo.SessionState
    MONITORING_READY: ConnectionInfo.SessionState
    COMMANDING_WAIT: ConnectionInfo.SessionState
    COMMANDING_ACTIVE: ConnectionInfo.SessionState
    class Quality(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        POOR: _ClassVar[ConnectionInfo.Quality]
        FAIR: _ClassVar[ConnectionInfo.Quality]
        GOOD: _ClassVar[ConnectionInfo.Quality]
        EXCELLENT: _ClassVar[ConnectionInfo.Quality]
    POOR: ConnectionInfo.Quality
    FAIR: ConnectionInfo.Quality
    GOOD: ConnectionInfo.Quality
    EXCELLENT: ConnectionInfo.Quality
    SESSIONSTATE_FIELD_NUMBER: _ClassVar[int]
    QUALITY_FIELD_NUMBER: _ClassVar[int]
    SENDPERIOD_FIELD_NUMBER: _ClassVar[int]
    RECEIVEMULTIPLIER_FIELD_NUMBER: _ClassVar[int]
    sessionState: ConnectionInfo.SessionState
    quality: ConnectionInfo.Quality
    sendPeriod: int
    receiveMultiplier: int
    def __init__(self, sessionState: _Optional[_Union[ConnectionInfo.SessionState, str]] = ..., quality: _Optional[_Union[ConnectionInfo.Quality, str]] = ..., sendPeriod: _Optional[int] = ..., receiveMultiplier: _Optional[int] = ...) -> None: ...

class RobotInfo(_message.Message):
    __slots__ = ("numberOfJoints", "safetyState", "driveState", "operationMode", "controlMode")
    class SafetyState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        NORMAL_OPERATION: _ClassVar[RobotInfo.SafetyState]
        SAFETY_STOP_LEVEL_0: _ClassVar[RobotInfo.SafetyState]
        SAFETY_STOP_LEVEL_1: _ClassVar[RobotInfo.SafetyState]
        SAFETY_STOP_LEVEL_2: _ClassVar[RobotInfo.SafetyState]
    NORMAL_OPERATION: RobotInfo.SafetyState
    SAFETY_STOP_LEVEL_0: RobotInfo.SafetyState
    SAFETY_STOP_LEVEL_1: RobotInfo.SafetyState
    SAFETY_STOP_LEVEL_2: RobotInfo.SafetyState
    class OperationMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        T1: _ClassVar[RobotInfo.OperationMode]
        T2: _ClassVar[RobotInfo.OperationMode]
        AUT: _ClassVar[RobotInfo.OperationMode]
    T1: RobotInfo.OperationMode
    T2: RobotInfo.OperationMode
    AUT: RobotInfo.OperationMode
    class DriveState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        OFF: _ClassVar[RobotInfo.DriveState]
        TRANSITIONING: _ClassVar[RobotInfo.DriveState]
        ACTIVE: _ClassVar[RobotInfo.DriveState]
    OFF: RobotInfo.DriveState
    TRANSITIONING: RobotInfo.DriveState
    ACTIVE: RobotInfo.DriveState
    class ControlMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        POSITION: _ClassVar[RobotInfo.ControlMode]
        CARTESIAN_IMPEDANCE: _ClassVar[RobotInfo.ControlMode]
        JOINT_IMPEDANCE: _ClassVar[RobotInfo.ControlMode]
        NO_CONTROLMODE: _ClassVar[RobotInfo.ControlMode]
    POSITION: RobotInfo.ControlMode
    CARTESIAN_IMPEDANCE: RobotInfo.ControlMode
    JOINT_IMPEDANCE: RobotInfo.ControlMode
    NO_CONTROLMODE: RobotInfo.ControlMode
    NUMBEROFJOINTS_FIELD_NUMBER: _ClassVar[int]
    SAFETYSTATE_FIELD_NUMBER: _ClassVar[int]
    DRIVESTATE_FIELD_NUMBER: _ClassVar[int]
    OPERATIONMODE_FIELD_NUMBER: _ClassVar[int]
    CONTROLMODE_FIELD_NUMBER: _ClassVar[int]
    numberOfJoints: int
    safetyState: RobotInfo.SafetyState
    driveState: _containers.RepeatedScalarFieldContainer[RobotInfo.DriveState]
    operationMode: RobotInfo.OperationMode
    controlMode: RobotInfo.ControlMode
    def __init__(self, numberOfJoints: _Optional[int] = ..., safetyState: _Optional[_Union[RobotInfo.SafetyState, str]] = ..., driveState: _Optional[_Iterable[_Union[RobotInfo.DriveState, str]]] = ..., operationMode: _Optional[_Union[RobotInfo.OperationMode, str]] = ..., controlMode: _Optional[_Union[RobotInfo.ControlMode, str]] = ...) -> None: ...

class MessageMonitorData(_message.Message):
    __slots__ = ("measuredJointPosition", "measuredTorque", "commandedJointPosition", "commandedTorque", "externalTorque", "readIORequest", "timestamp")
    MEASUREDJOINTPOSITION_FIELD_NUMBER: _ClassVar[int]
    MEASUREDTORQUE_FIELD_NUMBER: _ClassVar[int]
    COMMANDEDJOINTPOSITION_FIELD_NUMBER: _ClassVar[int]
    COMMANDEDTORQUE_FIELD_NUMBER: _ClassVar[int]
    EXTERNALTORQUE_FIELD_NUMBER: _ClassVar[int]
    READIOREQUEST_FIELD_NUMBER: _ClassVar[int]
    TIMESTAMP_FIELD_NUMBER: _ClassVar[int]
    measuredJointPosition: JointValues
    measuredTorque: JointValues
    commandedJointPosition: JointValues
    commandedTorque: JointValues
    externalTorque: JointValues
    readIORequest: _containers.RepeatedCompositeFieldContainer[FriIOValue]
    timestamp: TimeStamp
    def __init__(self, measuredJointPosition: _Optional[_Union[JointValues, _Mapping]] = ..., measuredTorque: _Optional[_Union[JointValues, _Mapping]] = ..., commandedJointPosition: _Optional[_Union[JointValues, _Mapping]] = ..., commandedTorque: _Optional[_Union[JointValues, _Mapping]] = ..., externalTorque: _Optional[_Union[JointValues, _Mapping]] = ..., readIORequest: _Optional[_Iterable[_Union[FriIOValue, _Mapping]]] = ..., timestamp: _Optional[_Union[TimeStamp, _Mapping]] = ...) -> None: ...

class MessageIpoData(_message.Message):
    __slots__ = ("jointPosition", "clientCommandMode", "overlayType", "trackingPerformance")
    class ClientCommandMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        NO_COMMAND_MODE: _ClassVar[MessageIpoData.ClientCommandMode]
        POSITION: _ClassVar[MessageIpoData.ClientCommandMode]
        WRENCH: _ClassVar[MessageIpoData.ClientCommandMode]
        TORQUE: _ClassVar[MessageIpoData.ClientCommandMode]
    NO_COMMAND_MODE: MessageIpoData.ClientCommandMode
    POSITION: MessageIpoData.ClientCommandMode
    WRENCH: MessageIpoData.ClientCommandMode
    TORQUE: MessageIpoData.ClientCommandMode
    class OverlayType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        NO_OVERLAY: _ClassVar[MessageIpoData.OverlayType]
        JOINT: _ClassVar[MessageIpoData.OverlayType]
        CARTESIAN: _ClassVar[MessageIpoData.OverlayType]
    NO_OVERLAY: MessageIpoData.OverlayType
    JOINT: MessageIpoData.OverlayType
    CARTESIAN: MessageIpoData.OverlayType
    JOINTPOSITION_FIELD_NUMBER: _ClassVar[int]
    CLIENTCOMMANDMODE_FIELD_NUMBER: _ClassVar[int]
    OVERLAYTYPE_FIELD_NUMBER: _ClassVar[int]
    TRACKINGPERFORMANCE_FIELD_NUMBER: _ClassVar[int]
    jointPosition: JointValues
    clientCommandMode: MessageIpoData.ClientCommandMode
    overlayType: MessageIpoData.OverlayType
    trackingPerformance: float
    def __init__(self, jointPosition: _Optional[_Union[JointValues, _Mapping]] = ..., clientCommandMode: _Optional[_Union[MessageIpoData.ClientCommandMode, str]] = ..., overlayType: _Optional[_Union[MessageIpoData.OverlayType, str]] = ..., trackingPerformance: _Optional[float] = ...) -> None: ...

class MessageCommandData(_message.Message):
    __slots__ = ("jointPosition", "cartesianWrenchFeedForward", "jointTorque", "commandedTransformations", "writeIORequest")
    JOINTPOSITION_FIELD_NUMBER: _ClassVar[int]
    CARTESIANWRENCHFEEDFORWARD_FIELD_NUMBER: _ClassVar[int]
    JOINTTORQUE_FIELD_NUMBER: _ClassVar[int]
    COMMANDEDTRANSFORMATIONS_FIELD_NUMBER: _ClassVar[int]
    WRITEIOREQUEST_FIELD_NUMBER: _ClassVar[int]
    jointPosition: JointValues
    cartesianWrenchFeedForward: CartesianVector
    jointTorque: JointValues
    commandedTransformations: _containers.RepeatedCompositeFieldContainer[Transformation]
    writeIORequest: _containers.RepeatedCompositeFieldContainer[FriIOValue]
    def __init__(self, jointPosition: _Optional[_Union[JointValues, _Mapping]] = ..., cartesianWrenchFeedForward: _Optional[_Union[CartesianVector, _Mapping]] = ..., jointTorque: _Optional[_Union[JointValues, _Mapping]] = ..., commandedTransformations: _Optional[_Iterable[_Union[Transformation, _Mapping]]] = ..., writeIORequest: _Optional[_Iterable[_Union[FriIOValue, _Mapping]]] = ...) -> None: ...

class MessageEndOf(_message.Message):
    __slots__ = ("messageLength", "messageChecksum")
    MESSAGELENGTH_FIELD_NUMBER: _ClassVar[int]
    MESSAGECHECKSUM_FIELD_NUMBER: _ClassVar[int]
    messageLength: int
    messageChecksum: Checksum
    def __init__(self, messageLength: _Optional[int] = ..., messageChecksum: _Optional[_Union[Checksum, _Mapping]] = ...) -> None: ...

class MonitoringMessage(_message.Message):
    __slots__ = ("header", "robotInfo", "monitorData", "connectionInfo", "ipoData", "requestedTransformations", "endOfMessageData")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    ROBOTINFO_FIELD_NUMBER: _ClassVar[int]
    MONITORDATA_FIELD_NUMBER: _ClassVar[int]
    CONNECTIONINFO_FIELD_NUMBER: _ClassVar[int]
    IPODATA_FIELD_NUMBER: _ClassVar[int]
    REQUESTEDTRANSFORMATIONS_FIELD_NUMBER: _ClassVar[int]
    ENDOFMESSAGEDATA_FIELD_NUMBER: _ClassVar[int]
    header: MessageHeader
    robotInfo: RobotInfo
    monitorData: MessageMonitorData
    connectionInfo: ConnectionInfo
    ipoData: MessageIpoData
    requestedTransformations: _containers.RepeatedCompositeFieldContainer[Transformation]
    endOfMessageData: MessageEndOf
    def __init__(self, header: _Optional[_Union[MessageHeader, _Mapping]] = ..., robotInfo: _Optional[_Union[RobotInfo, _Mapping]] = ..., monitorData: _Optional[_Union[MessageMonitorData, _Mapping]] = ..., connectionInfo: _Optional[_Union[ConnectionInfo, _Mapping]] = ..., ipoData: _Optional[_Union[MessageIpoData, _Mapping]] = ..., requestedTransformations: _Optional[_Iterable[_Union[Transformation, _Mapping]]] = ..., endOfMessageData: _Optional[_Union[MessageEndOf, _Mapping]] = ...) -> None: ...

class CommandMessage(_message.Message):
    __slots__ = ("header", "commandData", "endOfMessageData")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    COMMANDDATA_FIELD_NUMBER: _ClassVar[int]
    ENDOFMESSAGEDATA_FIELD_NUMBER: _ClassVar[int]
    header: MessageHeader
    commandData: MessageCommandData
    endOfMessageData: MessageEndOf
    def __init__(self, header: _Optional[_Union[MessageHeader, _Mapping]] = ..., commandData: _Optional[_Union[MessageCommandData, _Mapping]] = ..., endOfMessageData: _Optional[_Union[MessageEndOf, _Mapping]] = ...) -> None: ...

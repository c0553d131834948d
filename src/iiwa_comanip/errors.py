"""The exception hierarchy: one root, typed subclasses carrying fields.

Library code raises these; only the CLI turns them into a message and an exit code.
The control loop never lets one escape: the supervisor turns hardware errors into a
latched fault and a stop.
"""

from __future__ import annotations

from typing import Any


class ComanipError(Exception):
    """Root of every error this package raises on purpose."""


class ConfigError(ComanipError):
    """A configuration value is missing, of the wrong type, or out of range.

    The message names the file, the key, the value found and what is allowed.
    """

    def __init__(self, file: str, key: str, value: Any, allowed: str, detail: str = "") -> None:
        self.file = str(file)
        self.key = key
        self.value = value
        self.allowed = allowed
        self.detail = detail
        msg = f"{self.file}: {key} = {value!r}: {allowed}"
        if detail:
            msg += f" ({detail})"
        super().__init__(msg)


class PathError(ComanipError):
    """A path (list of poses) is unusable; ``pose_index`` or ``key`` says where."""

    def __init__(self, reason: str, *, file: str | None = None, pose_index: int | None = None,
                 key: str | None = None) -> None:
        self.reason = reason
        self.file = file
        self.pose_index = pose_index
        self.key = key
        where = []
        if file:
            where.append(str(file))
        if pose_index is not None:
            where.append(f"pose {pose_index}")
        if key:
            where.append(f"key {key!r}")
        super().__init__((": ".join(where) + ": " if where else "") + reason)


class FieldError(ValueError):
    """A value object's field is out of range or of the wrong type (raised by ``__post_init__`` / ``from_mapping``).

    A plain ``ValueError`` (not a :class:`ComanipError`) because it comes from constructing a value,
    not from a file: the config loader catches it and raises :class:`ConfigError` with the file,
    using ``key`` (the field name), ``value`` and ``allowed``.
    """

    def __init__(self, key: str, value: Any, allowed: str) -> None:
        self.key = key
        self.value = value
        self.allowed = allowed
        super().__init__(f"{key} = {value!r}: {allowed}")


class LimiterError(ComanipError):
    """The motion limiter got a non-finite target or ruckig refused the input; ``result`` is ruckig's code."""

    def __init__(self, reason: str, result: str = "") -> None:
        self.reason = reason
        self.result = result
        super().__init__(f"motion limiter: {reason}" + (f" ({result})" if result else ""))


class ModelError(ComanipError):
    """The robot description cannot be loaded or does not have what the config names."""


class ModelInputError(ModelError, ValueError):
    """A model call got an array of the wrong length (q, tau, wrench); the message gives both lengths."""


class HardwareError(ComanipError):
    """Root of errors from real or mock devices."""


class CanBusError(HardwareError):
    """Sending or receiving on the CAN bus failed (bus-off, no buffer, interface down)."""

    def __init__(self, channel: str, reason: str) -> None:
        self.channel = channel
        self.reason = reason
        super().__init__(f"CAN {channel}: {reason}")


class CanOpenError(HardwareError):
    """The CAN interface could not be opened: ``interface`` (python-can backend), ``channel``, ``reason``
    (what it means on this machine) and ``errno`` (from the OS, None if it gave none)."""

    def __init__(self, interface: str, channel: str, reason: str, errno: int | None = None) -> None:
        self.interface = interface
        self.channel = channel
        self.reason = reason
        self.errno = errno
        super().__init__(f"cannot open CAN {interface}:{channel}: {reason}")


class DriveError(HardwareError):
    """A wheel drive failed: EMCY, fault bit, missing heartbeat, refused transition, SDO error."""

    def __init__(self, node_id: int, code: str, reason: str) -> None:
        self.node_id = node_id
        self.code = code
        self.reason = reason
        super().__init__(f"drive node {node_id}: {code}: {reason}")


class BusLoadError(HardwareError):
    """The configured CAN cycle would load the bus above the allowed fraction."""

    def __init__(self, load_fraction: float, limit_fraction: float, detail: str = "") -> None:
        self.load_fraction = load_fraction
        self.limit_fraction = limit_fraction
        super().__init__(
            f"CAN bus load {load_fraction:.1%} exceeds the limit {limit_fraction:.0%}"
            + (f": {detail}" if detail else ""))


class ArmLinkError(HardwareError):
    """The arm link socket cannot be opened or used."""


class StartRefused(ComanipError):
    """A Start command was refused; ``reason`` is shown to the operator."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


class CalibrationError(ComanipError):
    """A calibration could not produce a trustworthy result."""


class UiError(ComanipError):
    """The operator interface server could not start (address in use, bad bind, child died)."""

    def __init__(self, bind: str, reason: str) -> None:
        self.bind = bind
        self.reason = reason
        super().__init__(f"UI server on {bind}: {reason}")


class ArmPacketError(ArmLinkError):
    """An arm link datagram is malformed; ``reason`` is one of the receiver's counter names
    (``bad_size``, ``bad_magic``, ``bad_version``, ``bad_crc``, ``non_finite``, ``unknown_arm``)."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"arm link datagram: {reason}" + (f" ({detail})" if detail else ""))


class PoseStreamError(HardwareError):
    """The external pose stream socket cannot be opened or used."""


class PosePacketError(PoseStreamError):
    """An external pose datagram is malformed; ``reason`` is one of the receiver's counter names
    (``bad_size``, ``bad_magic``, ``bad_version``, ``bad_crc``, ``non_finite``, ``bad_covariance``)."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"pose stream datagram: {reason}" + (f" ({detail})" if detail else ""))


class KeyFileError(ComanipError):
    """An HMAC key file (``arm_link.hmac_key_file``, ``pose.stream_hmac_key_file``) is unusable."""

    def __init__(self, file: str, reason: str) -> None:
        self.file = file
        self.reason = reason
        super().__init__(f"HMAC key file {file}: {reason}")


class BenchError(ComanipError):
    """A benchmark part could not run or did not report (``part``: e.g. ``loop 500 Hz``)."""

    def __init__(self, part: str, reason: str) -> None:
        self.part = part
        self.reason = reason
        super().__init__(f"bench {part}: {reason}")


class TeachInError(ComanipError):
    """A path teach-in ended without a usable recording (refused, fault); ``points`` were recorded."""

    def __init__(self, reason: str, points: int = 0) -> None:
        self.reason = reason
        self.points = points
        super().__init__(f"{reason} ({points} points recorded; nothing written)")


class InstanceLockError(ComanipError):
    """Another daemon already drives this CAN channel: ``channel`` (``interface:channel``), the other
    instance's ``pid`` (None if it could not be read) and the lock file ``path``."""

    def __init__(self, channel: str, pid: int | None, path: str, detail: str = "") -> None:
        self.channel = channel
        self.pid = pid
        self.path = str(path)
        self.detail = detail
        if detail:
            msg = f"cannot take the instance lock {self.path} for CAN {channel}: {detail}"
        else:
            who = f"pid {pid}" if pid is not None else "a process whose pid could not be read"
            msg = (f"CAN {channel} is already driven by another iiwa-comanip instance ({who}, lock "
                   f"{self.path}); stop it first")
        super().__init__(msg)


def not_utf8_detail(exc: UnicodeDecodeError) -> str:
    """Where a file stops being UTF-8, for a one-line error: ``byte 0xff at line 3, column 7: invalid start byte``."""
    data = bytes(exc.object)
    line = data.count(b"\n", 0, exc.start) + 1
    column = exc.start - (data.rfind(b"\n", 0, exc.start) + 1) + 1
    return f"byte 0x{data[exc.start]:02x} at line {line}, column {column}: {exc.reason}"


class FriError(HardwareError):
    """A KUKA FRI session cannot be opened or used (socket, responder process)."""


class FriDecodeError(FriError):
    """A datagram is not a usable FRI monitoring message; ``reason`` is one of
    :data:`iiwa_comanip.hw.fri.REJECT_REASONS` (``oversize``, ``bad_encoding``, ``missing_required``,
    ``bad_identifier``, ``bad_joint_count``, ``non_finite``), also the session's counter names."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"FRI monitoring message: {reason}" + (f" ({detail})" if detail else ""))


class FriEncodeError(FriError, ValueError):
    """:func:`iiwa_comanip.hw.fri.encode_command` got a bad argument (``name``, ``value``, what is ``allowed``)."""

    def __init__(self, name: str, value: Any, allowed: str) -> None:
        self.name = name
        self.value = value
        self.allowed = allowed
        super().__init__(f"FRI command: {name} = {value!r}: {allowed}")


class MissingExtraError(ComanipError):
    """A command needs packages of an optional extra that is not installed (the robot install has none)."""

    def __init__(self, command: str, extra: str, packages: tuple[str, ...]) -> None:
        self.command = command
        self.extra = extra
        self.packages = packages
        super().__init__(f"{command} needs {', '.join(packages)} (the '{extra}' extra, not part of the robot "
                         f"install): pip install 'iiwa-comanip[{extra}]' (tools/setup installs it)")


def require_extra(command: str, extra: str, *modules: str) -> None:
    """Raise :class:`MissingExtraError` unless every module in ``modules`` can be imported."""
    import importlib.util

    missing = tuple(m for m in modules if importlib.util.find_spec(m) is None)
    if missing:
        raise MissingExtraError(command, extra, missing)

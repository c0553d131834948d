"""The loop side of the operator interface: hand statuses to the UI server, take commands back.

The web server runs in its own process (``multiprocessing`` *spawn* context), so HTTP and
WebSocket work never takes the control loop's GIL. Two channels join the processes:

* **status, loop -> server**: a single-slot shared-memory buffer. :meth:`UiBridge.publish`
  JSON-encodes the status at most ``status_rate_hz`` times a second (the call is a clock
  read and a return otherwise), then copies the bytes into the slot under a lock taken with
  ``acquire(block=False)``. If the server holds the lock at that instant, or is dead, the status
  is dropped (the next one replaces it anyway): there is no back-pressure and no wait.
* **commands, server -> loop**: a ``multiprocessing`` queue of ``(id, kind, args)`` tuples.
  :meth:`UiBridge.poll_commands` drains it with ``get_nowait``. The server validates every
  request (401/400/413/422/429) before anything reaches the queue; the controller may still
  refuse a command and says why in the next status (``last_command_result``).

Slot layout (little endian): ``u64 seq | u32 length | payload[length]``; ``seq`` counts the
statuses written, so the server sends a status to clients only when it is new.

The token: :meth:`UiBridge.start` applies ``IIWA_COMANIP_UI_TOKEN`` (if set) over the configured
token and hands the result to the child inside the pickled process object, which *spawn* sends
through a pipe; the variable is taken out of the environment while the child is spawned, so the
token is in neither the server's argv nor its environment.
"""

from __future__ import annotations

import json
import logging
import math
import multiprocessing as mp
import os
import queue
import struct
import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Literal, TypedDict
from collections.abc import Callable, Mapping
from urllib.parse import quote

from iiwa_comanip.errors import ConfigError, UiError

if TYPE_CHECKING:
    from iiwa_comanip.layers.path import Path as RoutePath
    from iiwa_comanip.runtime.config import Config

log = logging.getLogger(__name__)

#: environment variable that overrides the configured token (keeps secrets out of files and argv)
TOKEN_ENV = "IIWA_COMANIP_UI_TOKEN"

#: the publish rate is capped here whatever the config says (encoding cost in the loop)
MAX_PUBLISH_RATE_HZ = 30.0

SLOT_HEADER = struct.Struct("<QI")
DEFAULT_SLOT_BYTES = 256 * 1024

States = Literal["IDLE", "COMANIPULATING", "ARRIVED", "CANCELLED", "FAULT", "TEACHING"]
STATES: tuple[str, ...] = ("IDLE", "COMANIPULATING", "ARRIVED", "CANCELLED", "FAULT", "TEACHING")
ROUTES: tuple[str, ...] = ("forward", "reverse")
COMMAND_KINDS: tuple[str, ...] = ("start", "cancel", "reset", "profile")
PROJECTOR_ROTATIONS: tuple[int, ...] = (0, 90, 180, 270)


# --------------------------------------------------------------------------- status schema
class Pose2D(TypedDict):
    """Platform pose in the map frame: ``x``, ``y`` [m], ``yaw`` [rad] (``map_H_base`` in SE(2))."""
    x: float
    y: float
    yaw: float


class Twist2D(TypedDict):
    """Platform twist in the base frame: ``vx``, ``vy`` [m/s], ``wz`` [rad/s]."""
    vx: float
    vy: float
    wz: float


class Forces(TypedDict):
    """Estimated operator force per arm, ``[fx, fy, fz]`` [N] in the base frame."""
    left: list[float]
    right: list[float]


class ArmResidual(TypedDict):
    """One arm's wrench at rest while idle (IDLE, ARRIVED, CANCELLED), after tool compensation
    (``runtime.residual``), base frame: ``force_n`` ``[fx, fy, fz]`` [N], ``torque_nm`` ``[tx, ty, tz]``
    [N·m], ``force_norm_n`` [N] and the ``samples`` averaged. A part held while idle shows as its
    weight share in ``fz``. Above 1.5 N with nobody touching: calibrate the arm (``hw/bring-up.md``)."""
    force_n: list[float]
    torque_nm: list[float]
    force_norm_n: float
    samples: int


class Arrow(TypedDict):
    """Eq. 28: direction to the next path pose in the base (robot) frame.

    ``angle_rad = atan2(dY, dX)`` with ``(dX, dY) = map_H_base^-1 * map_T_path[i+1]``,
    counter-clockwise from x forward; ``distance_m = hypot(dX, dY)``; ``next_index = i + 1``.
    """
    angle_rad: float
    distance_m: float
    next_index: int


class Movement(TypedDict):
    """Movement direction from V_p (paper section 3.4): ``angle_rad = atan2(vy, vx)``, ``speed_m_s``."""
    angle_rad: float
    speed_m_s: float


class Leds(TypedDict):
    """LED sides on (True) or off at this instant."""
    front: bool
    rear: bool
    left: bool
    right: bool


class Fault(TypedDict, total=False):
    """A latched fault (:meth:`iiwa_comanip.runtime.supervisor.Fault.as_dict`): ``code`` (stable
    identifier), ``message`` (technical, for engineers), ``t_s`` [s]; the operator's ``title``,
    ``what_happened`` and ``what_to_do`` (``supervisor.FAULT_TEXTS``)."""
    code: str
    message: str
    t_s: float
    title: str
    what_happened: str
    what_to_do: str


class LoopStats(TypedDict):
    """Control-loop statistics: rate [Hz], lateness percentiles and maximum [us], counters."""
    rate_hz: float
    p50_us: float
    p99_us: float
    max_us: float
    overruns: int
    skipped: int


class CueEvent(TypedDict):
    """A cue the browser plays once: ``seq`` grows by one per event; ``kind`` is one of
    ``start``, ``arrived``, ``cancelled``, ``fault``, ``turn`` (turn the part); ``stamp`` [s] is the loop clock."""
    seq: int
    kind: str
    stamp: float


class CommandResult(TypedDict):
    """The controller's answer to a UI command: ``id`` from :class:`UiCommand`, ``kind``,
    ``accepted`` and, when refused, ``reason`` (e.g. "platform 0.42 m outside the lane")."""
    id: int
    kind: str
    accepted: bool
    reason: str


class UiStatus(TypedDict, total=False):
    """What the loop publishes (every key optional for the UI; the pages show what is there).

    ``state``: one of :data:`STATES`; ``path`` / ``route`` / ``profile``: names (``None`` when
    idle); ``lane_half_width_m`` [m]; ``progress_pct`` [0-100]; ``deviation_m`` [m] distance to
    the path polyline; ``events``: the last few :class:`CueEvent` (at least the latest of each
    kind); ``stamp`` [s] monotonic loop time of the status.
    """
    state: str
    path: str | None
    route: str | None
    profile: str | None
    lane_half_width_m: float
    progress_pct: float
    deviation_m: float
    pose: Pose2D
    twist: Twist2D
    forces: Forces
    arrow: Arrow
    movement: Movement
    leds: Leds
    faults: list[Fault]
    loop: LoopStats
    events: list[CueEvent]
    last_command_result: CommandResult | None
    arm_residual: dict[str, ArmResidual | None]   #: per arm; None when not idle or just moved
    stamp: float
    inputs: dict[str, dict[str, int]]    # reject counters per input (arm_link, pose_stream, ...)
    heading_band_deg: float | None       #: the heading band's half-width [deg] (None: no band)
    heading_error_deg: float | None      #: the yaw relative to the band's reference [deg]
    turn_cue: str | None                 #: "left" / "right": turn the part (layers.feedback.TurnCue); None


# --------------------------------------------------------------------------- config
@dataclass(frozen=True)
class UiConfig:
    """Operator interface settings (``[ui]`` in the robot config).

    ``projector_rotation_deg`` and ``projector_flip`` correct for how the projector is mounted:
    the robot-frame picture (x forward = up, y left = left) is first mirrored left-right if
    ``projector_flip``, then rotated counter-clockwise on the image by ``projector_rotation_deg``.
    """
    token: str
    bind_host: str = "127.0.0.1"
    port: int = 8080
    projector_rotation_deg: int = 0
    projector_flip: bool = False
    status_rate_hz: float = 20.0
    max_body_bytes: int = 4096
    command_rate_per_s: float = 5.0       #: sustained rate of start/reset/profile commands
    command_burst: int = 5                #: bucket size for those commands
    cancel_rate_per_s: float = 20.0       #: cancel has its own bucket: start spam never starves it
    auth_failures_per_s: float = 2.0      #: failed-token attempts before 429 (slows guessing)
    max_lane_half_width_m: float = 3.0    #: largest lane half width a Start may ask for [m]
    slot_bytes: int = DEFAULT_SLOT_BYTES  #: status slot size; larger statuses are dropped
    link_timeout_s: float = 1.0           #: the pages show "no link" when no fresh status came for this long [s]
    # connection guard (ui.guard) and status stream limits (ui.server): Cancel stays reachable
    max_connections: int = 1024           #: open connections in all (stalled ones give way to newcomers)
    max_connections_per_client: int = 256  #: per client address, above which its stalled ones give way
    max_requests: int = 64                #: requests in progress without the token (commands are exempt)
    max_requests_per_client: int = 16     #: ... per client address
    request_rate_per_client: float = 50.0  #: [1/s] requests without the token per client address
    header_timeout_s: float = 5.0         #: [s] a request's headers complete after connect / last response
    request_timeout_s: float = 10.0       #: [s] a request's body and response
    max_stream_clients: int = 32          #: status stream clients in all
    stream_backlog_bytes: int = 32768     #: unsent bytes above which a stream client is skipped [bytes]
    stream_stall_timeout_s: float = 5.0   #: [s] skipped (not reading) this long: the client is dropped
    stream_proven_s: float = 30.0         #: [s] streaming this long without a stall: never evicted

    def __post_init__(self) -> None:
        where = "[ui]"
        if not isinstance(self.token, str) or not self.token:
            raise ConfigError(where, "ui.token", "<empty>" if not self.token else "<non-string>",
                              f"a non-empty string (or set {TOKEN_ENV})")
        if not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ConfigError(where, "ui.port", self.port, "an integer in [0, 65535] (0 = any free port)")
        if self.projector_rotation_deg not in PROJECTOR_ROTATIONS:
            raise ConfigError(where, "ui.projector_rotation_deg", self.projector_rotation_deg,
                              "one of 0, 90, 180, 270")
        if not 15.0 <= float(self.status_rate_hz) <= 60.0:
            raise ConfigError(where, "ui.status_rate_hz", self.status_rate_hz, "a rate in [15, 60] Hz")
        if not 64 <= self.max_body_bytes <= 1 << 20:
            raise ConfigError(where, "ui.max_body_bytes", self.max_body_bytes, "an integer in [64, 1048576]")
        for key in ("command_rate_per_s", "cancel_rate_per_s", "auth_failures_per_s", "max_lane_half_width_m"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(where, f"ui.{key}", v, "a positive number")
        if self.command_burst < 1:
            raise ConfigError(where, "ui.command_burst", self.command_burst, "an integer >= 1")
        if self.slot_bytes < 4096:
            raise ConfigError(where, "ui.slot_bytes", self.slot_bytes, "an integer >= 4096")
        if not (isinstance(self.link_timeout_s, (int, float)) and 0.2 <= self.link_timeout_s <= 10.0):
            raise ConfigError(where, "ui.link_timeout_s", self.link_timeout_s, "a time in [0.2, 10] s")
        for key in ("max_connections", "max_connections_per_client", "max_requests", "max_requests_per_client",
                    "max_stream_clients", "stream_backlog_bytes"):
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(where, f"ui.{key}", v, "an integer >= 1")
        for key in ("header_timeout_s", "request_timeout_s", "stream_stall_timeout_s", "stream_proven_s",
                    "request_rate_per_client"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(where, f"ui.{key}", v, "a positive number of seconds")

    @property
    def bind(self) -> str:
        return f"{self.bind_host}:{self.port}"


def parse_bind(text: str) -> tuple[str, int]:
    """``"HOST:PORT"`` (``[v6]:PORT`` for IPv6) -> ``(host, port)``; for ``--ui-bind``."""
    host, sep, port_s = text.rpartition(":")
    if not sep or not host or not port_s.isdigit() or not 0 <= int(port_s) <= 65535:
        raise ConfigError("--ui-bind", "ui-bind", text, "HOST:PORT, e.g. 0.0.0.0:8080")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    return host, int(port_s)


def apply_overrides(cfg: UiConfig, ui_bind: str | None = None,
                    environ: Mapping[str, str] | None = None) -> UiConfig:
    """The command line's ``--ui-bind HOST:PORT`` and ``IIWA_COMANIP_UI_TOKEN`` over the config."""
    environ = os.environ if environ is None else environ
    changes: dict[str, Any] = {}
    if ui_bind:
        changes["bind_host"], changes["port"] = parse_bind(ui_bind)
    token = environ.get(TOKEN_ENV)
    if token:
        changes["token"] = token
    return replace(cfg, **changes) if changes else cfg


# --------------------------------------------------------------------------- what the daemon offers
PoseTuple = tuple[float, float, float]


@dataclass(frozen=True)
class ProfileInfo:
    """What the tablet tells the operator about a force profile: the push at which the platform
    starts to move (``min_force_n`` [N]), the push for full speed (``max_force_n`` [N]) and that
    speed (``max_speed_m_s`` [m/s]) (``layers.force.ForceProfile``, eq. 8-10)."""
    min_force_n: float
    max_force_n: float
    max_speed_m_s: float


@dataclass(frozen=True)
class UiCatalog:
    """What the pages show besides the status, taken from the daemon's config.

    ``paths``: name -> poses ``(x [m], y [m], yaw [rad])`` in the map frame (``GET /api/paths/{name}``,
    for the map); ``profiles``: name -> :class:`ProfileInfo`; ``default_profile`` and
    ``default_lane_half_width_m`` [m]: what a Start uses when the operator does not choose
    (``profiles.default``, ``paths.lane_half_width_m``); ``footprint_length_m`` / ``footprint_width_m``
    [m]: the platform's outline on the map, x forward / y left (the wheels' outline from
    ``[platform]``); ``max_arm_force_n`` [N]: the supervisor's force limit on one arm
    (``safety.max_force_n``). Every field may be empty: the pages then leave that part out.
    """
    paths: Mapping[str, tuple[PoseTuple, ...]] = field(default_factory=dict)
    profiles: Mapping[str, ProfileInfo] = field(default_factory=dict)
    default_profile: str | None = None
    default_lane_half_width_m: float | None = None
    footprint_length_m: float | None = None
    footprint_width_m: float | None = None
    max_arm_force_n: float | None = None

    @classmethod
    def from_config(cls, config: Config, paths: Mapping[str, RoutePath] | None = None) -> UiCatalog:
        """From the daemon's config; ``paths`` (default: the configured ones) as the controller has them."""
        routes = config.paths.paths if paths is None else paths
        plat = config.platform
        return cls(
            paths={name: tuple((float(x), float(y), float(yaw)) for x, y, yaw in p.poses)
                   for name, p in sorted(routes.items())},
            profiles={name: ProfileInfo(float(p.min_force_n), float(p.max_force_n), float(p.max_speed_m_s))
                      for name, p in sorted(config.profiles.profiles.items())},
            default_profile=config.profiles.default,
            default_lane_half_width_m=float(config.paths.lane_half_width_m),
            footprint_length_m=2.0 * (plat.lx_m + plat.wheel_radius_m),
            footprint_width_m=2.0 * (plat.ly_m + plat.wheel_radius_m),
            max_arm_force_n=float(config.safety.max_force_n))

    def defaults(self) -> dict[str, Any]:
        """The JSON ``/api/ui-config`` adds: everything but the path geometry."""
        return {"default_profile": self.default_profile,
                "default_lane_half_width_m": self.default_lane_half_width_m,
                "profile_info": {name: {"min_force_n": p.min_force_n, "max_force_n": p.max_force_n,
                                        "max_speed_m_s": p.max_speed_m_s} for name, p in self.profiles.items()},
                "footprint": ({"length_m": self.footprint_length_m, "width_m": self.footprint_width_m}
                              if self.footprint_length_m and self.footprint_width_m else None),
                "max_arm_force_n": self.max_arm_force_n}


# --------------------------------------------------------------------------- commands
@dataclass(frozen=True)
class UiCommand:
    """A validated operator command. ``kind``: ``start`` (args ``path``, ``route``, ``profile``,
    ``lane_half_width_m``), ``cancel`` (no args), ``reset`` (no args), ``profile`` (``profile``).
    ``id`` numbers commands from one server run so ``last_command_result`` can refer to them."""
    kind: str
    args: dict[str, Any] = field(default_factory=dict)
    id: int = 0


# --------------------------------------------------------------------------- the status slot
class StatusSlot:
    """Single-slot shared buffer: the writer never waits, the reader copies the latest.

    ``buf`` is any writable buffer (a ``multiprocessing.RawArray`` across processes);
    ``lock`` a ``multiprocessing.Lock`` (or anything with ``acquire(block, timeout)``/``release``).
    """

    def __init__(self, buf: Any, lock: Any) -> None:
        self._buf = buf
        self._view = memoryview(buf).cast("B")
        self._lock = lock
        self._seq = 0
        self.capacity = len(self._view) - SLOT_HEADER.size

    def try_write(self, payload: bytes) -> bool:
        """Copy ``payload`` in if the lock is free right now; False (dropped) otherwise."""
        n = len(payload)
        if n > self.capacity or not self._lock.acquire(False):
            return False
        try:
            self._seq += 1
            self._view[SLOT_HEADER.size:SLOT_HEADER.size + n] = payload
            SLOT_HEADER.pack_into(self._view, 0, self._seq, n)
        finally:
            self._lock.release()
        return True

    def read(self, last_seq: int = -1, timeout_s: float = 0.05) -> tuple[int, bytes | None]:
        """``(seq, payload)``; payload is ``None`` when nothing new since ``last_seq``
        (or the lock was not had within ``timeout_s``). Reader side only."""
        if not self._lock.acquire(True, timeout_s):
            return last_seq, None
        try:
            seq, n = SLOT_HEADER.unpack_from(self._view, 0)
            if seq == last_seq or seq == 0:
                return seq, None
            return seq, bytes(self._view[SLOT_HEADER.size:SLOT_HEADER.size + n])
        finally:
            self._lock.release()


def _json_default(obj: Any) -> Any:
    """numpy scalars and arrays (and anything with ``tolist``/``item``) -> plain Python."""
    tolist = getattr(obj, "tolist", None)
    if tolist is not None:
        return tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


def encode_status(status: Mapping[str, Any]) -> bytes:
    """Status -> compact JSON bytes (NaN/inf written as ``NaN``/``Infinity``; the server turns
    them into ``null`` before a browser sees them)."""
    return json.dumps(status, separators=(",", ":"), default=_json_default).encode()


# --------------------------------------------------------------------------- the bridge
class UiBridge:
    """Created by the daemon; :meth:`publish` and :meth:`poll_commands` are called by the loop.

    ``clock`` is the monotonic clock [s] used for the publish rate limit (injectable for tests).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._ctx = mp.get_context("spawn")
        self._proc: mp.process.BaseProcess | None = None
        self._slot: StatusSlot | None = None
        self._commands: Any = None
        self._period_s = 1.0 / 20.0
        self._next_publish_s = -math.inf
        self._url = ""
        self._token = ""
        self.published = 0          #: statuses written to the slot
        self.dropped = 0            #: statuses dropped (slot busy, too large, not encodable)
        self.bad_commands = 0       #: queue items that were not well-formed commands

    # -- daemon side ------------------------------------------------------------------
    def start(self, ui_config: UiConfig, paths: list[str], profiles: list[str],
              ready_timeout_s: float = 20.0, catalog: UiCatalog | None = None) -> None:
        """Spawn the server process and wait until it listens (not called from the loop).

        ``paths`` / ``profiles``: the names a command may use; ``catalog``: the path geometry and the
        defaults the pages show (:class:`UiCatalog`; none: names only).
        Raises :class:`~iiwa_comanip.errors.UiError` if it cannot bind or does not come up.
        """
        if self._proc is not None:
            raise UiError(ui_config.bind, "already started")
        cfg = apply_overrides(ui_config)
        from iiwa_comanip.ui import server  # the child imports it again; here only to fail early

        buf = self._ctx.RawArray("B", cfg.slot_bytes)
        lock = self._ctx.Lock()
        commands = self._ctx.Queue(maxsize=64)
        self.attach(StatusSlot(buf, lock), commands, cfg.status_rate_hz)
        ready_rx, ready_tx = self._ctx.Pipe(duplex=False)
        self._proc = self._ctx.Process(
            target=server.child_main, name="iiwa-comanip-ui", daemon=True,
            args=(cfg, list(paths), list(profiles), buf, lock, commands, ready_tx, catalog or UiCatalog()))
        hidden = os.environ.pop(TOKEN_ENV, None)  # the child gets the token by pipe, not environment
        try:
            self._proc.start()
        finally:
            if hidden is not None:
                os.environ[TOKEN_ENV] = hidden
        ready_tx.close()
        try:
            if not ready_rx.poll(ready_timeout_s):
                self.stop()
                raise UiError(cfg.bind, f"server did not start within {ready_timeout_s:g} s")
            try:
                msg = ready_rx.recv()
            except EOFError:
                self.stop()
                raise UiError(cfg.bind, "server process exited while starting") from None
        finally:
            ready_rx.close()
        if "error" in msg:
            self.stop()
            raise UiError(cfg.bind, msg["error"])
        host = msg["host"]
        shown = f"[{host}]" if ":" in host else host
        self._url = f"http://{shown}:{msg['port']}"
        self._token = cfg.token
        log.info("UI server at %s (pid %d)", self._url, self._proc.pid)

    def attach(self, slot: StatusSlot, commands: Any, status_rate_hz: float) -> None:
        """Use ``slot`` and ``commands`` (anything with ``get_nowait``) without a server process;
        :meth:`start` calls it, tests and in-process tools may too."""
        self._slot = slot
        self._commands = commands
        self._period_s = 1.0 / min(float(status_rate_hz), MAX_PUBLISH_RATE_HZ)
        self._next_publish_s = -math.inf

    def stop(self, timeout_s: float = 3.0) -> None:
        """Stop the server process (terminate, then kill); safe to call twice."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout_s)
            if proc.is_alive():
                proc.kill()
                proc.join(timeout_s)
        q, self._commands, self._slot = self._commands, None, None
        if q is not None and hasattr(q, "cancel_join_thread"):
            q.close()
            q.cancel_join_thread()

    @property
    def url(self) -> str:
        """``http://host:port`` the server listens on ("" before :meth:`start`)."""
        return self._url

    @property
    def tablet_url(self) -> str:
        """The tablet page with the token in its fragment (``/tablet#token=...``: the page keeps it and
        clears the address bar; a fragment never reaches the server or its logs). "" before :meth:`start`."""
        return f"{self._url}/tablet#token={quote(self._token, safe='')}" if self._url else ""

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def is_alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    # -- loop side ----------------------------------------------------------------------
    def wants_status(self) -> bool:
        """True when the next :meth:`publish` would be sent (build the dict only then)."""
        return self._slot is not None and self._clock() >= self._next_publish_s

    def publish(self, status: Mapping[str, Any]) -> bool:
        """Offer a status; O(1) unless due, never blocks, never raises. True if written."""
        slot = self._slot
        if slot is None:
            return False
        now = self._clock()
        if now < self._next_publish_s:
            return False
        # absolute schedule; after a gap (or the first call) restart from now, no catch-up burst
        nxt = self._next_publish_s + self._period_s
        self._next_publish_s = nxt if nxt > now else now + self._period_s
        try:
            payload = encode_status(status)
        except (TypeError, ValueError, OverflowError, RecursionError):
            self.dropped += 1
            return False
        try:
            ok = slot.try_write(payload)
        except (OSError, ValueError):
            ok = False
        if ok:
            self.published += 1
        else:
            self.dropped += 1
        return ok

    def poll_commands(self, max_n: int = 8) -> list[UiCommand]:
        """Commands received since the last call (at most ``max_n``); never blocks or raises."""
        q = self._commands
        if q is None:
            return []
        out: list[UiCommand] = []
        while len(out) < max_n:
            try:
                item = q.get_nowait()
            except (queue.Empty, OSError, ValueError, EOFError):
                break
            try:
                cid, kind, args = item
                if kind not in COMMAND_KINDS or not isinstance(args, dict):
                    raise ValueError(kind)
                out.append(UiCommand(kind=kind, args=args, id=int(cid)))
            except (TypeError, ValueError):
                self.bad_commands += 1
        return out

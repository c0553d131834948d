"""Robot configuration: TOML under ``config/`` -> frozen, validated dataclasses.

The dataclasses below *are* the schema: every option is a field whose metadata (made by :func:`opt`)
carries its unit, allowed range or choices, default and one-line doc. :func:`load_config` walks them to
validate a file, and :func:`schema_markdown` walks them to produce ``docs/configuration.md`` (a test checks
the document matches), so the code, the errors and the documentation cannot drift apart.

Every problem raises :class:`~iiwa_comanip.errors.ConfigError` naming the file, the dotted key
(``loop.rate_hz``, ``can.node_ids[2]``, ``robot.arms.left.mount``), the value and what is allowed: a
missing key, a wrong type (booleans are not numbers, floats are not integers), a value out of range or not
among the choices, and an unknown key (a typo such as ``rate_hx`` is caught, with a "did you mean").
Relative paths resolve against the directory of the file that names them.

Files read besides the main one: the profiles file (``[profile.<name>]`` tables, built with
:meth:`iiwa_comanip.layers.force.ForceProfile.from_mapping`), each arm's tool file (:class:`ToolFile`),
its arm-parameter file (:func:`iiwa_comanip.arm_params.load_arm_params`) and the path directory
(:func:`iiwa_comanip.pathfile.load_paths`, which raises its own :class:`~iiwa_comanip.errors.PathError`
naming file, pose and key).

``IIWA_COMANIP_UI_TOKEN`` in the environment overrides ``ui.token``.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import datetime as _dt
import difflib
import ipaddress
import math
import os
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal
from collections.abc import Mapping

from iiwa_comanip import resources
from iiwa_comanip.errors import ConfigError, FieldError, not_utf8_detail

__all__ = [
    "ArmLinkSection", "ArmSection", "AudioSection", "CanSection", "Config", "FriSection", "LedLinesSection",
    "LedsSection",
    "LoopSection", "PathsSection", "PlatformSection", "PoseSection", "ProfilesSection", "RealtimeSection",
    "RecorderSection", "RobotSection", "SafetySection", "ToolFile", "UiSection", "UI_TOKEN_ENV",
    "UI_TOKEN_PLACEHOLDER", "default_config_path", "load_config", "load_tool_file", "schema_markdown",
]

UI_TOKEN_ENV = "IIWA_COMANIP_UI_TOKEN"
UI_TOKEN_PLACEHOLDER = "change-me-before-deploying"

_REQUIRED: Any = dataclasses.MISSING
_NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")


def opt(default: Any = _REQUIRED, *, doc: str, unit: str = "", lo: float | None = None, hi: float | None = None,
        lo_open: bool = False, hi_open: bool = False, choices: tuple[Any, ...] | None = None,
        length: int | None = None, min_length: int = 0, unique: bool = False, allow_empty: bool = False,
        exists: Literal["file", "dir"] | None = None, default_doc: str | None = None) -> Any:
    """A schema field: ``default`` (omit for a required key), ``doc``, ``unit``, range ``[lo, hi]`` (open
    ends with ``lo_open``/``hi_open``) or ``choices``, for lists ``length``/``min_length``/``unique``
    (range and choices then apply per element), for paths ``exists`` (checked after resolving)."""
    meta = dict(doc=doc, unit=unit, lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, choices=choices,
                length=length, min_length=min_length, unique=unique, allow_empty=allow_empty, exists=exists,
                default_doc=default_doc, required=default is _REQUIRED)
    if default is _REQUIRED:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


def derived(default: Any = None, factory: Any = None) -> Any:
    """A field filled by the loader (loaded files), not read from TOML and not documented as a key."""
    if factory is not None:
        return field(default_factory=factory, metadata={"derived": True}, compare=False)
    return field(default=default, metadata={"derived": True}, compare=False)


# --------------------------------------------------------------------------------------------- sections
@dataclass(frozen=True, kw_only=True)
class ToolFile:
    """A tool file (``config/tools/*.toml``): the tool's mass and centre of mass, as calibrated."""

    arm: str = opt(doc="arm the tool is mounted on (must match the arm that names the file)")
    mass_kg: float = opt(doc="tool mass", unit="kg", lo=0.0, hi=7.0)
    com_m: tuple[float, ...] = opt(doc="centre of mass in the TCP frame (x, y, z)", unit="m", length=3,
                                   lo=-0.5, hi=0.5)
    mass_std_kg: float = opt(0.0, doc="standard deviation of the mass estimate", unit="kg", lo=0.0, hi=7.0)
    com_std_m: tuple[float, ...] = opt((0.0, 0.0, 0.0), doc="standard deviation of the CoM estimate",
                                       unit="m", length=3, lo=0.0, hi=0.5)
    date: str = opt("", doc="when the tool was calibrated (TOML date or string)", allow_empty=True)
    source: str = opt("", doc="how the values were obtained (e.g. 'calibrate-tool, 12 poses', 'datasheet')",
                      allow_empty=True)

    def params(self) -> Any:
        """The force layer's :class:`~iiwa_comanip.layers.force.ToolParams`."""
        from iiwa_comanip.layers.force import ToolParams
        return ToolParams(mass_kg=self.mass_kg, com_m=(self.com_m[0], self.com_m[1], self.com_m[2]))


@dataclass(frozen=True, kw_only=True)
class ArmSection:
    """``[robot.arms.<name>]``: one arm of the URDF."""

    joints: tuple[str, ...] = opt(doc="URDF joint names, base (A1) to tip; q and tau follow this order",
                                  min_length=1, unique=True)
    tcp_frame: str = opt(doc="URDF link (or joint) whose frame is the TCP")
    mount: tuple[float, ...] | None = opt(None, doc="arm base placement in the base frame "
                                          "(x, y, z [m], roll, pitch, yaw [rad]); absent: the URDF's",
                                          unit="m, rad", length=6, lo=-10.0, hi=10.0)
    tool: Path | None = opt(None, doc="tool file (mass, CoM); absent: no tool compensation", exists="file")
    tool_params: ToolFile | None = derived()
    arm_params: Path | None = opt(None, doc="arm-parameter file (`config/arms/<arm>.toml`, written by "
                                  "`calibrate-arm`): the arm's identified gravity model and torque offsets, "
                                  "used instead of the URDF's inertials; absent: the URDF's", exists="file")


@dataclass(frozen=True, kw_only=True)
class RobotSection:
    """``[robot]``: robot description."""

    urdf: Path | None = opt(None, doc="URDF file; absent: the shipped urdf/comanip_robot.urdf", exists="file")
    arms: Mapping[str, ArmSection] = opt(doc="one table per arm, `[robot.arms.<name>]` (name: lower-case "
                                         "letters, digits, _)", min_length=1)


_BITRATES = (10_000, 20_000, 50_000, 125_000, 250_000, 500_000, 800_000, 1_000_000)


@dataclass(frozen=True, kw_only=True)
class CanSection:
    """``[can]``: the wheel drives' CANopen bus."""

    interface: str = opt("socketcan", doc="python-can interface name")
    channel: str = opt("can0", doc="python-can channel (SocketCAN interface)")
    bitrate: int = opt(1_000_000, doc="bus bitrate (CiA 301 rates)", unit="bit/s", choices=_BITRATES)
    node_ids: tuple[int, ...] = opt(doc="CANopen node ids of the wheel drives, in order FL, FR, RR, RL",
                                    length=4, lo=1, hi=127, unique=True)
    directions: tuple[int, ...] = opt(doc="motor sign per wheel (FL, FR, RR, RL): +1 if a positive motor "
                                      "velocity turns the wheel forward", length=4, choices=(-1, 1))
    gear_ratio: float = opt(doc="motor revolutions per wheel revolution", lo=0.0, hi=1000.0, lo_open=True)
    encoder_counts_per_rev: int = opt(doc="encoder counts per motor revolution", lo=1, hi=2**31 - 1)
    velocity_unit: Literal["rpm", "counts_per_s"] = opt(
        "rpm", doc="unit of the drives' velocity objects (0x60FF target, 0x606C actual) at the motor shaft")
    heartbeat_period_ms: int = opt(100, doc="heartbeat producer period of master and drives", unit="ms",
                                   lo=10, hi=10_000)
    consumer_timeout_ms: int = opt(300, doc="drives' heartbeat-consumer timeout on the master (> heartbeat "
                                   "period); the drives stop when the master goes silent", unit="ms",
                                   lo=20, hi=60_000)
    rpdo_timeout_ms: int = opt(50, doc="drives' RPDO (target velocity) timeout (> 2 loop periods)", unit="ms",
                               lo=1, hi=10_000)
    profile_accel_rad_s2: float = opt(20.0, doc="drive profile acceleration (0x6083), at the wheel",
                                      unit="rad/s^2", lo=0.0, hi=1000.0, lo_open=True)
    profile_decel_rad_s2: float = opt(20.0, doc="drive profile deceleration (0x6084), at the wheel",
                                      unit="rad/s^2", lo=0.0, hi=1000.0, lo_open=True)
    quick_stop_decel_rad_s2: float = opt(40.0, doc="drive quick-stop deceleration (0x6085), at the wheel",
                                         unit="rad/s^2", lo=0.0, hi=1000.0, lo_open=True)
    bus_load_limit: float = opt(0.5, doc="largest allowed worst-case bus load of one cycle (fraction)",
                                lo=0.0, hi=1.0, lo_open=True)


@dataclass(frozen=True, kw_only=True)
class RealtimeSection:
    """``[loop.realtime]``: real-time setup of the loop thread (each step degrades to a warning)."""

    enabled: bool = opt(True, doc="apply the real-time setup at start")
    priority: int = opt(80, doc="SCHED_FIFO priority", lo=1, hi=99)
    cpus: tuple[int, ...] = opt((), doc="CPUs to pin the loop thread to; empty: no pinning", lo=0, hi=4095,
                                unique=True)
    lock_memory: bool = opt(True, doc="mlockall(MCL_CURRENT | MCL_FUTURE)")
    timer_slack_ns: int = opt(1, doc="timer slack of the loop thread", unit="ns", lo=1, hi=10_000_000)
    freeze_gc: bool = opt(True, doc="collect, freeze and disable the cyclic GC before the loop")


@dataclass(frozen=True, kw_only=True)
class LoopSection:
    """``[loop]``: the fixed-rate control loop."""

    rate_hz: float = opt(200.0, doc="control rate", unit="Hz", lo=10.0, hi=2000.0)
    busy_wait_us: float = opt(200.0, doc="final part of each wait spent spinning instead of sleeping",
                              unit="us", lo=0.0, hi=5000.0)
    realtime: RealtimeSection = derived(RealtimeSection())


@dataclass(frozen=True, kw_only=True)
class PlatformSection:
    """``[platform]``: Mecanum platform geometry (no defaults: measure the robot)."""

    wheel_radius_m: float = opt(doc="wheel radius", unit="m", lo=0.0, hi=1.0, lo_open=True)
    lx_m: float = opt(doc="half the wheelbase (front-rear axle distance / 2)", unit="m", lo=0.0, hi=5.0,
                      lo_open=True)
    ly_m: float = opt(doc="half the track (left-right wheel distance / 2)", unit="m", lo=0.0, hi=5.0,
                      lo_open=True)
    max_wheel_speed_rad_s: float = opt(doc="largest wheel speed commanded", unit="rad/s", lo=0.0, hi=1000.0,
                                       lo_open=True)


@dataclass(frozen=True, kw_only=True)
class SafetySection:
    """``[safety]``: supervisor limits; crossing one latches a fault and stops the platform."""

    arm_sample_max_age_s: float = opt(0.05, doc="oldest usable arm sample", unit="s", lo=0.0, hi=1.0,
                                      lo_open=True)
    max_force_n: float = opt(150.0, doc="largest operator force on one arm", unit="N", lo=0.0, hi=1000.0,
                             lo_open=True)
    arm_disagreement_n: float = opt(40.0, doc="largest difference between the arms' force estimates",
                                    unit="N", lo=0.0, hi=1000.0, lo_open=True)
    min_conditioning: float = opt(0.02, doc="smallest allowed singular value of an arm's TCP Jacobian",
                                  lo=0.0, hi=10.0)
    overrun_streak: int = opt(5, doc="consecutive loop overruns that latch a fault", unit="cycles",
                              lo=1, hi=10_000)
    lane_tolerance_m: float = opt(0.05, doc="how far outside the lane the measured pose may be before a "
                                  "fault", unit="m", lo=0.0, hi=1.0)


@dataclass(frozen=True, kw_only=True)
class LedLinesSection:
    """``[leds.lines]``: GPIO line offsets on ``leds.chip``."""

    front: int = opt(17, doc="line offset of the front LED", lo=0, hi=1023)
    rear: int = opt(27, doc="line offset of the rear LED", lo=0, hi=1023)
    left: int = opt(22, doc="line offset of the left LED", lo=0, hi=1023)
    right: int = opt(23, doc="line offset of the right LED", lo=0, hi=1023)


@dataclass(frozen=True, kw_only=True)
class LedsSection:
    """``[leds]``: direction LEDs."""

    backend: Literal["fake", "gpiod"] = opt("fake", doc="fake (records states) or gpiod (libgpiod v2)")
    chip: str = opt("/dev/gpiochip0", doc="GPIO chip device")
    active_low: bool = opt(False, doc="LED on = line low")
    dead_band_m_s: float = opt(0.02, doc="speeds below this show no direction", unit="m/s", lo=0.0, hi=1.0)
    blink_period_s: float = opt(0.5, doc="blink period", unit="s", lo=0.0, hi=10.0, lo_open=True)
    lines: LedLinesSection = derived(LedLinesSection())


@dataclass(frozen=True, kw_only=True)
class AudioSection:
    """``[audio]``: audio cues."""

    backend: Literal["fake", "speaker"] = opt("fake", doc="fake (records cues) or speaker (plays files)")
    player: tuple[str, ...] = opt(("aplay", "-q"), doc="command that plays a cue file (the file is appended)",
                                  min_length=1)
    cue_dir: Path = opt(Path("cues"), doc="directory of cue files (must exist with backend = speaker)")


@dataclass(frozen=True, kw_only=True)
class UiSection:
    """``[ui]``: tablet and projector web pages."""

    enabled: bool = opt(True, doc="serve the UI")
    bind_host: str = opt("127.0.0.1", doc="address the web server binds")
    port: int = opt(8080, doc="TCP port of the web server", lo=1, hi=65535)
    token: str = opt("", doc=f"access token (>= 8 characters); ${UI_TOKEN_ENV} overrides it; the "
                     "placeholder is refused on a non-loopback bind_host", allow_empty=True)
    projector_rotation_deg: int = opt(0, doc="rotation of the projected arrow page", unit="deg",
                                      choices=(0, 90, 180, 270))
    projector_flip: bool = opt(False, doc="mirror the projected page (rear projection)")
    link_timeout_s: float = opt(1.0, doc="the tablet and projector show \"no link\" and refuse every command "
                                "when no fresh status (its stamp advancing) came for this long", unit="s",
                                lo=0.2, hi=10.0)
    start_timeout_s: float = opt(60.0, doc="longest wait for the web server process to listen at start-up "
                                           "(it takes about 1 s; more on a slow board or an emulated test rig)",
                                 unit="s", lo=1.0, hi=3600.0)
    token_from_env: bool = derived(False)


@dataclass(frozen=True, kw_only=True)
class FriSection:
    """``[arm_link.fri]``: KUKA FRI sessions with the two Sunrise controllers (`hw/fri.md`)."""

    bind_host: str = opt("127.0.0.1", doc="address the FRI client binds (the robot PC's address on the KONI "
                         "network, or 0.0.0.0)")
    left_port: int = opt(30200, doc="UDP port of the left arm's session (the client port of its Sunrise "
                         "application)", lo=1, hi=65535)
    right_port: int = opt(30201, doc="UDP port of the right arm's session; may equal left_port when the robot "
                          "hosts differ (LBRServer unchanged sends both arms to 30200)", lo=1, hi=65535)
    left_robot_host: str = opt("127.0.0.1", doc="IPv4 address of the left arm's Sunrise controller (KONI); "
                               "datagrams from any other address are counted and dropped")
    right_robot_host: str = opt("127.0.0.1", doc="IPv4 address of the right arm's Sunrise controller (KONI)")
    torque: Literal["measured", "external"] = opt(
        "measured", doc="measured: tau = measured_torque_sign * measuredTorque; external: tau = g(q) - "
        "externalTorque with g from our model (see sunrise_load)")
    measured_torque_sign: int = opt(-1, doc="sign from measuredTorque to our tau (the iiwa reports it negated; "
                                    "confirm with the push test of hw/bring-up.md)", choices=(-1, 1))
    sunrise_load: Literal["none", "tool"] = opt(
        "none", doc="load data configured on the Sunrise side, which externalTorque already accounts for: "
        "none -> tau = g_arm(q) - externalTorque; tool -> tau = g_arm+tool(q) - externalTorque")
    malformed_streak: int = opt(3, doc="malformed datagrams in a row from a robot that latch FRI_MALFORMED "
                                "while the platform moves", unit="datagrams", lo=1, hi=1000)


@dataclass(frozen=True, kw_only=True)
class ArmLinkSection:
    """``[arm_link]``: UDP stream of arm samples (q, tau) from the two iiwa controllers."""

    bind_host: str = opt("127.0.0.1", doc="address the receiver binds")
    port: int = opt(30300, doc="UDP port of the receiver", lo=1, hi=65535)
    allowed_senders: tuple[str, ...] = opt(("127.0.0.1",), doc="source addresses accepted (IP addresses or "
                                           "networks such as \"10.0.0.0/24\"); datagrams from others are "
                                           "counted (bad_sender) and dropped", min_length=1)
    max_seq_jump: int = opt(100, doc="largest forward sequence jump accepted while an arm's stream is live; "
                            "a larger one needs the arm silent for arm_sample_max_age_s and resync_datagrams "
                            "in order (hw/armlink.md)", unit="datagrams", lo=1, hi=100_000)
    resync_datagrams: int = opt(3, doc="consecutive in-order datagrams that (re)synchronize an arm's stream",
                                unit="datagrams", lo=1, hi=16)
    hmac_key_file: Path | None = opt(None, doc="file with the HMAC-SHA256 key (hex, chmod 600): every datagram "
                                     "must then be authenticated (version 2); absent: no authentication",
                                     exists="file")
    protocol: Literal["udp", "fri"] = opt("udp", doc="udp: our arm-link datagram (hw/armlink.md, "
                                          "bind_host/port); fri: KUKA FRI with each Sunrise controller "
                                          "([arm_link.fri], hw/fri.md)")
    fri: FriSection = derived(FriSection())


@dataclass(frozen=True, kw_only=True)
class PathsSection:
    """``[paths]``: taught paths and lanes."""

    directory: Path = opt(Path("paths"), doc="directory of path files (*.toml)", exists="dir")
    arrival_radius_m: float = opt(0.1, doc="destination reached within this distance of the last pose",
                                  unit="m", lo=0.0, hi=5.0, lo_open=True)
    lane_half_width_m: float = opt(0.25, doc="default lane half width d (paper: 0.25 and 0.5)", unit="m",
                                   lo=0.0, hi=5.0, lo_open=True)
    lane_mode: Literal["projection", "paper"] = opt("projection", doc="projection (slide along the virtual "
                                                    "wall) or paper (literal eq. 23-24)")
    pose_margin_m: float = opt(0.0, doc="taken off d before the lane is enforced on the estimated pose; set "
                               "it to the localization's worst error so the true platform stays within d",
                               unit="m", lo=0.0, hi=1.0)
    arrival_speed_m_s: float = opt(0.05, doc="ARRIVED only once the platform is this slow within the arrival "
                                   "radius (it brakes to a stop at the last pose first)", unit="m/s", lo=0.0,
                                   hi=0.5, lo_open=True)
    lookahead_m: float = opt(1.0, doc="the arrow (eq. 28) points at the first path pose at least this far "
                             "ahead of the progress ...", unit="m", lo=0.0, hi=20.0)
    sharp_bend_deg: float = opt(45.0, doc="... but never past a bend of at least this heading change",
                                unit="deg", lo=0.0, hi=180.0, lo_open=True)
    max_poses: int = opt(10000, doc="path files with more poses are refused (the loop's cost does not grow with "
                         "it; memory and the load time do)", lo=2, hi=1000000)
    heading_band_deg: float = opt(0.0, doc="heading band: the platform's yaw stays within this of the path's "
                                  "tangent, for paths whose file sets no heading_band_deg and a Start that "
                                  "gives none; 0: off", unit="deg", lo=0.0, hi=180.0, hi_open=True)
    heading_blend_m: float = opt(1.0, doc="the heading band's tangent turns across each vertex over this arc "
                                 "length on either side (at most half of each segment)", unit="m", lo=0.0,
                                 hi=10.0, lo_open=True)
    turn_cue_min_held: float = opt(0.5, doc="\"turn the part\" cue (projector, tablet, sound): on when the "
                                   "heading band cuts the linear speed by at least this fraction while the "
                                   "operator pushes (the requested speed above leds.dead_band_m_s) ...",
                                   lo=0.0, hi=1.0, lo_open=True)
    turn_cue_on_delay_s: float = opt(0.3, doc="... for at least this long ...", unit="s", lo=0.0, hi=10.0)
    turn_cue_off_delay_s: float = opt(0.8, doc="... and off once the band has not held it back for this long",
                                      unit="s", lo=0.0, hi=10.0)
    paths: Mapping[str, Any] = derived(factory=lambda: types.MappingProxyType({}))


@dataclass(frozen=True, kw_only=True)
class ProfilesSection:
    """``[profiles]``: force/velocity profiles."""

    file: Path = opt(Path("profiles.toml"), doc="profiles file (`[profile.<name>]` tables)", exists="file")
    default: str = opt("transit", doc="profile selected at start (a name in the file)")
    profiles: Mapping[str, Any] = derived(factory=lambda: types.MappingProxyType({}))


@dataclass(frozen=True, kw_only=True)
class PoseSection:
    """``[pose]``: where the platform pose comes from."""

    source: Literal["odometry", "external", "fused"] = opt(
        "odometry", doc="wheel odometry, an external localization, or both fused")
    initial_x_m: float = opt(0.0, doc="initial x in the map frame", unit="m", lo=-1e4, hi=1e4)
    initial_y_m: float = opt(0.0, doc="initial y in the map frame", unit="m", lo=-1e4, hi=1e4)
    initial_yaw_deg: float = opt(0.0, doc="initial yaw in the map frame", unit="deg", lo=-360.0, hi=360.0)
    external_max_age_s: float = opt(0.2, doc="oldest usable external pose", unit="s", lo=0.0, hi=10.0,
                                    lo_open=True)
    external_required: bool = opt(True, doc="with source = \"fused\": a stale external pose is a fault "
                                            "(false: run on odometry until it returns)")
    external_latency_s: float = opt(0.0, doc="latency added to the stream's own stamp (a sender that stamps "
                                             "at send time)", unit="s", lo=0.0, hi=2.0)
    stream_bind_host: str = opt("0.0.0.0", doc="address the external pose receiver binds (hw/pose_stream.md)")
    stream_port: int = opt(30310, doc="UDP port of the external pose receiver", lo=1, hi=65535)
    stream_allowed_senders: tuple[str, ...] = opt(("127.0.0.1",), doc="source addresses of the localization "
                                                  "system (IP addresses or networks); others are counted "
                                                  "(bad_sender) and dropped", min_length=1)
    stream_max_seq_jump: int = opt(100, doc="largest forward sequence jump accepted while the pose stream is "
                                   "live (hw/pose_stream.md)", unit="datagrams", lo=1, hi=100_000)
    stream_resync_datagrams: int = opt(3, doc="consecutive in-order datagrams that (re)synchronize the pose "
                                       "stream (after 1 s of silence)", unit="datagrams", lo=1, hi=16)
    stream_hmac_key_file: Path | None = opt(None, doc="file with the HMAC-SHA256 key of the pose stream (hex, "
                                            "chmod 600); absent: no authentication", exists="file")
    gate_chi2: float = opt(25.0, doc="fused: an external pose whose Mahalanobis distance² to the prediction "
                           "(3 degrees of freedom) exceeds this is refused and counted (16.27: 99.9 %, "
                           "25: 1 in 65 000)",
                           lo=1.0, hi=1000.0)
    gate_streak: int = opt(5, doc="fused: this many refused poses in a row are a fault (POSE_INCONSISTENT)",
                           unit="poses", lo=1, hi=1000)
    max_jump_m: float = opt(0.3, doc="an external pose farther than this from the estimate is refused "
                                     "(fault)", unit="m", lo=0.0, hi=10.0, lo_open=True)
    max_jump_deg: float = opt(10.0, doc="an external yaw farther than this from the estimate is refused "
                                        "(fault)", unit="deg", lo=0.0, hi=180.0, lo_open=True)
    max_correction_m_s: float = opt(0.1, doc="fused: fastest the estimate may be corrected (no jumps)",
                                    unit="m/s", lo=0.0, hi=1.0, lo_open=True)
    max_correction_deg_s: float = opt(5.0, doc="fused: fastest the yaw may be corrected", unit="deg/s",
                                      lo=0.0, hi=90.0, lo_open=True)


@dataclass(frozen=True, kw_only=True)
class RecorderSection:
    """``[recorder]``: per-run trace and summary."""

    enabled: bool = opt(True, doc="record a trace and a summary per run")
    directory: Path | None = opt(None, doc="where run directories are created; absent: `$STATE_DIRECTORY/runs` "
                                 "under systemd (StateDirectory=), else `runs` in the current directory")
    rate_hz: float = opt(15.0, doc="trace rate (paper: 15 Hz)", unit="Hz", lo=0.0, hi=200.0, lo_open=True)
    mcap: str = opt("fault", doc="full-rate MCAP record: `off`; `fault` keeps the last `mcap_ring_s` in memory and "
                    "writes them and the next `mcap_after_fault_s` to `fault-<n>-<CODE>.mcap` when a fault latches; "
                    "`always` writes the whole run to `run.mcap` (`simulate` and `demo` use `always`)",
                    choices=("off", "fault", "always"))
    mcap_ring_s: float = opt(10.0, doc="`fault` mode: seconds of cycles kept before a fault", unit="s", lo=0.5,
                             hi=120.0)
    mcap_after_fault_s: float = opt(5.0, doc="`fault` mode: seconds recorded after a fault", unit="s", lo=0.0,
                                    hi=600.0)
    mcap_tf_rate_hz: float = opt(20.0, doc="rate of the robot's frames (`/tf`) and force arrows in the MCAP",
                                 unit="Hz", lo=1.0, hi=200.0)
    mcap_queue_s: float = opt(0.75, doc="cycles the MCAP queue holds before it drops them (counted in the "
                              "summary); with `flush_interval_s`, how far the file may lag: what a SIGKILL can lose",
                              unit="s", lo=0.1, hi=30.0)
    flush_interval_s: float = opt(0.25, doc="the record's files are flushed at least this often: what a SIGKILL "
                                  "can lose (summary.json is rewritten every `summary_interval_s`)", unit="s",
                                  lo=0.05, hi=1.0)
    summary_interval_s: float = opt(0.5, doc="a provisional summary.json (`final: false`) is written this often",
                                    unit="s", lo=0.1, hi=1.0)
    fallback_directory: Path | None = opt(None, doc="where summary.json goes when the run directory cannot be "
                                          "written; absent: `iiwa-comanip-runs` in the system's temporary directory")


@dataclass(frozen=True, kw_only=True)
class Config:
    """The whole configuration; ``file`` is the main file it was loaded from."""

    robot: RobotSection = derived()
    can: CanSection = derived()
    loop: LoopSection = derived(LoopSection())
    platform: PlatformSection = derived()
    safety: SafetySection = derived(SafetySection())
    leds: LedsSection = derived(LedsSection())
    audio: AudioSection = derived(AudioSection())
    ui: UiSection = derived(UiSection())
    arm_link: ArmLinkSection = derived(ArmLinkSection())
    paths: PathsSection = derived(PathsSection())
    profiles: ProfilesSection = derived(ProfilesSection())
    pose: PoseSection = derived(PoseSection())
    recorder: RecorderSection = derived(RecorderSection())
    file: Path = derived(Path())

    @property
    def default_profile(self) -> Any:
        """The :class:`~iiwa_comanip.layers.force.ForceProfile` named by ``profiles.default``."""
        return self.profiles.profiles[self.profiles.default]

    @property
    def tools(self) -> dict[str, Any]:
        """Arm name -> :class:`~iiwa_comanip.layers.force.ToolParams` (mass 0 for an arm without a tool file)."""
        from iiwa_comanip.layers.force import ToolParams
        return {name: (arm.tool_params.params() if arm.tool_params else ToolParams(0.0, (0.0, 0.0, 0.0)))
                for name, arm in self.robot.arms.items()}


#: top-level tables -> section class; nested sub-tables are the fields typed with a section class.
SECTIONS: dict[str, type] = {
    "robot": RobotSection, "can": CanSection, "loop": LoopSection, "platform": PlatformSection,
    "safety": SafetySection, "leds": LedsSection, "audio": AudioSection, "ui": UiSection,
    "arm_link": ArmLinkSection, "paths": PathsSection, "profiles": ProfilesSection, "pose": PoseSection,
    "recorder": RecorderSection,
}
#: sub-tables: (section class, field name) -> section class
SUBSECTIONS: dict[tuple[type, str], type] = {
    (LoopSection, "realtime"): RealtimeSection,
    (LedsSection, "lines"): LedLinesSection,
    (ArmLinkSection, "fri"): FriSection,
}


# --------------------------------------------------------------------------------------------- validation
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _schema_fields(cls: type) -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(cls) if not f.metadata.get("derived")]


def _is_mapping(tp: Any) -> bool:
    return typing.get_origin(tp) in (collections.abc.Mapping, dict)


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return args[0], True
    return tp, False


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() and abs(v) < 1e15 else f"{v:g}"


def _range_text(meta: Mapping[str, Any]) -> str:
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and hi is not None:
        return f"{'(' if meta['lo_open'] else '['}{_num(lo)}, {_num(hi)}{')' if meta['hi_open'] else ']'}"
    if lo is not None:
        return f"{'>' if meta['lo_open'] else '>='} {_num(lo)}"
    if hi is not None:
        return f"{'<' if meta['hi_open'] else '<='} {_num(hi)}"
    return ""


def _constraint(meta: Mapping[str, Any]) -> str:
    rng = _range_text(meta)
    return f"in {rng}" if rng[:1] in ("[", "(") else rng


def _scalar_text(tp: Any, meta: Mapping[str, Any]) -> str:
    unit = f" [{meta['unit']}]" if meta.get("unit") else ""
    if meta.get("choices") is not None:
        return "one of " + ", ".join(repr(c) for c in meta["choices"]) + unit
    if typing.get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(c) for c in typing.get_args(tp))
    if tp is bool:
        return "true or false"
    if tp is Path:
        return "a path (string; relative to the config file's directory)"
    if tp is str:
        return "a string" if meta.get("allow_empty") else "a non-empty string"
    kind = "an integer" if tp is int else "a number"
    c = _constraint(meta)
    return f"{kind} {c}{unit}" if c else f"{kind}{unit}"


def allowed_text(tp: Any, meta: Mapping[str, Any]) -> str:
    """What a key accepts, in words (used by the errors and the documentation)."""
    tp, _ = _unwrap_optional(tp)
    if typing.get_origin(tp) is tuple:
        elem = typing.get_args(tp)[0]
        n = meta.get("length")
        count = f"{n} " if n else (f"at least {meta['min_length']} " if meta.get("min_length") else "")
        kind = {int: "integers", float: "numbers", str: "strings"}[elem]
        s = f"a list of {count}{kind}"
        if meta.get("choices") is not None:
            s += ", each one of " + ", ".join(repr(c) for c in meta["choices"])
        elif _constraint(meta):
            s += ", each " + _constraint(meta)
        if meta.get("unit"):
            s += f" [{meta['unit']}]"
        if meta.get("unique"):
            s += ", no duplicates"
        return s
    if _is_mapping(tp):
        return "a table of tables"
    return _scalar_text(tp, meta)


class _Ctx:
    def __init__(self, file: Path) -> None:
        self.file = file
        self.dir = file.parent

    def error(self, key: str, value: Any, allowed: str, detail: str = "") -> ConfigError:
        return ConfigError(str(self.file), key, value, allowed, detail)


def _check_scalar(tp: Any, value: Any, key: str, meta: Mapping[str, Any], ctx: _Ctx) -> Any:
    allowed = _scalar_text(tp, meta)
    if typing.get_origin(tp) is Literal:
        if value not in typing.get_args(tp) or not isinstance(value, str):
            raise ctx.error(key, value, allowed)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ctx.error(key, value, allowed)
        return value
    if tp is str or tp is Path:
        if isinstance(value, (_dt.date, _dt.time)) and tp is str:
            value = value.isoformat()
        if not isinstance(value, str):
            raise ctx.error(key, value, allowed)
        if not value and not meta.get("allow_empty"):
            raise ctx.error(key, value, allowed)
        if tp is Path:
            p = Path(value).expanduser()
            return p if p.is_absolute() else (ctx.dir / p)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ctx.error(key, value, allowed)
        v: float = value
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ctx.error(key, value, allowed)
        v = float(value)
    else:  # pragma: no cover - schema bug
        raise TypeError(f"unsupported schema type {tp!r} for {key}")
    if meta.get("choices") is not None:
        if v not in meta["choices"]:
            raise ctx.error(key, value, allowed)
        return v
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (v < lo or (meta["lo_open"] and v == lo)):
        raise ctx.error(key, value, allowed)
    if hi is not None and (v > hi or (meta["hi_open"] and v == hi)):
        raise ctx.error(key, value, allowed)
    return v


def _check_value(tp: Any, value: Any, key: str, meta: Mapping[str, Any], ctx: _Ctx) -> Any:
    tp, _ = _unwrap_optional(tp)
    if typing.get_origin(tp) is tuple:
        allowed = allowed_text(tp, meta)
        if not isinstance(value, list):
            raise ctx.error(key, value, allowed)
        n = meta.get("length")
        if (n is not None and len(value) != n) or len(value) < (meta.get("min_length") or 0):
            raise ctx.error(key, value, allowed, f"got {len(value)} elements")
        elem = typing.get_args(tp)[0]
        out = tuple(_check_scalar(elem, v, f"{key}[{i}]", meta, ctx) for i, v in enumerate(value))
        if meta.get("unique") and len(set(out)) != len(out):
            dup = next(v for v in out if out.count(v) > 1)
            raise ctx.error(key, value, allowed, f"{dup!r} appears more than once")
        return out
    return _check_scalar(tp, value, key, meta, ctx)


def _unknown(ctx: _Ctx, key: str, value: Any, known: list[str]) -> ConfigError:
    leaf = key.rsplit(".", 1)[-1]
    close = difflib.get_close_matches(leaf, known, n=1) or [k for k in known if k.startswith(leaf)][:1]
    return ctx.error(key, value, "unknown key; allowed: " + ", ".join(known),
                     f"did you mean {close[0]!r}?" if close else "")


def _parse_table(cls: type, table: Any, prefix: str, ctx: _Ctx) -> Any:
    if not isinstance(table, dict):
        raise ctx.error(prefix, table, "a table")
    hints = _hints(cls)
    subs = {name: sub for (owner, name), sub in SUBSECTIONS.items() if owner is cls}
    known = [f.name for f in _schema_fields(cls)] + list(subs)
    for key, value in table.items():
        if key not in known:
            raise _unknown(ctx, f"{prefix}.{key}" if prefix else key, value, known)
    kwargs: dict[str, Any] = {}
    for f in _schema_fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        tp = hints[f.name]
        meta = f.metadata
        if _is_mapping(tp):   # named sub-tables (robot.arms)
            raw = table.get(f.name)
            if raw is None:
                raise ctx.error(key, None, f"missing (required): {meta['doc']}")
            if not isinstance(raw, dict) or not raw:
                raise ctx.error(key, raw, "at least one table " + meta["doc"])
            elem = typing.get_args(tp)[1]
            items = {}
            for name, sub in raw.items():
                if not _NAME_RE.match(name):
                    raise ctx.error(f"{key}.{name}", sub, "a name of lower-case letters, digits and _")
                items[name] = _parse_table(elem, sub, f"{key}.{name}", ctx)
            kwargs[f.name] = types.MappingProxyType(items)
        elif f.name in table:
            kwargs[f.name] = _check_value(tp, table[f.name], key, meta, ctx)
        elif meta.get("required"):
            raise ctx.error(key, None, f"missing (required): {allowed_text(tp, meta)}")
        else:
            default = f.default
            if isinstance(default, Path) and not default.is_absolute():
                default = ctx.dir / default
            kwargs[f.name] = default
        if tp is not None and (f.name in kwargs) and meta.get("exists") and kwargs[f.name] is not None:
            p: Path = kwargs[f.name]
            ok = p.is_file() if meta["exists"] == "file" else p.is_dir()
            if not ok:
                what = "an existing file" if meta["exists"] == "file" else "an existing directory"
                raise ctx.error(key, table.get(f.name, str(p)), what, f"resolved to {p}")
    for name, sub in subs.items():
        kwargs[name] = _parse_table(sub, table.get(name, {}), f"{prefix}.{name}" if prefix else name, ctx)
    return cls(**kwargs)


def _read_toml(path: Path, key: str = "(file)", owner: Path | None = None) -> dict[str, Any]:
    """Read a TOML file; problems are ConfigError naming ``owner`` (the file that referenced it) and ``key``."""
    report = owner or path
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(str(report), key, str(path), "an existing, readable TOML file",
                          "file not found") from None
    except OSError as exc:
        raise ConfigError(str(report), key, str(path), "an existing, readable TOML file",
                          exc.strerror or str(exc)) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), "(syntax)", str(path.name), "valid TOML", str(exc)) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(str(path), "(encoding)", str(path.name), "UTF-8 text (TOML files are UTF-8)",
                          not_utf8_detail(exc)) from None


def load_tool_file(path: str | os.PathLike[str]) -> ToolFile:
    """Read and validate a tool file (keys: see :class:`ToolFile`). Errors name the tool file."""
    p = Path(path)
    data = _read_toml(p)
    return _parse_table(ToolFile, data, "", _Ctx(p))


def _load_profiles(section: ProfilesSection, ctx: _Ctx) -> ProfilesSection:
    pfile = section.file
    data = _read_toml(pfile, "profiles.file", ctx.file)
    pctx = _Ctx(pfile)
    for key in data:
        if key != "profile":
            raise _unknown(pctx, key, data[key], ["profile"])
    tables = data.get("profile")
    if not isinstance(tables, dict) or not tables:
        raise pctx.error("profile", tables, "at least one [profile.<name>] table")
    from iiwa_comanip.layers.force import ForceProfile
    profiles: dict[str, Any] = {}
    for name, values in tables.items():
        if not isinstance(values, dict):
            raise pctx.error(f"profile.{name}", values, "a table")
        try:
            profiles[name] = ForceProfile.from_mapping(name, values)
        except FieldError as exc:
            raise pctx.error(f"profile.{name}.{exc.key}", exc.value, exc.allowed) from None
        except (ValueError, TypeError) as exc:
            raise pctx.error(f"profile.{name}", values, "a valid force profile", str(exc)) from None
    if section.default not in profiles:
        raise ctx.error("profiles.default", section.default,
                        f"a profile in {pfile.name}: " + ", ".join(sorted(profiles)))
    return dataclasses.replace(section, profiles=types.MappingProxyType(profiles))


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _check_input_security(cfg: Config, ctx: _Ctx) -> None:
    """Sender lists parse as addresses or networks; key files hold a usable key (hw/udp.py)."""
    from iiwa_comanip.errors import KeyFileError
    from iiwa_comanip.hw.udp import SenderFilter, load_key_file

    for key, senders in (("arm_link.allowed_senders", cfg.arm_link.allowed_senders),
                         ("pose.stream_allowed_senders", cfg.pose.stream_allowed_senders)):
        for i, text in enumerate(senders):
            try:
                SenderFilter([text])
            except ValueError:
                raise ctx.error(f"{key}[{i}]", text, "an IP address or network (\"10.0.0.7\", \"10.0.0.0/24\")") \
                    from None
    for key, path in (("arm_link.hmac_key_file", cfg.arm_link.hmac_key_file),
                      ("pose.stream_hmac_key_file", cfg.pose.stream_hmac_key_file)):
        if path is not None:
            try:
                load_key_file(path)
            except KeyFileError as exc:
                raise ctx.error(key, str(path), "a key file: hex digits of >= 16 bytes, chmod 600",
                                exc.reason) from None


def _cross_checks(cfg: Config, ctx: _Ctx) -> None:
    _check_input_security(cfg, ctx)
    seen: dict[str, str] = {}
    for name, arm in cfg.robot.arms.items():
        for j in arm.joints:
            if j in seen:
                raise ctx.error(f"robot.arms.{name}.joints", list(arm.joints),
                                "joint names not used by another arm", f"{j!r} is also in arm {seen[j]!r}")
            seen[j] = name
    can = cfg.can
    if can.consumer_timeout_ms <= can.heartbeat_period_ms:
        raise ctx.error("can.consumer_timeout_ms", can.consumer_timeout_ms,
                        f"more than can.heartbeat_period_ms = {can.heartbeat_period_ms} [ms]")
    period_ms = 1000.0 / cfg.loop.rate_hz
    if can.rpdo_timeout_ms <= 2 * period_ms:
        raise ctx.error("can.rpdo_timeout_ms", can.rpdo_timeout_ms,
                        f"more than 2 loop periods = {2 * period_ms:g} [ms] at loop.rate_hz = {cfg.loop.rate_hz:g}")
    if cfg.loop.busy_wait_us * 1e-6 >= 1.0 / cfg.loop.rate_hz:
        raise ctx.error("loop.busy_wait_us", cfg.loop.busy_wait_us,
                        f"less than one loop period = {1e6 / cfg.loop.rate_hz:g} [us]")
    if cfg.leds.backend == "gpiod":
        lines = cfg.leds.lines
        offs = [lines.front, lines.rear, lines.left, lines.right]
        if len(set(offs)) != 4:
            raise ctx.error("leds.lines", dataclasses.asdict(lines), "four different line offsets")
    if cfg.audio.backend == "speaker" and not cfg.audio.cue_dir.is_dir():
        raise ctx.error("audio.cue_dir", str(cfg.audio.cue_dir), "an existing directory with backend = speaker")
    _check_fri(cfg, ctx)
    ui = cfg.ui
    if ui.enabled:
        if not ui.token:
            raise ctx.error("ui.token", ui.token, f"a token of at least 8 characters (or set ${UI_TOKEN_ENV})")
        if len(ui.token) < 8:
            raise ctx.error("ui.token", "<from environment>" if ui.token_from_env else ui.token,
                            "a token of at least 8 characters")
        if ui.token == UI_TOKEN_PLACEHOLDER and not _is_loopback(ui.bind_host):
            raise ctx.error("ui.token", ui.token, f"a real token when ui.bind_host = {ui.bind_host!r} is not "
                            f"loopback (set it here or in ${UI_TOKEN_ENV})")


def _check_fri(cfg: Config, ctx: _Ctx) -> None:
    """``[arm_link.fri]``: IPv4 robot addresses, two different ports (checked whatever the protocol, so a
    file is valid before it is switched to FRI); with protocol = "fri" the arms must be left and right."""
    f = cfg.arm_link.fri
    for key in ("bind_host", "left_robot_host", "right_robot_host"):
        value = getattr(f, key)
        try:
            ipaddress.IPv4Address(value)
        except ValueError:
            raise ctx.error(f"arm_link.fri.{key}", value, "an IPv4 address (e.g. 172.31.1.147)") from None
    if f.left_port == f.right_port and f.left_robot_host == f.right_robot_host:
        raise ctx.error("arm_link.fri.right_port", f.right_port, f"a port other than arm_link.fri.left_port = "
                        f"{f.left_port}, or two different robot hosts (one port serves both arms only when "
                        "the sender's address tells them apart)")
    if cfg.arm_link.protocol == "fri" and set(cfg.robot.arms) != {"left", "right"}:
        raise ctx.error("arm_link.protocol", "fri", "arms named left and right ([robot.arms.left], "
                        "[robot.arms.right]) with FRI", f"configured: {', '.join(cfg.robot.arms)}")


def default_config_path() -> Path:
    """The shipped ``config/robot.toml``."""
    return resources.config_dir() / "robot.toml"


def load_config(path: str | os.PathLike[str] | None = None, *, env: Mapping[str, str] | None = None,
                load_paths: bool = True) -> Config:
    """Load and validate the configuration (default: the shipped ``config/robot.toml``).

    Reads the profiles file and the tool files it names and, with ``load_paths``, every path file in
    ``paths.directory``. ``env`` (default ``os.environ``) may override ``ui.token``. Raises
    :class:`ConfigError` (or :class:`~iiwa_comanip.errors.PathError` from a path file).
    """
    file = Path(path) if path is not None else default_config_path()
    env = os.environ if env is None else env
    ctx = _Ctx(file)
    data = _read_toml(file)
    for key, value in data.items():
        if key not in SECTIONS:
            raise _unknown(ctx, key, value, list(SECTIONS))
    sections: dict[str, Any] = {}
    for name, cls in SECTIONS.items():
        sections[name] = _parse_table(cls, data.get(name, {}), name, ctx)

    arms = {}
    for name, arm in sections["robot"].arms.items():
        tool = None
        if arm.tool is not None:
            tool = load_tool_file(arm.tool)
            if tool.arm != name:
                raise ConfigError(str(arm.tool), "arm", tool.arm, f"{name!r} (the file is named by "
                                  f"robot.arms.{name}.tool in {file})")
        if arm.arm_params is not None:
            from iiwa_comanip.arm_params import load_arm_params
            ap = load_arm_params(arm.arm_params)
            if ap.arm != name or tuple(ap.joints) != tuple(arm.joints):
                raise ConfigError(str(arm.arm_params), "arm/joints", f"{ap.arm} {list(ap.joints)}",
                                  f"arm {name!r} with joints {list(arm.joints)} (the file is named by "
                                  f"robot.arms.{name}.arm_params in {file})")
        arms[name] = dataclasses.replace(arm, tool_params=tool)
    robot = sections["robot"]
    sections["robot"] = dataclasses.replace(robot, arms=types.MappingProxyType(arms),
                                            urdf=robot.urdf if robot.urdf is not None else resources.urdf_path())
    sections["profiles"] = _load_profiles(sections["profiles"], ctx)
    if env.get(UI_TOKEN_ENV):
        sections["ui"] = dataclasses.replace(sections["ui"], token=env[UI_TOKEN_ENV], token_from_env=True)
    if load_paths:
        from iiwa_comanip.pathfile import load_paths as _load_paths
        sections["paths"] = dataclasses.replace(
            sections["paths"], paths=types.MappingProxyType(_load_paths(sections["paths"].directory,
                                                                        max_poses=sections["paths"].max_poses)))
    cfg = Config(**sections, file=file)
    _cross_checks(cfg, ctx)
    return cfg


# --------------------------------------------------------------------------------------------- documentation
def _default_text(f: dataclasses.Field, tp: Any) -> str:
    meta = f.metadata
    if meta.get("default_doc"):
        return meta["default_doc"]
    if meta.get("required"):
        return "**required**"
    d = f.default
    if d is None:
        return "absent"
    if isinstance(d, bool):
        return "`true`" if d else "`false`"
    if isinstance(d, Path):
        return f'`"{d}"`'
    if isinstance(d, str):
        return f'`"{d}"`'
    if isinstance(d, tuple):
        return "`[" + ", ".join(f'"{v}"' if isinstance(v, str) else f"{v:g}" for v in d) + "]`"
    if isinstance(d, float):
        return f"`{d:g}`"
    return f"`{d}`"


def _rows(cls: type, prefix: str) -> list[str]:
    hints = _hints(cls)
    out = []
    for f in _schema_fields(cls):
        tp = hints[f.name]
        if _is_mapping(tp):
            continue
        cells = (f"`{prefix}{f.name}`", allowed_text(tp, f.metadata), _default_text(f, tp), f.metadata["doc"])
        out.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return out


def schema_markdown() -> str:
    """The key reference of ``docs/configuration.md``, generated from the schema."""
    lines: list[str] = []

    def table(title: str, cls: type, prefix: str) -> None:
        doc = (cls.__doc__ or "").strip().splitlines()[0].replace("``", "`")
        lines.extend([f"### {title}", "", doc, "", "| key | allowed | default | meaning |", "|---|---|---|---|"])
        lines.extend(_rows(cls, prefix))
        lines.append("")

    for name, cls in SECTIONS.items():
        table(f"`[{name}]`", cls, f"{name}.")
        if cls is RobotSection:
            table("`[robot.arms.<name>]`", ArmSection, "robot.arms.<name>.")
        for (owner, sub_name), sub in SUBSECTIONS.items():
            if owner is cls:
                table(f"`[{name}.{sub_name}]`", sub, f"{name}.{sub_name}.")
    table("Tool files (`config/tools/*.toml`)", ToolFile, "")
    return "\n".join(lines).rstrip() + "\n"


if __name__ == "__main__":  # pragma: no cover - `python -m iiwa_comanip.runtime.config` prints the reference
    print(schema_markdown(), end="")

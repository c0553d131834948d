"""User interface management layer (paper sec. 3.4, eq. 28, and the LEDs of sec. 4).

Two cues (sec. 3.4):

- *Direction to the next path pose* (eq. 28): ``D_{i+1} = map_H_base⁻¹ · map_T_path_{i+1}``, the
  next path pose's position in the platform's base frame. For the planar pose ``(x, y, yaw)``::

      [dx, dy] = R(−yaw) · ([x_{i+1}, y_{i+1}] − [x, y])

  (``dz`` is 0 on the floor and dropped). The projector draws the arrow at ``atan2(dy, dx)``.
  *Which* pose is "next" (:class:`LookAhead`, docs/architecture.md "The arrow"): on a taught path
  with a pose every few centimetres the literal next pose is under the part and the arrow jitters,
  so the next pose is read as a look-ahead target: the first vertex of the path at least
  ``lookahead_m`` ahead of the progress, but never past the next sharp bend (the first vertex where
  the path's heading has turned by ``sharp_bend_rad`` or more since the progress). The vertices are
  those of the path without its collinear poses, so inserting collinear poses changes nothing.
- *Movement direction*, from the twist ``V_p``: the LEDs at the front/rear blink while the platform
  moves forward/backward, the side ones while it moves left/right (sec. 4). Speeds within
  ``dead_band_m_s`` of zero light nothing; a pure rotation lights nothing (the paper has no cue for it).

Audio cues mark the start and the arrival (sec. 3.4); :class:`FeedbackEvent` names them (plus fault,
cancel and "turn the part") and :class:`EventEdges` turns persistent conditions into one event per
transition.

- *Turn the part* (ours, with the optional heading band of ``layers/heading.py``): at a bend the band
  holds the linear speed back until the operator turns the part; :class:`TurnCue` turns the band's
  ``turn_needed`` into a steady ``"left"`` / ``"right"`` / ``None`` for the projector, the tablet and
  the audio cue (on-delay and off-delay: it never flickers at the cycle rate).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum


# --------------------------------------------------------------------------- eq. 28
@dataclass(frozen=True, slots=True)
class Direction:
    """The next path pose in the base frame: ``dx`` forward, ``dy`` left [m], bearing [rad], distance [m]."""

    dx: float
    dy: float
    angle_rad: float
    distance_m: float


def direction_to_next(map_pose: Sequence[float], map_next_xy: Sequence[float]) -> Direction:
    """Eq. 28: ``map_H_base⁻¹ · map_T_path_{i+1}`` for ``map_pose = (x, y, yaw)`` and ``map_next_xy = (x, y)``.

    The bearing is ``atan2(dy, dx)`` in ``(−π, π]``, 0 straight ahead, positive to the left; it is 0
    when the platform is on the pose (distance 0).
    """
    x, y, yaw = map_pose
    ex = map_next_xy[0] - x
    ey = map_next_xy[1] - y
    c, s = math.cos(yaw), math.sin(yaw)
    dx = c * ex + s * ey
    dy = -s * ex + c * ey
    return Direction(dx, dy, math.atan2(dy, dx), math.hypot(dx, dy))


class LookAhead:
    """The target of eq. 28's arrow: the index of the vertex to point at, from the progress.

    ``vertex_arc_m``: arc length of each vertex of the polyline (``M >= 2``, increasing) [m];
    ``segment_heading_rad``: heading of each of its ``M - 1`` segments, unwrapped (the difference of
    two is the turn between them) [rad] (``layers.path.Simplified.arc_m`` and ``.heading_rad``).
    :meth:`update` with the progress ``s`` [m] (monotone during a run) returns the first vertex
    ``j`` after the segment ``k`` holding ``s`` such that

    - ``arc[j] - s >= lookahead_m`` (far enough ahead), or
    - ``|heading[j] - heading[k]| >= sharp_bend_rad`` (the path leaves vertex ``j`` turned sharply
      from the direction at ``s``: the arrow never points past the next sharp bend), or
    - ``j`` is the last vertex.

    The answer is kept while the segment and the target stay valid, so the cost per cycle is O(1)
    except when the target moves on (then the vertices up to the new one are visited).
    """

    __slots__ = ("lookahead_m", "sharp_bend_rad", "_arc", "_heading", "_k", "_j", "_stop")

    def __init__(self, vertex_arc_m: Sequence[float], segment_heading_rad: Sequence[float], lookahead_m: float,
                 sharp_bend_rad: float) -> None:
        if len(vertex_arc_m) < 2 or len(segment_heading_rad) != len(vertex_arc_m) - 1:
            raise ValueError(f"LookAhead: {len(vertex_arc_m)} vertices need {len(vertex_arc_m) - 1} headings, "
                             f"got {len(segment_heading_rad)}")
        if not (math.isfinite(lookahead_m) and lookahead_m >= 0.0):
            raise ValueError(f"LookAhead lookahead_m = {lookahead_m!r}: a finite number >= 0 [m]")
        if not (sharp_bend_rad > 0.0):
            raise ValueError(f"LookAhead sharp_bend_rad = {sharp_bend_rad!r}: a number > 0 [rad]")
        self.lookahead_m = float(lookahead_m)
        self.sharp_bend_rad = float(sharp_bend_rad)
        self._arc = vertex_arc_m
        self._heading = segment_heading_rad
        self._k = -1          # segment of the last update
        self._j = 1           # its target
        self._stop = False    # the target is a sharp bend (valid until the segment changes)

    def update(self, s_m: float) -> int:
        """The target vertex for the progress ``s_m`` [m] (class docstring)."""
        arc, heading = self._arc, self._heading
        last = len(arc) - 1
        k = bisect_right(arc, s_m) - 1
        k = 0 if k < 0 else (last - 1 if k > last - 1 else k)
        j = self._j
        if k == self._k and (j == last or self._stop or arc[j] - s_m >= self.lookahead_m):
            return j
        h0 = heading[k]
        j = k + 1
        stop = False
        while j < last and arc[j] - s_m < self.lookahead_m:
            if abs(heading[j] - h0) >= self.sharp_bend_rad:
                stop = True
                break
            j += 1
        self._k, self._j, self._stop = k, j, stop
        return j


# --------------------------------------------------------------------------- LEDs
@dataclass(frozen=True, slots=True)
class LedState:
    """Which LED groups are lit this cycle."""

    front: bool = False
    rear: bool = False
    left: bool = False
    right: bool = False


_LED_STATES = {(f, b, left, r): LedState(f, b, left, r)
               for f in (False, True) for b in (False, True) for left in (False, True) for r in (False, True)}
LEDS_OFF = _LED_STATES[(False, False, False, False)]


class LedPattern:
    """Movement-direction LEDs (sec. 4): blink the side(s) the platform moves toward.

    ``V_p = (vx, vy, wz)`` in the base frame; a group is *active* while its speed component exceeds
    ``dead_band_m_s`` in its direction (front: ``vx > db``, rear: ``vx < −db``, left: ``vy > db``,
    right: ``vy < −db``; diagonal motion activates two groups). Active groups blink together with
    period ``blink_period_s``, lit for the first half of each period counted from the moment the
    platform started moving (so a light comes on at once). The caller's clock ``t_s`` drives it: no
    threads, no time calls. A clock that goes backwards restarts the phase.
    """

    def __init__(self, dead_band_m_s: float, blink_period_s: float) -> None:
        if not (math.isfinite(dead_band_m_s) and dead_band_m_s >= 0.0):
            raise ValueError(f"LedPattern dead_band_m_s = {dead_band_m_s!r}: a finite number >= 0 [m/s]")
        if not (math.isfinite(blink_period_s) and blink_period_s > 0.0):
            raise ValueError(f"LedPattern blink_period_s = {blink_period_s!r}: a finite number > 0 [s]")
        self.dead_band_m_s = float(dead_band_m_s)
        self.blink_period_s = float(blink_period_s)
        self._t0: float | None = None     # start of the blink phase; None while nothing is active

    def reset(self) -> None:
        self._t0 = None

    def update(self, V_p: Sequence[float], t_s: float) -> LedState:
        vx, vy = V_p[0], V_p[1]
        db = self.dead_band_m_s
        front, rear, left, right = vx > db, vx < -db, vy > db, vy < -db   # NaN compares False: all off
        if not (front or rear or left or right):
            self._t0 = None
            return LEDS_OFF
        if self._t0 is None or t_s < self._t0:
            self._t0 = t_s
        if (t_s - self._t0) % self.blink_period_s >= 0.5 * self.blink_period_s:
            return LEDS_OFF
        return _LED_STATES[(front, rear, left, right)]


# --------------------------------------------------------------------------- turn the part
#: the words of :class:`TurnCue`'s output for the band's direction (+1 counter-clockwise, -1 clockwise)
TURN_WORDS: dict[int, str] = {1: "left", -1: "right"}


class TurnCue:
    """The "turn the part" cue: which way the operator must turn the part for the platform to go on.

    Inputs each cycle (:meth:`update`): the heading band's ``turn_needed`` (``direction`` +1: turn
    counter-clockwise, -1: clockwise, 0: the band holds nothing back; ``held`` in ``[0, 1]``, the
    fraction of the linear speed it cut), whether the operator is *pushing* (the requested linear speed,
    the force layer's filtered twist ``|V_f|``, above the LEDs' dead band: the caller decides) and the
    caller's clock ``t_s`` [s]. The rule:

    - a cycle *asks* for direction ``w`` when ``pushing and direction != 0 and held >= min_held``;
    - the cue comes **on** (``value`` becomes ``"left"`` / ``"right"``) once the cycles have asked for
      the same direction without a break for at least ``on_delay_s`` (0: at once); :attr:`came_on` is
      true for that one update (and for a change of direction, which needs the same on-delay);
    - it goes **off** (``None``) once no cycle has asked for its direction for ``off_delay_s``
      (so a band that lets the part creep on for a few cycles, or a push that wavers, does not make the
      cue flicker). Letting go of the part is "not asking": the cue goes off after ``off_delay_s``.

    Explicit state, no threads, no time calls. A clock that goes backwards restarts both delays from
    that time (the cue keeps its value). NaN ``held`` never asks.
    """

    __slots__ = ("min_held", "on_delay_s", "off_delay_s", "value", "came_on", "_want", "_want_t", "_asked_t")

    def __init__(self, min_held: float = 0.5, on_delay_s: float = 0.3, off_delay_s: float = 0.8) -> None:
        if not (math.isfinite(min_held) and 0.0 < min_held <= 1.0):
            raise ValueError(f"TurnCue min_held = {min_held!r}: a fraction in (0, 1]")
        for name, v in (("on_delay_s", on_delay_s), ("off_delay_s", off_delay_s)):
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"TurnCue {name} = {v!r}: a finite number >= 0 [s]")
        self.min_held = float(min_held)
        self.on_delay_s = float(on_delay_s)
        self.off_delay_s = float(off_delay_s)
        #: the cue: None, "left" or "right"
        self.value: str | None = None
        #: the last update switched the cue on (or to the other direction): play the cue once
        self.came_on = False
        self._want: str | None = None      # the direction asked for without a break since _want_t
        self._want_t = 0.0
        self._asked_t = 0.0                # last time a cycle asked for the cue's own direction

    def reset(self) -> None:
        self.value = None
        self.came_on = False
        self._want = None

    def update(self, direction: int, held: float, pushing: bool, t_s: float) -> str | None:
        """The cue after this cycle (class docstring)."""
        self.came_on = False
        ask = TURN_WORDS.get(direction) if (pushing and held >= self.min_held) else None
        if t_s < self._want_t or t_s < self._asked_t:        # the clock went back: restart the delays
            self._want_t = self._asked_t = t_s
        if ask is not None and ask == self.value:
            self._asked_t = t_s
            self._want = None
        elif ask is not None:
            if self._want != ask:
                self._want, self._want_t = ask, t_s
            if t_s - self._want_t >= self.on_delay_s:
                self.value, self.came_on, self._asked_t, self._want = ask, True, t_s, None
        else:
            self._want = None
        if self.value is not None and ask != self.value and t_s - self._asked_t >= self.off_delay_s:
            self.value = None
        return self.value


# --------------------------------------------------------------------------- events
class FeedbackEvent(str, Enum):  # noqa: UP042 - str() stays "FeedbackEvent.X" in logs (StrEnum: "X")
    """Cues for audio and UI (sec. 3.4: start and destination reached; fault, cancel and "turn the part"
    (:class:`TurnCue` came on) are ours)."""

    START = "start"
    DESTINATION_REACHED = "destination_reached"
    FAULT = "fault"
    CANCELLED = "cancelled"
    TURN_THE_PART = "turn_the_part"


_NO_EVENTS: tuple[FeedbackEvent, ...] = ()


class EventEdges:
    """Rising-edge detector: ``update(*active)`` returns each event once, when its condition becomes true.

    ``active`` are the events whose condition holds now (e.g. ``START`` while co-manipulating,
    ``FAULT`` while a fault is latched). An event is emitted again only after its condition was false
    for at least one update. Events come out in the enum's order.
    """

    def __init__(self) -> None:
        self._prev: frozenset[FeedbackEvent] = frozenset()

    def reset(self) -> None:
        self._prev = frozenset()

    def update(self, *active: FeedbackEvent) -> tuple[FeedbackEvent, ...]:
        now = frozenset(active)
        if now == self._prev:
            return _NO_EVENTS
        new = now - self._prev
        self._prev = now
        if not new:
            return _NO_EVENTS
        return tuple(e for e in FeedbackEvent if e in new)

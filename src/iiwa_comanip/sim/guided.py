"""The cue-following simulated operator (``--operator guided``, issue #15 item 1).

A person beside the part who has never seen the path: like the paper's subjects (sec. 5, "no previous
knowledge about the defined path"), they are guided only by what the robot shows and what they feel.

What the person knows
---------------------
* **The projected arrow** (eq. 28, as the projector page draws it): :class:`Cues` built from the
  controller's ``CycleOutputs`` -- the arrow's bearing in the robot frame (``CycleOutputs.arrow``, drawn
  only while COMANIPULATING) and its distance as printed under it (0.1 m resolution). The page refreshes
  at the UI stream's 20 Hz; the person reads it with a **perception noise** on the angle (Ornstein-
  Uhlenbeck, std ``arrow_noise_deg``, correlation ``arrow_noise_time_s``). With ``arrow=False`` the
  projector is off (the A/B "arrow cue off").
* **The LEDs** (sec. 4): whether the robot is following (a group lit within the last blink period).
* **The start, arrival and fault cues**: the person pushes once they see the robot co-manipulating
  (start sound), lets go when it shows ARRIVED (destination sound), a fault or a cancel.
* **The destination, once in sight**: within ``sight_m`` of the last pose the person sees the station
  (its position; nothing of the path): they plan to stop there (and, without the arrow, head for it);
  with ``destination_profile`` set they then select that profile on the tablet (transit -> positioning).
* **What the part does**: its true velocity and turn rate as felt through the hands -- including the
  lane's walls, felt as a push the part does not answer.

All of it is perceived ``reaction_delay_s`` late (0.2-0.4 s; a history buffer). The person does **not**
know the path polyline, d, the progress, or the controller's gain or thresholds.

What the person does (every call, map frame)
--------------------------------------------
1. **Direction** ``u``: toward the arrow, ``u = R(ψ + θ̃)·x̂`` (ψ the part's heading, θ̃ the noisy bearing)
   -- while the printed distance is under ``0.3 m`` the target is under the part and the last direction
   is kept; once the destination is in sight the person heads for it more and more, ``u ∝ (1 − w)·u_arrow
   + w·u_dest``, ``w = clamp((sight − dist) / (sight / 2), 0, 1)`` (the lane's walls keep them in; this
   is where a wide lane allows a shortcut); without the arrow, toward the destination once in sight,
   else along the way the part gives
   (``u`` follows the felt direction of motion with time constant ``follow_time_s``; at the start the
   robot's forward axis).
2. **Speed** wanted: the preferred speed ``v_pref``, slowed (a) for a turn ahead -- the arrow has become
   short, ``v <= sqrt(v_turn² + 2 a (D − 0.3))`` for a printed distance ``D``, (b) while turning,
   ``v <= v_pref·max(0.3, cos α)``, α between ``u`` and the part's motion, (c) to stop at the
   destination in sight, ``v <= sqrt(2 a (dist − 0.05))``, never below ``creep_speed_m_s`` until the
   arrival cue; reached with the comfortable acceleration ``a`` (rate-limited plan ``v_plan``).
   ``v_d = v_plan·u`` without its components into the walls felt (3).
3. **Walls by feel**: with the force ``F`` and motion ``v`` of one reaction delay ago, a wall of normal
   ``n`` is felt when the push across the motion, ``|F − (F·v̂)v̂| >= wall_force_n``, has kept an angle of
   more than 25° to the motion without the motion turning toward it (the angle not falling by more than
   3°) for ``feel_time_s`` (or, standing, ``|F| >= wall_force_n`` without motion: ``n = F̂``). The person
   stops pushing along ``n`` (``v_d`` loses its component along ``n``, the learnt push along ``n`` eases
   off with a 0.3 s time constant) for ``wall_memory_s``. Walls ahead with nowhere to go (the wanted
   speed mostly removed, standing for ``1.2·feel_time_s``) make the person **probe sideways**: along the
   wall, first toward the arrow's side (else the subject's preferred side), for ``probe_s``; the side
   is swapped if the part then leads back the way they came (more than 135° from their recent way).
4. **Force, by feel**: ``F = k̂·v_d + Kp·(v_d − v) + I``, ``İ = Ki·(v_d − v)``: pushing harder while the part
   moves slower than wanted; ``k̂`` (N per m/s) starts at a personal prior and is learnt from steady
   motion (time constant ``learn_time_s``); ``|F| <= max_force_n`` (a human limit), the integral clamped
   with it (anti-windup).
   The hands deliver the force through a first-order lag ``force_lag_s`` (muscles do not step).
5. **Twist**: the part is turned toward the walking direction (:class:`~iiwa_comanip.sim.turning.PartTurner`)
   and the lever moment of ``F`` about the part's centre is cancelled for an off-centre grip.
6. **Giving up**: a person whose part has not moved 0.1 m for ``give_up_s`` cancels on the tablet
   (:meth:`take_requests`) and lets go; so does one whose arrow has not come 0.1 m closer to its target
   for ``give_up_s`` (a new target shows as a jump of the printed distance by more than 0.5 m), and one
   who, without an arrow to trust, finds themselves back within 0.3 m of where they were more than
   15 s ago (going in circles: breadcrumbs every 0.5 m).

Deterministic for a subject (its seed) and a sequence of calls and cues.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from iiwa_comanip.errors import ConfigError
from iiwa_comanip.sim.turning import PartTurner, TurnHabit

if TYPE_CHECKING:
    from iiwa_comanip.runtime.controller import CycleOutputs

__all__ = ["Cues", "GuidedSubject", "draw_guided_subjects", "GuidedOperator", "Request", "NEAR_M",
           "UI_PERIOD_S"]

Pose = tuple[float, float, float]
Wrench = tuple[float, float, float]

#: the projector's "near" distance: the arrow turns white, the target is under the part [m]
NEAR_M = 0.3
#: the UI status stream's period (20 Hz) [s]
UI_PERIOD_S = 0.05
_LED_HOLD_S = 0.5          # a blinking LED group counts as lit for one blink period [s]


@dataclass(frozen=True, slots=True)
class Cues:
    """What the robot shows the person in one cycle.

    ``state``: the controller's state (``ControllerState`` value); ``arrow_angle_rad`` the projector's
    arrow in the robot frame (0 ahead, positive to the left) and ``arrow_distance_m`` its printed
    distance (0.1 m steps), both None when the projector draws no arrow; ``leds`` (front, rear, left,
    right) lit.
    """

    state: str
    arrow_angle_rad: float | None = None
    arrow_distance_m: float | None = None
    leds: tuple[bool, bool, bool, bool] = (False, False, False, False)

    @classmethod
    def from_outputs(cls, out: CycleOutputs | None, *, arrow: bool = True) -> Cues | None:
        """The cues of a controller cycle (None before the first); ``arrow=False``: the projector is off."""
        if out is None:
            return None
        state = out.state.value
        a = out.arrow if arrow and state == "COMANIPULATING" else None
        leds = (out.leds.front, out.leds.rear, out.leds.left, out.leds.right)
        if a is None:
            return cls(state, None, None, leds)
        return cls(state, float(a.angle_rad), round(float(a.distance_m), 1), leds)


@dataclass(frozen=True)
class Request:
    """A tablet action of the person: ``kind`` ``"cancel"`` or ``"profile"`` with its ``value``."""

    kind: str
    value: str


@dataclass(frozen=True)
class GuidedSubject:
    """One cue-following person (SI units; ranges those :func:`draw_guided_subjects` uses).

    ``reaction_delay_s`` 0.2-0.4; ``arrow_noise_deg`` 2-6 (std), ``arrow_noise_time_s`` 0.3-1;
    ``preferred_speed_m_s`` 0.5-0.9; ``comfortable_accel_m_s2`` 0.25-0.5; ``turn_speed_m_s`` 0.2-0.35 (speed
    for a turn ahead); ``creep_speed_m_s`` 0.08-0.15; ``sight_m`` 2-4 (destination seen within);
    ``kp_n_per_m_s`` 30-60, ``ki_n_per_m`` 30-80 (push by feel); ``effort_prior_n_per_m_s`` 40-120 (first
    guess of the push per speed), ``learn_time_s`` 2-5; ``max_force_n`` 70-120 (human limit);
    ``wall_force_n`` 20-35, ``feel_time_s`` 0.25-0.5, ``wall_memory_s`` 1.5-3; ``probe_s`` 1-2;
    ``follow_time_s`` 0.5-1.5; ``give_up_s`` 15-25; ``force_lag_s`` 0.08-0.15; ``side`` +1 (left) / −1
    (right) preferred probe side; ``turn`` the twist habit (max couple 10-22 N·m).
    """

    name: str = "G0"
    seed: int = 0
    reaction_delay_s: float = 0.3
    arrow_noise_deg: float = 4.0
    arrow_noise_time_s: float = 0.5
    preferred_speed_m_s: float = 0.7
    comfortable_accel_m_s2: float = 0.35
    turn_speed_m_s: float = 0.25
    creep_speed_m_s: float = 0.1
    sight_m: float = 3.0
    kp_n_per_m_s: float = 45.0
    ki_n_per_m: float = 50.0
    effort_prior_n_per_m_s: float = 80.0
    learn_time_s: float = 3.0
    max_force_n: float = 95.0
    wall_force_n: float = 25.0
    feel_time_s: float = 0.35
    wall_memory_s: float = 2.0
    probe_s: float = 1.5
    follow_time_s: float = 1.0
    give_up_s: float = 20.0
    force_lag_s: float = 0.1
    side: int = 1
    turn: TurnHabit = field(default_factory=TurnHabit)

    def __post_init__(self) -> None:
        for key in ("preferred_speed_m_s", "comfortable_accel_m_s2", "turn_speed_m_s", "creep_speed_m_s",
                    "sight_m", "max_force_n", "wall_force_n", "feel_time_s", "wall_memory_s", "probe_s",
                    "follow_time_s", "give_up_s", "learn_time_s", "arrow_noise_time_s", "force_lag_s"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError(f"<GuidedSubject {self.name}>", key, v, "a finite value > 0")
        for key in ("reaction_delay_s", "arrow_noise_deg", "kp_n_per_m_s", "ki_n_per_m", "effort_prior_n_per_m_s"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"<GuidedSubject {self.name}>", key, v, "a finite value >= 0")
        if self.side not in (-1, 1):
            raise ConfigError(f"<GuidedSubject {self.name}>", "side", self.side, "+1 or -1")


def draw_guided_subjects(seed: int, n: int = 20) -> list[GuidedSubject]:
    """``n`` cue-following subjects drawn from ``seed`` (deterministic; subject ``i`` is the same for any
    ``n > i``: each subject has its own stream)."""
    out = []
    for i in range(n):
        rng = np.random.default_rng([int(seed), i, 0x5EED])
        u = rng.uniform
        out.append(GuidedSubject(
            name=f"G{i + 1}",
            seed=int(rng.integers(0, 2**31 - 1)),
            reaction_delay_s=float(u(0.2, 0.4)),
            arrow_noise_deg=float(u(2.0, 6.0)),
            arrow_noise_time_s=float(u(0.3, 1.0)),
            preferred_speed_m_s=float(u(0.5, 0.9)),
            comfortable_accel_m_s2=float(u(0.25, 0.5)),
            turn_speed_m_s=float(u(0.2, 0.35)),
            creep_speed_m_s=float(u(0.08, 0.15)),
            sight_m=float(u(2.0, 4.0)),
            kp_n_per_m_s=float(u(30.0, 60.0)),
            ki_n_per_m=float(u(30.0, 80.0)),
            effort_prior_n_per_m_s=float(u(40.0, 120.0)),
            learn_time_s=float(u(2.0, 5.0)),
            max_force_n=float(u(70.0, 120.0)),
            wall_force_n=float(u(20.0, 35.0)),
            feel_time_s=float(u(0.25, 0.5)),
            wall_memory_s=float(u(1.5, 3.0)),
            probe_s=float(u(1.0, 2.0)),
            follow_time_s=float(u(0.5, 1.5)),
            give_up_s=float(u(15.0, 25.0)),
            force_lag_s=float(u(0.08, 0.15)),
            side=1 if u() < 0.5 else -1,
            turn=TurnHabit(gain_1_s=float(u(0.6, 1.5)), max_rate_rad_s=float(u(0.2, 0.4)),
                           kp_nm_s=float(u(30.0, 60.0)), ki_nm=float(u(20.0, 60.0)),
                           max_couple_nm=float(u(10.0, 22.0)), patience_s=float(u(2.0, 4.0))),
        ))
    return out


@dataclass
class _Moment:
    """What the person perceives at ``t`` (replayed ``reaction_delay_s`` later) and the force applied then."""

    t: float
    pose: Pose
    v: tuple[float, float]          # map frame [m/s]
    wz: float
    cues: Cues | None
    force: tuple[float, float] = (0.0, 0.0)   # map frame [N], applied at t


def _unit(x: float, y: float, fallback: tuple[float, float]) -> tuple[float, float]:
    n = math.hypot(x, y)
    return (x / n, y / n) if n > 1e-9 else fallback


class GuidedOperator:
    """A person guided by the robot's cues (module docstring).

    Args:
        subject: the person.
        destination_xy: the last pose of the route in the map [m] (seen only within ``subject.sight_m``).
        cues: the robot's current cues (called once per :meth:`wrench`; e.g. ``Cues.from_outputs`` of
            the controller's last cycle).
        grip_offset_m: grip point minus part centre (x, y) in the base frame [m].
        twist: the person turns the part at bends (``False``: never twists it).
        destination_profile: profile selected on the tablet once the destination is in sight (None: none).
    """

    def __init__(self, subject: GuidedSubject, destination_xy: Sequence[float],
                 cues: Callable[[], Cues | None], *, grip_offset_m: tuple[float, float] = (0.0, 0.0),
                 twist: bool = True, destination_profile: str | None = None) -> None:
        self.subject = subject
        self.destination = (float(destination_xy[0]), float(destination_xy[1]))
        self._cue_source = cues
        self.grip = (float(grip_offset_m[0]), float(grip_offset_m[1]))
        self.turner = PartTurner(subject.turn, enabled=twist)
        self.destination_profile = destination_profile
        self._rng = np.random.default_rng(subject.seed)
        self._hist: deque[_Moment] = deque()
        self._cue: Cues | None = None
        self._cue_t = -math.inf
        self._last_t: float | None = None
        self._noise = 0.0
        self._u: tuple[float, float] | None = None
        self._way = (0.0, 0.0)                  # recent way of travel (low-passed velocity)
        self._v_plan = 0.0
        self._integral = np.zeros(2)
        self._k_hat = float(subject.effort_prior_n_per_m_s)
        self._walls: list[tuple[tuple[float, float], float]] = []     # (normal, felt at t)
        self._feel_s = 0.0
        self._feel_angle0: float | None = None
        self._stuck_s = 0.0
        self._probe: tuple[tuple[float, float], float] | None = None  # (direction, until t)
        self._probe_side = subject.side
        self._led_t = -math.inf
        self._anchor: tuple[float, float] | None = None
        self._anchor_t = 0.0
        self._requests: list[Request] = []
        self._crumbs: list[tuple[float, float, float]] = []     # (t, x, y) every 0.5 m walked
        self._closest = (math.inf, 0.0, math.inf)                # arrow: (reference distance, since t, last)
        self._hands = (0.0, 0.0, 0.0)           # force (map frame) and couple the hands deliver
        self._asked_profile = False
        self.started = False
        self.released = False
        self.gave_up = False
        #: the last wrench's planar force magnitude [N] and wanted speed [m/s] (for scoring and tests)
        self.last_force_n = 0.0
        self.last_wanted_speed_m_s = 0.0
        self.walls_felt = 0

    # ------------------------------------------------------------------ tablet
    def take_requests(self) -> list[Request]:
        """The tablet actions since the last call (the simulator carries them out)."""
        out, self._requests = self._requests, []
        return out

    # ------------------------------------------------------------------ perception
    def _perceive(self, t: float) -> Cues | None:
        """The projector / LEDs at the UI stream's rate: a new picture every :data:`UI_PERIOD_S`."""
        if t - self._cue_t >= UI_PERIOD_S - 1e-9:
            self._cue = self._cue_source()
            self._cue_t = t
        return self._cue

    def _seen(self, t: float) -> _Moment:
        horizon = t - self.subject.reaction_delay_s
        hist = self._hist
        while len(hist) > 1 and hist[1].t <= horizon + 1e-12:
            hist.popleft()
        return hist[0]

    # ------------------------------------------------------------------ the call
    def wrench(self, t_s: float, true_pose: Pose, true_twist: tuple[float, float, float]) -> Wrench:
        """The wrench the person applies at the grip, base frame ``(fx [N], fy [N], tz [N·m])``.

        Call once per cycle at increasing ``t_s`` [s] (time since Start).
        """
        sub = self.subject
        dt = 0.0 if self._last_t is None else max(0.0, t_s - self._last_t)
        self._last_t = t_s
        x, y, yaw = true_pose
        c, s = math.cos(yaw), math.sin(yaw)
        vx, vy, wz = true_twist
        now = _Moment(t_s, (x, y, yaw), (c * vx - s * vy, s * vx + c * vy), wz, self._perceive(t_s))
        self._hist.append(now)
        if dt > 0.0:                                   # perception noise on the arrow's angle (OU)
            a = math.exp(-dt / sub.arrow_noise_time_s)
            self._noise = (a * self._noise + math.radians(sub.arrow_noise_deg) * math.sqrt(1.0 - a * a)
                           * float(self._rng.standard_normal()))
        seen = self._seen(t_s)
        cue = seen.cues
        if cue is not None and any(cue.leds):
            self._led_t = seen.t
        if self.released:
            return self._apply(now, (0.0, 0.0), 0.0, yaw)
        if not self.started:
            if cue is None or cue.state != "COMANIPULATING":
                return self._apply(now, (0.0, 0.0), 0.0, yaw)
            self.started = True
            self._u = (math.cos(seen.pose[2]), math.sin(seen.pose[2]))
            self._anchor, self._anchor_t = (seen.pose[0], seen.pose[1]), t_s
        elif cue is not None and cue.state in ("ARRIVED", "FAULT", "CANCELLED", "IDLE"):
            self.released = True                        # the arrival / fault / cancel cue: let go
            return self._apply(now, (0.0, 0.0), 0.0, yaw)
        if self._give_up(t_s, seen):
            return self._apply(now, (0.0, 0.0), 0.0, yaw)

        sx, sy, syaw = seen.pose
        svx, svy = seen.v
        speed = math.hypot(svx, svy)
        if dt > 0.0 and speed > 0.05:
            a = math.exp(-dt / 6.0)
            self._way = (a * self._way[0] + (1 - a) * svx, a * self._way[1] + (1 - a) * svy)
        ddx, ddy = self.destination[0] - sx, self.destination[1] - sy
        dest_dist = math.hypot(ddx, ddy)
        in_sight = dest_dist <= sub.sight_m
        if in_sight and self.destination_profile is not None and not self._asked_profile:
            self._asked_profile = True
            self._requests.append(Request("profile", self.destination_profile))

        u = self._direction(t_s, dt, cue, seen, speed, in_sight, (ddx, ddy))
        v_want = self._wanted_speed(cue, u, seen.v, speed, in_sight, dest_dist)
        step_up, step_down = sub.comfortable_accel_m_s2 * dt, 2.0 * sub.comfortable_accel_m_s2 * dt
        self._v_plan = min(self._v_plan + step_up, max(self._v_plan - step_down, v_want))
        self.last_wanted_speed_m_s = self._v_plan
        vdx, vdy = self._v_plan * u[0], self._v_plan * u[1]
        self._feel_walls(t_s, dt, seen, speed)
        for n, _t in self._walls:
            p = vdx * n[0] + vdy * n[1]
            if p > 0.0:
                vdx, vdy = vdx - p * n[0], vdy - p * n[1]
        self._probe_when_stuck(t_s, dt, cue, seen, speed, (vdx, vdy))
        force = self._push(dt, (vdx, vdy), seen.v, speed)
        walk = math.atan2(u[1], u[0])
        tz = self.turner.couple(dt, walk, syaw, seen.wz)
        return self._apply(now, force, tz, yaw)

    # ------------------------------------------------------------------ pieces
    def _apply(self, now: _Moment, force: tuple[float, float], tz: float, yaw: float) -> Wrench:
        """The hands' lag on the wanted force (map frame) and couple; record the force; the base-frame
        wrench at the grip."""
        dt = 0.0 if len(self._hist) < 2 else now.t - self._hist[-2].t
        k = 1.0 - math.exp(-dt / self.subject.force_lag_s) if dt > 0.0 else 0.0
        h = self._hands
        self._hands = (h[0] + k * (force[0] - h[0]), h[1] + k * (force[1] - h[1]), h[2] + k * (tz - h[2]))
        fx_m, fy_m, tz = self._hands
        now.force = (fx_m, fy_m)
        self.last_force_n = math.hypot(fx_m, fy_m)
        c, s = math.cos(yaw), math.sin(yaw)
        fx = c * fx_m + s * fy_m
        fy = -s * fx_m + c * fy_m
        tz = tz - (self.grip[0] * fy - self.grip[1] * fx)   # cancel the lever moment of an off-centre grip
        lim = self.subject.turn.max_couple_nm
        return (fx, fy, max(-lim, min(lim, tz)))

    def _give_up(self, t: float, seen: _Moment) -> bool:
        """Step 6 of the module docstring."""
        x, y = seen.pose[0], seen.pose[1]
        why = ""
        ax, ay = self._anchor if self._anchor is not None else (x, y)
        if math.hypot(x - ax, y - ay) > 0.1:
            self._anchor, self._anchor_t = (x, y), t
        elif t - self._anchor_t >= self.subject.give_up_s:
            why = f"the part did not move for {self.subject.give_up_s:.0f} s"
        cue = seen.cues
        if cue is not None and cue.arrow_distance_m is not None:
            ref, since, last = self._closest
            dist = cue.arrow_distance_m
            if dist > last + 0.5 or dist <= ref - 0.1 + 1e-9:   # a new target, or 0.1 m closer to this one
                ref, since = dist, t
            elif t - since >= self.subject.give_up_s:
                why = f"the arrow came no closer for {self.subject.give_up_s:.0f} s"
            self._closest = (ref, since, dist)
        if not self._crumbs or math.hypot(x - self._crumbs[-1][1], y - self._crumbs[-1][2]) >= 0.5:
            arrow = seen.cues is not None and seen.cues.arrow_angle_rad is not None
            if not arrow and any(t - tc > 15.0 and math.hypot(x - cx, y - cy) < 0.3 for tc, cx, cy in self._crumbs):
                why = "going in circles"
            self._crumbs.append((t, x, y))
        if not why:
            return False
        self.gave_up = self.released = True
        self._requests.append(Request("cancel", f"operator {self.subject.name} gave up: {why}"))
        return True

    def _direction(self, t: float, dt: float, cue: Cues | None, seen: _Moment, speed: float, in_sight: bool,
                   to_dest: tuple[float, float]) -> tuple[float, float]:
        """Step 1 of the module docstring (and the probe of step 3 while it lasts)."""
        sub = self.subject
        u = self._u if self._u is not None else (1.0, 0.0)
        if self._probe is not None:
            if t < self._probe[1]:
                pu = self._probe[0]
                if speed > 0.05 and self._way_back(seen.v):       # leads back the way we came: other side
                    self._probe_side = -self._probe_side
                    pu = (-pu[0], -pu[1])
                    self._probe = (pu, self._probe[1])
                self._u = pu
                return pu
            self._probe = None
        if cue is not None and cue.arrow_angle_rad is not None and cue.arrow_distance_m is not None:
            if cue.arrow_distance_m >= NEAR_M:
                bearing = seen.pose[2] + cue.arrow_angle_rad + self._noise
                u = (math.cos(bearing), math.sin(bearing))
            if in_sight:
                dist = math.hypot(*to_dest)
                w = min(1.0, max(0.0, (sub.sight_m - dist) / (0.5 * sub.sight_m)))
                du = _unit(to_dest[0], to_dest[1], u)
                u = _unit((1.0 - w) * u[0] + w * du[0], (1.0 - w) * u[1] + w * du[1], du)
        elif in_sight:
            u = _unit(to_dest[0], to_dest[1], u)
        elif speed > 0.1 and dt > 0.0:
            vx, vy = seen.v[0] / speed, seen.v[1] / speed
            if not self._way_back(seen.v):
                a = dt / sub.follow_time_s
                u = _unit(u[0] + a * (vx - u[0]), u[1] + a * (vy - u[1]), u)
        self._u = u
        return u

    def _way_back(self, v: tuple[float, float]) -> bool:
        """The motion ``v`` points more than 135° away from the recent way of travel."""
        wn = math.hypot(*self._way)
        vn = math.hypot(*v)
        if wn < 0.05 or vn < 1e-9:
            return False
        return (v[0] * self._way[0] + v[1] * self._way[1]) / (wn * vn) < math.cos(math.radians(135.0))

    def _wanted_speed(self, cue: Cues | None, u: tuple[float, float], v: tuple[float, float], speed: float,
                      in_sight: bool, dest_dist: float) -> float:
        """Step 2 of the module docstring [m/s]."""
        sub = self.subject
        a = sub.comfortable_accel_m_s2
        want = sub.preferred_speed_m_s
        if cue is not None and cue.arrow_distance_m is not None:         # a short arrow: a turn ahead
            want = min(want, math.sqrt(sub.turn_speed_m_s ** 2 + 2.0 * a * max(0.0, cue.arrow_distance_m - NEAR_M)))
        if speed > 0.1:                                                  # turning now
            cos_a = (u[0] * v[0] + u[1] * v[1]) / speed
            want = min(want, sub.preferred_speed_m_s * max(0.3, cos_a))
        if in_sight:                                                     # stop at the station
            want = min(want, math.sqrt(2.0 * a * max(0.0, dest_dist - 0.05)))
        return max(want, sub.creep_speed_m_s)

    def _feel_walls(self, t: float, dt: float, seen: _Moment, speed: float) -> None:
        """Step 3: a push the part does not answer is a wall (module docstring)."""
        sub = self.subject
        self._walls = [(n, tw) for n, tw in self._walls if t - tw < sub.wall_memory_s]
        fx, fy = seen.force
        f = math.hypot(fx, fy)
        normal: tuple[float, float] | None = None
        if speed < 0.03:
            if f >= sub.wall_force_n:
                normal = (fx / f, fy / f)
                angle = math.pi
            else:
                angle = 0.0
        else:
            vx, vy = seen.v[0] / speed, seen.v[1] / speed
            along = fx * vx + fy * vy
            px, py = fx - along * vx, fy - along * vy
            across = math.hypot(px, py)
            angle = math.atan2(across, along)
            if across >= sub.wall_force_n and angle > math.radians(25.0):
                normal = (px / across, py / across)
        if normal is None:
            self._feel_s, self._feel_angle0 = 0.0, None
            return
        if self._feel_angle0 is None:
            self._feel_angle0 = angle
        if angle < self._feel_angle0 - math.radians(3.0):    # the motion turns toward the push: no wall
            self._feel_s, self._feel_angle0 = 0.0, angle
            return
        self._feel_s += dt
        if self._feel_s >= sub.feel_time_s:
            self._walls.append((normal, t))
            self.walls_felt += 1
            self._feel_s, self._feel_angle0 = 0.0, None

    def _probe_when_stuck(self, t: float, dt: float, cue: Cues | None, seen: _Moment, speed: float,
                          v_d: tuple[float, float]) -> None:
        """Step 3: the walls leave nowhere to go -> probe sideways along the wall."""
        sub = self.subject
        blocked = self._walls and math.hypot(*v_d) < 0.3 * max(self._v_plan, 1e-9)
        following = seen.t - self._led_t < _LED_HOLD_S
        if self._probe is None and blocked and speed < 0.03 and not following:
            self._stuck_s += dt
        else:
            self._stuck_s = 0.0
        if self._stuck_s < 1.2 * sub.feel_time_s:
            return
        n = self._walls[-1][0]
        side = self._probe_side
        if cue is not None and cue.arrow_angle_rad is not None:
            b = seen.pose[2] + cue.arrow_angle_rad
            lean = n[0] * math.sin(b) - n[1] * math.cos(b)               # z of n x arrow
            if abs(lean) > 0.05:
                side = 1 if lean > 0 else -1
        pu = (-side * n[1], side * n[0])                                   # n turned by 90° to that side
        self._probe = (pu, t + sub.probe_s)
        self._probe_side = -side                                           # next time, the other side
        self._stuck_s = 0.0

    def _push(self, dt: float, v_d: tuple[float, float], v: tuple[float, float], speed: float) -> tuple[float, float]:
        """Step 4: the force [N] in the map frame."""
        sub = self.subject
        ex, ey = v_d[0] - v[0], v_d[1] - v[1]
        integral = self._integral
        if dt > 0.0:
            integral[0] += sub.ki_n_per_m * ex * dt
            integral[1] += sub.ki_n_per_m * ey * dt
            for n, _t in self._walls:                  # ease off what pushes into a wall felt
                p = float(integral[0] * n[0] + integral[1] * n[1])
                if p > 0.0:
                    k = 1.0 - math.exp(-dt / 0.3)
                    integral[0] -= k * p * n[0]
                    integral[1] -= k * p * n[1]
            lim = sub.max_force_n
            ni = math.hypot(integral[0], integral[1])
            if ni > lim:
                integral *= lim / ni
        vd = math.hypot(*v_d)
        fx = self._k_hat * v_d[0] + sub.kp_n_per_m_s * ex + float(integral[0])
        fy = self._k_hat * v_d[1] + sub.kp_n_per_m_s * ey + float(integral[1])
        f = math.hypot(fx, fy)
        if f > sub.max_force_n:
            fx, fy = fx * sub.max_force_n / f, fy * sub.max_force_n / f
            f = sub.max_force_n
        # learn the push per speed from steady motion where it is wanted (not at a wall, not saturated)
        if dt > 0.0 and speed > 0.15 and vd > 0.15 and not self._walls and f < 0.95 * sub.max_force_n:
            cos_a = (v[0] * v_d[0] + v[1] * v_d[1]) / (speed * vd)
            if cos_a > 0.95 and abs(speed - vd) < 0.2 * vd:
                ratio = (fx * v[0] + fy * v[1]) / (speed * speed)
                k = dt / sub.learn_time_s
                self._k_hat += k * (min(max(ratio, 0.0), 400.0) - self._k_hat)
                # what the learnt push now carries, the integral no longer needs to
                integral *= 1.0 - k
        return (fx, fy)

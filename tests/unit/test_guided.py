"""The cue-following operator (sim.guided) against small hand-made worlds (no controller, no CAN).

The worlds stand for the robot as a person feels it: a cart whose velocity follows the push through the
paper's per-axis dead band and gain (eq. 8-9 on the mean of two arms: each arm sees half the push), a
first-order lag, optional walls; the cues are set by the test.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from iiwa_comanip.errors import ConfigError
from iiwa_comanip.layers.feedback import Direction, LedState
from iiwa_comanip.runtime.controller import ControllerState, CycleOutputs
from iiwa_comanip.sim.guided import Cues, GuidedOperator, GuidedSubject, Request, draw_guided_subjects

DT = 0.005


class Cart:
    """A planar cart, heading fixed at ``yaw``: base-frame velocity ``v = gain·(F/2 − min_f)`` per axis above
    the dead band (eq. 8-9 with each arm carrying half), saturated at ``v_max``, lagged by ``tau_s``; walls
    block the map-frame motion beyond ``y_max`` / ``x_max``."""

    def __init__(self, gain: float = 1.0 / 50.0, min_f: float = 8.0, v_max: float = 1.0, tau_s: float = 0.15,
                 yaw: float = 0.0, y_max: float = math.inf, x_max: float = math.inf) -> None:
        self.gain, self.min_f, self.v_max, self.tau = gain, min_f, v_max, tau_s
        self.x = self.y = 0.0
        self.yaw = yaw
        self.v = (0.0, 0.0)              # base frame
        self.y_max, self.x_max = y_max, x_max

    def step(self, wrench: tuple[float, float, float]) -> None:
        def axis(f: float) -> float:
            f_arm = abs(f) / 2.0
            if f_arm < self.min_f:
                return 0.0
            return math.copysign(min(self.v_max, self.gain * f_arm), f)

        target = (axis(wrench[0]), axis(wrench[1]))
        a = 1.0 - math.exp(-DT / self.tau)
        self.v = (self.v[0] + a * (target[0] - self.v[0]), self.v[1] + a * (target[1] - self.v[1]))
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        vx, vy = c * self.v[0] - s * self.v[1], s * self.v[0] + c * self.v[1]
        if self.y + vy * DT > self.y_max:         # a wall: the motion across it is removed (projection)
            vy = 0.0
        if self.x + vx * DT > self.x_max:
            vx = 0.0
        self.v = (c * vx + s * vy, -s * vx + c * vy)
        self.x += vx * DT
        self.y += vy * DT

    @property
    def pose(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.yaw)

    @property
    def twist(self) -> tuple[float, float, float]:
        return (self.v[0], self.v[1], 0.0)


def run(op: GuidedOperator, cart: Cart, t_end: float, cue=None) -> list[tuple[float, tuple[float, float, float]]]:
    """Step the operator and the cart; ``cue(t, cart)`` sets what the robot shows (default: an arrow 5 m ahead
    along +x in the map, while co-manipulating)."""
    out = []
    state = {"cue": None}
    op._cue_source = lambda: state["cue"]            # the test is the robot: its cues come from here
    for k in range(round(t_end / DT)):
        t = k * DT
        state["cue"] = cue(t, cart) if cue is not None else ahead(cart)
        w = op.wrench(t, cart.pose, cart.twist)
        out.append((t, w))
        cart.step(w)
    return out


def ahead(cart: Cart, target: tuple[float, float] = (50.0, 0.0), state: str = "COMANIPULATING") -> Cues:
    """The arrow toward ``target`` (map frame) as the projector draws it: bearing in the robot frame, distance."""
    dx, dy = target[0] - cart.x, target[1] - cart.y
    bearing = math.atan2(dy, dx) - cart.yaw
    return Cues(state, math.atan2(math.sin(bearing), math.cos(bearing)), round(math.hypot(dx, dy), 1),
                (cart.v[0] > 0.02, cart.v[0] < -0.02, cart.v[1] > 0.02, cart.v[1] < -0.02))


def subject(**kw: object) -> GuidedSubject:
    return replace(draw_guided_subjects(1, 1)[0], **kw)


def operator(sub: GuidedSubject, destination: tuple[float, float] = (50.0, 0.0), **kw: object) -> GuidedOperator:
    return GuidedOperator(sub, destination, lambda: None, **kw)


# ------------------------------------------------------------------------------------------ subjects, cues
def test_subjects_are_seeded_in_range_and_stable_in_n() -> None:
    a, b, c = draw_guided_subjects(3, 20), draw_guided_subjects(3, 20), draw_guided_subjects(4, 20)
    assert a == b and a != c
    assert draw_guided_subjects(3, 5) == a[:5]                 # subject i does not depend on how many are drawn
    assert len({s.name for s in a}) == 20
    for s in draw_guided_subjects(9, 200):
        assert 0.2 <= s.reaction_delay_s <= 0.4
        assert 2.0 <= s.arrow_noise_deg <= 6.0
        assert 0.5 <= s.preferred_speed_m_s <= 0.9
        assert 0.25 <= s.comfortable_accel_m_s2 <= 0.5
        assert 70.0 <= s.max_force_n <= 120.0
        assert 10.0 <= s.turn.max_couple_nm <= 22.0
    with pytest.raises(ConfigError, match="preferred_speed_m_s"):
        GuidedSubject(preferred_speed_m_s=0.0)
    with pytest.raises(ConfigError, match="side"):
        GuidedSubject(side=0)


def test_the_person_knows_neither_the_path_nor_d_nor_the_gain() -> None:
    """What the constructor takes is all the operator knows besides the cues and the felt motion."""
    params = set(inspect.signature(GuidedOperator).parameters)
    assert params == {"subject", "destination_xy", "cues", "grip_offset_m", "twist", "destination_profile"}


def _outputs(state: ControllerState, arrow: Direction | None) -> CycleOutputs:
    return CycleOutputs(wheel_rad_s=(0.0,) * 4, twist_cmd=(0.0, 0.0, 0.0), quick_stop=False,
                        leds=LedState(front=True, left=True), events=[], state=state, arrow=arrow)


def test_cues_are_what_the_projector_draws() -> None:
    d = Direction(1.0, 1.0, math.pi / 4, 1.4142)
    c = Cues.from_outputs(_outputs(ControllerState.COMANIPULATING, d))
    assert c is not None
    assert (c.state, c.arrow_angle_rad, c.arrow_distance_m) == ("COMANIPULATING", math.pi / 4, 1.4)   # "1.4 m"
    assert c.leds == (True, False, True, False)
    off = Cues.from_outputs(_outputs(ControllerState.COMANIPULATING, d), arrow=False)
    assert off is not None and off.arrow_angle_rad is None and off.arrow_distance_m is None
    idle = Cues.from_outputs(_outputs(ControllerState.ARRIVED, d))       # drawn only while co-manipulating
    assert idle is not None and idle.arrow_angle_rad is None and idle.state == "ARRIVED"
    assert Cues.from_outputs(None) is None


# ------------------------------------------------------------------------------------------ behaviour
def test_pushes_only_after_seeing_the_start_and_reacts_late() -> None:
    sub = subject(reaction_delay_s=0.3)
    op, cart = operator(sub), Cart()
    out = run(op, cart, 2.0, cue=lambda t, c: ahead(c, state="IDLE" if t < 0.5 else "COMANIPULATING"))
    first = next(t for t, w in out if math.hypot(w[0], w[1]) > 0.0)
    assert 0.5 + 0.3 - DT <= first <= 0.5 + 0.3 + 0.06       # the cue, the UI's 20 Hz, the reaction delay


@pytest.mark.parametrize("gain", [1.0 / 100.0, 1.0 / 50.0, 1.0 / 25.0])
def test_finds_the_push_it_needs_by_feel(gain: float) -> None:
    """Whatever the robot's gain, the person ends up walking at their preferred speed (pushing as hard as that
    takes, not more than their limit)."""
    sub = subject(preferred_speed_m_s=0.6, max_force_n=110.0)
    op, cart = operator(sub), Cart(gain=gain)
    out = run(op, cart, 20.0)
    assert cart.v[0] == pytest.approx(0.6, abs=0.06)
    assert abs(cart.v[1]) < 0.05
    late = [w[0] for t, w in out if t > 15.0]
    needed = 2.0 * 0.6 / gain                                # total push for 0.6 m/s (eq. 8-9, two arms)
    assert sum(late) / len(late) == pytest.approx(needed, rel=0.15)
    assert max(math.hypot(w[0], w[1]) for _, w in out) <= sub.max_force_n + 1e-9


def test_a_robot_too_stiff_gets_the_human_limit_not_more() -> None:
    sub = subject(preferred_speed_m_s=0.8, max_force_n=80.0)
    op, cart = operator(sub), Cart(gain=1.0 / 200.0)         # 0.8 m/s would take 320 N
    out = run(op, cart, 15.0)
    forces = [math.hypot(w[0], w[1]) for _, w in out]
    assert max(forces) <= 80.0 + 1e-9
    assert min(forces[-200:]) >= 0.95 * 80.0                  # pushing as hard as they can
    assert cart.v[0] == pytest.approx(0.2, abs=0.02)          # and the robot goes as fast as that allows


def test_follows_the_arrow() -> None:
    """The arrow points 60 deg to the left of the robot: the person walks that way (robot heading 90 deg)."""
    sub = subject(arrow_noise_deg=0.0)
    cart = Cart(yaw=math.pi / 2)
    op = operator(sub)
    target = (cart.x + 30.0 * math.cos(math.pi / 2 + math.radians(60)),
              cart.y + 30.0 * math.sin(math.pi / 2 + math.radians(60)))
    run(op, cart, 12.0, cue=lambda t, c: ahead(c, target))
    heading = math.degrees(math.atan2(cart.y, cart.x))
    assert heading == pytest.approx(150.0, abs=8.0)
    assert math.hypot(cart.x, cart.y) > 3.0


def test_perception_noise_scatters_the_walking_direction() -> None:
    """Two subjects who differ only in the arrow's perception noise: the noisy one wanders off the line."""
    quiet, noisy = subject(arrow_noise_deg=0.0), subject(arrow_noise_deg=6.0, arrow_noise_time_s=1.0)
    lateral = {}
    for name, sub in (("quiet", quiet), ("noisy", noisy)):
        cart = Cart(min_f=0.0)                                  # no dead band: every sideways push moves it
        run(operator(sub), cart, 15.0, cue=lambda t, c: ahead(c, (c.x + 5.0, 0.0)))
        lateral[name] = abs(cart.y)
    assert lateral["quiet"] < 1e-6
    assert lateral["noisy"] > 1e-3


def test_feels_a_wall_and_stops_pushing_into_it() -> None:
    """The arrow points 45 deg into a wall at y = 0.2: the part slides along it; the person feels the resistance
    and stops pushing across it (no wind-up against the wall)."""
    sub = subject(arrow_noise_deg=0.0, wall_force_n=20.0)
    op, cart = operator(sub), Cart(y_max=0.2)
    out = run(op, cart, 20.0, cue=lambda t, c: ahead(c, (c.x + 10.0, c.y + 10.0)))
    assert cart.y == pytest.approx(0.2, abs=1e-3) and cart.x > 2.0       # slid along the wall
    assert op.walls_felt >= 1
    fy_late = [w[1] for t, w in out if t > 10.0]
    assert max(fy_late) < sub.max_force_n * 0.6                          # not pressed into it at the limit
    assert sum(fy_late) / len(fy_late) < sub.wall_force_n * 1.5


def test_probes_sideways_when_blocked_ahead() -> None:
    """Without an arrow, facing a wall across the way: the person stops pushing into it and tries along it."""
    sub = subject(side=1)
    op, cart = operator(sub), Cart(x_max=1.0)
    run(op, cart, 25.0, cue=lambda t, c: Cues("COMANIPULATING", None, None,
                                               (c.v[0] > 0.02, c.v[0] < -0.02, c.v[1] > 0.02, c.v[1] < -0.02)))
    assert cart.x == pytest.approx(1.0, abs=0.01)
    assert abs(cart.y) > 0.5                                             # found the way along the wall


def test_gives_up_on_a_part_that_will_not_move() -> None:
    sub = subject(give_up_s=15.0)
    op, cart = operator(sub), Cart(gain=0.0)
    out = run(op, cart, 18.0)
    assert op.gave_up and op.released
    reqs = op.take_requests()
    assert [r.kind for r in reqs] == ["cancel"] and "gave up" in reqs[0].value
    assert op.take_requests() == []
    assert all(math.hypot(w[0], w[1]) < 1.0 for t, w in out if t > 15.6)      # let go (the hands' lag)


def test_stops_at_the_destination_in_sight_asks_for_the_profile_and_lets_go_on_arrival() -> None:
    sub = subject(sight_m=3.0, preferred_speed_m_s=0.7, arrow_noise_deg=0.0)
    op = operator(sub, destination=(6.0, 0.0), destination_profile="positioning")
    cart = Cart()
    arrived_at: dict[str, float] = {}

    def cue(t: float, c: Cart) -> Cues:
        if "t" not in arrived_at and math.hypot(6.0 - c.x, c.y) < 0.1 and math.hypot(*c.v) < 0.05:
            arrived_at["t"] = t
        return ahead(c, (6.0, 0.0), state="ARRIVED" if "t" in arrived_at else "COMANIPULATING")

    out = run(op, cart, 30.0, cue=cue)
    assert op.take_requests() == [Request("profile", "positioning")]
    assert "t" in arrived_at and cart.x == pytest.approx(6.0, abs=0.15)
    t_arr = arrived_at["t"]
    assert all(math.hypot(w[0], w[1]) < 1.0 for t, w in out if t > t_arr + sub.reaction_delay_s + 0.7)
    assert op.released


def test_turns_the_part_toward_where_it_walks() -> None:
    """Walking 90 deg to the left of the robot's heading: a positive couple (counter-clockwise); never twists
    with twist=False."""
    sub = subject(arrow_noise_deg=0.0)
    for twist, sign in ((True, 1.0), (False, 0.0)):
        cart = Cart()
        out = run(operator(sub, twist=twist), cart, 3.0, cue=lambda t, c: ahead(c, (c.x, c.y + 10.0)))
        tz = [w[2] for t, w in out if t > 1.5]
        if sign:
            assert min(tz) > 0.0 and max(tz) <= sub.turn.max_couple_nm + 1e-9
        else:
            assert all(v == 0.0 for v in tz)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), gain=st.floats(1.0 / 150.0, 1.0 / 20.0))
def test_deterministic_and_bounded_for_any_subject(seed: int, gain: float) -> None:
    sub = draw_guided_subjects(seed, 1)[0]
    runs = []
    for _ in range(2):
        out = run(operator(sub), Cart(gain=gain), 4.0, cue=lambda t, c: ahead(c, (c.x + 3.0, c.y + 1.0)))
        runs.append(out)
    assert runs[0] == runs[1]
    for _t, w in runs[0]:
        assert all(math.isfinite(v) for v in w)
        assert math.hypot(w[0], w[1]) <= sub.max_force_n + 1e-9
        assert abs(w[2]) <= sub.turn.max_couple_nm + 1e-9

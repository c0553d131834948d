"""Feedback layer: eq. 28 direction to the next pose, LED pattern, event edges."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from iiwa_comanip.layers.feedback import (LEDS_OFF, EventEdges, FeedbackEvent, LedPattern, LedState, LookAhead,
                                          direction_to_next)

E = FeedbackEvent


# ----------------------------------------------------------------------------- eq. 28
@pytest.mark.parametrize("pose, nxt, expected", [
    ((0.0, 0.0, 0.0), (2.0, 0.0), (2.0, 0.0, 0.0, 2.0)),                  # straight ahead
    ((0.0, 0.0, math.pi / 2), (2.0, 0.0), (0.0, -2.0, -math.pi / 2, 2.0)),  # robot faces +y: pose is to its right
    ((1.0, 1.0, math.pi / 2), (1.0, 3.0), (2.0, 0.0, 0.0, 2.0)),          # faces +y, pose ahead
    ((1.0, 1.0, math.pi), (1.0, 3.0), (0.0, -2.0, -math.pi / 2, 2.0)),    # faces −x: +y is to its right
    ((3.0, 4.0, -math.pi / 2), (3.0, 6.0), (-2.0, 0.0, math.pi, 2.0)),    # faces −y: pose behind
    ((0.0, 0.0, math.pi / 4), (1.0, 1.0), (math.sqrt(2), 0.0, 0.0, math.sqrt(2))),
    ((0.0, 0.0, 0.0), (-3.0, 4.0), (-3.0, 4.0, math.atan2(4, -3), 5.0)),
])
def test_known_directions(pose: tuple[float, float, float], nxt: tuple[float, float],
                          expected: tuple[float, float, float, float]) -> None:
    d = direction_to_next(pose, nxt)
    assert (d.dx, d.dy, d.angle_rad, d.distance_m) == pytest.approx(expected, abs=1e-12)


def test_on_the_pose() -> None:
    d = direction_to_next((1.0, 2.0, 0.3), (1.0, 2.0))
    assert (d.dx, d.dy, d.angle_rad, d.distance_m) == (0.0, 0.0, 0.0, 0.0)


@given(st.floats(-50, 50), st.floats(-50, 50), st.floats(-7, 7), st.floats(-50, 50), st.floats(-50, 50))
def test_inverse_transform(x: float, y: float, yaw: float, nx: float, ny: float) -> None:
    """map_H_base · D = map_T_next: going back to the map frame recovers the next pose."""
    d = direction_to_next((x, y, yaw), (nx, ny))
    c, s = math.cos(yaw), math.sin(yaw)
    assert (x + c * d.dx - s * d.dy, y + s * d.dx + c * d.dy) == pytest.approx((nx, ny), abs=1e-9)
    assert d.distance_m == pytest.approx(math.hypot(nx - x, ny - y), abs=1e-9)


# ----------------------------------------------------------------------------- LEDs
def test_direction_mapping_and_dead_band() -> None:
    leds = LedPattern(dead_band_m_s=0.03, blink_period_s=0.5)
    assert leds.update((0.5, 0.0, 0.0), 0.0) == LedState(front=True)
    leds.reset()
    assert leds.update((-0.5, 0.0, 0.0), 0.0) == LedState(rear=True)
    leds.reset()
    assert leds.update((0.0, 0.2, 0.0), 0.0) == LedState(left=True)
    leds.reset()
    assert leds.update((0.0, -0.2, 0.0), 0.0) == LedState(right=True)
    leds.reset()
    assert leds.update((0.1, -0.1, 0.0), 0.0) == LedState(front=True, right=True)
    # inside the dead band, and pure rotation: nothing
    assert leds.update((0.03, -0.029, 0.0), 0.1) == LEDS_OFF
    assert leds.update((0.0, 0.0, 0.8), 0.2) == LEDS_OFF
    assert leds.update((math.nan, 0.0, 0.0), 0.3) == LEDS_OFF
    # just outside the dead band
    assert leds.update((0.0301, 0.0, 0.0), 0.4) == LedState(front=True)


def test_blink_timing_follows_the_callers_clock() -> None:
    leds = LedPattern(dead_band_m_s=0.03, blink_period_s=0.5)
    v = (0.0, 0.3, 0.0)
    t0 = 10.0
    seq = [leds.update(v, t0 + k * 0.125).left for k in range(9)]
    # on for the first half period from the start of motion, off for the second, and again
    assert seq == [True, True, False, False, True, True, False, False, True]
    # stopping and starting again restarts the phase: lit at once
    assert leds.update((0.0, 0.0, 0.0), 11.25) == LEDS_OFF
    assert leds.update(v, 11.3).left is True
    assert leds.update(v, 11.3 + 0.25).left is False


def test_blink_phase_is_shared_when_direction_changes() -> None:
    leds = LedPattern(dead_band_m_s=0.0, blink_period_s=1.0)
    assert leds.update((0.2, 0.0, 0.0), 0.0) == LedState(front=True)
    assert leds.update((0.2, 0.2, 0.0), 0.25) == LedState(front=True, left=True)
    assert leds.update((0.0, 0.2, 0.0), 0.75) == LEDS_OFF          # off half of the same phase
    assert leds.update((0.0, 0.2, 0.0), 1.1) == LedState(left=True)


def test_clock_going_backwards_restarts_phase() -> None:
    leds = LedPattern(0.01, 0.5)
    leds.update((0.2, 0.0, 0.0), 5.0)
    assert leds.update((0.2, 0.0, 0.0), 5.3).front is False
    assert leds.update((0.2, 0.0, 0.0), 1.0).front is True


def test_led_pattern_validation() -> None:
    with pytest.raises(ValueError, match="blink_period_s"):
        LedPattern(0.03, 0.0)
    with pytest.raises(ValueError, match="dead_band_m_s"):
        LedPattern(-0.1, 0.5)


# ----------------------------------------------------------------------------- events
def test_events_emitted_once_per_transition() -> None:
    edges = EventEdges()
    assert edges.update() == ()
    assert edges.update(E.START) == (E.START,)
    assert edges.update(E.START) == ()
    assert edges.update(E.START) == ()
    assert edges.update(E.DESTINATION_REACHED) == (E.DESTINATION_REACHED,)
    assert edges.update(E.DESTINATION_REACHED) == ()
    assert edges.update() == ()
    assert edges.update(E.START) == (E.START,)                      # a new start after the condition cleared
    assert edges.update(E.CANCELLED, E.FAULT) == (E.FAULT, E.CANCELLED)  # enum order
    assert edges.update(E.FAULT) == ()
    edges.reset()
    assert edges.update(E.FAULT) == (E.FAULT,)


def test_event_values() -> None:
    assert [e.value for e in FeedbackEvent] == ["start", "destination_reached", "fault", "cancelled", "turn_the_part"]


# ----------------------------------------------------------------------------- eq. 28's target
def lookahead_for(poses: list[tuple[float, float]], lookahead_m: float = 1.0, sharp_deg: float = 45.0):
    from iiwa_comanip.layers.path import Path

    path = Path.from_poses([(x, y, 0.0) for x, y in poses])
    corners = path.simplified
    return path, corners, LookAhead(corners.arc_m, corners.heading_rad, lookahead_m, math.radians(sharp_deg))


def test_lookahead_skips_close_poses_on_a_dense_straight() -> None:
    """A pose every 5 cm on a 6 m straight: the target is the end of the straight, not the pose 5 cm
    ahead (the straight is one segment of the polyline without its collinear poses)."""
    path, corners, la = lookahead_for([(0.05 * k, 0.0) for k in range(121)])
    assert corners.path.num_poses == 2
    for s in (0.0, 1.3, 5.5):
        assert corners.pose_index[la.update(s)] == 120


def test_lookahead_distance_and_sharp_bends() -> None:
    # a gentle zigzag, a pose every 0.4 m (3 deg turns), then a 90 deg corner at x = 4
    pts = [(0.4 * k, 0.01 * (k % 2)) for k in range(11)] + [(4.0, 0.5 * k) for k in range(1, 7)]
    path, corners, la = lookahead_for(pts)
    arc = corners.arc_m
    j = la.update(0.0)
    assert arc[j] >= 1.0 and arc[j - 1] < 1.0                       # the first pose at least 1 m ahead
    j = la.update(3.5)
    assert corners.path.poses[j][:2] == pytest.approx((4.0, 0.0))   # never past the 90 deg corner
    j = la.update(4.1)                                              # past it: 1 m ahead on the new leg
    assert arc[j] >= 5.1 and arc[j - 1] < 5.1
    assert la.update(path.length_m) == corners.path.num_poses - 1   # at the end: the last pose


def test_lookahead_cumulative_turn_is_a_sharp_bend() -> None:
    """A 90 deg bend made of six 15 deg turns 10 cm apart (an arc as a planner exports it) stops the
    target at the vertex where the heading has turned 45 deg since the progress."""
    h, x, y = 0.0, 2.0, 0.0
    pts = [(0.0, 0.0), (x, y)]
    for _ in range(6):
        h += math.radians(15)
        x, y = x + 0.1 * math.cos(h), y + 0.1 * math.sin(h)
        pts.append((x, y))
    pts.append((x + 3 * math.cos(h), y + 3 * math.sin(h)))
    path, corners, la = lookahead_for(pts, lookahead_m=1.5)
    j = la.update(1.2)
    turned = corners.heading_rad[j] - corners.heading_rad[0]
    assert turned >= math.radians(45) - 1e-9 and corners.heading_rad[j - 1] - corners.heading_rad[0] < math.radians(45)


@given(st.lists(st.floats(0.0, 30.0), min_size=1, max_size=30))
def test_lookahead_target_is_ahead(ss: list[float]) -> None:
    path, corners, la = lookahead_for([(0, 0), (2, 0), (2, 0.1), (4, 0.1), (4, 3), (8, 3), (8, 3.3)])
    for s in sorted(ss):
        j = la.update(s)
        assert 1 <= j <= corners.path.num_poses - 1
        assert corners.arc_m[j] > min(s, path.length_m) or j == corners.path.num_poses - 1


def test_lookahead_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError, match="headings"):
        LookAhead((0.0, 1.0, 2.0), (0.0,), 1.0, 0.5)
    with pytest.raises(ValueError, match="lookahead_m"):
        LookAhead((0.0, 1.0), (0.0,), -1.0, 0.5)
    with pytest.raises(ValueError, match="sharp_bend_rad"):
        LookAhead((0.0, 1.0), (0.0,), 1.0, 0.0)


# ----------------------------------------------------------------------------- turn the part
def run_cue(cue, inputs, dt: float = 0.005, t0: float = 0.0):
    """``inputs``: a list of ``(seconds, direction, held, pushing)``; returns ``[(t, value, came_on)]``
    of every cycle at ``dt``."""
    out = []
    t = t0
    for seconds, direction, held, pushing in inputs:
        for _ in range(int(round(seconds / dt))):
            out.append((t, cue.update(direction, held, pushing, t), cue.came_on))
            t += dt
    return out


def test_turn_cue_comes_on_after_the_on_delay_and_once() -> None:
    from iiwa_comanip.layers.feedback import TurnCue

    cue = TurnCue(min_held=0.5, on_delay_s=0.3, off_delay_s=0.8)
    trace = run_cue(cue, [(0.2, 0, 0.0, True), (0.5, 1, 0.9, True)])
    on = [t for t, v, _ in trace if v is not None]
    assert on and on[0] == pytest.approx(0.2 + 0.3, abs=0.0051)           # asked from 0.2 s, on 0.3 s later
    assert all(v == "left" for t, v, _ in trace if t >= 0.5 - 1e-9)
    assert [t for t, _, came in trace if came] == [on[0]]                  # came_on exactly once
    cue.reset()
    trace = run_cue(cue, [(0.5, -1, 1.0, True)])
    assert trace[-1][1] == "right" and sum(c for _, _, c in trace) == 1


def test_turn_cue_needs_the_threshold_and_an_unbroken_ask() -> None:
    from iiwa_comanip.layers.feedback import TurnCue

    cue = TurnCue(min_held=0.5, on_delay_s=0.3, off_delay_s=0.8)
    assert all(v is None for _, v, _ in run_cue(cue, [(2.0, 1, 0.49, True)]))       # held too little
    assert all(v is None for _, v, _ in run_cue(cue, [(2.0, 1, math.nan, True)]))
    # asks of 0.25 s broken by one cycle that does not ask: never on
    pattern = [(0.25, 1, 1.0, True), (0.005, 0, 0.0, True)] * 8
    assert all(v is None for _, v, _ in run_cue(cue, pattern))


def test_turn_cue_is_off_while_the_operator_does_not_push() -> None:
    from iiwa_comanip.layers.feedback import TurnCue

    cue = TurnCue(min_held=0.5, on_delay_s=0.3, off_delay_s=0.8)
    assert all(v is None for _, v, _ in run_cue(cue, [(2.0, 1, 1.0, False)]))       # held, but nobody pushes
    trace = run_cue(cue, [(1.0, 1, 1.0, True), (2.0, 1, 1.0, False)])
    assert trace[int(1.0 / 0.005) - 1][1] == "left"
    off = [t for t, v, _ in trace if t > 1.0 and v is None]
    assert off and off[0] == pytest.approx(1.0 - 0.005 + 0.8, abs=0.0051)         # let go: off after the off-delay


def test_turn_cue_hysteresis_never_flickers_at_the_cycle_rate() -> None:
    """The band lets the part creep on every other cycle (held 1, 0, 1, 0 ...): the cue stays on; it goes off
    only after the band has held nothing back for the off-delay, then needs the on-delay again."""
    from iiwa_comanip.layers.feedback import TurnCue

    cue = TurnCue(min_held=0.5, on_delay_s=0.3, off_delay_s=0.8)
    run_cue(cue, [(0.5, 1, 1.0, True)])
    assert cue.value == "left"
    flicker = run_cue(cue, [(0.005, 1, 1.0, True), (0.005, 0, 0.0, True)] * 200, t0=0.5)
    assert all(v == "left" for _, v, _ in flicker) and not any(c for _, _, c in flicker)
    gap = run_cue(cue, [(0.75, 0, 0.0, True), (0.005, 1, 1.0, True), (0.75, 1, 0.3, True)], t0=2.5)
    assert all(v == "left" for _, v, _ in gap[:-10])                      # a short break: still on
    later = run_cue(cue, [(1.0, 0, 0.0, True)], t0=4.0)
    changes = [(v) for (_, v, _), (_, w, _) in zip(later, later[1:]) if v != w]
    assert later[-1][1] is None and len(changes) == 1                      # one switch off, none back
    again = run_cue(cue, [(0.2, 1, 1.0, True)], t0=5.0)
    assert all(v is None for _, v, _ in again)                             # back on only after the on-delay


def test_turn_cue_direction_change_and_validation() -> None:
    from iiwa_comanip.layers.feedback import TurnCue

    cue = TurnCue(min_held=0.5, on_delay_s=0.0, off_delay_s=0.5)
    assert cue.update(1, 1.0, True, 0.0) == "left" and cue.came_on            # no on-delay: at once
    assert cue.update(1, 1.0, True, 0.005) == "left" and not cue.came_on
    assert cue.update(-1, 1.0, True, 0.01) == "right" and cue.came_on         # the other way: a new cue
    cue.reset()
    assert cue.value is None and cue.update(0, 0.0, True, 0.02) is None
    for bad in ({"min_held": 0.0}, {"min_held": 1.5}, {"on_delay_s": -1.0}, {"off_delay_s": math.inf}):
        with pytest.raises(ValueError):
            TurnCue(**bad)

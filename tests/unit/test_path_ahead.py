"""Path layer: the look-ahead braking margin (walls ahead), the ray cast behind it and the post-limiter guard."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from iiwa_comanip.layers.path import Braking, Lane, Path
from test_path import point_in_lane, polylines

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

STRAIGHT = Path.from_poses([(0, 0, 0), (10, 0, 0)])
ELL = Path.from_poses([(0, 0, 0), (5, 0, 0), (5, 5, 0)])          # a 90 deg left bend at (5, 0)


# -------------------------------------------------------------------------------------- ray cast


def test_exit_distance_on_a_straight_lane() -> None:
    lane = Lane(STRAIGHT, 0.5)
    assert lane.exit_distance_m(2.0, 0.0, 1.0, 0.0) == pytest.approx(8.5)       # the end cap
    assert lane.exit_distance_m(2.0, 0.0, -1.0, 0.0) == pytest.approx(2.5)      # the start cap
    assert lane.exit_distance_m(2.0, 0.0, 0.0, 1.0) == pytest.approx(0.5)
    assert lane.exit_distance_m(2.0, 0.0, 1.0, 1.0) == pytest.approx(0.5 * math.sqrt(2.0))
    assert lane.exit_distance_m(2.0, 0.0, 0.0, 1.0, tolerance_m=0.01) == pytest.approx(0.51)
    assert lane.exit_distance_m(2.0, 0.4, 0.0, 1.0) == pytest.approx(0.1)
    assert lane.exit_distance_m(2.0, 2.0, 0.0, 1.0) == 0.0                       # outside: no free way


def test_exit_distance_sees_the_outer_wall_of_a_bend() -> None:
    lane = Lane(ELL, 0.5)
    # along the first segment toward the vertex: out through the outer disk at (5, 0)
    assert lane.exit_distance_m(4.0, 0.0, 1.0, 0.0) == pytest.approx(1.5)
    # the normal-at-closest-point margin sees 0.5 m to the wall here: the look-ahead sees the wall ahead
    assert lane.exit_distance_m(4.0, -0.4, 1.0, 0.0) == pytest.approx(1.0 + math.sqrt(0.25 - 0.16))
    # toward the inside of the bend the two capsules overlap: the ray goes on into the second one, out at its end cap
    assert lane.exit_distance_m(4.8, -0.2, 0.0, 1.0) == pytest.approx(5.2 + math.sqrt(0.25 - 0.04), abs=1e-9)


def test_a_ray_along_a_curved_wall_exits_after_about_sqrt_2_r_eps() -> None:
    lane = Lane(STRAIGHT, 0.25)
    # on the end cap, moving tangentially: the inflated cap lets it go sqrt(2 r eps + eps^2) further
    x, y = 10.0 + 0.25 * math.cos(0.3), 0.25 * math.sin(0.3)
    ux, uy = -math.sin(0.3), math.cos(0.3)
    eps = 0.01
    assert lane.exit_distance_m(x, y, ux, uy, tolerance_m=eps) == pytest.approx(math.sqrt(2 * 0.25 * eps + eps * eps))


@SETTINGS
@given(polylines(), st.floats(0.05, 1.0), st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.floats(-math.pi, math.pi),
       st.floats(-math.pi, math.pi), st.sampled_from([0.0, 0.01]), st.sampled_from([math.inf, 0.5, 2.0]))
# found by hypothesis: a middle pose 0.5 mm off the chord (the walls drop it); start on the wall, and the exit
@example(Path.from_poses([(0, 0, 0), (0.031, 0.0005, 0), (0.062, 0, 0)]), 0.5, 0.0, 1.0, 2.0, 0.0, 0.0, math.inf)
@example(Path.from_poses([(0, 0, 0), (0.031, 0.0005, 0), (0.062, 0, 0)]), 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, math.inf)
def test_exit_distance_is_sound_and_conservative(path: Path, d: float, s: float, r: float, a: float, th: float,
                                                 eps: float, horizon: float) -> None:
    """Every sampled point of the ray before the exit is inside the inflated lane; with the whole path in
    the window (horizon inf), just past the exit is outside the enforced one (the exit is the first one).

    The enforced lane is ``d - dev`` around ``Path.walls`` (the poses simplified to 1 mm, ``dev`` their
    deviation from the poses): never wider than d around the poses, so the first-exit check is made
    against the walls' polyline, and the start point is drawn within ``d - 2 dev`` of the poses."""
    lane = Lane(path, d)
    dev = path.walls.deviation_m
    x, y = point_in_lane(path, d - 2.0 * dev, s, r, a)
    lane.reset((x, y, 0.0))
    ux, uy = math.cos(th), math.sin(th)
    L = lane.exit_distance_m(x, y, ux, uy, tolerance_m=eps, horizon_m=horizon)
    R = d + eps
    top = min(L, horizon, 50.0)
    n = max(2, int(top / 0.01))
    for k in range(n + 1):
        t = top * k / n
        assert path.distance_to(x + t * ux, y + t * uy) <= R + 1e-9
    if horizon == math.inf:
        t = L + 1e-6
        assert path.walls.path.distance_to(x + t * ux, y + t * uy) > R - dev - 1e-9


# -------------------------------------------------------------------------------------- braking


AHEAD = Braking(1.0, math.inf, 0.0, ahead_tolerance_m=0.01)


def test_braking_ahead_slows_the_approach_to_the_end_cap() -> None:
    """Backward toward the start cap (no end braking there): the ray sees the cap 1.5 m (+ eps) away."""
    lane = Lane(STRAIGHT, 0.5, braking=AHEAD)
    lane.reset((1.0, 0.0, 0.0))
    out = lane.step((1.0, 0.0, 0.0), (-2.0, 0.0, 0.0), 0.005)
    # free way 1.5 + 0.01 m -> v <= sqrt(2 a L); the normal-only margin would let 2 m/s through
    assert out.limited and out.twist[0] == pytest.approx(-math.sqrt(2.0 * 1.51), rel=1e-9)
    normal_only = Lane(STRAIGHT, 0.5, braking=Braking(1.0, math.inf, 0.0))
    normal_only.reset((1.0, 0.0, 0.0))
    assert normal_only.step((1.0, 0.0, 0.0), (-2.0, 0.0, 0.0), 0.005).twist == (-2.0, 0.0, 0.0)


def test_end_braking_stops_at_the_destination_before_the_end_cap() -> None:
    """Toward the end, the end braking stops at the last pose (1 m), stricter than the end cap (1.51 m)."""
    lane = Lane(STRAIGHT, 0.5, braking=AHEAD)
    lane.reset((9.0, 0.0, 0.0))
    out = lane.step((9.0, 0.0, 0.0), (2.0, 0.0, 0.0), 0.005)
    assert out.limited and out.twist[0] == pytest.approx(math.sqrt(2.0 * 1.0), rel=1e-9)


def test_braking_ahead_lets_the_platform_slide_along_a_curved_wall() -> None:
    """On the end cap, pushed around it: slow (the tangent ray leaves the inflated cap soon) but not blocked."""
    lane = Lane(STRAIGHT, 0.25, braking=AHEAD)
    x, y = 10.0 + 0.249 * math.cos(0.3), 0.249 * math.sin(0.3)
    lane.reset((x, y, 0.0))
    out = lane.step((x, y, 0.0), (-math.sin(0.3), math.cos(0.3), 0.0), 0.005)
    speed = math.hypot(*out.twist[:2])
    chord = math.sqrt(0.26**2 - 0.249**2)             # the tangent ray's way out of the inflated cap
    assert speed == pytest.approx(math.sqrt(2 * 1.0 * chord), rel=1e-6)
    assert 0.3 < speed < 1.0


def test_braking_ahead_is_the_stopping_model_of_the_braking() -> None:
    b = Braking(0.64, 3.0, 0.03, ahead_tolerance_m=0.0)
    lane = Lane(STRAIGHT, 0.5, braking=b)
    lane.reset((2.0, 0.0, 0.0))
    v = lane.step((2.0, 0.0, 0.0), (-3.0, 0.0, 0.0), 0.005).twist[0]    # toward the start cap, 2.5 m
    assert -3.0 < v < 0.0
    assert b.stopping_distance_m(v) == pytest.approx(2.5, rel=1e-9)


@pytest.mark.parametrize("bad", [-0.01, math.nan, math.inf])
def test_bad_tolerance(bad: float) -> None:
    with pytest.raises(ValueError, match="ahead_tolerance_m"):
        Braking(1.0, ahead_tolerance_m=bad)


def follow(path: Path, d: float, braking: Braking, lane_braking: Braking | None, pose: tuple[float, float],
           rng: random.Random, cycles: int, decel: float, delay: int, guard: bool) -> float:
    """A double-integrator platform: its velocity moves toward the command of ``delay`` cycles ago by at
    most ``decel * dt`` per cycle (a vector limit). The command is the lane's V_p, or, with ``guard``,
    a slow limiter (0.8 m/s^2) following V_p, then the lane's guard with ``braking``. Returns the
    worst distance to the path."""
    dt = 0.005
    lane = Lane(path, d, braking=lane_braking)
    x, y = pose
    lane.reset((x, y, 0.0))
    vx = vy = 0.0
    lx = ly = 0.0                       # the slow limiter's state
    queue = [(0.0, 0.0)] * delay
    V = (rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), 0.0)
    worst = 0.0
    for _ in range(cycles):
        if rng.random() < 0.02:
            V = (rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), 0.0)
        cx, cy, _ = lane.step((x, y, 0.0), V, dt).twist
        if guard:
            ex, ey = cx - lx, cy - ly
            n = math.hypot(ex, ey)
            g = min(1.0, 0.8 * dt / n) if n > 0.0 else 0.0
            lx, ly = lx + g * ex, ly + g * ey
            (lx, ly, _), _clipped = lane.guard((x, y, 0.0), (lx, ly, 0.0), dt, braking)
            cx, cy = lx, ly
        queue.append((cx, cy))
        tx, ty = queue.pop(0)
        ex, ey = tx - vx, ty - vy
        n = math.hypot(ex, ey)
        g = min(1.0, decel * dt / n) if n > 0.0 else 0.0
        vx, vy = vx + g * ex, vy + g * ey
        x += vx * dt
        y += vy * dt
        worst = max(worst, path.distance_to(x, y))
    return worst


@SETTINGS
@given(polylines(), st.floats(0.1, 1.0), st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.floats(-math.pi, math.pi),
       st.integers(0, 2**32 - 1), st.floats(1.0, 3.0), st.integers(0, 6))
def test_a_lagging_platform_with_finite_decel_stays_in_the_lane(path: Path, d: float, s: float, r: float, a: float,
                                                                 seed: int, decel: float, delay: int) -> None:
    """Random pushes on random polylines (hairpins, sharp bends, end caps): V_p (lane with the look-ahead
    margin of the slow limiter) -> a slow limiter -> the lane's guard with the platform's braking -> a
    platform that follows with a lag of ``delay`` cycles and a finite deceleration ``decel``: it never
    leaves the lane by more than the tolerance (+1 mm)."""
    eps = 0.005
    lane_b = Braking(0.64, math.inf, 0.03, ahead_tolerance_m=eps)
    guard_b = Braking(0.8 * decel, math.inf, (delay + 1) * 0.005, ahead_tolerance_m=eps)
    worst = follow(path, d, guard_b, lane_b, point_in_lane(path, d, s, r, a), random.Random(seed), 300, decel,
                   delay, guard=True)
    assert worst <= d + eps + 1e-3

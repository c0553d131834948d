"""Path management layer (eq. 12-27): lane invariants, segment tracking, paper mode, braking margin."""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from iiwa_comanip.errors import PathError, StartRefused
from iiwa_comanip.layers.path import Braking, Lane, OutsideLaneError, Path
from iiwa_comanip.limiter import stopping_distance_m

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ----------------------------------------------------------------------------------- strategies


@st.composite
def polylines(draw: st.DrawFn) -> Path:
    """Random polylines with sharp bends, hairpins (turns near +-180 deg) and very short segments."""
    n = draw(st.integers(2, 7))
    heading = draw(st.floats(-math.pi, math.pi))
    x = draw(st.floats(-5, 5))
    y = draw(st.floats(-5, 5))
    poses = [(x, y, heading)]
    for _ in range(n - 1):
        length = draw(st.one_of(st.floats(0.01, 0.05), st.floats(0.05, 3.0)))
        poses.append((poses[-1][0] + length * math.cos(heading), poses[-1][1] + length * math.sin(heading), heading))
        sharp = st.sampled_from([math.radians(a) for a in (-178, 178, 120, -110, 90)])
        turn = draw(st.one_of(st.floats(-3.1, 3.1), sharp))
        heading += turn
    return Path.from_poses(poses)


def point_in_lane(path: Path, d: float, s_frac: float, off_r: float, off_a: float) -> tuple[float, float]:
    """A point inside the lane of half-width ``d``: within ``0.999 (d - 2 delta)`` of the path point at
    ``s_frac`` of its length, ``delta`` the walls' deviation from the poses (the enforced lane is
    ``d - delta`` around the walls, which are within ``delta`` of that point)."""
    px, py = path.point_at(s_frac * path.length_m)
    r = 0.999 * (d - 2.0 * path.walls.deviation_m) * off_r
    return px + r * math.cos(off_a), py + r * math.sin(off_a)


def advance(pose: tuple[float, float, float], twist: tuple[float, float, float],
            dt: float) -> tuple[float, float, float]:
    """p + map_R_base (vx, vy) dt, yaw + wz dt."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    return (x + (c * twist[0] - s * twist[1]) * dt, y + (s * twist[0] + c * twist[1]) * dt, yaw + twist[2] * dt)


unit = st.floats(0.0, 1.0)
angle = st.floats(-math.pi, math.pi)
half_width = st.floats(0.05, 1.0)
twist = st.tuples(st.floats(-2.0, 2.0), st.floats(-2.0, 2.0), st.floats(-1.0, 1.0))
dts = st.floats(0.001, 0.2)
modes = st.sampled_from(["projection", "paper"])
brakings = st.one_of(st.none(), st.builds(Braking, st.floats(0.2, 3.0), st.sampled_from([math.inf, 5.0, 20.0]),
                                          st.floats(0.0, 0.05)))


# ------------------------------------------------------------------------------------------ Path


def test_path_precomputes_geometry() -> None:
    p = Path.from_poses([(0, 0, 0), (3, 0, 0), (3, 4, 1.0)])
    assert p.num_poses == 3 and p.num_segments == 2
    assert p.length_m == pytest.approx(7.0)
    assert p.segment_start_m(1) == pytest.approx(3.0)
    assert p.segment_direction(1) == pytest.approx((0.0, 1.0))
    assert p.point_at(5.0) == pytest.approx((3.0, 2.0))
    assert p.point_at(-1.0) == (0.0, 0.0) and p.point_at(99.0) == pytest.approx((3.0, 4.0))
    assert p.turn_angles_rad() == pytest.approx((math.pi / 2,))
    assert p.distance_to(1.5, -0.5) == pytest.approx(0.5)
    assert p.distance_to(4.0, 5.0) == pytest.approx(math.sqrt(2))   # beyond the end: distance to the end point
    assert p.closest(2.0, 1.0)[0] == 0   # tie between both segments goes to the lower index


def test_reversed_route() -> None:
    p = Path.from_poses([(0, 0, 0.0), (3, 0, 0.5), (3, 4, math.pi / 2)])
    r = p.reversed()
    assert [q[:2] for q in r.poses] == [(3, 4), (3, 0), (0, 0)]
    assert [q[2] for q in r.poses] == pytest.approx([-math.pi / 2, 0.5 - math.pi, math.pi])
    assert r.length_m == pytest.approx(p.length_m)
    assert r.turn_angles_rad() == pytest.approx((-math.pi / 2,))
    for a, b in zip(r.reversed().poses, p.poses):
        assert a == pytest.approx(b, abs=1e-12)


@pytest.mark.parametrize(("poses", "index", "words"), [
    ([(0, 0, 0)], None, "at least 2 poses"),
    ([], None, "at least 2 poses"),
    ([(0, 0, 0), (1, 0, 0), (1, 0, 0.3)], 2, "same position as pose 1"),
    ([(0, 0, 0), (1, 0, 0), (1 + 1e-7, 0, 0)], 2, "same position"),
    ([(0, 0, 0), (math.nan, 0, 0)], 1, "x = nan"),
    ([(0, 0, 0), (1, 0, 0), (2, math.inf, 0)], 2, "y = inf"),
    ([(0, 0, math.nan), (1, 0, 0)], 0, "yaw = nan"),
    ([(0, 0, 0), (1, 0)], 1, "expected 3 values"),
    ([(0, 0, 0), ("a", 0, 0)], 1, "expected (x [m], y [m], yaw [rad]) numbers"),
])
def test_bad_paths_name_the_pose(poses: list, index: int | None, words: str) -> None:
    with pytest.raises(PathError) as exc:
        Path.from_poses(poses)
    assert exc.value.pose_index == index
    assert words in str(exc.value)
    if index is not None:
        assert f"pose {index}" in str(exc.value)


def test_non_consecutive_duplicates_allowed() -> None:
    loop = Path.from_poses([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 0, 0)])
    assert loop.num_segments == 3


@pytest.mark.parametrize("bad", [0.0, -0.1, math.nan, math.inf])
def test_bad_half_width(bad: float) -> None:
    p = Path.from_poses([(0, 0, 0), (1, 0, 0)])
    with pytest.raises(PathError, match="half_width_m") as exc:
        Lane(p, bad)
    assert exc.value.key == "half_width_m"


def test_bad_lane_options() -> None:
    p = Path.from_poses([(0, 0, 0), (1, 0, 0)])
    with pytest.raises(PathError, match="mode"):
        Lane(p, 0.2, mode="literal")  # type: ignore[arg-type]
    with pytest.raises(PathError, match="arrival_radius_m"):
        Lane(p, 0.2, arrival_radius_m=0.0)
    with pytest.raises(ValueError, match="decel_m_s2"):
        Braking(0.0)
    with pytest.raises(ValueError, match="jerk_m_s3"):
        Braking(1.0, math.nan)
    with pytest.raises(ValueError, match="latency_s"):
        Braking(1.0, latency_s=-1.0)
    lane = Lane(p, 0.2)
    with pytest.raises(ValueError, match="dt_s"):
        lane.step((0, 0, 0), (0.1, 0, 0), 0.0)


# ------------------------------------------------------------------------------------ start/reset


def test_reset_refuses_outside_and_picks_first_segment() -> None:
    loop = Path.from_poses([(0, 0, 0), (2, 0, 0), (2, 2, 0), (0.1, 0.1, 0)])   # closed route
    lane = Lane(loop, 0.3)
    assert lane.contains(0.05, 0.0) and not lane.contains(1.3, 0.5)
    assert lane.reset((0.05, 0.0, 0.0)) == 0        # near the start AND the end: the start wins
    with pytest.raises(OutsideLaneError) as exc:
        lane.reset((1.3, 0.5, 0.0))
    assert isinstance(exc.value, StartRefused)
    assert exc.value.deviation_m == pytest.approx(0.5) and "outside the lane" in str(exc.value)
    assert exc.value.enforced_half_width_m == lane.enforced_half_width_m == 0.3   # walls are the poses
    assert "0.200 m outside the lane of half-width 0.300 m" in str(exc.value)
    with pytest.raises(OutsideLaneError):
        lane.reset((math.nan, 0.0, 0.0))
    assert lane.reset((1.0, 1.1, 0.0)) == 2           # only the closing segment is near
    assert lane.reset((0.3, 0.1, 0.0)) == 0           # near segments 0 and 2: the lowest index
    assert lane.reset((0.3, 0.1, 0.0), segment=2) == 2  # unless told


def test_refused_start_names_the_enforced_lane() -> None:
    """Walls 0.5 mm off the poses (a 0.5 mm dent at (2, -0.0005) is dropped from them): the enforced lane
    is d - 0.5 mm; a start 0.2998 m from the path is refused and the message says by how much, not
    '0.300 m outside the lane of half-width 0.300 m'."""
    path = Path.from_poses([(0, 0, 0), (2, -0.0005, 0), (4, 0, 0)])
    lane = Lane(path, 0.3)
    assert path.walls.pose_index == (0, 2) and path.walls.deviation_m == pytest.approx(0.0005)
    assert lane.enforced_half_width_m == pytest.approx(0.2995)
    with pytest.raises(OutsideLaneError) as exc:
        lane.reset((0.0, 0.2998, 0.0))
    assert exc.value.half_width_m == 0.3 and exc.value.enforced_half_width_m == pytest.approx(0.2995)
    assert ("0.2998 m from the path, 0.30 mm outside the lane of half-width 0.300 m (0.2995 m enforced"
            in str(exc.value))


# -------------------------------------------------------------------------------- lane invariants


@SETTINGS
@given(polylines(), half_width, unit, unit, angle, angle, twist, dts, modes, brakings)
def test_one_step_stays_in_lane_and_never_adds_motion(path: Path, d: float, s: float, r: float, a: float,
                                                      yaw: float, V_f: tuple[float, float, float], dt: float,
                                                      mode: str, braking: Braking | None) -> None:
    lane = Lane(path, d, mode=mode, braking=braking)  # type: ignore[arg-type]
    x, y = point_in_lane(path, d, s, r, a)
    lane.reset((x, y, yaw))
    out = lane.step((x, y, yaw), V_f, dt)
    nx, ny, _ = advance((x, y, yaw), out.twist, dt)
    assert path.distance_to(nx, ny) <= d + 1e-9
    assert math.hypot(out.twist[0], out.twist[1]) <= math.hypot(V_f[0], V_f[1]) + 1e-12
    assert out.twist[2] == V_f[2]
    assert 0.0 <= out.progress <= 1.0 and out.next_index == out.segment + 1
    # the deviation is measured to the walls' polyline, within its deviation (<= 1 mm) of the poses'
    assert out.deviation_m == pytest.approx(path.distance_to(x, y), abs=path.walls.deviation_m + 1e-12)
    if not out.limited:
        assert out.twist == V_f


@SETTINGS
@given(polylines(), half_width, unit, unit, angle, st.integers(0, 2**32 - 1), modes, brakings)
def test_random_walk_never_leaves_the_lane(path: Path, d: float, s: float, r: float, a: float, seed: int,
                                           mode: str, braking: Braking | None) -> None:
    """Many cycles with random operator pushes, and sometimes a straight shove: deviation <= d at bends too."""
    rng = random.Random(seed)
    lane = Lane(path, d, mode=mode, braking=braking)  # type: ignore[arg-type]
    pose = (*point_in_lane(path, d, s, r, a), rng.uniform(-math.pi, math.pi))
    lane.reset(pose)
    V = (rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), rng.uniform(-0.5, 0.5))
    for _ in range(150):
        if rng.random() < 0.1:
            V = (rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), rng.uniform(-0.5, 0.5))
        dt = rng.choice((0.005, 0.02, 0.1))
        out = lane.step(pose, V, dt)
        assert math.hypot(out.twist[0], out.twist[1]) <= math.hypot(V[0], V[1]) + 1e-12
        pose = advance(pose, out.twist, dt)
        assert path.distance_to(pose[0], pose[1]) <= d + 1e-9


@SETTINGS
@given(polylines(), half_width, unit, angle, st.floats(1.05, 3.0), angle, twist, dts, modes)
def test_outside_the_lane_distance_does_not_grow(path: Path, d: float, s: float, a: float, k: float, yaw: float,
                                                 V_f: tuple[float, float, float], dt: float, mode: str) -> None:
    """After a localisation jump outside the lane, the platform may only move so that its distance does not grow."""
    px, py = path.point_at(s * path.length_m)
    x, y = px + k * d * math.cos(a), py + k * d * math.sin(a)
    dev = path.distance_to(x, y)
    lane = Lane(path, d, mode=mode)  # type: ignore[arg-type]
    out = lane.step((x, y, yaw), V_f, dt)
    nx, ny, _ = advance((x, y, yaw), out.twist, dt)
    # held against the walls' polyline (within delta <= 1 mm of the poses', so 2 delta here)
    assert path.distance_to(nx, ny) <= max(d, dev) + 2 * path.walls.deviation_m + 1e-9
    assert math.hypot(out.twist[0], out.twist[1]) <= math.hypot(V_f[0], V_f[1]) + 1e-12


def test_slides_along_the_wall() -> None:
    """Projection mode: a diagonal push at the wall keeps its component along the wall."""
    lane = Lane(Path.from_poses([(0, 0, 0), (10, 0, 0)]), 0.25)
    out = lane.step((2.0, 0.25, 0.0), (0.5, 0.5, 0.1), 0.005)
    assert out.limited
    assert out.twist == pytest.approx((0.5, 0.0, 0.1), abs=1e-9)
    # the same push in a base rotated by 90 deg: base x is map y
    out = lane.step((2.0, 0.25, math.pi / 2), (0.5, -0.5, 0.0), 0.005)
    assert out.twist == pytest.approx((0.0, -0.5, 0.0), abs=1e-9)
    free = lane.step((2.0, 0.0, 0.0), (0.5, 0.5, 0.0), 0.005)
    assert not free.limited and free.twist == (0.5, 0.5, 0.0)


def test_bad_inputs_do_not_move() -> None:
    lane = Lane(Path.from_poses([(0, 0, 0), (10, 0, 0)]), 0.25)
    assert lane.step((1.0, 0.0, 0.0), (math.nan, 0.0, 0.0), 0.005).twist == (0.0, 0.0, 0.0)
    good = lane.step((3.0, 0.1, 0.0), (0.2, 0.0, 0.0), 0.005)
    bad = lane.step((math.inf, 0.0, 0.0), (0.2, 0.0, 0.0), 0.005)
    assert bad.twist == (0.0, 0.0, 0.0) and bad.limited
    assert (bad.progress, bad.deviation_m, bad.segment) == (good.progress, good.deviation_m, good.segment)


# ----------------------------------------------------------------------------------- tracking


def push_along(lane: Lane, pose: tuple[float, float, float], speed: float, dt: float, max_steps: int,
               inputs: list[tuple[tuple[float, float, float], tuple[float, float, float]]] | None = None):
    """The operator pushes toward a point of the path 0.8 d ahead of the progress (pure pursuit; a longer
    look-ahead on a hairpin thinner than the lane aims at the return strand beside the platform),
    and lets go within half the arrival radius of the last pose once at the end of the route (then the
    platform stands: arrival). ``inputs``: gets each cycle's ``(pose, V_f)`` (the pose of the last
    one is where it arrived)."""
    path = lane.path
    fx, fy = path.poses[-1][:2]
    history = []
    for _ in range(max_steps):
        s = lane.observe(pose).progress_m    # the tracking of step() sees the same pose again
        tx, ty = path.point_at(s + 0.8 * lane.half_width_m)
        ex, ey = tx - pose[0], ty - pose[1]
        n = math.hypot(ex, ey)
        ux, uy = (ex / n, ey / n) if n > 1e-9 else (0.0, 0.0)
        c, si = math.cos(pose[2]), math.sin(pose[2])
        at_end = path.length_m - s <= lane.half_width_m + 0.5 * lane.arrival_radius_m
        v = 0.0 if at_end and math.hypot(fx - pose[0], fy - pose[1]) < 0.5 * lane.arrival_radius_m else speed
        V = (v * (c * ux + si * uy), v * (-si * ux + c * uy), 0.3 if v else 0.0)
        if inputs is not None:
            inputs.append((pose, V))
        out = lane.step(pose, V, dt)
        history.append(out)
        if out.arrived:
            break
        pose = advance(pose, out.twist, dt)
        assert path.distance_to(pose[0], pose[1]) <= lane.half_width_m + 1e-9
    return history


@settings(max_examples=30, deadline=None)
@given(polylines(), st.floats(0.1, 0.6), unit, angle, angle)
def test_pushing_along_the_path_makes_monotonic_progress_and_arrives(path: Path, d: float, r: float, a: float,
                                                                     yaw: float) -> None:
    lane = Lane(path, d, arrival_radius_m=0.15)
    x, y = point_in_lane(path, d, 0.0, r, a)
    lane.reset((x, y, yaw))
    dt, speed = 0.02, 0.6
    steps = int(3 * (path.length_m + 2 * d) / (speed * dt)) + 200
    hist = push_along(lane, (x, y, yaw), speed, dt, steps)
    assert hist[-1].arrived, f"stalled at segment {hist[-1].segment}, progress {hist[-1].progress:.3f}"
    assert hist[-1].progress == 1.0 and hist[-1].progress_m == path.length_m
    for prev, cur in zip(hist, hist[1:]):
        assert cur.progress_m >= prev.progress_m, path.poses
        assert cur.progress >= prev.progress, path.poses
        # the projection moves with the platform: never more than the window per tracking (two a cycle here)
        assert abs(cur.tracked_m - prev.tracked_m) <= 4 * d + 1e-9


@settings(max_examples=40, deadline=None)
@given(st.floats(0.02, 0.55), st.floats(0.0, 1.0), st.sampled_from(["projection", "paper"]))
def test_tracking_never_skips_across_a_hairpin(w: float, frac: float, mode: str) -> None:
    """Strands w apart (lanes overlap); pushed along strand 1 closer to strand 2 than to strand 1,
    the tracked segment stays on strand 1 until the platform is near the bottom of the U."""
    d = 0.3
    L = 4.0
    path = Path.from_poses([(0, 0, 0), (L, 0, 0), (L, w, math.pi / 2), (0, w, math.pi)])
    lane = Lane(path, d, mode=mode)  # type: ignore[arg-type]
    y0 = min(d, w) * (0.5 + 0.49 * frac)          # at or past mid-way toward strand 2 (w - y0 <= y0)
    pose = (0.2, y0, 0.0)
    assert lane.reset(pose) == 0
    for _ in range(600):
        out = lane.step(pose, (0.8, 0.0, 0.0), 0.01)
        if pose[0] < L - d:
            assert out.segment == 0, f"jumped to segment {out.segment} at x = {pose[0]:.3f}"
            assert out.progress_m <= pose[0] + 1e-9
        pose = advance(pose, out.twist, 0.01)
    if mode == "projection":
        assert pose[0] > L - d    # reached the bottom of the U


def walk(lane: Lane, a: tuple[float, float], b: tuple[float, float], step_m: float = 0.01):
    """Observe the platform moving in a straight line from a to b; the last PathStep."""
    n = max(1, int(math.hypot(b[0] - a[0], b[1] - a[1]) / step_m))
    for k in range(1, n + 1):
        out = lane.observe((a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n))
    return out


def test_tracking_is_local() -> None:
    """A platform seen 3.5 m further at once (a localisation jump) is not tracked there in one cycle:
    the projection moves at most the window (2 d) per cycle toward it."""
    path = Path.from_poses([(0, 0, 0), (5, 0, 0), (5, 5, 0)])
    lane = Lane(path, 0.5)
    lane.reset((1.0, 0.4, 0.0))
    assert lane.observe((4.5, 0.3)).tracked_m == pytest.approx(2.0)
    assert lane.observe((4.5, 0.3)).tracked_m == pytest.approx(3.0)
    assert lane.observe((4.5, 0.3)).tracked_m == pytest.approx(4.0)
    assert lane.observe((4.5, 0.3)).tracked_m == pytest.approx(4.5)


def test_inner_corner_advances_and_progress_jumps_forward() -> None:
    path = Path.from_poses([(0, 0, 0), (5, 0, 0), (5, 5, 0)])
    lane = Lane(path, 0.5)
    lane.reset((1.0, 0.4, 0.0))
    out = walk(lane, (1.0, 0.4), (4.4, 0.3))
    assert out.segment == 0 and out.progress_m == pytest.approx(4.4)     # 0.6 m from segment 1: not in its lane
    out = walk(lane, (4.4, 0.3), (4.6, 0.3))    # inside the bend, in the lane of segment 1: progress jumps forward
    assert out.segment == 1 and out.progress_m == pytest.approx(5.3) and out.tracked_m == pytest.approx(5.3)
    out = walk(lane, (4.6, 0.3), (4.7, 0.4))
    assert out.segment == 1 and out.progress_m == pytest.approx(5.4) and out.tracked_m == pytest.approx(5.4)
    out = walk(lane, (4.7, 0.4), (4.5, -0.2))   # pulled back: the projection goes back, the progress does not
    assert out.segment == 0 and out.tracked_m == pytest.approx(4.5) and out.progress_m == pytest.approx(5.4)
    lane.reset((4.5, -0.2, 0.0))
    assert lane.segment == 0
    out = lane.observe((5.3, -0.3))    # the outer wedge: past the end of 0, before the start of 1: the vertex
    assert out.progress_m == pytest.approx(5.0)


def test_arrival_needs_the_end_of_the_route_and_a_stop() -> None:
    loop = Path.from_poses([(0, 0, 0), (3, 0, 0), (3, 3, 0), (0.0, 0.3, 0)])
    lane = Lane(loop, 0.4, arrival_radius_m=0.2, arrival_speed_m_s=0.05)
    lane.reset((0.0, 0.1, 0.0))
    out = lane.step((0.0, 0.1, 0.0), (0.0, 0.0, 0.0), 0.005)
    assert not out.arrived and out.segment == 0     # near the end pose, but at the start of the route
    lane.reset((1.5, 1.65, 0.0), segment=2)
    out = lane.step((0.05, 0.35, 0.0), (0.3, 0.0, 0.0), 0.005)
    assert not out.arrived                          # at the destination, but moving at 0.3 m/s
    assert not lane.step((0.05, 0.35, 0.0), (0.0, 0.0, 0.0), 0.005, speed_m_s=0.2).arrived   # still rolling
    out = lane.step((0.05, 0.35, 0.0), (0.0, 0.0, 0.0), 0.005, speed_m_s=0.04)
    assert out.arrived and out.progress == 1.0 and out.progress_m == loop.length_m
    # latched: moving off again keeps ARRIVED and 100 %
    later = lane.observe((0.3, 0.3))
    assert later.arrived and later.progress == 1.0


@pytest.mark.parametrize("offset", [0.0, 0.1, -0.3])
def test_end_braking_stops_at_the_last_pose(offset: float) -> None:
    """Pushed hard along the path at the destination, a platform that follows the command with the
    braking's deceleration stops at the line through the last pose (not in the end cap d further);
    then pushed toward the last pose it slides along that line and arrives there."""
    b = Braking(0.64, 3.0, 0.03, ahead_tolerance_m=0.005)
    lane = Lane(Path.from_poses([(0, 0, 0), (4, 0, 0)]), 0.5, braking=b, arrival_radius_m=0.1)
    dt = 0.005
    pose = (2.0, offset, 0.0)
    lane.reset(pose)
    vx = vy = 0.0
    furthest = 0.0
    for k in range(4000):
        fx, fy = 4.0 - pose[0], -pose[1]
        push = (1.0, 0.0) if k < 2000 else (fx / math.hypot(fx, fy) * 0.3, fy / math.hypot(fx, fy) * 0.3)
        if math.hypot(fx, fy) < 0.05:
            push = (0.0, 0.0)                                   # the operator lets go
        out = lane.step(pose, (*push, 0.0), dt, speed_m_s=math.hypot(vx, vy))
        if out.arrived:
            break
        # the drives follow with a finite deceleration (a vector limit)
        ex, ey = out.twist[0] - vx, out.twist[1] - vy
        n = math.hypot(ex, ey)
        g = min(1.0, 0.64 * dt / n) if n > 0.0 else 0.0
        vx, vy = vx + g * ex, vy + g * ey
        pose = (pose[0] + vx * dt, pose[1] + vy * dt, 0.0)
        furthest = max(furthest, pose[0])
        if k == 1999:
            assert abs(pose[0] - 4.0) < 0.01 and vx < 1e-3       # stopped at the line, not in the end cap
    assert out.arrived and out.progress == 1.0
    assert math.hypot(pose[0] - 4.0, pose[1]) <= 0.1
    assert furthest <= 4.0 + 0.01


def test_end_braking_leaves_motion_along_the_end_line_free() -> None:
    lane = Lane(Path.from_poses([(0, 0, 0), (4, 0, 0)]), 0.5, braking=Braking(1.0, math.inf, 0.0))
    lane.reset((3.9, 0.0, 0.0))
    lane.observe((4.0, 0.3))
    out = lane.step((4.0, 0.3, 0.0), (0.5, -0.3, 0.0), 0.005)   # at the line: forward removed, sideways kept
    assert out.limited and out.twist == pytest.approx((0.0, -0.3, 0.0), abs=1e-9)
    back = lane.step((4.0, 0.3, 0.0), (-0.5, 0.0, 0.0), 0.005)
    assert not back.limited


# --------------------------------------------------------------------------------- paper mode


def test_paper_mode_literal_defect_stops_progress_on_long_segments() -> None:
    """Eq. 23 read literally bounds the L-frame x by d: pushed along a 5 m segment, the platform
    stops d from the segment's first pose. The projection mode goes all the way."""
    path = Path.from_poses([(0, 0, 0), (5, 0, 0)])
    for mode, expected in (("paper", 0.25), ("projection", 5.25)):    # projection: up to the end cap
        lane = Lane(path, 0.25, mode=mode)  # type: ignore[arg-type]
        pose = (0.0, 0.0, 0.0)
        lane.reset(pose)
        for _ in range(2000):
            out = lane.step(pose, (1.0, 0.0, 0.0), 0.005)
            pose = advance(pose, out.twist, 0.005)
        assert pose[0] == pytest.approx(expected, abs=0.006)


def test_paper_mode_holds_the_offending_axis_only() -> None:
    lane = Lane(Path.from_poses([(0, 0, 0), (0, 5, 0)]), 0.25, mode="paper")   # segment along map +y
    # L frame: x along map +y, y along map -x. Near the right wall (map x = 0.24 -> L y = -0.24).
    out = lane.step((0.24, 0.1, 0.0), (0.4, 0.4, 0.0), 0.05)   # map displacement (0.02, 0.02)
    assert out.limited
    assert out.twist == pytest.approx((0.0, 0.4, 0.0))          # L-y held, L-x passes


# ------------------------------------------------------------------------------------ braking


def test_braking_speed_is_the_limiter_model() -> None:
    b = Braking(1.5, 10.0, 0.03)
    for D in (0.01, 0.3, 2.0):
        assert stopping_distance_m(b.max_speed_m_s(D), 1.5, 10.0, 0.03) == pytest.approx(D)
    assert Braking(2.0).max_speed_m_s(0.25) == pytest.approx(1.0)    # v^2/(2a) = 0.25
    assert b.max_speed_m_s(0.0) == 0.0 and b.max_speed_m_s(-1.0) == 0.0


def test_braking_limits_only_the_component_toward_the_wall() -> None:
    b = Braking(1.0, math.inf, 0.0)
    lane = Lane(Path.from_poses([(0, 0, 0), (10, 0, 0)]), 0.5, braking=b)
    out = lane.step((2.0, 0.42, 0.0), (0.8, 1.0, 0.0), 0.005)     # margin 0.08 m -> v_toward <= 0.4
    assert out.limited
    assert out.twist[0] == pytest.approx(0.8)
    assert out.twist[1] == pytest.approx(math.sqrt(2 * 1.0 * 0.08))
    away = lane.step((2.0, 0.42, 0.0), (0.8, -1.0, 0.0), 0.005)   # away from the wall: untouched
    assert not away.limited and away.twist == (0.8, -1.0, 0.0)
    centre = lane.step((2.0, 0.0, 0.0), (0.0, -2.0, 0.0), 0.005)  # on the centre line: both walls 0.5 m away
    assert centre.twist[1] == pytest.approx(-1.0)


@pytest.mark.parametrize("with_braking", [True, False])
def test_braking_margin_keeps_a_decelerating_platform_inside(with_braking: bool) -> None:
    """A platform whose velocity can change by at most a*dt per cycle, shoved at the wall at 1 m/s:
    with the margin it stops inside the lane; without it it overshoots by about v^2/(2a)."""
    a, dt, d = 1.0, 0.005, 0.5
    lane = Lane(Path.from_poses([(0, 0, 0), (20, 0, 0)]), d,
                braking=Braking(a, math.inf, 0.0) if with_braking else None)
    x, y, vy = 1.0, 0.0, 1.0          # moving toward the left wall at 1 m/s already
    worst = 0.0
    for _ in range(600):
        cmd = lane.step((x, y, 0.0), (0.0, 1.0, 0.0), dt).twist[1]
        vy += max(-a * dt, min(a * dt, cmd - vy))
        y += vy * dt
        worst = max(worst, y)
    if with_braking:
        assert worst <= d + 0.01
    else:
        assert worst > d + 0.3

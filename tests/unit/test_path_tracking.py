"""Issue #12: tracking, progress, arrival and the lane as properties of the polyline, not of its sampling.

Random polylines (sharp bends, hairpins, short segments) and random resamplings of them (collinear
poses inserted at random, or a pose every 0.02-20 m along each segment): the same simplified polyline,
the same lane, the same run; monotone progress; arrival at the same place; the lane invariant d.
The spatial index against brute force; the regressions of the issue (the 107 deg bend, the dense
paper route, one collinear pose before the sharp bend, paths that come back by themselves); a path
of 100 000 poses.
"""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from iiwa_comanip.layers.path import SIMPLIFY_TOLERANCE_M, Braking, Lane, Path
from iiwa_comanip.pathfile import load_path
from iiwa_comanip.resources import config_dir
from test_path import advance, point_in_lane, push_along

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
PAPER = load_path(config_dir() / "paths" / "paper_route.toml").path
STRAIGHT_DEMO = load_path(config_dir() / "paths" / "straight_demo.toml").path


# ----------------------------------------------------------------------------------- strategies


@st.composite
def routes(draw: st.DrawFn) -> Path:
    """Random polylines with sharp bends, hairpins and short segments; every bend at least 0.6 deg
    (a smaller one is, to the micrometre, a collinear pose: the resampling tests compare exactly)."""
    n = draw(st.integers(2, 7))
    heading = draw(st.floats(-math.pi, math.pi))
    poses = [(draw(st.floats(-5, 5)), draw(st.floats(-5, 5)), heading)]
    for _ in range(n - 1):
        length = draw(st.one_of(st.floats(0.02, 0.08), st.floats(0.08, 4.0)))
        poses.append((poses[-1][0] + length * math.cos(heading), poses[-1][1] + length * math.sin(heading), heading))
        turn = draw(st.one_of(st.floats(0.01, 3.1), st.sampled_from([math.radians(a) for a in (178, 120, 107, 90)])))
        heading += turn if draw(st.booleans()) else -turn
    return Path.from_poses(poses)


def resample(path: Path, rng: random.Random, spacing_m: float | None) -> Path:
    """The same polyline with more poses: a pose every ``spacing_m`` along each segment (the original
    poses kept), or, with ``None``, 0-4 poses inserted at random places of each segment."""
    out = [path.poses[0]]
    for k in range(path.num_segments):
        (ax, ay, yaw), (bx, by, _) = path.poses[k], path.poses[k + 1]
        length = path.segment_length_m(k)
        if spacing_m is None:
            ts = sorted(rng.uniform(0.05, 0.95) for _ in range(rng.randint(0, 4)))
        else:
            ts = [i * spacing_m / length for i in range(1, int(length / spacing_m) + 1)]
        for t in ts:
            if 1e-5 < t * length < length - 1e-5:
                p = (ax + t * (bx - ax), ay + t * (by - ay), yaw)
                if math.hypot(p[0] - out[-1][0], p[1] - out[-1][1]) > 1e-5:
                    out.append(p)
        out.append(path.poses[k + 1])
    return Path.from_poses(out)


spacings = st.one_of(st.none(), st.sampled_from([0.02, 0.05, 0.1, 0.3, 1.0, 20.0]))


# ------------------------------------------------------------------------------- the polyline


@SETTINGS
@given(routes(), spacings, st.integers(0, 2**31))
def test_resampling_gives_the_same_polyline(path: Path, spacing: float | None, seed: int) -> None:
    dense = resample(path, random.Random(seed), spacing)
    a, b = path.simplified, dense.simplified
    assert a.path.num_poses == b.path.num_poses
    for p, q in zip(a.path.poses, b.path.poses):
        assert p[:2] == pytest.approx(q[:2], abs=1e-9)
    assert b.deviation_m <= SIMPLIFY_TOLERANCE_M
    assert [dense.poses[i] for i in b.pose_index] == list(b.path.poses)
    assert b.arc_m[-1] == pytest.approx(dense.length_m) and a.arc_m[-1] == pytest.approx(path.length_m)


#: hypothesis finds (pinned): a start 0.999 d from the first pose outside the enforced lane d - delta
#: (walls 0.57 mm off the poses); a platform driven along the line of a segment into a 90 deg bend,
#: the cycle where tracking moves on to the next segment chosen by rounding (597 vs 598 cycles, and
#: twists that differ from that cycle on, arriving 3 mm apart).
FIND_START = Path.from_poses([
    (-2.220446049250313e-16, -2.3812232922889825e-113, 2.0686306666966683),
    (-1.7414392209035503, 3.2041564657826855, 2.0686306666966683),
    (-3.4141304081196533, 6.356551990326482, 2.0586306666966685),
    (-2.81521910512698, 6.674340050435131, 0.48783433990177194),
    (-2.7603476302787286, 6.704162357625808, 0.49783433990177195),
    (-2.740907710579383, 6.708862306783298, 0.23721595272736284)])
FIND_BEND = [(0.0, 0.0, 2.0625), (-0.9442568225939204, 1.7630595715927564, 2.0625),
             (-2.79132003238782, 5.311067110906316, 2.05078125),
             (-1.90431814755943, 5.77283291335479, 0.47998492320510344)]
FIND_STEPS = Path.from_poses(FIND_BEND + [(-1.8500799170457367, 5.74177708699735, -0.5200150767948966),
                                          (-1.829925023710112, 5.729814784506625, -0.5356400767948966)])
FIND_TWIST = Path.from_poses(FIND_BEND + [(-1.8864866452360773, 5.781890370221498, 0.46998492320510343)])


@SETTINGS
@given(routes(), spacings, st.integers(0, 2**31), st.floats(0.1, 0.6), st.floats(0.0, 1.0), st.floats(-3.0, 3.0))
@example(path=PAPER, spacing=0.1, seed=0, d=0.5, r=0.0, a=0.0)
@example(path=PAPER, spacing=None, seed=3, d=0.25, r=0.5, a=1.0)
@example(path=FIND_START, spacing=None, seed=373, d=0.5368341278564436, r=0.9999999999999999, a=0.507099)
@example(path=FIND_STEPS, spacing=None, seed=0, d=0.1, r=0.0, a=0.0)
@example(path=FIND_TWIST, spacing=None, seed=0, d=0.1, r=0.0, a=0.0)
def test_resampled_run_is_the_same_run(path: Path, spacing: float | None, seed: int, d: float, r: float,
                                       a: float) -> None:
    """The same lane: fed the inputs (pose, V_f) of the run on the path, the lane of the resampled path
    gives the same twists and progress to 1e-9 and arrives in the same cycle (it works on the same
    polyline; only the walls' deviation from the poses, and so the enforced half-width, may differ by
    rounding: the inserted poses are on the chords to ~1e-16 m).

    The same run, as issue #12 states it: the operator pushing along the resampled path to the end
    (closed loop) arrives at the same destination, with a time within 2 % of the run on the path; progress
    is monotone, the lane holds (``push_along``). Not the trajectory to the bit: the operator's target
    comes from the path's own arc lengths (rounding differs with the sampling), and the tracking moves
    on at the inside of a bend as soon as the platform is in the next segment's capsule, which a platform
    driven exactly along a segment's line sits on the edge of (``FIND_STEPS``, ``FIND_TWIST``)."""
    dense = resample(path, random.Random(seed), spacing)
    braking = Braking(0.64, 3.0, 0.03, ahead_tolerance_m=0.005)
    runs, inputs = [], []
    for p in (path, dense):
        lane = Lane(p, d, arrival_radius_m=0.15, braking=braking)
        x, y = point_in_lane(p, d, 0.0, r, a)
        lane.reset((x, y, 0.0))
        steps = int(3 * (p.length_m + 2 * d) / (0.6 * 0.02)) + 300
        inputs.append([])
        runs.append(push_along(lane, (x, y, 0.0), 0.6, 0.02, steps, inputs[-1]))
    coarse, fine = runs
    assert fine[-1].arrived and coarse[-1].arrived, path.poses
    # the same lane, open loop: the coarse run's inputs into the resampled path's lane
    lane = Lane(dense, d, arrival_radius_m=0.15, braking=braking)
    lane.reset(inputs[0][0][0])
    for (pose, V), u in zip(inputs[0], coarse):
        lane.observe(pose)          # as push_along does
        v = lane.step(pose, V, 0.02)
        assert v.twist == pytest.approx(u.twist, abs=1e-9) and v.arrived == u.arrived
        assert v.progress == pytest.approx(u.progress, abs=1e-9)
        assert v.deviation_m == pytest.approx(u.deviation_m, abs=1e-9)
    # the same run, closed loop: same destination, time within 2 %
    final = path.poses[-1][:2]
    for run in inputs:
        assert math.dist(run[-1][0][:2], final) <= 0.15
    assert abs(len(fine) - len(coarse)) <= 0.02 * len(coarse)
    for prev, cur in zip(fine, fine[1:]):
        assert cur.progress_m >= prev.progress_m and cur.progress >= prev.progress
    assert fine[-1].progress == coarse[-1].progress == 1.0


@SETTINGS
@given(routes(), spacings, st.integers(0, 2**31), st.floats(0.05, 1.0), st.floats(0.0, 1.0), st.floats(0.0, 1.0),
       st.floats(-math.pi, math.pi), st.integers(0, 2**31))
def test_random_walk_on_a_resampled_path_never_leaves_the_lane(path: Path, spacing: float | None, seed: int, d: float,
                                                               s: float, r: float, a: float, walk_seed: int) -> None:
    """The lane invariant d on dense paths: random pushes, the platform never gets further than d from the
    polyline, and the progress never decreases."""
    dense = resample(path, random.Random(seed), spacing)
    rng = random.Random(walk_seed)
    lane = Lane(dense, d, braking=Braking(1.0, math.inf, 0.02, ahead_tolerance_m=0.005))
    pose = (*point_in_lane(dense, d, s, r, a), rng.uniform(-math.pi, math.pi))
    lane.reset(pose)
    V = (rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), rng.uniform(-0.5, 0.5))
    last = 0.0
    for _ in range(200):
        if rng.random() < 0.1:
            V = (rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), rng.uniform(-0.5, 0.5))
        out = lane.step(pose, V, 0.02)
        assert out.progress_m >= last
        last = out.progress_m
        pose = advance(pose, out.twist, 0.02)
        assert path.distance_to(pose[0], pose[1]) <= d + 1e-9


# -------------------------------------------------------------------------------- the index


@st.composite
def long_routes(draw: st.DrawFn) -> Path:
    """Random walks of 20-150 poses (enough segments for the index to be used), some coming back."""
    n = draw(st.integers(20, 150))
    rng = random.Random(draw(st.integers(0, 2**31)))
    step = draw(st.sampled_from([0.05, 0.3, 1.5]))
    heading = 0.0
    poses = [(0.0, 0.0, 0.0)]
    for _ in range(n - 1):
        heading += rng.gauss(0.0, 0.8)
        length = step * rng.uniform(0.2, 1.5)
        poses.append((poses[-1][0] + length * math.cos(heading), poses[-1][1] + length * math.sin(heading), 0.0))
    return Path.from_poses(poses)


def brute_closest(path: Path, x: float, y: float) -> tuple[int, float]:
    return path._closest_among(range(path.num_segments), x, y)[0::3]  # type: ignore[return-value]


@SETTINGS
@given(long_routes(), st.lists(st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(0.0, 30.0)),
                               min_size=1, max_size=20))
def test_indexed_closest_is_the_brute_force_one(path: Path, queries: list[tuple[float, float, float]]) -> None:
    """Near the path and far from it (up to 30 m): the same segment (ties: the lower index) and distance."""
    for fx, fy, far in queries:
        px, py = path.point_at(abs(fx) * path.length_m)
        x, y = px + fy * far, py + fx * far
        k, dist = brute_closest(path, x, y)
        got = path.closest(x, y)
        assert got[3] == pytest.approx(dist, abs=1e-12)
        assert got[0] == k


@SETTINGS
@given(long_routes(), st.floats(0.05, 0.6), st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.floats(-math.pi, math.pi),
       st.floats(-math.pi, math.pi), st.sampled_from([0.1, 0.5, 1.5, 4.0]))
def test_ray_cast_with_the_index_is_exact_up_to_the_horizon(path: Path, d: float, s: float, r: float, a: float,
                                                            th: float, horizon: float) -> None:
    lane = Lane(path, d)
    x, y = point_in_lane(path, d, s, r, a)
    ux, uy = math.cos(th), math.sin(th)
    full = lane.exit_distance_m(x, y, ux, uy, tolerance_m=0.005)        # every capsule
    near = lane.exit_distance_m(x, y, ux, uy, tolerance_m=0.005, horizon_m=horizon)
    if full < horizon:
        assert near == pytest.approx(full, abs=1e-12)
    else:
        assert near >= horizon


# ---------------------------------------------------------------------------- the regressions


def bend_route(angle_deg: float, spacing_m: float | None) -> Path:
    """4 m, a bend of ``angle_deg``, 3 m more; optionally a pose every ``spacing_m``."""
    h = math.radians(-angle_deg)
    path = Path.from_poses([(0, 0, 0), (4, 0, h), (4 + 3 * math.cos(h), 3 * math.sin(h), h)])
    return path if spacing_m is None else resample(path, random.Random(0), spacing_m)


def drive(path: Path, d: float, seed: int = 0):
    lane = Lane(path, d, arrival_radius_m=0.1, braking=Braking(0.64, 3.0, 0.03, ahead_tolerance_m=0.005))
    x, y = point_in_lane(path, d, 0.0, 0.5, 1.0 + seed)
    lane.reset((x, y, 0.0))
    return push_along(lane, (x, y, 0.0), 0.8, 0.01, 8000)


@pytest.mark.parametrize("d", [0.25, 0.5])
@pytest.mark.parametrize("path", [bend_route(107, 0.1), resample(PAPER, random.Random(0), 0.1),
                                  resample(PAPER, random.Random(0), 0.02),
                                  resample(STRAIGHT_DEMO, random.Random(0), 0.1)],
                         ids=["bend107-0.1m", "paper-0.1m", "paper-0.02m", "straight_demo-0.1m"])
def test_dense_routes_arrive_with_full_progress(path: Path, d: float) -> None:
    """The issue's cases: with a pose every 0.1 m (or 0.02 m) progress no longer freezes (67 %, 85 %)."""
    hist = drive(path, d)
    assert hist[-1].arrived and hist[-1].progress == 1.0
    assert max(h.progress for h in hist[:-1]) <= 0.999


def test_one_collinear_pose_before_the_sharp_bend_changes_nothing() -> None:
    """The issue's one-pose case: a collinear pose 0.31 m before the sharp bend of paper_route."""
    poses = list(PAPER.poses)
    (ax, ay, yaw), (bx, by, _) = poses[4], poses[5]
    t = 1.0 - 0.31 / math.hypot(bx - ax, by - ay)
    extra = Path.from_poses(poses[:5] + [(ax + t * (bx - ax), ay + t * (by - ay), yaw)] + poses[5:])
    for d in (0.25, 0.5):
        a, b = drive(PAPER, d), drive(extra, d)
        assert a[-1].arrived and b[-1].arrived and len(a) == len(b)
        assert [c for h in a for c in h.twist] == pytest.approx([c for h in b for c in h.twist], abs=1e-9)


def test_a_route_that_comes_back_by_itself_is_not_short_cut() -> None:
    """A loop whose last leg passes 0.3 m from its first (capsules of d = 0.25 overlap): walking along the
    first leg on the side of the last, progress follows the first leg; it arrives only at the end."""
    loop = Path.from_poses([(0, 0, 0), (6, 0, 0), (6, 3, 0), (1, 3, 0), (1, 0.3, 0), (5, 0.3, 0)])
    lane = Lane(loop, 0.25, arrival_radius_m=0.1)
    lane.reset((0.1, 0.0, 0.0))
    for k in range(1, 500):
        x = 0.1 + 5.6 * k / 500              # up to 5.7: the lane of the corner at x = 6 starts at 5.75
        out = lane.step((x, 0.16, 0.0), (0.0, 0.0, 0.0), 0.005)      # nearer the last leg (y = 0.3) than the first
        assert out.progress_m == pytest.approx(x, abs=1e-9) and out.segment == 0
        assert not out.arrived


def test_a_hundred_thousand_poses() -> None:
    """A 10 km straight line of 100 000 poses is one segment to the lane; a serpentine of 100 000 poses is
    tracked locally in its middle."""
    line = Path.from_poses([(0.1 * k, 0.0, 0.0) for k in range(100_000)])
    assert line.simplified.path.num_poses == 2
    lane = Lane(line, 0.25)
    lane.reset((5000.0, 0.1, 0.0), segment=49_999)
    out = lane.step((5000.0, 0.1, 0.0), (1.0, 1.0, 0.0), 0.005)
    assert out.segment == 50_000 and out.progress_m == pytest.approx(5000.0)
    from iiwa_comanip.bench import lane_bench_path

    serp = lane_bench_path(100_000)
    mid = serp.pose_arc_m(50_004)
    lane = Lane(serp, 0.25)
    x, y = serp.point_at(mid)
    lane.reset((x, y, 0.0), segment=50_004)
    for k in range(100):
        x, y = serp.point_at(mid + 0.005 * k)
        out = lane.step((x, y, 0.0), (0.0, 0.0, 0.0), 0.005)
        assert out.tracked_m == pytest.approx(mid + 0.005 * k, abs=1e-6)


def test_the_walls_follow_the_curvature_not_the_sampling() -> None:
    """A curve with a pose every 2 cm: the walls' polyline keeps a vertex about every 10 cm (1 mm
    tolerance on a 1.6 m radius), the tracked one keeps them all; the lane is never wider than d."""
    from iiwa_comanip.bench import lane_bench_path

    dense = lane_bench_path(2000, spacing_m=0.02)
    walls = dense.walls
    assert dense.simplified.path.num_poses > 0.9 * dense.num_poses
    assert walls.path.num_poses < 0.3 * dense.num_poses
    assert 0.0 < walls.deviation_m <= 1e-3
    lane = Lane(dense, 0.25)
    assert lane.contains(*dense.point_at(10.0))
    rng = random.Random(1)
    for _ in range(200):
        x, y = point_in_lane(dense, 0.25, rng.random(), rng.random(), rng.uniform(-3, 3))
        if lane.contains(x, y):
            assert dense.distance_to(x, y) <= 0.25 + 1e-12

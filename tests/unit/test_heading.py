"""Issue #12 item 7: the heading band (``layers/heading.py``).

The reference against a hand computation; the limits never add motion; and, closed loop with the
lane, the motion limiter and the post-limiter guards as the controller chains them, for random
polylines, lane widths, bands, start poses inside the band and random twists: the yaw never leaves
the band by more than a small tolerance, and the lane still holds.
"""

from __future__ import annotations

import math
import random

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from iiwa_comanip.errors import StartRefused
from iiwa_comanip.layers.heading import AngularBraking, HeadingBand, HeadingReference, OutsideHeadingBandError, wrap
from iiwa_comanip.layers.path import Braking, Lane, Path
from iiwa_comanip.limiter import MotionLimiter, MotionLimits
from test_path_tracking import routes

DT = 0.005
LIM = MotionLimits(max_accel_m_s2=0.8, max_jerk_m_s3=3.0, max_angular_accel_rad_s2=1.0, max_angular_jerk_rad_s3=4.0,
                   estop_decel_m_s2=2.0, estop_jerk_m_s3=20.0, estop_angular_decel_rad_s2=3.0,
                   estop_angular_jerk_rad_s3=30.0)
# as the controller builds them: 0.8 of the limiter's limits, its jerk, 30 ms latency (V_p); the drives' (guard)
LIN = Braking(decel_m_s2=0.64, jerk_m_s3=3.0, latency_s=0.03, ahead_tolerance_m=0.005)
ANG = AngularBraking(decel_rad_s2=0.8, jerk_rad_s3=4.0, latency_s=0.03)
LIN_DRIVE = Braking(decel_m_s2=1.13, latency_s=0.04, ahead_tolerance_m=0.005)
ANG_DRIVE = AngularBraking(decel_rad_s2=2.1, latency_s=0.04)
#: the band holds to this [rad] (0.5 deg: the discrete cycle against the continuous stopping model)
TOL_RAD = math.radians(0.5)


# ----------------------------------------------------------------------------------- reference
def test_reference_blends_across_vertices_by_hand() -> None:
    # 0 -> (4, 0) -> (4, 2): a +90 deg bend at s = 4; blend 1 m before, min(1, 2/2) = 1 m after
    ref = HeadingReference((0.0, 4.0, 6.0), (0.0, math.pi / 2), blend_m=1.0)
    assert ref.knots == ((0.0, 0.0), (3.0, 0.0), (5.0, math.pi / 2), (6.0, math.pi / 2))
    assert ref.at(2.0) == 0.0
    assert ref.at(4.0) == pytest.approx(math.pi / 4)
    assert ref.at(3.5) == pytest.approx(math.pi / 8)
    assert ref.at(9.0) == pytest.approx(math.pi / 2)
    assert ref.range_over(2.5, 1.0, True) == pytest.approx((0.0, math.pi / 8))
    assert ref.range_over(4.0, 3.0, False) == pytest.approx((0.0, math.pi / 4))
    # the reference leaves [-0.1, 0.1] at s = 3 + 0.1 / (pi/4 per m)
    assert ref.room(2.0, -0.1, 0.1, True, 5.0) == pytest.approx(1.0 + 0.1 / (math.pi / 4))
    assert ref.room(2.0, -0.1, 0.1, False, 5.0) == 5.0
    assert ref.room(4.0, -0.1, 0.1, True, 5.0) == 0.0


def test_short_segments_blend_over_half_their_length() -> None:
    ref = HeadingReference((0.0, 0.2, 0.3, 2.0), (0.0, 1.0, 0.5), blend_m=1.0)
    s = [k for k, _ in ref.knots]
    assert s == pytest.approx([0.0, 0.1, 0.25, 0.25, 0.3 + 0.85, 2.0])
    assert all(b >= a for a, b in zip(s, s[1:]))
    assert ref.at(0.25) == pytest.approx(1.0)


def test_band_refuses_a_start_outside_and_accepts_inside() -> None:
    path = Path.from_poses([(0, 0, 0), (5, 0, 0)])
    band = HeadingBand(path, math.radians(20), ANG, LIN)
    assert band.reset((1.0, 0.0, math.radians(15)), 1.0) == pytest.approx(math.radians(15))
    with pytest.raises(OutsideHeadingBandError) as exc:
        band.reset((1.0, 0.0, math.radians(25)), 1.0)
    assert isinstance(exc.value, StartRefused) and "+25.0 deg" in exc.value.reason


def test_rotation_toward_the_edge_is_limited_by_the_stopping_model() -> None:
    path = Path.from_poses([(0, 0, 0), (10, 0, 0)])
    band = HeadingBand(path, math.radians(10), AngularBraking(1.0), None)
    band.reset((1.0, 0.0, 0.0), 1.0)
    # room 10 deg toward +: w <= sqrt(2 a room); away from the edge (negative) the same room, unlimited below it
    (vx, vy, wz), lim = band.limit((1.0, 0.0, 0.0), (0.0, 0.0, 2.0), 1.0)
    assert lim and wz == pytest.approx(math.sqrt(2 * math.radians(10)))
    (_, _, wz), lim = band.limit((1.0, 0.0, 0.0), (0.0, 0.0, 0.1), 1.0)
    assert not lim and wz == 0.1
    (_, _, wz), lim = band.limit((1.0, 0.0, math.radians(10)), (0.0, 0.0, 0.3), 1.0)
    assert lim and wz == 0.0
    (_, _, wz), lim = band.limit((1.0, 0.0, math.radians(10)), (0.0, 0.0, -0.3), 1.0)
    assert not lim and wz == -0.3


def test_the_platform_waits_at_a_bend_until_turned() -> None:
    """Before a +90 deg bend with the yaw at the right edge of the band, driving on is stopped where the
    reference would leave the band; once the operator turns the part, it may go on."""
    path = Path.from_poses([(0, 0, 0), (4, 0, math.pi / 2), (4, 4, math.pi / 2)])
    th = math.radians(15)
    band = HeadingBand(path, th, ANG, LIN)
    band.reset((2.9, 0.0, 0.0), 2.9)
    # the reference reaches +15 deg at s = 3 + 15/45 m: 0.433 m ahead: v <= v_max(0.433)
    (vx, _, _), lim = band.limit((2.9, 0.0, 0.0), (1.0, 0.0, 0.0), 2.9)
    assert lim and vx == pytest.approx(LIN.max_speed_m_s(1.1 + math.radians(15) / (math.pi / 4) - 1.0), rel=1e-9)
    assert band.turn_needed == (1, pytest.approx(1.0 - vx))          # the path turns left: turn the part left
    # just past that point (the band followed the platform there): outside by 0.15 deg, it may not go on
    band.reset((3.32, 0.0, 0.0), 3.32)
    (vx, vy, _), lim = band.limit((3.34, 0.0, 0.0), (0.5, 0.0, 0.0), 3.34)
    assert band.position_m == pytest.approx(3.34) and band.error_rad < -math.radians(15)
    assert lim and vx == 0.0 and vy == 0.0 and band.turn_needed == (1, 1.0)
    (vx, _, wz), lim = band.limit((3.34, 0.0, math.radians(20)), (0.5, 0.0, 0.0), 3.34)
    assert vx > 0.1
    # the mirror image: a -90 deg bend asks for a turn to the right; driving away from the bend holds nothing
    mirror = HeadingBand(Path.from_poses([(0, 0, 0), (4, 0, -math.pi / 2), (4, -4, -math.pi / 2)]), th, ANG, LIN)
    mirror.reset((3.32, 0.0, 0.0), 3.32)
    mirror.limit((3.34, 0.0, 0.0), (0.5, 0.0, 0.0), 3.34)
    assert mirror.turn_needed == (-1, 1.0)
    mirror.limit((3.34, 0.0, 0.0), (-0.05, 0.0, 0.0), 3.34)
    assert mirror.turn_needed == (0, 0.0)


def test_at_a_vertex_the_band_looks_back_along_the_segment_before() -> None:
    """Outside a 143 deg hairpin the tracked position is clamped at the vertex; motion back along the first
    segment (forward along the second one's direction by its dot product) moves the band's position back,
    where the reference leaves the band 4 mm behind: the speed is limited by that room, not let through."""
    path = Path.from_poses([(0, 0, 0), (1, 0, 0), (1 + math.cos(-2.5), math.sin(-2.5), -2.5)])
    th = 0.3
    band = HeadingBand(path, th, ANG, LIN)
    assert band.reference.at(1.0) == pytest.approx(-1.25)
    yaw = -1.25 - th + 0.01                     # 0.01 rad inside the lower edge; backward the reference rises
    pose = (1.05, 0.02, yaw)
    band.reset(pose, 1.0)
    wx, wy = -0.1, 0.0                          # back along the first segment, in the map frame
    c, s = math.cos(yaw), math.sin(yaw)
    (vx, vy, _), lim = band.limit(pose, (c * wx + s * wy, -s * wx + c * wy, 0.0), 1.0)
    assert lim and math.hypot(vx, vy) == pytest.approx(LIN.max_speed_m_s(0.01 / 2.5), rel=1e-6)


@given(st.floats(-math.pi, math.pi), st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-2.0, 2.0),
       st.floats(0.0, 6.0))
@settings(max_examples=200, deadline=None)
def test_never_adds_motion(yaw: float, vx: float, vy: float, wz: float, s: float) -> None:
    path = Path.from_poses([(0, 0, 0), (3, 0, 1.0), (4, 2, 1.0), (6, 0, 0)])
    band = HeadingBand(path, math.radians(30), ANG, LIN)
    p = path.point_at(s)
    (ox, oy, ow), _ = band.limit((p[0], p[1], yaw), (vx, vy, wz), s)
    assert abs(ow) <= abs(wz) and (ow == 0.0 or math.copysign(1.0, ow) == math.copysign(1.0, wz))
    assert math.hypot(ox, oy) <= math.hypot(vx, vy) + 1e-12
    assert abs(ox * vy - oy * vx) <= 1e-9        # the linear direction is kept


# ----------------------------------------------------------------------------------- closed loop
def run_band(path: Path, d: float, theta: float, start_r: float, start_e: float, seed: int,
             cycles: int = 1600) -> tuple[float, float, float]:
    """The controller's chain on the kinematic platform: lane.step -> band -> limiter -> lane.guard ->
    band guard -> integrate. Random piecewise-constant twists (pushes, twists, pulls back). Returns
    ``(max |e| - theta [rad], max deviation - d [m], progress [m])``."""
    rng = random.Random(seed)
    lane = Lane(path, d, braking=LIN)
    s0 = start_r * path.length_m
    x, y = path.point_at(s0)
    lane.reset((x, y, 0.0))
    band = HeadingBand(path, theta, ANG, LIN)
    # one observe after the reset, as the controller's Start (a second one may move the tracking on: at a
    # point the path passes twice, reset picks the earlier pass and the tracking then moves on to the later)
    tracked = lane.observe((x, y, 0.0)).tracked_m
    yaw = band.reference.at(tracked) + 0.98 * start_e * theta
    band.reset((x, y, yaw), tracked)
    lim = MotionLimiter(DT, LIM)
    worst_e = worst_dev = -math.inf
    target = (0.0, 0.0, 0.0)
    for k in range(cycles):
        if k % rng.randint(20, 200) == 0:
            a = rng.uniform(-math.pi, math.pi)
            v = rng.uniform(0.0, 1.2)
            target = (v * math.cos(a), v * math.sin(a), rng.uniform(-1.5, 1.5))
            if rng.random() < 0.4:        # walk along the path, twisting
                h = band.reference.at(band.position_m) - yaw
                target = (v * math.cos(h), v * math.sin(h), target[2])
        pose = (x, y, yaw)
        ps = lane.step(pose, target, DT)
        vp, _ = band.limit(pose, ps.twist, ps.tracked_m)
        cmd = lim.step(vp)
        guarded, clipped = lane.guard(pose, cmd, DT, LIN_DRIVE)
        guarded, bclipped = band.limit(pose, guarded, ps.tracked_m, LIN_DRIVE, ANG_DRIVE, update=False)
        if clipped or bclipped:
            if max(abs(a - b) for a, b in zip(lim.twist, guarded)) > 0.005:
                lim.reset(guarded)
            cmd = guarded
        c, s = math.cos(yaw), math.sin(yaw)
        x += (c * cmd[0] - s * cmd[1]) * DT
        y += (s * cmd[0] + c * cmd[1]) * DT
        yaw += cmd[2] * DT
        band.follow((x, y, yaw), lane.observe((x, y, yaw)).tracked_m)
        worst_e = max(worst_e, abs(band.error_at(yaw)) - theta)
        worst_dev = max(worst_dev, lane.distance_to_path(x, y) - d)
    return worst_e, worst_dev, lane.observe((x, y, yaw)).progress_m


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(routes(), st.floats(0.1, 0.6), st.floats(math.radians(5), math.radians(60)), st.floats(0.0, 0.95),
       st.floats(-1.0, 1.0), st.integers(0, 2**31))
@example(Path.from_poses([(0, 0, 0), (4, 0, 0), (4 + 3 * math.cos(1.87), 3 * math.sin(1.87), 0)]),
         0.25, math.radians(20), 0.5, -1.0, 1)        # the paper's 107 deg bend, yaw at the lagging edge
@example(Path.from_poses([(0, 0, 0), (2, 0, 0), (2, 0.3, 0), (0, 0.3, 0)]), 0.2, math.radians(10), 0.6, 1.0, 2)
# a 0.11 m path with a 143 deg hairpin in a 0.5 m lane, theta = 0.5 rad: the platform outside the hairpin, its
# projection clamped at the vertex, moves back along the first segment (the band only looked forward, along the second)
@example(Path.from_poses([(0, 0, 0), (0.04296875, 0, 0), (-0.013361660468143778, -0.042080072632309444, -2.5)]),
         0.5, 0.5, 0.34375, -0.5, 50834)
# the start: yaw drawn at the first observe's tracked position, band reset at a second observe's (moved on)
@example(Path.from_poses([(0.0, 0.0, 0.0), (0.0625, 0.0, 0.0), (0.09626889411675874, -0.05259193655049353, -1.0),
                          (0.07676201115361143, -0.09521525343294736, -2.0),
                          (0.1427893923173688, 0.06347123169308945, -5.106686068549907),
                          (0.19588763177206292, 0.006164228702076516, -7.106686068549907)]),
         0.1328125, 0.1, 0.875, 0.0, 0)
# paths that come back near themselves (0.8-1 m, 7 poses, short segments with sharp turns): at a vertex the tracking
# jumped back to an earlier pass and the band's position followed it backward where no limit had looked; the
# reference there is steep (33 rad/m) and the yaw ended 0.65 / 0.75 deg past the band
@example(Path.from_poses([(-1.389329841692465, 0.22172138233833394, 2.2551502256517653),
                          (-1.403194419226772, 0.23871462020472645, 2.2551502256517653),
                          (-1.2675461263230274, 0.4387701491759507, 0.9749521059427959),
                          (-1.1503108742270425, 0.7070169670181072, 1.1587699740870536),
                          (-1.5004816127863918, 0.8183504617623125, 2.8337589301685346),
                          (-1.4891926008586707, 0.766844063033161, 4.92815403256173),
                          (-1.5418007455613942, 0.763804860709404, 3.1992990799445753)]),
         0.5, 0.4375, 0.125, 0.6427711164944749, 0)
@example(Path.from_poses([(-4.668692237088315, -4.4535732866190845, -2.7277758400536047),
                          (-4.962349807263945, -4.5825408178004645, -2.7277758400536047),
                          (-4.922055223054965, -4.674291117908208, -1.1569795132587082),
                          (-4.912085363635971, -4.7065595383701035, -1.2711338633417444),
                          (-4.766579294293146, -4.607787296749449, 0.5963684362921882),
                          (-4.734948059171813, -4.6480971632148815, -0.9054532549257275),
                          (-4.767633756004941, -4.743126443837357, -1.902074793006019)]),
         0.3239619710828088, 0.4375, 0.125, 0.0, 0)
def test_yaw_never_leaves_the_band(path: Path, d: float, theta: float, start_r: float, start_e: float,
                                   seed: int) -> None:
    worst_e, worst_dev, _ = run_band(path, d, theta, start_r, start_e, seed)
    assert worst_e <= TOL_RAD, math.degrees(worst_e)
    assert worst_dev <= 1e-3, worst_dev


def test_wrap() -> None:
    assert wrap(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap(-0.25) == -0.25


# ----------------------------------------------------------------------------------- wiring
@pytest.fixture(scope="module")
def config():
    from iiwa_comanip.runtime.config import load_config

    return load_config(None)


def _cycle(ctl, t: float, pose):
    import numpy as np

    from iiwa_comanip.runtime.controller import CycleInputs

    def sample(arm):
        q = np.asarray(ctl.model.hold_q(arm))
        return type("S", (), {"q": q, "tau": np.asarray(ctl.model.gravity_torques(arm, q))})()

    return ctl.step(CycleInputs(t_s=t, arm_samples={a: sample(a) for a in ctl.arms},
                                arm_ages_s={a: 0.001 for a in ctl.arms}, pose=pose))


def test_start_takes_the_band_from_the_start_then_the_path_file_then_the_config(config) -> None:
    from dataclasses import replace

    from iiwa_comanip.runtime.controller import ControllerState, build_controller

    ctl = build_controller(config)
    pose = tuple(ctl.paths["paper_route"].poses[0])
    _cycle(ctl, 0.0, pose)
    ctl.start("paper_route", lane_half_width_m=0.25)
    assert ctl.mission is not None and ctl.mission.band is None            # off by default
    assert ctl.status()["heading_band_deg"] is None
    ctl = build_controller(config)
    ctl.paths["paper_route"].heading_band_deg = 25.0
    try:
        _cycle(ctl, 0.0, pose)
        ctl.start("paper_route", lane_half_width_m=0.25)
        assert ctl.mission.band is not None and ctl.status()["heading_band_deg"] == pytest.approx(25.0)
        out = _cycle(ctl, 0.005, pose)
        assert out.state is ControllerState.COMANIPULATING and out.heading_ref_rad == pytest.approx(0.0)
        ctl2 = build_controller(config)
        _cycle(ctl2, 0.0, pose)
        ctl2.start("paper_route", lane_half_width_m=0.25, heading_band_deg=0.0)         # the Start's wins
        assert ctl2.mission.band is None
    finally:
        ctl.paths["paper_route"].heading_band_deg = None
    ctl3 = build_controller(config)
    ctl3.params = replace(ctl3.params, heading_band_deg=10.0)
    turned = (pose[0], pose[1], math.radians(12.0))
    _cycle(ctl3, 0.0, turned)
    with pytest.raises(StartRefused, match=r"\+12.0 deg .* ±10.0 deg"):
        ctl3.start("paper_route", lane_half_width_m=0.25)
    with pytest.raises(StartRefused, match="heading band"):
        ctl3.start("paper_route", lane_half_width_m=0.25, heading_band_deg=-1.0)
    ctl3.start("paper_route", lane_half_width_m=0.25, heading_band_deg=15.0)
    assert ctl3.status()["heading_error_deg"] == pytest.approx(12.0)


def test_path_file_key(tmp_path) -> None:
    from iiwa_comanip.errors import PathError
    from iiwa_comanip.pathfile import load_path, parse_path, save_path

    poses = [{"x": 0, "y": 0, "yaw_deg": 0}, {"x": 1, "y": 0, "yaw_deg": 0}]
    doc = {"name": "p", "heading_band_deg": 20, "pose": poses}
    pf = parse_path(doc)
    assert pf.path.heading_band_deg == 20.0 and pf.path.reversed().heading_band_deg == 20.0
    save_path(tmp_path / "p.toml", "p", pf.path)
    assert load_path(tmp_path / "p.toml").path.heading_band_deg == 20.0
    assert parse_path({**doc, "heading_band_deg": 0}).path.heading_band_deg == 0.0
    assert parse_path({k: v for k, v in doc.items() if k != "heading_band_deg"}).path.heading_band_deg is None
    for bad in (180, -1, True, "20", math.nan):
        with pytest.raises(PathError, match="heading_band_deg"):
            parse_path({**doc, "heading_band_deg": bad})


def test_api_start_field() -> None:
    from iiwa_comanip.ui.server import ApiError, validate_start

    base = {"path": "paper_route", "route": "forward"}
    paths, profiles = ["paper_route"], ["transit"]
    assert validate_start({**base, "heading_band_deg": 30}, paths, profiles, 2.0)["heading_band_deg"] == 30.0
    assert "heading_band_deg" not in validate_start({**base, "heading_band_deg": None}, paths, profiles, 2.0)
    for bad, code in ((180, 422), (-0.5, 422), ("x", 400), (True, 400)):
        with pytest.raises(ApiError) as exc:
            validate_start({**base, "heading_band_deg": bad}, ["paper_route"], ["transit"], 2.0)
        assert exc.value.status == code

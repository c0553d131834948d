"""Simulated operators: determinism, bounds, direction, coverage."""

from __future__ import annotations

import math

import numpy as np
import pytest

from iiwa_comanip.errors import ConfigError
from iiwa_comanip.sim.operator import (AdversarialOperator, NominalOperator, PathGeometry, Subject,
                                       draw_subjects, min_jerk, min_jerk_stop_speed)
from iiwa_comanip.sim.plant import PlatformParams, PlatformPlant, twist_to_wheels

L_PATH = [(0.0, 0.0, 0.0), (4.0, 0.0, 0.0), (4.0, 3.0, math.pi / 2)]


def kinematic_run(op: NominalOperator, t_end: float, gain: float = 0.01, dt: float = 0.01):
    """Platform velocity = gain * force (an ideal admittance), no lane: returns the wrenches."""
    plant = PlatformPlant(PlatformParams(), L_PATH[0])
    out = []
    for k in range(round(t_end / dt)):
        t = k * dt
        w = op.wrench(t, plant.true_pose, plant.true_twist)
        out.append((t, plant.true_pose, w))
        plant.command(twist_to_wheels(plant.params, gain * w[0], gain * w[1], 0.0))
        plant.step(dt)
    return out, plant


def test_min_jerk_profiles() -> None:
    assert min_jerk(0.0) == 0.0 and min_jerk(1.0) == 1.0 and min_jerk(0.5) == pytest.approx(0.5)
    assert min_jerk(-1.0) == 0.0 and min_jerk(2.0) == 1.0
    assert min_jerk_stop_speed(2.0, 1.0) == 1.0
    assert min_jerk_stop_speed(0.0, 1.0) == 0.0
    speeds = [min_jerk_stop_speed(r, 1.0) for r in np.linspace(0.0, 1.0, 50)]
    assert np.all(np.diff(speeds) >= -1e-12)


def test_subjects_are_seeded_and_in_range() -> None:
    a, b, c = draw_subjects(11), draw_subjects(11), draw_subjects(12)
    assert a == b and a != c and len(a) == 5
    for s in draw_subjects(5, n=50):
        assert 0.5 <= s.preferred_speed_m_s <= 1.0
        assert 0.2 <= s.reaction_delay_s <= 0.5
    with pytest.raises(ConfigError, match="preferred_speed_m_s"):
        Subject(preferred_speed_m_s=0.0)


def test_path_geometry_projection_and_bends() -> None:
    g = PathGeometry(L_PATH)
    assert g.length_m == pytest.approx(7.0)
    assert g.bends == [(pytest.approx(4.0), pytest.approx(math.pi / 2))]
    assert g.project(2.0, 0.3, 1.5) == (pytest.approx(2.0), pytest.approx(0.3))
    assert g.point_at(5.0) == pytest.approx((4.0, 1.0, 0.0, 1.0))


def test_nominal_is_deterministic_and_bounded() -> None:
    s = draw_subjects(3)[0]
    w1, _ = kinematic_run(NominalOperator(s, L_PATH, 0.25), 6.0)
    w2, _ = kinematic_run(NominalOperator(s, L_PATH, 0.25), 6.0)
    assert [w for *_, w in w1] == [w for *_, w in w2]
    for *_, (fx, fy, tz) in w1:
        assert math.hypot(fx, fy) <= s.max_force_n + 1e-9
        assert abs(tz) <= 30.0 + 1e-9


def test_nominal_reacts_late_starts_smoothly_pushes_along_the_path_and_releases() -> None:
    s = Subject(reaction_delay_s=0.3, preferred_speed_m_s=0.8, wander_fraction=0.0)
    op = NominalOperator(s, L_PATH, 0.25)
    trace, plant = kinematic_run(op, 30.0)
    # nothing before the reaction delay; forces of the order of tens of N afterwards
    assert all(w == (0.0, 0.0, 0.0) or math.hypot(w[0], w[1]) < 1e-9 for t, _, w in trace if t < 0.3)
    mid = [w for t, _, w in trace if 2.5 < t < 4.0]
    assert all(20.0 < math.hypot(w[0], w[1]) < 100.0 for w in mid)
    # on the first segment (heading 0) the force points along +x
    for t, pose, (fx, fy, _) in trace:
        if 1.0 < t < 3.0 and pose[0] < 2.5:
            assert fx > 0 and abs(math.atan2(fy, fx)) < math.radians(20)
    # reaches the destination and lets go
    assert op.released
    assert math.hypot(plant.true_pose[0] - 4.0, plant.true_pose[1] - 3.0) <= 0.1
    assert trace[-1][2] == (0.0, 0.0, 0.0)


def test_wider_lane_means_a_faster_cruise_and_a_longer_lookahead() -> None:
    s = draw_subjects(2)[1]
    narrow, wide = NominalOperator(s, L_PATH, 0.25), NominalOperator(s, L_PATH, 0.5)
    assert wide.cruise_m_s > narrow.cruise_m_s
    assert wide.lookahead_m > narrow.lookahead_m
    assert wide.desired_speed(20.0, 3.9, 3.0) > narrow.desired_speed(20.0, 3.9, 3.0)   # at the bend


def test_nominal_compensates_an_off_centre_grip() -> None:
    s = Subject(wander_fraction=0.0, reaction_delay_s=0.2)
    op = NominalOperator(s, L_PATH, 0.25, grip_offset_m=(0.0, 0.2), max_couple_nm=100.0)
    fx, fy, tz = 0.0, 0.0, 0.0
    for k in range(300):
        fx, fy, tz = op.wrench(k * 0.01, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    # moment about the part centre = tz + (r x F)_z = 0
    assert tz + (0.0 * fy - 0.2 * fx) == pytest.approx(0.0, abs=1e-9)


def test_adversarial_seeded_bounded_covers_all_directions_and_releases() -> None:
    a, b = AdversarialOperator(4, 150.0, 30.0), AdversarialOperator(4, 150.0, 30.0)
    ts = np.arange(0.0, 300.0, 0.05)
    wa = [a.wrench(float(t), (0, 0, 0), (0, 0, 0)) for t in ts]
    assert wa == [b.wrench(float(t)) for t in ts]
    # a pure function of time: asking again, in any order, gives the same answer
    assert [a.wrench(float(t)) for t in ts[::-7]] == wa[::-7]
    f = np.array([math.hypot(w[0], w[1]) for w in wa])
    tz = np.array([w[2] for w in wa])
    assert f.max() <= 150.0 + 1e-9 and np.abs(tz).max() <= 30.0
    assert np.isclose(f, 150.0).mean() > 0.2          # often at the maximum
    assert (f == 0.0).mean() > 0.05                   # releases
    assert tz.min() < -20.0 and tz.max() > 20.0       # twisting both ways
    angles = np.array([math.atan2(w[1], w[0]) for w in wa if math.hypot(w[0], w[1]) > 1.0])
    hist, _ = np.histogram(angles, bins=8, range=(-math.pi, math.pi))
    assert np.all(hist > 0)                            # forward, backward, both walls, diagonals
    assert AdversarialOperator(5, 150.0, 30.0).wrench(100.0) != a.wrench(100.0)

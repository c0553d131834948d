"""sim.turning: how a simulated person turns the part at bends."""

from __future__ import annotations

import math

import pytest

from iiwa_comanip.errors import ConfigError
from iiwa_comanip.sim.turning import PartTurner, TurnHabit, wrap

DT = 0.005


def test_wrap() -> None:
    assert wrap(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap(-3 * math.pi / 2) == pytest.approx(math.pi / 2)
    assert wrap(0.3) == pytest.approx(0.3)


def test_couple_turns_toward_the_walk_within_the_limit_and_not_inside_the_dead_band() -> None:
    h = TurnHabit(max_couple_nm=18.0, dead_band_rad=math.radians(10.0))
    left, right = PartTurner(h), PartTurner(h)
    m_left = [left.couple(DT, math.radians(60.0), 0.0, 0.0) for _ in range(200)]
    m_right = [right.couple(DT, math.radians(-60.0), 0.0, 0.0) for _ in range(200)]
    assert all(m > 0.0 for m in m_left) and all(m < 0.0 for m in m_right)
    assert max(m_left) <= 18.0 + 1e-9 and min(m_right) >= -18.0 - 1e-9
    calm = PartTurner(h)
    assert all(calm.couple(DT, math.radians(8.0), 0.0, 0.0) == 0.0 for _ in range(100))
    assert PartTurner(h, enabled=False).couple(DT, 1.0, 0.0, 0.0) == 0.0


def test_pushes_harder_while_the_part_turns_slower_than_wanted() -> None:
    t = PartTurner(TurnHabit(max_couple_nm=25.0, patience_s=100.0))
    first = t.couple(DT, 1.0, 0.0, 0.0)
    later = [t.couple(DT, 1.0, 0.0, 0.0) for _ in range(100)][-1]
    assert later > first
    # the part turns as fast as wanted: the couple eases (no push beyond what the rate error asks)
    steady = PartTurner(TurnHabit(max_couple_nm=25.0, gain_1_s=1.0, max_rate_rad_s=0.3))
    for _ in range(400):
        m = steady.couple(DT, 1.0, 0.0, 0.3)
    assert abs(m) < 1.0


def test_a_part_that_will_not_turn_is_accepted_until_the_next_bend() -> None:
    h = TurnHabit(max_couple_nm=20.0, patience_s=2.0, retry_rad=math.radians(30.0))
    t = PartTurner(h)
    ms = [t.couple(DT, 1.0, 0.0, 0.0) for _ in range(round(4.0 / DT))]   # the robot never turns
    assert max(ms) >= 0.8 * 20.0
    assert ms[-1] == 0.0                                                # gave up twisting
    assert t.couple(DT, 1.0 + math.radians(8.0), 0.0, 0.0) == 0.0       # the accepted offset: content
    again = [t.couple(DT, 1.0 + math.radians(40.0), 0.0, 0.0) for _ in range(50)]
    assert max(again) > 0.0                                             # the next bend: tries again


def test_habit_is_checked() -> None:
    with pytest.raises(ConfigError, match="max_couple_nm"):
        TurnHabit(max_couple_nm=-1.0)

"""sim.compare: paired A/B statistics and the verdicts on the paper's findings (hand-made runs)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pytest

from iiwa_comanip.sim.compare import (COMPARISONS, CONDITIONS, compare, comparison_markdown, conditions_for, findings,
                                      findings_markdown, sharp_bend_share)
from iiwa_comanip.sim.stats import Interval


@dataclass
class Run:
    completed: bool = True
    time_s: float | None = 20.0
    mean_deviation_m: float = 0.1
    max_deviation_m: float = 0.25
    wall_contact_s: float = 1.0
    peak_force_n: float = 80.0
    final_distance_m: float = 0.05
    lane_half_width_m: float = 0.25
    subject: str = "G1"
    samples: list[tuple[float, float, float, float, float, str]] = field(default_factory=list)


def _side(n: int, f) -> dict[tuple[int, str], Run]:
    return {(i, route): f(i, route) for i in range(n) for route in ("forward", "reverse")}


def test_conditions_for_the_comparisons() -> None:
    assert conditions_for([]) == ["base", "wide"]
    assert conditions_for(["profile"]) == ["base", "wide", "positioning"]
    assert conditions_for([c.name for c in COMPARISONS]) == list(CONDITIONS)
    with pytest.raises(ValueError, match="unknown comparison"):
        conditions_for(["colour"])


def test_paired_difference_is_b_minus_a_per_run() -> None:
    a = _side(6, lambda i, r: Run(time_s=20.0 + i, mean_deviation_m=0.1 + 0.01 * i))
    b = _side(6, lambda i, r: Run(time_s=18.0 + i + (1.0 if r == "reverse" else 0.0),
                                  mean_deviation_m=0.1 + 0.01 * i, lane_half_width_m=0.5))
    st = compare({"base": a, "wide": b}, COMPARISONS[0])
    assert st.runs == 12
    assert st.diff["time_s"].mean == pytest.approx(-1.5)
    assert st.by_route["time_s"]["forward"].mean == pytest.approx(-2.0)
    assert (st.by_route["time_s"]["reverse"].lo, st.by_route["time_s"]["reverse"].hi) == (pytest.approx(-1.0),) * 2
    assert st.diff["mean_deviation_m"].mean == pytest.approx(0.0, abs=1e-12)
    assert st.diff["relative_deviation"].mean < 0.0            # the same deviation in a lane twice as wide
    assert st.a["time_s"].mean == pytest.approx(22.5)


def test_time_and_final_distance_only_over_completed_pairs() -> None:
    a = _side(4, lambda i, r: Run(time_s=20.0))
    b = _side(4, lambda i, r: Run(completed=i != 0, time_s=25.0 if i != 0 else None))
    st = compare({"base": a, "positioning": b}, [c for c in COMPARISONS if c.name == "profile"][0])
    assert st.diff["completed"].mean == pytest.approx(-0.25)
    assert st.diff["time_s"].n == 6 and st.diff["time_s"].mean == pytest.approx(5.0)
    assert st.diff["final_distance_m"].n == 6


def test_verdicts_follow_the_deciding_interval() -> None:
    a = _side(8, lambda i, r: Run(time_s=27.0 + i % 3, mean_deviation_m=0.12 + 0.005 * i))
    faster = _side(8, lambda i, r: Run(time_s=23.0 + i % 3, mean_deviation_m=0.16 + 0.005 * i,
                                       lane_half_width_m=0.5))
    slower = _side(8, lambda i, r: Run(time_s=30.0 + i % 3, mean_deviation_m=0.12 + 0.005 * i + (0.01 if i % 2 else
                                       -0.01), lane_half_width_m=0.5))
    width = COMPARISONS[0]
    by = {f.key: f for f in findings({"width": compare({"base": a, "wide": faster}, width)})}
    assert by["F4"].verdict == "reproduced" and by["F4"].interval.hi < 0.0
    assert by["F2"].verdict == "reproduced"
    by = {f.key: f for f in findings({"width": compare({"base": a, "wide": slower}, width)})}
    assert by["F4"].verdict == "contradicted" and by["F4"].interval.lo > 0.0
    assert by["F2"].verdict.startswith("not reproduced")
    assert by["F2"].interval.lo <= 0.0 <= by["F2"].interval.hi
    md = "\n".join(findings_markdown(list(by.values())))
    assert "| F4 |" in md and "**contradicted**" in md
    table = "\n".join(comparison_markdown({"width": compare({"base": a, "wide": slower}, width)},
                                          {"base": "d = 0.25", "wide": "d = 0.5"}))
    assert "| time to ARRIVED [s] |" in table and "16 pairs" in table


def test_share_of_maxima_at_sharp_bends() -> None:
    near = Run(subject="G1", samples=[(0.0, 0.0, 0.1, 0.0, 0.0, "C"), (1.0, 5.0, 0.25, 10.5, 1.2, "C")])
    far = Run(subject="G2", samples=[(0.0, 0.0, 0.2, 3.0, 1.4, "C"), (1.0, 5.0, 0.1, 10.5, 1.2, "C")])
    iv = sharp_bend_share([near, far, near], [(10.675, 1.45)])
    assert iv.mean == pytest.approx(2.0 / 3.0) and iv.clusters == 2
    reach = Interval(0.9, 0.8, 1.0, 10, 5)
    keys = [f.key for f in findings({}, reach=reach, near_bend=iv)]
    assert keys == ["F1", "F1b"]
    assert math.isfinite(iv.lo)

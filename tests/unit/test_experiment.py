"""sim.experiment: grouping and statistics of Tables 1-2, CSV and Markdown output (no simulation)."""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from iiwa_comanip.sim.experiment import (
    PAPER_TABLE1, PAPER_TABLE2, group_stats, markdown_report, table1, table2, write_tables,
)


@dataclass
class FakeRun:
    lane_half_width_m: float
    route: str
    time_s: float | None
    deviation_samples_m: list[float] = field(default_factory=list)
    completed: bool = True
    lane_excess_m: float = 0.0


def test_group_stats_time_sample_std_and_pooled_deviation() -> None:
    runs = [FakeRun(0.25, "forward", 20.0, [0.0, 0.2]), FakeRun(0.25, "forward", 24.0, [0.1, 0.1, 0.1, 0.2])]
    s = group_stats(runs)
    assert s.runs == 2 and s.completed == 2
    assert s.time_mean_s == pytest.approx(22.0)
    assert s.time_std_s == pytest.approx(math.sqrt(8.0))          # ddof = 1: (4 + 4) / 1
    pool = [0.0, 0.2, 0.1, 0.1, 0.1, 0.2]
    mean = sum(pool) / 6
    assert s.deviation_mean_m == pytest.approx(mean)
    assert s.deviation_std_m == pytest.approx(math.sqrt(sum((d - mean) ** 2 for d in pool) / 6))   # ddof = 0
    assert s.deviation_max_m == pytest.approx(0.2)


def test_incomplete_runs_count_for_deviation_not_for_time() -> None:
    runs = [FakeRun(0.5, "reverse", 18.0, [0.1]), FakeRun(0.5, "reverse", None, [0.6], completed=False,
                                                           lane_excess_m=0.1)]
    s = group_stats(runs)
    assert (s.runs, s.completed) == (2, 1)
    assert s.time_mean_s == 18.0 and s.time_std_s == 0.0
    assert s.deviation_max_m == pytest.approx(0.6)
    assert s.lane_excess_max_m == pytest.approx(0.1)
    none = group_stats([FakeRun(0.5, "reverse", None, [], completed=False)])
    assert math.isnan(none.time_mean_s) and math.isnan(none.deviation_mean_m)


def _runs() -> list[FakeRun]:
    out = []
    for d in (0.5, 0.25):                      # out of order on purpose
        for route in ("reverse", "forward"):
            for k in range(5):
                out.append(FakeRun(d, route, 20.0 + k + (5.0 if d == 0.25 else 0.0), [0.1 * d, 0.9 * d]))
    return out


def test_tables_group_in_the_papers_order() -> None:
    t1 = table1(_runs())
    assert list(t1) == [(0.25, "forward"), (0.25, "reverse"), (0.5, "forward"), (0.5, "reverse")]
    assert all(s.runs == 5 for s in t1.values())
    t2 = table2(_runs())
    assert list(t2) == [0.25, 0.5]
    assert t2[0.25].runs == 10
    assert t2[0.25].time_mean_s == pytest.approx(27.0)
    assert t2[0.5].time_mean_s == pytest.approx(22.0)
    assert t2[0.5].deviation_max_m == pytest.approx(0.45)


def test_csv_and_markdown_put_ours_beside_the_papers(tmp_path: Path) -> None:
    t1, t2 = table1(_runs()), table2(_runs())
    p1, p2 = write_tables(t1, t2, tmp_path)
    rows1 = list(csv.DictReader(p1.open()))
    assert [(r["d_m"], r["route"]) for r in rows1] == [("0.25", "shelf->insp"), ("0.25", "insp->shelf"),
                                                       ("0.5", "shelf->insp"), ("0.5", "insp->shelf")]
    assert rows1[0]["time_mean_s"] == "27.00" and rows1[0]["runs"] == "5"
    rows2 = list(csv.DictReader(p2.open()))
    assert [r["d_m"] for r in rows2] == ["0.25", "0.5"]
    assert rows2[1]["deviation_max_m"] == "0.450"
    md = markdown_report(t1, t2)
    assert "| 0.25 | shelf->insp | paper | 26.6 | 5.69 | 0.249 | 0.129 | 0.075 |" in md
    assert "| 0.5 | paper | 23.4 | 3.97 | 0.499 | 0.163 | 0.108 |" in md
    assert "| 0.25 | ours (10/10) | 27.00 |" in md


def test_paper_numbers_are_the_papers() -> None:
    assert PAPER_TABLE1[(0.25, "reverse")] == (27.4, 6.93, 0.250, 0.107, 0.068)
    assert PAPER_TABLE1[(0.5, "forward")] == (23.5, 3.49, 0.499, 0.158, 0.102)
    assert PAPER_TABLE2[0.25] == (27.0, 5.99, 0.250, 0.118, 0.071)
    assert PAPER_TABLE2[0.5][0] < PAPER_TABLE2[0.25][0]           # the wider lane is faster

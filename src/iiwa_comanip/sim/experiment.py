"""``iiwa-comanip experiment``: the paper's protocol (Sec. 5) on the simulator.

Five subjects (:func:`~iiwa_comanip.sim.operator.draw_subjects`), each carrying the part along the
route in both directions (shelf -> inspection = ``forward``, inspection -> shelf = ``reverse``) with
both lane half-widths (d = 0.25 m and 0.5 m): 20 runs of :func:`~iiwa_comanip.sim.simulate.simulate`.

Statistics, as we read the paper's Tables 1-2:

* time: mean and sample standard deviation (``ddof = 1``) over the runs of a group;
* deviation: the 15 Hz samples of every run of the group pooled; maximum, mean and population
  standard deviation of the pool (a run that did not complete still contributes its samples, and is
  flagged in the ``completed`` column).

Table 1 groups by (d, route), Table 2 by d (both routes).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path as FsPath
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from iiwa_comanip.runtime.config import Config

__all__ = ["PAPER_TABLE1", "PAPER_TABLE2", "GroupStats", "group_stats", "table1", "table2", "write_tables",
           "markdown_report", "run_experiment", "ROUTE_LABELS"]

ROUTE_LABELS = {"forward": "shelf->insp", "reverse": "insp->shelf"}

#: Table 1 of the paper: (d [m], route) -> (time mean [s], time std [s], dev max, dev mean, dev std [m])
PAPER_TABLE1: dict[tuple[float, str], tuple[float, float, float, float, float]] = {
    (0.25, "forward"): (26.6, 5.69, 0.249, 0.129, 0.075),
    (0.25, "reverse"): (27.4, 6.93, 0.250, 0.107, 0.068),
    (0.5, "forward"): (23.5, 3.49, 0.499, 0.158, 0.102),
    (0.5, "reverse"): (23.2, 6.93, 0.492, 0.168, 0.113),
}
#: Table 2 of the paper: d [m] -> (time mean, time std, dev max, dev mean, dev std)
PAPER_TABLE2: dict[float, tuple[float, float, float, float, float]] = {
    0.25: (27.0, 5.99, 0.250, 0.118, 0.071),
    0.5: (23.4, 3.97, 0.499, 0.163, 0.108),
}

_COLUMNS = ("time_mean_s", "time_std_s", "deviation_max_m", "deviation_mean_m", "deviation_std_m")


@dataclass(frozen=True)
class GroupStats:
    """Statistics of a group of runs (see the module docstring)."""

    runs: int
    completed: int
    time_mean_s: float
    time_std_s: float
    deviation_max_m: float
    deviation_mean_m: float
    deviation_std_m: float
    lane_excess_max_m: float

    def values(self) -> tuple[float, float, float, float, float]:
        return (self.time_mean_s, self.time_std_s, self.deviation_max_m, self.deviation_mean_m, self.deviation_std_m)


def group_stats(results: Sequence[Any]) -> GroupStats:
    """Statistics of runs with ``completed``, ``time_s``, ``deviation_samples_m`` and ``lane_excess_m``."""
    times = [r.time_s for r in results if r.completed and r.time_s is not None]
    n_t = len(times)
    t_mean = sum(times) / n_t if n_t else math.nan
    t_std = math.sqrt(sum((t - t_mean) ** 2 for t in times) / (n_t - 1)) if n_t > 1 else (0.0 if n_t else math.nan)
    pool = [d for r in results for d in r.deviation_samples_m]
    n = len(pool)
    mean = sum(pool) / n if n else math.nan
    std = math.sqrt(sum((d - mean) ** 2 for d in pool) / n) if n else math.nan
    return GroupStats(runs=len(results), completed=n_t, time_mean_s=t_mean, time_std_s=t_std,
                      deviation_max_m=max(pool) if n else math.nan, deviation_mean_m=mean, deviation_std_m=std,
                      lane_excess_max_m=max((r.lane_excess_m for r in results), default=0.0))


def table1(results: Iterable[Any]) -> dict[tuple[float, str], GroupStats]:
    """Group by (d, route), in the paper's row order."""
    groups: dict[tuple[float, str], list[Any]] = {}
    for r in results:
        groups.setdefault((float(r.lane_half_width_m), r.route), []).append(r)
    order = sorted(groups, key=lambda k: (k[0], k[1] != "forward"))
    return {k: group_stats(groups[k]) for k in order}


def table2(results: Iterable[Any]) -> dict[float, GroupStats]:
    """Group by d (both routes merged)."""
    groups: dict[float, list[Any]] = {}
    for r in results:
        groups.setdefault(float(r.lane_half_width_m), []).append(r)
    return {d: group_stats(groups[d]) for d in sorted(groups)}


def _f(v: float, digits: int) -> str:
    return "nan" if not math.isfinite(v) else f"{v:.{digits}f}"


def _row(stats: GroupStats) -> list[str]:
    t_mean, t_std, d_max, d_mean, d_std = stats.values()
    return [_f(t_mean, 2), _f(t_std, 2), _f(d_max, 3), _f(d_mean, 3), _f(d_std, 3)]


def write_tables(t1: dict[tuple[float, str], GroupStats], t2: dict[float, GroupStats],
                 out_dir: str | FsPath) -> tuple[FsPath, FsPath]:
    """``table1.csv`` and ``table2.csv`` (ours, with run and completion counts and the lane excess)."""
    out = FsPath(out_dir)
    p1, p2 = out / "table1.csv", out / "table2.csv"
    extra = ["runs", "completed", "lane_excess_max_m"]
    with open(p1, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["d_m", "route", *_COLUMNS, *extra])
        for (d, route), s in t1.items():
            w.writerow([f"{d:g}", ROUTE_LABELS.get(route, route), *_row(s), s.runs, s.completed,
                        _f(s.lane_excess_max_m, 4)])
    with open(p2, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["d_m", *_COLUMNS, *extra])
        for d, s in t2.items():
            w.writerow([f"{d:g}", *_row(s), s.runs, s.completed, _f(s.lane_excess_max_m, 4)])
    return p1, p2


def _paper_cells(values: tuple[float, ...] | None) -> list[str]:
    if values is None:
        return ["-"] * 5
    t_mean, t_std, d_max, d_mean, d_std = values
    return [f"{t_mean:.1f}", f"{t_std:.2f}", f"{d_max:.3f}", f"{d_mean:.3f}", f"{d_std:.3f}"]


def markdown_report(t1: dict[tuple[float, str], GroupStats], t2: dict[float, GroupStats], *,
                    title: str = "Simulated experiment vs. the paper", notes: Sequence[str] = ()) -> str:
    """Markdown with our numbers beside the paper's (Tables 1 and 2)."""
    head = ("| d [m] | route | | time mean [s] | time σ [s] | dev. max [m] | dev. mean [m] | dev. σ [m] |\n"
            "|---|---|---|---:|---:|---:|---:|---:|\n")
    lines = [f"# {title}", ""]
    lines += list(notes) + ([""] if notes else [])
    lines += ["## Table 1: per lane half-width and route", "", head.rstrip("\n")]
    for (d, route), s in t1.items():
        label = ROUTE_LABELS.get(route, route)
        lines.append(f"| {d:g} | {label} | ours ({s.completed}/{s.runs}) | " + " | ".join(_row(s)) + " |")
        lines.append(f"| {d:g} | {label} | paper | " + " | ".join(_paper_cells(PAPER_TABLE1.get((d, route)))) + " |")
    lines += ["", "## Table 2: per lane half-width (both routes)", "",
              "| d [m] | | time mean [s] | time σ [s] | dev. max [m] | dev. mean [m] | dev. σ [m] |",
              "|---|---|---:|---:|---:|---:|---:|"]
    for d, s in t2.items():
        lines.append(f"| {d:g} | ours ({s.completed}/{s.runs}) | " + " | ".join(_row(s)) + " |")
        lines.append(f"| {d:g} | paper | " + " | ".join(_paper_cells(PAPER_TABLE2.get(d))) + " |")
    worst = max((s.lane_excess_max_m for s in t1.values()), default=0.0)
    lines += ["", f"Largest excursion of the true platform position beyond the lane (every cycle): "
              f"{worst * 1000:.1f} mm (must hold: at most 10 mm)."]
    return "\n".join(lines) + "\n"


def run_experiment(config: Config, out_dir: str | FsPath, *, path: str = "paper_route", seed: int = 0,
                   n_subjects: int = 5, widths: Sequence[float] = (0.25, 0.5),
                   routes: Sequence[str] = ("forward", "reverse"), max_time_s: float = 180.0,
                   on_run: Callable[[int, int, Any], None] | None = None, keep_runs: bool = True) -> list[Any]:
    """All runs of the protocol; writes ``runs/<subject>-<route>-d<d>/`` (if ``keep_runs``), the
    tables, ``experiment.md`` and ``figure8.png`` to ``out_dir``; returns the results."""
    from iiwa_comanip.runtime.controller import build_controller
    from iiwa_comanip.sim.figures import figure8
    from iiwa_comanip.sim.operator import draw_subjects
    from iiwa_comanip.sim.simulate import SimOptions, simulate

    out = FsPath(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    subjects = draw_subjects(seed, n_subjects)
    model = build_controller(config).model        # Pinocchio loaded once, a fresh controller per run
    plan = [(s, i, route, d) for i, s in enumerate(subjects) for d in widths for route in routes]
    results = []
    for n, (subject, i, route, d) in enumerate(plan):
        run_dir = out / "runs" / f"{subject.name}-{route}-d{d:g}" if keep_runs else None
        opts = SimOptions(path=path, lane_half_width_m=d, operator="nominal", seed=seed * 1000 + i,
                          route=route, max_time_s=max_time_s, subject=subject)
        res = simulate(config, opts, run_dir, controller=build_controller(config, model=model))
        results.append(res)
        if on_run is not None:
            on_run(n + 1, len(plan), res)
    t1, t2 = table1(results), table2(results)
    write_tables(t1, t2, out)
    notes = [f"{n_subjects} simulated subjects (seed {seed}), path `{path}`, both routes, d = "
             f"{', '.join(f'{d:g}' for d in widths)} m; {len(results)} runs. Time: mean and sample σ over the "
             "completed runs; deviation: 15 Hz samples of the true platform position pooled over the runs."]
    (out / "experiment.md").write_text(markdown_report(t1, t2, notes=notes), encoding="utf-8")
    # Figure 8: the first subject, shelf -> inspection, with both lane widths
    first = [r for r in results if r.subject == subjects[0].name and r.route == routes[0]]
    figure8(first or results[:2], out / "figure8.png")
    return results

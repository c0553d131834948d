"""A/B comparisons of the simulated experiment and the paper's findings they test (issue #15, item 3).

Every comparison runs the **same subjects with the same seeds** on both sides (the cue-following
operator of :mod:`iiwa_comanip.sim.guided`, both routes); only one condition changes:

==============  =====================================================================================
``width``       d = 0.25 m (A) vs 0.5 m (B)
``arrow``       projected arrow on (A) vs off (B), d = 0.25 m
``arrow-wide``  projected arrow on (A) vs off (B), d = 0.5 m ("even with wide lanes", sec. 6)
``lane-mode``   ``projection`` (A) vs ``paper`` (B) lane mode (literal eq. 23-24), d = 0.25 m
``profile``     transit all the way (A) vs the positioning profile selected on the tablet once the
                destination is in sight (B), d = 0.25 m
==============  =====================================================================================

Metrics per run (:data:`METRICS`): completion (ARRIVED), time to ARRIVED (completed runs only), mean
deviation (also as a fraction of d) and max deviation of the true platform position, wall contact (time
within 1 cm of the lane border), peak planar operator force, final distance to the destination
(completed runs only). Per side the pooled mean with a subject-cluster bootstrap 95 % interval; the
**paired difference** B − A over the runs where both sides have a value, with its interval
(:mod:`iiwa_comanip.sim.stats`).

:func:`findings` turns the intervals into the verdicts of the paper's claims (sec. 5-6): *reproduced*
when the deciding interval excludes 0 on the paper's side, *contradicted* when it excludes 0 on the
other side, *not reproduced* (no evidence either way) when it contains 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from iiwa_comanip.sim.stats import Interval, cluster_bootstrap

__all__ = ["Condition", "Comparison", "CONDITIONS", "COMPARISONS", "METRICS", "Metric", "ComparisonStats",
           "Finding", "compare", "findings", "conditions_for", "sharp_bend_share", "comparison_rows",
           "comparison_markdown", "findings_markdown"]

LaneModeName = Literal["projection", "paper"]


@dataclass(frozen=True)
class Condition:
    """One side of a comparison: what the runs of this condition change against the baseline."""

    name: str
    label: str
    width_index: int = 0                   #: 0: the narrow lane (d = widths[0]), 1: the wide one
    arrow: bool = True
    lane_mode: LaneModeName = "projection"
    destination_profile: str | None = None


@dataclass(frozen=True)
class Comparison:
    """Condition ``a`` against condition ``b`` (B − A is the paired difference)."""

    name: str
    title: str
    a: str
    b: str


CONDITIONS: dict[str, Condition] = {c.name: c for c in (
    Condition("base", "arrow, projection lane, narrow d, transit"),
    Condition("wide", "arrow, projection lane, wide d, transit", width_index=1),
    Condition("no-arrow", "no arrow, projection lane, narrow d, transit", arrow=False),
    Condition("no-arrow-wide", "no arrow, projection lane, wide d, transit", width_index=1, arrow=False),
    Condition("paper-lane", "arrow, paper lane mode (eq. 23-24), narrow d, transit", lane_mode="paper"),
    Condition("positioning", "arrow, projection lane, narrow d, positioning at the destination",
              destination_profile="positioning"),
)}

COMPARISONS: tuple[Comparison, ...] = (
    Comparison("width", "lane half-width: narrow (A) vs wide (B)", "base", "wide"),
    Comparison("arrow", "arrow cue: on (A) vs off (B), narrow lane", "base", "no-arrow"),
    Comparison("arrow-wide", "arrow cue: on (A) vs off (B), wide lane", "wide", "no-arrow-wide"),
    Comparison("lane-mode", "lane mode: projection (A) vs paper eq. 23-24 (B), narrow lane", "base", "paper-lane"),
    Comparison("profile", "at the destination: transit (A) vs positioning (B), narrow lane", "base", "positioning"),
)


def conditions_for(names: Sequence[str]) -> list[str]:
    """The conditions the comparisons ``names`` need (baseline first, each once, in :data:`CONDITIONS` order)."""
    by_name = {c.name: c for c in COMPARISONS}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise ValueError(f"unknown comparison(s) {', '.join(unknown)}; known: {', '.join(by_name)}")
    need = {"base", "wide"}
    for n in names:
        need |= {by_name[n].a, by_name[n].b}
    return [c for c in CONDITIONS if c in need]


@dataclass(frozen=True)
class Metric:
    """A per-run number: ``name``, unit, digits, and how to read it from a run (NaN = no value)."""

    name: str
    label: str
    unit: str
    digits: int
    get: Callable[[Any], float]


def _time(r: Any) -> float:
    return float(r.time_s) if r.completed and r.time_s is not None else math.nan


def _final(r: Any) -> float:
    return float(r.final_distance_m) if r.completed else math.nan


METRICS: tuple[Metric, ...] = (
    Metric("completed", "completion rate", "", 2, lambda r: 1.0 if r.completed else 0.0),
    Metric("time_s", "time to ARRIVED", "s", 1, _time),
    Metric("mean_deviation_m", "mean deviation", "m", 3, lambda r: float(r.mean_deviation_m)),
    Metric("relative_deviation", "mean deviation / d", "", 3,
           lambda r: float(r.mean_deviation_m) / float(r.lane_half_width_m)),
    Metric("max_deviation_m", "max deviation", "m", 3, lambda r: float(r.max_deviation_m)),
    Metric("wall_contact_s", "wall contact", "s", 1, lambda r: float(r.wall_contact_s)),
    Metric("peak_force_n", "peak operator force", "N", 0, lambda r: float(r.peak_force_n)),
    Metric("final_distance_m", "final distance to the destination", "m", 3, _final),
)
_METRIC = {m.name: m for m in METRICS}

#: a run key: (subject index, route)
Key = tuple[int, str]


@dataclass(frozen=True)
class ComparisonStats:
    """All metrics of one comparison: ``a``, ``b`` and ``diff`` (B − A, paired) intervals per metric name,
    and the paired difference per route (``by_route[metric][route]``)."""

    comparison: Comparison
    a: dict[str, Interval]
    b: dict[str, Interval]
    diff: dict[str, Interval]
    by_route: dict[str, dict[str, Interval]]
    runs: int


def _clusters(runs: Mapping[Key, Any], metric: Metric) -> list[list[float]]:
    by_subject: dict[int, list[float]] = {}
    for (subject, _route), r in sorted(runs.items()):
        by_subject.setdefault(subject, []).append(metric.get(r))
    return [by_subject[s] for s in sorted(by_subject)]


def _paired(a: Mapping[Key, Any], b: Mapping[Key, Any], metric: Metric,
            route: str | None = None) -> list[list[float]]:
    by_subject: dict[int, list[float]] = {}
    for key in sorted(set(a) & set(b)):
        if route is not None and key[1] != route:
            continue
        by_subject.setdefault(key[0], []).append(metric.get(b[key]) - metric.get(a[key]))   # NaN if either
    return [by_subject[s] for s in sorted(by_subject)]


def compare(results: Mapping[str, Mapping[Key, Any]], comparison: Comparison, *, seed: int = 0) -> ComparisonStats:
    """The statistics of ``comparison`` from ``results[condition][(subject, route)]`` (runs with the
    :class:`~iiwa_comanip.sim.simulate.SimResult` fields the metrics read)."""
    ra, rb = results[comparison.a], results[comparison.b]
    a, b, diff = {}, {}, {}
    by_route: dict[str, dict[str, Interval]] = {}
    routes = sorted({k[1] for k in set(ra) & set(rb)})
    for i, m in enumerate(METRICS):
        s = seed * 1000 + 10 * i
        a[m.name] = cluster_bootstrap(_clusters(ra, m), seed=s)
        b[m.name] = cluster_bootstrap(_clusters(rb, m), seed=s + 1)
        diff[m.name] = cluster_bootstrap(_paired(ra, rb, m), seed=s + 2)
        by_route[m.name] = {route: cluster_bootstrap(_paired(ra, rb, m, route), seed=s + 3 + j)
                            for j, route in enumerate(routes)}
    return ComparisonStats(comparison, a, b, diff, by_route, len(set(ra) & set(rb)))


# ------------------------------------------------------------------------------------------ findings
@dataclass(frozen=True)
class Finding:
    """A claim of the paper and the verdict of our experiment on it."""

    key: str
    claim: str
    source: str
    test: str
    interval: Interval | None
    unit: str
    digits: int
    verdict: str
    why: str


def _verdict(iv: Interval, expected: int) -> str:
    side = iv.excludes_zero()
    if side == 0:
        return "not reproduced (interval contains 0)"
    return "reproduced" if side == expected else "contradicted"


def sharp_bend_share(runs: Sequence[Any], bends_xy: Sequence[tuple[float, float]], radius_m: float = 1.5,
                     seed: int = 0) -> Interval:
    """Share of ``runs`` whose largest deviation (15 Hz samples) lies within ``radius_m`` of a sharp bend's
    vertex ``bends_xy``, with its subject bootstrap interval (runs carry ``subject_index`` via the caller's
    grouping: here every run is its own cluster when the index is missing)."""
    clusters: dict[Any, list[float]] = {}
    for i, r in enumerate(runs):
        if not r.samples:
            continue
        smp = max(r.samples, key=lambda s: s[2])
        near = any(math.hypot(smp[3] - bx, smp[4] - by) <= radius_m for bx, by in bends_xy)
        clusters.setdefault(getattr(r, "subject", i), []).append(1.0 if near else 0.0)
    return cluster_bootstrap(list(clusters.values()), seed=seed)


def findings(stats: Mapping[str, ComparisonStats], reach: Interval | None = None,
             near_bend: Interval | None = None) -> list[Finding]:
    """The paper's findings (sec. 5-6) with the interval that decides each (module docstring).

    ``reach``: the share of baseline and wide-lane runs whose max deviation reaches d (within 1 cm);
    ``near_bend``: the share of those maxima at a sharp bend.
    """
    out: list[Finding] = []

    def add(key: str, claim: str, source: str, comp: str, metric: str, expected: int, test: str,
            why: Callable[[str, ComparisonStats], str]) -> None:
        st = stats.get(comp)
        if st is None:
            return
        iv = st.diff[metric]
        verdict = _verdict(iv, expected)
        m = _METRIC[metric]
        out.append(Finding(key, claim, source, test, iv, m.unit, m.digits, verdict, why(verdict, st)))

    def by_route(st: ComparisonStats, metric: str) -> str:
        m = _METRIC[metric]
        parts = [f"{route}: {iv.text(m.digits, m.unit)}" for route, iv in st.by_route[metric].items()]
        return "; ".join(parts)

    if reach is not None:
        ok = math.isfinite(reach.lo) and reach.lo >= 0.5
        out.append(Finding(
            "F1", "the maximum allowed deviation d is reached during the transports", "sec. 5, Tables 1-2",
            "share of runs (narrow and wide lane) whose max deviation is >= d - 1 cm; reproduced if its interval "
            "lies above 0.5", reach, "", 2, "reproduced" if ok else "not reproduced",
            "the subjects follow an arrow that points at a vertex >= 1 m ahead and never past a sharp bend, so on "
            "the straight parts they stay near the path; the border is reached where the walk overshoots a sharp "
            "bend (reaction delay and the arrow's jump to the next leg) or heads for the destination across the "
            "last bend."))
    if near_bend is not None:
        ok = math.isfinite(near_bend.lo) and near_bend.lo > 0.5
        out.append(Finding(
            "F1b", "the maximum deviation happens mainly at sharp bends", "sec. 5",
            "share of runs whose largest deviation lies within 1.5 m of a bend of >= 45 deg; reproduced if its "
            "interval lies above 0.5", near_bend, "", 2, "reproduced" if ok else "not reproduced",
            "an arrow-guided subject leaves the centre line mostly where the arrow's target jumps to the next leg "
            "(the sharp bend) and where the destination comes in sight."))
    def sign(st: ComparisonStats, metric: str, route: str) -> int:
        iv = st.by_route[metric].get(route)
        return iv.excludes_zero() if iv is not None else 0

    def w_f2(v: str, st: ComparisonStats) -> str:
        head = "Per route " + by_route(st, "mean_deviation_m") + ". "
        if v == "reproduced":
            return head + ("The wider lane leaves more room where the subjects leave the centre line: the overshoot "
                           "at the sharp bend and the cut toward the destination in sight; on the straights the "
                           "arrow keeps them near the path whatever d.")
        return head + ("Guided by the arrow, the subjects stay near the path whatever d; the lane width shows only "
                       "where they reach the border, too seldom here to move the mean.")

    def w_f3(v: str, st: ComparisonStats) -> str:
        return ("Mean deviation / d per route " + by_route(st, "relative_deviation") + ". "
                + ("The arrow, not the walls, keeps the subjects near the path: doubling d does not double the "
                   "deviation." if v == "reproduced" else
                   "The subjects use the wider lane in proportion: the deviation scales with d."))

    def w_f4(v: str, st: ComparisonStats) -> str:
        head = "Per route " + by_route(st, "time_s") + ". "
        fwd, rev = sign(st, "time_s", "forward"), sign(st, "time_s", "reverse")
        parts = []
        if fwd < 0 or rev < 0:
            parts.append("where the wide lane saves time, the subject heads for the destination once in sight and "
                         "cuts the last sharp bend (the forward route ends 1.6 m after it), which the narrow lane "
                         "turns into a slide along its wall")
        if fwd > 0 or rev > 0:
            parts.append("where it costs time, the sharp bend comes first (the reverse route starts 1.6 m before "
                         "it, the destination out of sight): the arrow never points past a sharp bend, nothing is "
                         "cut, and a wider lane lets the overshoot at the bend grow before the walls stop it")
        if not parts:
            parts.append("the arrow never points past a sharp bend, so a subject who follows it takes the same line "
                         "whatever d; only the walls differ, and they are seldom reached")
        text = "; ".join(parts)
        return head + text[0].upper() + text[1:] + "."

    def w_f5a(v: str, st: ComparisonStats) -> str:
        return ("Per route " + by_route(st, "wall_contact_s") + ". The walls are reached at the sharp bend and on "
                "the way to the destination; a wider lane is reached less often there.")

    def w_f5b(v: str, st: ComparisonStats) -> str:
        return ("Per route " + by_route(st, "peak_force_n") + ". The peak push comes from starting (the learnt push "
                "overshoots the 8 N per arm dead band) and from pressing along walls; "
                + ("fewer wall contacts lower it." if v == "reproduced" else
                   "it depends on the subject far more than on d."))

    def w_f6(v: str, st: ComparisonStats) -> str:
        return ("Per route " + by_route(st, "mean_deviation_m") + ". Without the arrow the subjects find the way by "
                "the walls (the part slides along the lane border, the LEDs and the felt motion say where it gives) "
                "and by the destination once in sight; with it they aim at the next vertex and come back to the "
                "centre line after the sharp bend.")

    add("F2", "mean deviation is lower with d = 0.25 m than with 0.5 m", "sec. 5, Table 2 (0.118 vs 0.163 m)",
        "width", "mean_deviation_m", 1, "paired difference of the mean deviation, wide - narrow, > 0", w_f2)
    add("F3", "the mean deviation grows much less than the lane (only 0.05 m more for a lane twice as wide)",
        "sec. 5, Table 2 (0.47 d vs 0.33 d)", "width", "relative_deviation", -1,
        "paired difference of the mean deviation as a fraction of d, wide - narrow, < 0", w_f3)
    add("F4", "users cover the path in less time with a wider lane", "sec. 5, Table 2 (27.0 vs 23.4 s)",
        "width", "time_s", -1, "paired difference of the time to ARRIVED, wide - narrow, < 0", w_f4)
    add("F5a", "transport is more comfortable with a greater d: fewer wall contacts", "sec. 5 (conclusion)",
        "width", "wall_contact_s", -1, "paired difference of the time at the lane border, wide - narrow, < 0", w_f5a)
    add("F5b", "transport is more comfortable with a greater d: less push needed", "sec. 5 (conclusion)",
        "width", "peak_force_n", -1, "paired difference of the peak operator force, wide - narrow, < 0", w_f5b)
    add("F6", "the projected arrows keep the operators close to the path even with wide lanes",
        "sec. 6 (and sec. 5: 'allow them to re-enter the path after sharp bends')", "arrow-wide",
        "mean_deviation_m", 1, "paired difference of the mean deviation, arrow off - on, wide lane, > 0", w_f6)
    add("F6b", "the projected arrows keep the operators close to the path (narrow lane)", "sec. 5-6", "arrow",
        "mean_deviation_m", 1, "paired difference of the mean deviation, arrow off - on, narrow lane, > 0", w_f6)
    add("F7", "the path management layer (eq. 21-27 as written) lets the operators complete the transports",
        "sec. 3.3, sec. 5", "lane-mode", "completed", 1,
        "paired difference of the completion rate, paper mode - projection, >= 0 (the paper's subjects completed "
        "every transport); contradicted if its interval lies below 0",
        lambda v, st: ("Read literally, eq. 23 bounds the L-frame x coordinate (along the segment) by d as it "
                       "bounds y: the platform cannot get further than d from the segment's first pose, so the "
                       "subjects stall on the first segment and give up; the projection reading (slide along the "
                       "wall) completes. The paper's robot must have bounded only the lateral coordinate."
                       if v == "contradicted" else
                       "Completion rate paper mode " + st.b["completed"].text(2) + "."))
    add("F8", "a positioning profile gives a slower, more precise final approach", "sec. 3.1 (profiles)", "profile",
        "final_distance_m", -1, "paired difference of the final distance to the destination, positioning - transit, "
        "< 0",
        lambda v, st: ("Time per route " + by_route(st, "time_s") + "; peak push "
                       + st.diff["peak_force_n"].text(0, "N") + ". ARRIVED already needs the platform within "
                       "the arrival radius and almost stopped (end braking), so both profiles end close to the "
                       "destination; "
                       + ("the slower profile ends closer." if v == "reproduced" else
                          "the slower profile does not end measurably closer.")))
    return out


# ------------------------------------------------------------------------------------------ output
def comparison_rows(stats: Mapping[str, ComparisonStats]) -> list[dict[str, Any]]:
    """Flat rows for ``compare.csv``: comparison, metric, side (``A``, ``B``, ``B-A``, ``B-A <route>``), the
    interval's mean, lo, hi, n, clusters."""
    rows = []
    for name, st in stats.items():
        for m in METRICS:
            sides = [("A", st.a[m.name]), ("B", st.b[m.name]), ("B-A", st.diff[m.name])]
            sides += [(f"B-A {route}", iv) for route, iv in st.by_route[m.name].items()]
            for side, iv in sides:
                rows.append({"comparison": name, "metric": m.name, "side": side, "mean": iv.mean, "lo": iv.lo,
                             "hi": iv.hi, "n": iv.n, "clusters": iv.clusters})
    return rows


def comparison_markdown(stats: Mapping[str, ComparisonStats], labels: Mapping[str, str]) -> list[str]:
    """A Markdown table per comparison (``labels``: condition name -> its description with d)."""
    lines: list[str] = []
    for name, st in stats.items():
        c = st.comparison
        lines += [f"### `{name}`: {c.title}", "",
                  f"A = `{c.a}` ({labels.get(c.a, c.a)}), B = `{c.b}` ({labels.get(c.b, c.b)}); {st.runs} pairs "
                  "of runs (same subject, seed and route).", "",
                  "| metric | A | B | B − A, paired | pairs |", "|---|---:|---:|---:|---:|"]
        for m in METRICS:
            d = st.diff[m.name]
            unit = f" [{m.unit}]" if m.unit else ""
            lines.append(f"| {m.label}{unit} | {st.a[m.name].text(m.digits)} | {st.b[m.name].text(m.digits)} | "
                         f"**{d.text(m.digits)}** | {d.n} |")
        lines.append("")
    return lines


def findings_markdown(found: Sequence[Finding]) -> list[str]:
    """The findings table and, under it, why each came out as it did."""
    lines = ["| | the paper says | where | test | deciding interval (95 %) | verdict |",
             "|---|---|---|---|---:|---|"]
    for f in found:
        iv = f.interval.text(f.digits, f.unit) if f.interval is not None else "-"
        lines.append(f"| {f.key} | {f.claim} | {f.source} | {f.test} | {iv} | **{f.verdict}** |")
    lines.append("")
    for f in found:
        lines += [f"- **{f.key}** ({f.verdict}): {f.why}"]
    lines.append("")
    return lines

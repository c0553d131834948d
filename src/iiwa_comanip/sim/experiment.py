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
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from iiwa_comanip.errors import ComanipError, ConfigError, HardwareError
from iiwa_comanip.sim.compare import CONDITIONS, sharp_bend_share
from iiwa_comanip.sim.stats import cluster_bootstrap

if TYPE_CHECKING:
    from iiwa_comanip.layers.path import Path
    from iiwa_comanip.runtime.config import Config
    from iiwa_comanip.sim.compare import ComparisonStats, Finding
    from iiwa_comanip.sim.guided import GuidedSubject
    from iiwa_comanip.sim.simulate import SimResult

__all__ = ["PAPER_TABLE1", "PAPER_TABLE2", "GroupStats", "group_stats", "table1", "table2", "write_tables",
           "markdown_report", "run_experiment", "ROUTE_LABELS", "RunSpec", "ExperimentResult", "plan_runs",
           "write_outputs", "run_specs", "WALL_CONTACT_M", "RunFailed", "ATTEMPTS"]

#: a run's max deviation "reaches d" within this [m] (the simulator's wall-contact band)
WALL_CONTACT_M = 0.01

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


# ------------------------------------------------------------------------------------------ runs
@dataclass(frozen=True)
class RunSpec:
    """One simulated run of the experiment: a subject on a route under a condition (:mod:`.compare`)."""

    index: int
    condition: str
    subject_index: int
    subject: GuidedSubject
    route: str
    seed: int
    lane_half_width_m: float
    arrow: bool
    lane_mode: str
    destination_profile: str | None
    path: str
    max_time_s: float
    run_dir: str | None


@dataclass
class ExperimentResult:
    """What :func:`run_experiment` measured: ``runs[condition][(subject index, route)]`` (SimResults), the
    comparisons' statistics and the findings, the wall time and the worker count."""

    runs: dict[str, dict[tuple[int, str], SimResult]]
    stats: dict[str, ComparisonStats]
    findings: list[Finding]
    wall_time_s: float
    jobs: int
    failed: list[str] = field(default_factory=list)      #: runs that failed every attempt (machine trouble)

    def all_runs(self) -> list[SimResult]:
        return [r for by_key in self.runs.values() for r in by_key.values()]


_WORKER: dict[str, Any] = {}


def _worker_init(config_file: str) -> None:
    """Each worker process loads the config and the Pinocchio model once."""
    from iiwa_comanip.runtime.config import load_config
    from iiwa_comanip.runtime.controller import build_controller

    config = load_config(config_file)
    _WORKER["config"] = config
    _WORKER["model"] = build_controller(config).model


class RunFailed(ComanipError):
    """A run of the experiment failed ``attempts`` times (``reason``: the last error); picklable, so a worker's
    failure reaches the parent process as it is."""

    def __init__(self, run: str, reason: str, attempts: int = 1) -> None:
        self.run, self.reason, self.attempts = run, reason, attempts
        super().__init__(f"experiment run {run}: {reason} ({attempts} attempt(s))")

    def __reduce__(self) -> tuple[type, tuple[str, str, int]]:
        return (RunFailed, (self.run, self.reason, self.attempts))


#: a run is tried this often: the drives' bring-up runs on the wall clock and can fail on a loaded machine,
#: and a run with a barrier timeout is no longer guaranteed to be the run of its seed
ATTEMPTS = 3


def _run(spec: RunSpec) -> tuple[int, SimResult]:
    """One run in this process with the worker's config and model (``_worker_init`` or the caller's), tried
    up to :data:`ATTEMPTS` times while the bring-up fails (:class:`HardwareError`) or a barrier timed out."""
    import dataclasses
    import logging

    from iiwa_comanip.runtime.controller import build_controller
    from iiwa_comanip.sim.simulate import SimOptions, simulate

    config = _WORKER["config"]
    if spec.lane_mode != config.paths.lane_mode:
        config = dataclasses.replace(config, paths=dataclasses.replace(config.paths, lane_mode=spec.lane_mode))
    opts = SimOptions(path=spec.path, lane_half_width_m=spec.lane_half_width_m, operator="guided", seed=spec.seed,
                      route=spec.route, max_time_s=spec.max_time_s, subject=spec.subject, arrow=spec.arrow,
                      destination_profile=spec.destination_profile)
    label = f"{spec.condition}/{spec.subject.name}-{spec.route}"
    res: SimResult | None = None
    for attempt in range(1, ATTEMPTS + 1):
        try:
            res = simulate(config, opts, spec.run_dir, controller=build_controller(config, model=_WORKER["model"]))
        except HardwareError as exc:
            if attempt == ATTEMPTS:
                raise RunFailed(label, str(exc), attempt) from None
            logging.getLogger(__name__).warning("%s: %s; trying again", label, exc)
            continue
        except Exception as exc:  # noqa: BLE001 - the process boundary: an error the parent can unpickle
            raise RunFailed(label, f"{type(exc).__name__}: {exc}", attempt) from None
        if res.barrier_timeouts == 0:
            break
        logging.getLogger(__name__).warning("%s: %d barrier timeout(s); trying again", label, res.barrier_timeouts)
    assert res is not None
    return spec.index, res


def _attempt(spec: RunSpec) -> tuple[int, SimResult | RunFailed]:
    """:func:`_run`, its failure returned instead of raised (the worker goes on with the next run)."""
    try:
        return _run(spec)
    except RunFailed as exc:
        return spec.index, exc


def run_specs(config: Config, specs: Sequence[RunSpec], *, jobs: int = 1,
              on_run: Callable[[int, int, RunSpec, SimResult], None] | None = None,
              failures: list[RunFailed] | None = None) -> dict[int, SimResult]:
    """Run ``specs`` (``RunSpec.index`` must be its position) in this process (``jobs = 1``, with ``config``)
    or on ``jobs`` worker processes (each loads ``config.file``); ``on_run(done, total, spec, result)`` as
    runs finish. Returns ``{index: result}``; each result depends only on its spec (deterministic). A run
    that failed :data:`ATTEMPTS` times is missing from the result and appended to ``failures`` (raised when
    ``failures`` is None)."""
    done: dict[int, SimResult] = {}
    finished = 0

    def take(i: int, res: SimResult | RunFailed) -> None:
        nonlocal finished
        finished += 1
        if isinstance(res, RunFailed):
            if failures is None:
                raise res
            failures.append(res)
            return
        done[i] = res
        if on_run is not None:
            on_run(finished, len(specs), specs[i], res)

    if jobs <= 1 or len(specs) <= 1:
        from iiwa_comanip.runtime.controller import build_controller

        _WORKER["config"] = config
        _WORKER["model"] = build_controller(config).model
        for spec in specs:
            take(*_attempt(spec))
        return done
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")        # canopen and the sockets use threads: no fork
    with ctx.Pool(min(jobs, len(specs)), initializer=_worker_init, initargs=(str(config.file),)) as pool:
        for i, res in pool.imap_unordered(_attempt, specs):
            take(i, res)
    return done


def plan_runs(out_dir: str | FsPath | None, conditions: Sequence[str], subjects: Sequence[GuidedSubject], *,
              path: str, seed: int, widths: Sequence[float], routes: Sequence[str], max_time_s: float) -> list[RunSpec]:
    """Every run: condition x subject x route; subject ``i`` has seed ``1000·seed + i`` in every condition and
    on both routes (the pairing of the comparisons)."""
    specs: list[RunSpec] = []
    for cname in conditions:
        cond = CONDITIONS[cname]
        for i, subject in enumerate(subjects):
            for route in routes:
                run_dir = (str(FsPath(out_dir) / "runs" / cname / f"{subject.name}-{route}")
                           if out_dir is not None else None)
                specs.append(RunSpec(len(specs), cname, i, subject, route, 1000 * seed + i,
                                     float(widths[cond.width_index]), cond.arrow, cond.lane_mode,
                                     cond.destination_profile, path, max_time_s, run_dir))
    return specs


def run_experiment(config: Config, out_dir: str | FsPath, *, path: str = "paper_route", seed: int = 0,
                   n_subjects: int = 5, widths: Sequence[float] = (0.25, 0.5),
                   routes: Sequence[str] = ("forward", "reverse"), max_time_s: float = 180.0,
                   compare: Sequence[str] = (), jobs: int = 1,
                   on_run: Callable[[int, int, RunSpec, SimResult], None] | None = None,
                   keep_runs: bool = True) -> ExperimentResult:
    """The paper's protocol (conditions ``base`` and ``wide``: d = ``widths``) and the comparisons ``compare``
    (names of :data:`~iiwa_comanip.sim.compare.COMPARISONS`), all with the cue-following operator.

    Writes to ``out_dir``: ``runs/<condition>/<subject>-<route>/`` (if ``keep_runs``), ``runs.csv``,
    ``table1.csv``, ``table2.csv``, ``compare.csv`` (with comparisons), ``experiment.md``, ``figure8.png`` and
    ``compare.png`` (with comparisons). ``jobs`` > 1 runs that many worker processes (at most 2 on the
    shipped machine); each loads ``config.file`` (a config changed in memory needs ``jobs = 1``). The
    results do not depend on ``jobs``: every run is deterministic for its seed.
    """
    import time

    from iiwa_comanip.sim.compare import COMPARISONS, compare as compare_stats, conditions_for, findings
    from iiwa_comanip.sim.guided import draw_guided_subjects

    if len(widths) != 2:
        raise ConfigError("--widths", "widths", widths, "two lane half-widths [m]: narrow,wide")
    wall0 = time.monotonic()
    out = FsPath(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    subjects = draw_guided_subjects(seed, n_subjects)
    conditions = conditions_for(list(compare))
    specs = plan_runs(out if keep_runs else None, conditions, subjects, path=path, seed=seed, widths=widths,
                      routes=routes, max_time_s=max_time_s)
    jobs = max(1, min(int(jobs), len(specs)))
    failed: list[RunFailed] = []
    done = run_specs(config, specs, jobs=jobs, on_run=on_run, failures=failed)
    runs: dict[str, dict[tuple[int, str], SimResult]] = {c: {} for c in conditions}
    for spec in specs:
        if spec.index in done:
            runs[spec.condition][(spec.subject_index, spec.route)] = done[spec.index]
    names = [c.name for c in COMPARISONS if c.name in compare]
    stats = {c.name: compare_stats(runs, c, seed=seed) for c in COMPARISONS if c.name in names}
    base_wide = list(runs["base"].values()) + list(runs["wide"].values())
    reach = cluster_bootstrap(_by_subject(base_wide, lambda r: 1.0 if r.max_deviation_m >= r.lane_half_width_m
                                           - WALL_CONTACT_M else 0.0), seed=seed)
    near = sharp_bend_share(base_wide, _sharp_bends(_route_path(config, path)), seed=seed + 1)
    found = findings(stats, reach=reach, near_bend=near)
    result = ExperimentResult(runs, stats, found, time.monotonic() - wall0, jobs, [str(f) for f in failed])
    write_outputs(result, out, path=path, seed=seed, subjects=subjects, widths=widths, routes=routes, specs=specs)
    return result


def _by_subject(runs: Iterable[SimResult], get: Callable[[SimResult], float]) -> list[list[float]]:
    groups: dict[str, list[float]] = {}
    for r in runs:
        groups.setdefault(r.subject, []).append(get(r))
    return [groups[k] for k in sorted(groups)]


def _route_path(config: Config, path: str) -> Path:
    from iiwa_comanip.sim.simulate import _resolve_path

    return _resolve_path(config, path)[1]


def _sharp_bends(path: Path, sharp_deg: float = 45.0) -> list[tuple[float, float]]:
    """The positions of the vertices where the path turns by ``sharp_deg`` or more."""
    xy = [(float(p[0]), float(p[1])) for p in path.simplified.path.poses]
    out = []
    for a, b, c in zip(xy, xy[1:], xy[2:]):
        h0 = math.atan2(b[1] - a[1], b[0] - a[0])
        h1 = math.atan2(c[1] - b[1], c[0] - b[0])
        if abs(math.remainder(h1 - h0, math.tau)) >= math.radians(sharp_deg):
            out.append(b)
    return out


# ------------------------------------------------------------------------------------------ outputs
_RUN_COLUMNS = ("condition", "subject", "route", "seed", "d_m", "arrow", "lane_mode", "destination_profile",
                "completed", "end_state", "time_s", "mean_deviation_m", "max_deviation_m", "wall_contact_s",
                "peak_force_n", "final_distance_m", "lane_excess_m", "max_heading_change_deg", "faults", "requests",
                "barrier_timeouts")


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else f"{v:.4f}"
    return str(v)


def write_runs_csv(specs: Sequence[RunSpec], results: Mapping[int, SimResult], file: FsPath) -> FsPath:
    """``runs.csv``: one row per run (the conditions and every score)."""
    with open(file, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(_RUN_COLUMNS)
        for sp in specs:
            r = results[sp.index]
            w.writerow([_cell(v) for v in (
                sp.condition, sp.subject.name, sp.route, sp.seed, sp.lane_half_width_m, sp.arrow, sp.lane_mode,
                sp.destination_profile or "", r.completed, r.end_state, r.time_s, r.mean_deviation_m,
                r.max_deviation_m, r.wall_contact_s, r.peak_force_n, r.final_distance_m, r.lane_excess_m,
                r.max_heading_change_deg, " ".join(f["code"] for f in r.faults), " | ".join(r.operator_requests),
                r.barrier_timeouts)])
    return file


def write_outputs(result: ExperimentResult, out: FsPath, *, path: str, seed: int, subjects: Sequence[GuidedSubject],
                  widths: Sequence[float], routes: Sequence[str], specs: Sequence[RunSpec]) -> None:
    """The files of :func:`run_experiment` (its docstring)."""
    from iiwa_comanip.sim.compare import comparison_markdown, comparison_rows, findings_markdown
    from iiwa_comanip.sim.figures import compare_figure, figure8

    by_index = {sp.index: result.runs[sp.condition][(sp.subject_index, sp.route)] for sp in specs
                if (sp.subject_index, sp.route) in result.runs[sp.condition]}
    write_runs_csv([sp for sp in specs if sp.index in by_index], by_index, out / "runs.csv")
    protocol = list(result.runs["base"].values()) + list(result.runs["wide"].values())
    t1, t2 = table1(protocol), table2(protocol)
    write_tables(t1, t2, out)
    if result.stats:
        rows = comparison_rows(result.stats)
        with open(out / "compare.csv", "w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            for row in rows:
                w.writerow({k: _cell(v) for k, v in row.items()})
        compare_figure(result.stats, out / "compare.png")
    first = subjects[0].name
    pair = [result.runs[c][(0, routes[0])] for c in ("base", "wide") if (0, routes[0]) in result.runs[c]]
    figure8(pair, out / "figure8.png",
            titles=[f"{first} {ROUTE_LABELS.get(routes[0], routes[0])}, d = {r.lane_half_width_m:g} m"
                    + (f": {r.time_s:.1f} s" if r.completed and r.time_s is not None else ": not completed")
                    for r in pair])
    from iiwa_comanip.sim.simulate import SimOptions

    dflt = SimOptions()
    every = result.all_runs()
    worst = max((r.lane_excess_m for r in every), default=0.0)
    faults = sorted({f["code"] for r in every for f in r.faults})
    timeouts = sum(r.barrier_timeouts for r in every)
    n_cond = len(result.runs)
    cmd = (f"iiwa-comanip experiment --path {path} --seed {seed} --subjects {len(subjects)} "
           f"--widths {widths[0]:g},{widths[1]:g}"
           + (f" --compare {','.join(result.stats)}" if result.stats else "") + f" --jobs {result.jobs} --out DIR")
    labels = {name: CONDITIONS[name].label.replace("narrow d", f"d = {widths[0]:g} m")
              .replace("wide d", f"d = {widths[1]:g} m") for name in result.runs}
    notes = [
        f"`{cmd}`: {len(every)} simulated runs ({n_cond} condition(s) x {len(subjects)} subjects x "
        f"{len(routes)} routes) in {result.wall_time_s / 60.0:.1f} min of wall time with {result.jobs} worker "
        "process(es) on this machine (2 cores, shared).",
        "",
        "The subjects are **cue-following** simulated operators (`sim.guided`, `--operator guided`): they know "
        "only what a person beside the part knows -- the projected arrow of eq. 28 as the projector draws it, "
        "the LEDs, the destination once in sight (2-4 m) and the lane's walls felt through the part -- with a "
        "reaction delay of 0.2-0.4 s, noise on the arrow's angle, and their own walking speed, acceleration and "
        "push limit; they know neither the path, nor d, nor the controller's gain. Every run has the "
        f"disturbances of `sim.disturbances`: tools differing from the tool files by a drawn error "
        f"(`{dflt.tool_error}`), torque sensor noise ({dflt.torque_noise_nm:g} N·m) and offsets "
        f"({dflt.torque_bias_nm:g} N·m std), an arm link with {dflt.arm_latency_s * 1000:g} ms latency and "
        f"{dflt.arm_loss * 100:g} % loss, and the part turned at bends. Tables 1-2 come from the conditions `base` "
        "and `wide` "
        f"(d = {widths[0]:g} and {widths[1]:g} m), all {len(subjects)} subjects (the paper: 5). Time: mean and "
        "sample σ over the completed runs; deviation: 15 Hz samples of the TRUE platform position pooled.",
    ]
    md = markdown_report(t1, t2, title="Simulated experiment vs. the paper", notes=notes).rstrip("\n").split("\n")
    md += ["", "![Figure 8: trajectory percentage and deviation of two transports (guided operator)](figure8.png)", ""]
    if result.stats:
        md += ["## A/B comparisons", "",
               "Pooled mean over the runs with a 95 % bootstrap interval (10 000 resamples of the subjects, both "
               "routes of a subject together); B − A is the paired difference (same subject, seed and route), "
               "over the pairs where both sides have a value (time and final distance: completed runs only).",
               ""]
        md += comparison_markdown(result.stats, labels)
        md += ["![A/B: paired differences with their 95 % intervals](compare.png)", ""]
    md += ["## The paper's findings", "",
           "Reproduced: the deciding interval excludes 0 on the paper's side; contradicted: it excludes 0 on the "
           "other side; not reproduced: it contains 0 (no evidence either way at this sample size).", ""]
    md += findings_markdown(result.findings)
    md += ["## Checks", "",
           f"- Largest excursion of the true platform position beyond the lane, every 5 ms cycle of every run: "
           f"{worst * 1000:.1f} mm (must hold: at most 10 mm).",
           f"- Faults latched: {', '.join(faults) or 'none'}; barrier timeouts (a run no longer guaranteed "
           f"reproducible): {timeouts}.",
           f"- Runs that failed every attempt (the drives' wall-clock bring-up on a loaded machine; left out of "
           f"the statistics): {len(result.failed)}" + "".join(f"\n  - {f}" for f in result.failed),
           ""]
    (out / "experiment.md").write_text("\n".join(md), encoding="utf-8")

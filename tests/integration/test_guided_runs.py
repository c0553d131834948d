"""Issue #15 in simulated time: the cue-following operator (``--operator guided``) on the daemon's controller,
with the disturbances of ``sim.disturbances``; the experiment's A/B command.

Must hold: the same seed gives byte-identical traces; the guided operator completes >= 95 % of the runs on the
shipped routes and their 0.1 m resamplings with d = 0.25 m, the true platform never beyond d + 0.01 m.
CI runs a few cases; the ``slow`` sweep runs 20 subjects x both routes x 4 paths on two worker processes.
"""

from __future__ import annotations

import csv
import json
import math
import pickle
from dataclasses import replace
from pathlib import Path as FsPath

import pytest

from iiwa_comanip.cli import main
from iiwa_comanip.pathfile import load_path, save_path
from iiwa_comanip.resources import config_dir
from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.sim.experiment import RunFailed, RunSpec, run_specs
from iiwa_comanip.sim.guided import draw_guided_subjects
from iiwa_comanip.sim.simulate import LANE_TOLERANCE_M, SIM_EPOCH_NS, SIM_EPOCH_UTC, SimOptions, simulate
from iiwa_comanip.sim.turning import TurnHabit

SHIPPED = ("paper_route", "straight_demo")


def resampled(path, step_m: float):
    """The same polyline with a pose every ``step_m`` of arc length (the corners cut by less than a step)."""
    from iiwa_comanip.layers.path import Path

    n = int(path.length_m / step_m)
    xy = [path.point_at(k * step_m) for k in range(n + 1)]
    if path.length_m - n * step_m > 1e-6:
        xy.append(path.point_at(path.length_m))
    poses = [(x, y, math.atan2(b[1] - a[1], b[0] - a[0]))
             for (x, y), (a, b) in zip(xy, list(zip(xy, xy[1:])) + [(xy[-2], xy[-1])])]
    return Path.from_poses(poses)


@pytest.fixture(scope="module")
def config():
    return load_config(None)


@pytest.fixture(scope="module")
def dense(tmp_path_factory) -> dict[str, FsPath]:
    out = tmp_path_factory.mktemp("dense")
    files = {}
    for name in SHIPPED:
        base = load_path(config_dir() / "paths" / f"{name}.toml").path
        f = out / f"{name}_0.1m.toml"
        save_path(f, f"{name}_dense", resampled(base, 0.1))
        files[name] = f
    return files


def check(r, d: float, label: object) -> None:
    assert r.faults == [], (label, r.faults)
    assert r.end_state == "ARRIVED" and r.completed, (label, r.end_state, r.operator_requests)
    assert r.max_deviation_m <= d + LANE_TOLERANCE_M, (label, r.max_deviation_m)


@pytest.fixture(scope="module")
def paper0(config):
    """The guided subject of seed 0 on the paper route, d = 0.25 m, arrow on (shared by two tests)."""
    return simulate(config, SimOptions(path="paper_route", lane_half_width_m=0.25, operator="guided", seed=0))


def test_guided_operator_arrives_on_the_paper_route(paper0) -> None:
    r = paper0
    check(r, 0.25, "paper_route")
    assert 15.0 < r.time_s < 60.0
    assert r.subject == "G1" and r.peak_force_n > 16.0          # it had to push past the dead band by itself
    assert r.arm_datagrams_lost > 0                              # the default arm link loses some datagrams


def test_guided_operator_arrives_on_a_dense_resampling(config, dense) -> None:
    r = simulate(config, SimOptions(path=str(dense["straight_demo"]), lane_half_width_m=0.25, operator="guided",
                                    seed=3, route="reverse"))
    check(r, 0.25, "straight_demo 0.1 m reverse")


def test_guided_operator_arrives_on_the_dense_paper_route_reverse(config, dense) -> None:
    """The cheap CI variant of the sweep's hardest case: the sharp bend first, poses every 0.1 m."""
    sub = draw_guided_subjects(11, 3)[2]
    r = simulate(config, SimOptions(path=str(dense["paper_route"]), lane_half_width_m=0.25, operator="guided",
                                    seed=7, route="reverse", subject=sub))
    check(r, 0.25, "paper_route 0.1 m reverse")
    assert r.final_distance_m <= config.paths.arrival_radius_m


def test_same_seed_same_files_other_seed_other_trace(tmp_path: FsPath) -> None:
    """trace.csv, summary.json and run.mcap are the same bytes for the same seed, in another directory."""
    files = ("trace.csv", "summary.json", "run.mcap")

    def run(seed: int, name: str) -> dict[str, bytes]:
        out = tmp_path / name
        assert main(["simulate", "--path", "paper_route", "--operator", "guided", "--lane-half-width", "0.25",
                     "--seed", str(seed), "--max-time", "6", "--arm-link", "0.01,0.05", "--tool-error", "datasheet",
                     "--quiet", "--no-figure", "--out", str(out)]) == 0
        return {f: (out / f).read_bytes() for f in files}

    a, b, c = run(4, "a"), run(4, "b"), run(5, "c")
    for f in files:
        assert a[f] == b[f], f
        assert a[f] != c[f], f
    summary = json.loads(a["summary.json"])
    assert summary["started_utc"] == SIM_EPOCH_UTC and summary["run_dir"] == "."
    assert summary["summary_file"] == "summary.json" and "wall_time_s" not in summary
    assert summary["mcap"]["start_ns"] == SIM_EPOCH_NS and summary["mcap"]["cycles_written"] > 1000


def test_the_arrow_is_what_keeps_the_operator_near_the_path(config, paper0) -> None:
    """Same subject and seed, the projector on and off: without the arrow the subject finds the way by the walls
    (and the destination once in sight), further from the path and longer against the border."""
    on = paper0
    off = simulate(config, SimOptions(path="paper_route", lane_half_width_m=0.25, operator="guided", seed=0,
                                      arrow=False))
    assert off.mean_deviation_m > on.mean_deviation_m + 0.02
    assert off.wall_contact_s > on.wall_contact_s
    assert off.max_deviation_m <= 0.25 + LANE_TOLERANCE_M


def test_the_twist_turns_the_platform_eq_6_and_10(config) -> None:
    """A subject strong enough to twist past the dead band (21 N·m at the part's centre is 3 N·m at the TCPs,
    eq. 10's min_torque) turns the platform at the bend; with --no-twist it never turns."""
    sub = replace(draw_guided_subjects(2, 1)[0], turn=TurnHabit(gain_1_s=1.5, max_couple_nm=22.0, patience_s=6.0))
    opts = SimOptions(path="straight_demo", lane_half_width_m=0.5, operator="guided", seed=2, subject=sub)
    turned = simulate(config, opts)
    straight = simulate(config, replace(opts, twist=False))
    check(turned, 0.5, "twist")
    assert turned.max_heading_change_deg > 2.0
    assert straight.max_heading_change_deg < 0.01


def test_experiment_compare_writes_the_ab_report(tmp_path: FsPath) -> None:
    """The cheap variant: one subject on the short demo path, two comparisons, two worker processes."""
    out = tmp_path / "exp"
    assert main(["experiment", "--path", "straight_demo", "--subjects", "1", "--compare", "width,profile",
                 "--jobs", "2", "--quiet", "--no-runs", "--out", str(out)]) == 0
    rows = list(csv.DictReader((out / "runs.csv").open()))
    assert sorted({r["condition"] for r in rows}) == ["base", "positioning", "wide"] and len(rows) == 6
    assert {r["seed"] for r in rows} == {"0"}                        # the same seed on every side
    md = (out / "experiment.md").read_text()
    for key in ("| F2 |", "| F4 |", "| F8 |", "### `width`", "### `profile`", "Largest excursion"):
        assert key in md
    assert all(v in md for v in ("reproduced",)) and "[" in md
    comp = list(csv.DictReader((out / "compare.csv").open()))
    assert {(r["comparison"], r["side"]) for r in comp} >= {("width", "B-A"), ("profile", "B-A forward")}
    assert (out / "compare.png").stat().st_size > 10_000 and (out / "figure8.png").stat().st_size > 10_000


@pytest.mark.slow
@pytest.mark.timeout(7200)           # 160 runs on two workers: ~20 min on a loaded 2-core machine (scaled)
def test_guided_completes_the_shipped_routes_and_resamplings(config, dense) -> None:
    """Must hold: >= 95 % ARRIVED with d = 0.25 m, the true platform never beyond d + 0.01 m (every run);
    20 subjects x both routes x the 2 shipped paths and their 0.1 m resamplings."""
    subjects = draw_guided_subjects(11, 20)
    specs = []
    for path in [*SHIPPED, *(str(f) for f in dense.values())]:
        for route in ("forward", "reverse"):
            for i, sub in enumerate(subjects):
                specs.append(RunSpec(len(specs), "base", i, sub, route, 100 + i, 0.25, True, "projection", None,
                                     path, 180.0, None))
    done = run_specs(config, specs, jobs=2)
    arrived = [done[s.index].completed and done[s.index].end_state == "ARRIVED" for s in specs]
    assert sum(arrived) >= math.ceil(0.95 * len(specs)), [(s.path, s.route, s.seed) for s, ok in zip(specs, arrived)
                                                          if not ok]
    worst = max(done[s.index].max_deviation_m for s in specs)
    assert worst <= 0.25 + LANE_TOLERANCE_M


@pytest.mark.slow
def test_experiment_results_do_not_depend_on_the_worker_count(tmp_path: FsPath) -> None:
    for jobs in ("1", "2"):
        assert main(["experiment", "--subjects", "1", "--compare", "width", "--jobs", jobs, "--quiet", "--no-runs",
                     "--out", str(tmp_path / jobs)]) == 0
    assert (tmp_path / "1" / "runs.csv").read_bytes() == (tmp_path / "2" / "runs.csv").read_bytes()
    assert (tmp_path / "1" / "compare.csv").read_bytes() == (tmp_path / "2" / "compare.csv").read_bytes()


def test_a_failing_run_is_reported_not_fatal_and_crosses_the_process_boundary(config, tmp_path: FsPath) -> None:
    """A run that fails (here: a path file that does not exist) is listed in ``failures``; the others run;
    the failure reaches the parent from a worker process (picklable), so the pool does not hang."""
    sub = draw_guided_subjects(0, 1)[0]
    good = RunSpec(0, "base", 0, sub, "forward", 0, 0.25, True, "projection", None, "straight_demo", 3.0, None)
    bad = replace(good, index=1, path=str(tmp_path / "missing.toml"))
    failures: list[RunFailed] = []
    done = run_specs(config, [good, bad], jobs=2, failures=failures)
    assert list(done) == [0] and done[0].sim_time_s >= 3.0
    assert len(failures) == 1 and "base/G1-forward" in str(failures[0]) and "missing.toml" in str(failures[0])
    again = pickle.loads(pickle.dumps(failures[0]))
    assert isinstance(again, RunFailed) and str(again) == str(failures[0])
    with pytest.raises(RunFailed):
        run_specs(config, [bad], jobs=1)

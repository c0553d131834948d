"""Issue #12 Must hold, in simulated time (``iiwa_comanip.sim.simulate``: the daemon's controller, mock
CiA 402 drives, the nominal simulated operator): dense versions of the shipped paths and a path taught
with ``teach-path --hw sim`` ARRIVE, stopped within the arrival radius of the last pose, the true
platform never further than d + 0.01 m from the path; inserting collinear poses changes neither the
arrival nor the time (within 2 %).

CI's cheap variant is seed 0 of the resampled paths on both routes and lane widths; the sweep (marker
``sweep``, off by default: ``.venv/bin/python -m pytest -m sweep``) adds the shipped paths themselves
(seeds 0-2) and seeds 1-2 of the resampled ones, the time comparison on both paths and lane widths, and
six heading band runs. With the heading band on (``layers/heading.py``, the operator twisting the part at
bends: ``torque_about_midpoint`` in the profile so the twist turns the platform) the run still arrives
and the true yaw stays within the band.
"""

from __future__ import annotations

import math
import re
from pathlib import Path as FsPath

import pytest

from iiwa_comanip.cli import main
from iiwa_comanip.layers.path import Path
from iiwa_comanip.pathfile import load_path, save_path
from iiwa_comanip.resources import config_dir
from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.sim.simulate import LANE_TOLERANCE_M, SimOptions, simulate

SHIPPED = ("paper_route", "straight_demo")


def every(path: Path, step_m: float, keep_poses: bool) -> Path:
    """A pose every ``step_m`` of arc length (a planner's export; the corners are cut by less than a
    step), or, with ``keep_poses``, also every original pose (the same polyline: collinear poses added)."""
    marks = [k * step_m for k in range(int(path.length_m / step_m) + 1)]
    if keep_poses:
        marks = sorted(set(marks) | {path.pose_arc_m(i) for i in range(path.num_poses)})
    if path.length_m - marks[-1] > 1e-6:
        marks.append(path.length_m)
    xy: list[tuple[float, float]] = []
    for s in marks:
        p = path.point_at(s)
        if not xy or math.hypot(p[0] - xy[-1][0], p[1] - xy[-1][1]) > 1e-4:
            xy.append(p)
    poses = [(x, y, math.atan2(b[1] - a[1], b[0] - a[0]))
             for (x, y), (a, b) in zip(xy, list(zip(xy, xy[1:])) + [(xy[-2], xy[-1])])]
    return Path.from_poses(poses)


@pytest.fixture(scope="module")
def config():
    return load_config(None)


@pytest.fixture(scope="module")
def dense_files(tmp_path_factory) -> dict[tuple[str, str], FsPath]:
    """Path files of the shipped paths with a pose every 0.1 m: ``pure`` and ``keep`` (module docstring)."""
    out = tmp_path_factory.mktemp("dense")
    files = {}
    for name in SHIPPED:
        base = load_path(config_dir() / "paths" / f"{name}.toml").path
        for kind in ("pure", "keep"):
            f = out / f"{name}_{kind}.toml"
            dense = every(base, 0.1, keep_poses=kind == "keep")
            assert dense.num_poses > 10 * base.num_poses
            save_path(f, f"{name}_{kind}", dense)
            files[(name, kind)] = f
    return files


@pytest.fixture(scope="module")
def taught(tmp_path_factory) -> FsPath:
    """The paper route as an operator teaches it (teach-path --hw sim, slip and a noisy localization),
    with a 1 cm tolerance: a pose where the recording bends by more than 1 cm."""
    f = tmp_path_factory.mktemp("taught") / "taught.toml"
    assert main(["teach-path", "--hw", "sim", "--out", str(f), "--tolerance", "0.01", "--seed", "3"]) == 0
    return f


def check_arrives(config, path: FsPath | str, d: float, seed: int = 0, route: str = "forward"):
    r = simulate(config, SimOptions(path=str(path), lane_half_width_m=d, seed=seed, route=route))
    label = (str(path), d, seed, route)
    assert r.faults == [], (label, r.faults)
    assert r.end_state == "ARRIVED" and r.completed, (label, r.end_state, r.samples[-1])
    assert r.final_distance_m <= config.paths.arrival_radius_m, (label, r.final_distance_m)
    assert r.max_deviation_m <= d + LANE_TOLERANCE_M, (label, r.max_deviation_m)
    shown = [smp[1] for smp in r.samples]                # progress [%] at 15 Hz: monotone, < 100 until ARRIVED
    assert all(b >= a for a, b in zip(shown, shown[1:])) and max(shown) <= 100.0, label
    return r


@pytest.mark.parametrize("route", ["forward", "reverse"])
@pytest.mark.parametrize("d", [0.25, 0.5])
@pytest.mark.parametrize("name", SHIPPED)
def test_dense_shipped_paths_arrive(config, dense_files, name: str, d: float, route: str) -> None:
    check_arrives(config, dense_files[(name, "pure")], d, route=route)


@pytest.mark.slow
@pytest.mark.sweep
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("route", ["forward", "reverse"])
@pytest.mark.parametrize("d", [0.25, 0.5])
@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_paths_arrive_sweep(config, name: str, d: float, route: str, seed: int) -> None:
    check_arrives(config, name, d, seed=seed, route=route)


@pytest.mark.parametrize("d", [0.25, 0.5])
def test_taught_path_arrives(config, taught, d: float) -> None:
    assert load_path(taught).path.num_poses >= 8
    check_arrives(config, taught, d)


def test_collinear_poses_change_neither_arrival_nor_time(config, dense_files) -> None:
    """paper_route and the same polyline with a pose every 0.1 m: the same run (time within 2 %)."""
    base = check_arrives(config, "paper_route", 0.5)
    dense = check_arrives(config, dense_files[("paper_route", "keep")], 0.5)
    assert abs(dense.time_s - base.time_s) <= 0.02 * base.time_s, (base.time_s, dense.time_s)
    assert abs(dense.final_distance_m - base.final_distance_m) <= 0.01


@pytest.mark.slow
@pytest.mark.sweep
@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("route", ["forward", "reverse"])
@pytest.mark.parametrize("d", [0.25, 0.5])
@pytest.mark.parametrize("name", SHIPPED)
def test_dense_shipped_paths_arrive_sweep(config, dense_files, name: str, d: float, route: str, seed: int) -> None:
    check_arrives(config, dense_files[(name, "pure")], d, seed=seed, route=route)


@pytest.mark.slow
@pytest.mark.sweep
@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("d", [0.25, 0.5])
def test_collinear_poses_time_sweep(config, dense_files, d: float, seed: int) -> None:
    for name in SHIPPED:
        base = check_arrives(config, name, d, seed=seed)
        dense = check_arrives(config, dense_files[(name, "keep")], d, seed=seed)
        assert abs(dense.time_s - base.time_s) <= 0.02 * base.time_s, (name, base.time_s, dense.time_s)


def check_band(config, path: str, d: float, band_deg: float, seed: int = 0, route: str = "forward"):
    r = simulate(config, SimOptions(path=path, lane_half_width_m=d, seed=seed, route=route, heading_band_deg=band_deg))
    label = (path, d, band_deg, seed, route)
    assert r.faults == [] and r.end_state == "ARRIVED", (label, r.end_state, r.faults)
    assert r.final_distance_m <= config.paths.arrival_radius_m, (label, r.final_distance_m)
    assert r.max_deviation_m <= d + LANE_TOLERANCE_M, (label, r.max_deviation_m)
    assert r.max_heading_error_deg is not None, label
    assert r.max_heading_error_deg <= band_deg + 0.5, (label, r.max_heading_error_deg)
    return r


def test_heading_band_run_stays_in_the_band_and_arrives(twisting_config) -> None:
    """paper_route, d = 0.25, band ±30 deg: the operator turns the part at the bends (107 deg at the
    station bay); without the band the same run lags the path's tangent by more than the band."""
    free = simulate(twisting_config, SimOptions(path="paper_route", lane_half_width_m=0.25, seed=0,
                                                heading_band_deg=0.0))
    assert free.end_state == "ARRIVED" and free.max_heading_error_deg is None
    r = check_band(twisting_config, "paper_route", 0.25, 30.0)
    assert r.max_heading_change_deg > 80.0          # it did turn into the station bay


@pytest.mark.slow
@pytest.mark.sweep
@pytest.mark.parametrize(("name", "route", "d", "band", "seed"), [
    ("paper_route", "reverse", 0.25, 30.0, 0), ("paper_route", "forward", 0.5, 30.0, 1),
    ("paper_route", "forward", 0.25, 30.0, 2), ("paper_route", "reverse", 0.5, 20.0, 2),
    ("straight_demo", "forward", 0.25, 15.0, 0), ("straight_demo", "reverse", 0.5, 20.0, 1)])
def test_heading_band_runs_sweep(twisting_config, name: str, route: str, d: float, band: float, seed: int) -> None:
    check_band(twisting_config, name, d, band, seed=seed, route=route)


@pytest.mark.slow
def test_demo_says_how_far_from_the_destination_it_stopped(tmp_path: FsPath,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    """`demo` (the daemon in real time, mock drives, the nominal operator) prints the final distance to the
    last pose in its summary line and records it in summary.json; when it ARRIVED (it does on a machine that
    keeps the 200 Hz loop: a starved real-time loop faults, ARM_STALE or RPDO timeout, and says so), both are
    within the arrival radius (it used to roll on 0.34-0.46 m after ARRIVED and stop 0.27-0.39 m away). The
    arrival itself is checked in simulated time above."""
    import json

    run_dir = tmp_path / "demo"
    rc = main(["demo", "--no-ui", "--max-time", "80", "--run-dir", str(run_dir)])
    out = capsys.readouterr().out
    m = re.search(r"summary: (.*?);.* final distance to the destination ([0-9.]+) m \(arrival radius", out)
    assert m is not None, out[-2000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert isinstance(summary["final_distance_m"], float)
    if m.group(1).startswith("ARRIVED"):
        assert rc == 0
        radius = load_config(None).paths.arrival_radius_m
        assert float(m.group(2)) <= radius and 0.0 <= summary["final_distance_m"] <= radius
        assert summary["completed"] is True and summary["state"] == "ARRIVED"
    else:                                   # a starved loop: the fault is in the summary, the distance too
        assert "fault" in out and summary["state"] == "FAULT", out[-2000:]

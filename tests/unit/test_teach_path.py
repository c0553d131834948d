"""Path teach-in: Douglas-Peucker; teach-path --hw sim on the paper route, replayed in its lane;
teach-path --hw mock through the daemon (TEACHING state) on a short route; how a teach-in ends."""

from __future__ import annotations

import math
import os
import shutil
import threading
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from _pose_sim import drive
from iiwa_comanip.cli import main
from iiwa_comanip.commands.teach_path import TeachSession, pose_source_warning, watch_enter
from iiwa_comanip.layers.path import Path
from iiwa_comanip.pathfile import load_path, save_path
from iiwa_comanip.pathsimplify import douglas_peucker, drop_close_points, hausdorff_m, poses_from_polyline
from iiwa_comanip.resources import config_dir
from iiwa_comanip.timescale import scaled

PAPER = config_dir() / "paths" / "paper_route.toml"


def test_dp_keeps_corners_drops_collinear() -> None:
    pts = [(x, 0.0) for x in np.linspace(0, 2, 21)] + [(2.0, y) for y in np.linspace(0.1, 1, 10)]
    idx = douglas_peucker(pts, 0.01)
    assert [pts[i] for i in idx] == [(0.0, 0.0), (2.0, 0.0), (2.0, 1.0)]


def test_dp_keeps_a_hairpin() -> None:
    """Distances to the chord SEGMENT: a route that goes out and comes back keeps its far end."""
    pts = [(0, 0), (1, 0), (2, 0), (1, 0.001), (0.5, 0.001)]
    assert douglas_peucker(pts, 0.05) == [0, 2, 4]


def test_dp_small_bump_under_tolerance_dropped() -> None:
    pts = [(0, 0), (1, 0.03), (2, 0)]
    assert douglas_peucker(pts, 0.05) == [0, 2]
    assert douglas_peucker(pts, 0.02) == [0, 1, 2]
    with pytest.raises(ValueError):
        douglas_peucker(pts, 0.0)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=2, max_size=40), st.floats(0.01, 1.0))
def test_dp_every_point_within_tolerance(pts, tol: float) -> None:
    idx = douglas_peucker(pts, tol)
    assert idx[0] == 0 and idx[-1] == len(pts) - 1 and idx == sorted(set(idx))
    assert hausdorff_m(pts, [pts[i] for i in idx]) <= tol + 1e-9


def test_drop_close_points_and_headings() -> None:
    pts = [(0, 0), (0.001, 0), (0.5, 0), (0.5, 0.001), (0.5, 1.0)]
    assert drop_close_points(pts, 0.05) == [0, 2, 4]
    poses = poses_from_polyline([(0, 0), (1, 0), (1, 1)])
    assert [round(math.degrees(p[2])) for p in poses] == [0, 90, 90]


@pytest.fixture(scope="module")
def taught(tmp_path_factory):
    out = tmp_path_factory.mktemp("paths") / "taught_route.toml"
    assert main(["teach-path", "--hw", "sim", "--out", str(out), "--tolerance", "0.05", "--seed", "3"]) == 0
    return out


def test_taught_path_matches_the_hidden_route(taught, capsys) -> None:
    pf = load_path(taught)
    ref = load_path(PAPER).path
    assert pf.name == "taught_route"
    assert 5 <= pf.path.num_poses <= 12           # a polyline, not the raw recording
    assert hausdorff_m(pf.path.poses, ref.poses) < 0.1
    assert abs(pf.path.length_m - ref.length_m) < 0.3
    assert math.hypot(*(np.subtract(pf.path.poses[-1][:2], ref.poses[-1][:2]))) < 0.05


def test_replayed_taught_path_keeps_the_platform_in_its_lane(taught) -> None:
    path = load_path(taught).path
    d = 0.25
    r = drive(path, d, seed=0)          # transit profile, slip 5 %, noisy delayed localization, fused
    assert r.arrived
    assert r.true_dev_max_m <= d + 0.01
    assert r.fused_err_max_m < 0.03


def test_refuses_existing_file_bad_tolerance_and_missing_directory(tmp_path, capsys) -> None:
    f = tmp_path / "x.toml"
    f.write_text("")
    assert main(["teach-path", "--hw", "mock", "--out", str(f)]) == 1
    assert "--force" in capsys.readouterr().err
    assert main(["teach-path", "--hw", "sim", "--out", str(tmp_path / "y.toml"), "--tolerance", "0"]) == 1
    assert "--tolerance" in capsys.readouterr().err
    assert main(["teach-path", "--hw", "real", "--out", str(tmp_path / "no" / "y.toml")]) == 1
    assert "existing directory" in capsys.readouterr().err
    assert main(["teach-path", "--hw", "sim", "--out", str(tmp_path / "z.toml"), "--profile", "nope"]) == 1
    assert "positioning" in capsys.readouterr().err


# --------------------------------------------------------------------------- the daemon (--hw mock)

def test_mock_teach_in_through_the_daemon(tmp_path, run_cli) -> None:
    """The daemon on mock hardware, the controller in TEACHING, a simulated operator along a short
    route with one bend: the written path has the bend and lies on the route."""
    ref_file = tmp_path / "short_ref.toml"
    ref = Path.from_poses(poses_from_polyline([(0.0, 0.0), (1.0, 0.0), (1.5, 0.3)]))
    save_path(ref_file, "short_ref", ref)
    cfg_dir = tmp_path / "config"                                 # the shipped config with a fused pose
    shutil.copytree(config_dir(), cfg_dir)
    robot = cfg_dir / "robot.toml"
    text = robot.read_text()
    assert 'source = "odometry"' in text
    robot.write_text(text.replace('source = "odometry"', 'source = "fused"', 1))
    out = tmp_path / "taught_short.toml"
    run = run_cli("teach-path", "--hw", "mock", "--config", str(robot), "--out", str(out), "--reference",
                  str(ref_file), "--no-ui", "--run-dir", str(tmp_path / "run"), "--max-time", f"{scaled(40):g}")
    assert run.rc == 0, run
    assert "warning" not in run.out, run                         # no drift warning, no pose faults
    assert "the simulated operator let go" in run.out, run       # ended by the operator, not the time limit
    pf = load_path(out)
    assert pf.path.num_poses == 3                                 # start, bend, end
    assert hausdorff_m(pf.path.poses, ref.poses) < 0.06
    assert math.hypot(*np.subtract(pf.path.poses[1][:2], (1.0, 0.0))) < 0.06
    assert math.hypot(*np.subtract(pf.path.poses[-1][:2], (1.5, 0.3))) < 0.06
    assert abs(pf.path.length_m - ref.length_m) < 0.1
    assert (tmp_path / "run" / "summary.json").exists()           # the daemon's own recorder ran


# --------------------------------------------------------------------------- how a teach-in ends

@pytest.fixture(scope="module")
def config_and_model():
    from iiwa_comanip.model import RobotModel
    from iiwa_comanip.runtime.config import load_config

    config = load_config()
    return config, RobotModel.from_config(config.robot)


@pytest.fixture
def controller(config_and_model):
    from iiwa_comanip.runtime.controller import build_controller

    return build_controller(*config_and_model)


def _runtime(ctl) -> SimpleNamespace:
    return SimpleNamespace(controller=ctl, last=None, hw=SimpleNamespace(world=None))


def _cycles(session: TeachSession, rt, t0: float, n: int, dt: float = 0.005) -> float:
    t = t0
    for _ in range(n):
        session.on_cycle(rt, t)
        t += dt
    return t


def test_odometry_source_is_warned(config_and_model) -> None:
    import dataclasses

    config = config_and_model[0]
    assert "drifts with wheel slip" in pose_source_warning(config)       # the shipped config: odometry
    fused = dataclasses.replace(config, pose=dataclasses.replace(config.pose, source="fused"))
    assert pose_source_warning(fused) is None


def test_session_starts_teaching_records_and_ends_with_enter(controller) -> None:
    rt = _runtime(controller)
    enter = threading.Event()
    enter.set()                                                    # pressed while the daemon was starting
    s = TeachSession("positioning", 20.0, end_request=enter)
    t = _cycles(s, rt, 10.0, 200)                                  # 1 s
    assert controller.state.value == "TEACHING" and controller.profile_name == "positioning"
    assert not s.stop_when(rt, t)
    assert len(s.rec.samples) == 20                                # 20 Hz for 1 s
    assert s.rec.samples[0][0] == pytest.approx(0.0)               # teach-in time, from its start
    enter.set()
    t = _cycles(s, rt, t, 1)
    assert controller.state.value == "IDLE"
    assert s.stop_when(rt, t) and s.rec.finished and s.fault is None
    assert "Enter" in s.ended
    _cycles(s, rt, t, 100)                                         # still recorded while coming to rest
    assert len(s.rec.samples) == 31                                # 0 .. 1.5 s at 20 Hz


def test_session_ends_on_tablet_cancel_and_signal(controller) -> None:
    for reason in ("cancelled by the operator", "service stopping (signal SIGINT)"):
        rt = _runtime(controller)
        s = TeachSession("positioning", 20.0)
        t = _cycles(s, rt, 0.0, 10)
        controller.cancel(reason)                                 # tablet Cancel / the daemon's controlled stop
        _cycles(s, rt, t, 1)
        assert s.stop_when(rt, t) and s.ended == reason and s.rec.finished


def test_session_fault_ends_without_recording(controller) -> None:
    from iiwa_comanip.runtime.supervisor import FaultCode

    rt = _runtime(controller)
    s = TeachSession("positioning", 20.0)
    t = _cycles(s, rt, 0.0, 100)
    n = len(s.rec.samples)
    controller.latch(FaultCode.ARM_STALE, "left arm silent")
    _cycles(s, rt, t, 100)
    assert s.stop_when(rt, t) and not s.rec.finished
    assert s.fault.startswith("ARM_STALE") and "left arm silent" in s.fault
    assert len(s.rec.samples) == n                                 # nothing recorded in FAULT


def test_session_refused_while_faulted(controller) -> None:
    from iiwa_comanip.runtime.supervisor import FaultCode

    rt = _runtime(controller)
    controller.latch(FaultCode.ARM_STALE, "x")
    s = TeachSession("positioning", 20.0)
    _cycles(s, rt, 0.0, 5)
    assert s.refused is not None and "reset first" in s.refused
    assert s.stop_when(rt, 0.0) and not s.rec.samples


def test_watch_enter_sets_on_a_line_not_on_eof() -> None:
    for data, expected in ((b"\n", True), (b"a\n\n", True), (b"", False)):
        r, w = os.pipe()
        with os.fdopen(r) as rs, os.fdopen(w, "wb") as ws:
            ev = threading.Event()
            th = watch_enter(rs, ev)
            ws.write(data)
            ws.close()
            th.join(timeout=scaled(5.0))
            assert not th.is_alive()
            assert ev.is_set() is expected

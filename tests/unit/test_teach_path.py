"""Path teach-in: Douglas-Peucker, and teach-path --hw mock on the paper route, replayed in its lane."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from _pose_sim import drive
from iiwa_comanip.cli import main
from iiwa_comanip.pathfile import load_path
from iiwa_comanip.pathsimplify import douglas_peucker, drop_close_points, hausdorff_m, poses_from_polyline
from iiwa_comanip.resources import config_dir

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
    assert main(["teach-path", "--hw", "mock", "--out", str(out), "--tolerance", "0.05", "--seed", "3"]) == 0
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


def test_refuses_existing_file_and_real_hw(tmp_path, capsys) -> None:
    f = tmp_path / "x.toml"
    f.write_text("")
    assert main(["teach-path", "--hw", "mock", "--out", str(f)]) == 1
    assert "--force" in capsys.readouterr().err
    assert main(["teach-path", "--hw", "real", "--out", str(tmp_path / "y.toml")]) == 1
    assert "not wired yet" in capsys.readouterr().err

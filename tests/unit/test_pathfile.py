"""Path files (config/paths/*.toml): load/save, validation messages, the shipped routes' geometry."""

from __future__ import annotations

import math
from pathlib import Path as FsPath

import pytest

from iiwa_comanip.errors import PathError
from iiwa_comanip.layers.path import Lane, Path
from iiwa_comanip.pathfile import load_path, load_path_files, load_paths, save_path

SHIPPED = FsPath(__file__).resolve().parents[2] / "config" / "paths"

GOOD = """\
name = "demo"
description = "two segments"

[[pose]]
x = 0.0
y = 0
yaw_deg = 0.0

[[pose]]
x = 2.0
y = 0.0
yaw_deg = 90

[[pose]]
x = 2.0
y = 1.5
yaw_deg = 90.0
"""


def write(tmp_path: FsPath, text: str, name: str = "p.toml") -> FsPath:
    f = tmp_path / name
    f.write_text(text)
    return f


def test_load_good_file(tmp_path: FsPath) -> None:
    pf = load_path(write(tmp_path, GOOD))
    assert pf.name == "demo" and pf.description == "two segments"
    assert pf.path.poses == ((0.0, 0.0, 0.0), (2.0, 0.0, math.pi / 2), (2.0, 1.5, math.pi / 2))
    assert pf.path.length_m == pytest.approx(3.5)
    assert pf.file.endswith("p.toml")


def test_save_then_load_round_trip(tmp_path: FsPath) -> None:
    path = Path.from_poses([(0.0, 0.0, 0.1), (1.25, -3.5, -2.0), (4.0, 1.0, math.pi)])
    f = tmp_path / "out.toml"
    save_path(f, "round", path, description="trip")
    pf = load_path(f)
    assert pf.name == "round" and pf.description == "trip"
    for a, b in zip(pf.path.poses, path.poses):
        assert a == pytest.approx(b, abs=1e-12)
    assert "yaw_deg" in f.read_text()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]   # no temporary file left
    save_path(f, "round", path)   # overwrite, no description key
    assert "description" not in f.read_text()


def test_save_refuses_a_bad_name(tmp_path: FsPath) -> None:
    path = Path.from_poses([(0, 0, 0), (1, 0, 0)])
    with pytest.raises(PathError, match="name"):
        save_path(tmp_path / "x.toml", "", path)
    assert not (tmp_path / "x.toml").exists()


POSE0 = "[[pose]]\nx = 0.0\ny = 0.0\nyaw_deg = 0.0\n"
POSE1 = "[[pose]]\nx = 1.0\ny = 0.0\nyaw_deg = 0.0\n"


@pytest.mark.parametrize(("text", "index", "key", "words"), [
    ('name = "a"\ncolour = "red"\n' + POSE0 + POSE1, None, "colour", "unknown key"),
    ('name = "a"\n' + POSE0 + POSE1 + "z = 0.0\n", 1, "z", "unknown key; allowed: x, y, yaw_deg"),
    ('name = "a"\n' + POSE0 + "[[pose]]\nx = 1.0\nyaw_deg = 0.0\n", 1, "y", "missing key"),
    ('name = "a"\n' + POSE0 + '[[pose]]\nx = "1.0"\ny = 0.0\nyaw_deg = 0.0\n', 1, "x", "must be a number"),
    ('name = "a"\n' + POSE0 + "[[pose]]\nx = true\ny = 0.0\nyaw_deg = 0.0\n", 1, "x", "must be a number"),
    ('name = "a"\n' + POSE0 + "[[pose]]\nx = 1.0\ny = 0.0\nyaw_deg = nan\n", 1, "yaw_deg", "must be finite"),
    ('name = "a"\n' + POSE0 + "[[pose]]\nx = inf\ny = 0.0\nyaw_deg = 0\n", 1, "x", "must be finite"),
    ('name = "a"\n' + POSE0, None, "pose", "at least 2 poses"),
    ('name = "a"\n' + POSE0 + POSE1 + POSE1, 2, None, "same position as pose 1"),
    (POSE0 + POSE1, None, "name", "missing key"),
    ('name = 3\n' + POSE0 + POSE1, None, "name", "non-empty string"),
    ('name = "a"\ndescription = 1\n' + POSE0 + POSE1, None, "description", "must be a string"),
    ('name = "a"\n', None, "pose", "missing [[pose]]"),
    ('name = "a"\npose = [1, 2]\n', None, "pose", "array of tables"),
])
def test_bad_files_name_file_pose_and_key(tmp_path: FsPath, text: str, index: int | None, key: str | None,
                                          words: str) -> None:
    f = write(tmp_path, text, "bad.toml")
    with pytest.raises(PathError) as exc:
        load_path(f)
    msg = str(exc.value)
    assert exc.value.file == str(f) and msg.startswith(str(f))
    assert exc.value.pose_index == index and exc.value.key == key
    if index is not None:
        assert f"pose {index}" in msg
    if key is not None:
        assert repr(key) in msg
    assert words in msg


def test_unreadable_and_invalid_toml(tmp_path: FsPath) -> None:
    with pytest.raises(PathError, match="cannot read"):
        load_path(tmp_path / "missing.toml")
    with pytest.raises(PathError, match="not valid TOML") as exc:
        load_path(write(tmp_path, 'name = "a\n'))
    assert exc.value.file.endswith("p.toml")


def test_load_directory_and_duplicate_names(tmp_path: FsPath) -> None:
    write(tmp_path, GOOD, "a.toml")
    write(tmp_path, GOOD.replace('"demo"', '"other"'), "b.toml")
    (tmp_path / "notes.txt").write_text("ignored")
    paths = load_paths(tmp_path)
    assert sorted(paths) == ["demo", "other"] and isinstance(paths["demo"], Path)
    write(tmp_path, GOOD, "c.toml")
    with pytest.raises(PathError) as exc:
        load_paths(tmp_path)
    assert exc.value.key == "name" and "c.toml" in str(exc.value) and "a.toml" in str(exc.value)
    with pytest.raises(PathError, match="not a directory"):
        load_paths(tmp_path / "nope")


# --------------------------------------------------------------------------------- shipped paths


def bends_deg(path: Path, min_deg: float = 10.0) -> list[float]:
    return [math.degrees(a) for a in path.turn_angles_rad() if abs(math.degrees(a)) >= min_deg]


def test_shipped_paths_load() -> None:
    files = load_path_files(SHIPPED)
    assert {"paper_route", "straight_demo"} <= set(files)
    for pf in files.values():
        assert pf.description


def test_paper_route_geometry() -> None:
    """Section 5 / Figure 6: shelf and inspection station 10 m apart, 3-5 bends, one sharp, 12-16 m."""
    path = load_path(SHIPPED / "paper_route.toml").path
    (x0, y0, _), (x1, y1, _) = path.poses[0], path.poses[-1]
    assert math.hypot(x1 - x0, y1 - y0) == pytest.approx(10.0, abs=0.05)
    assert 12.0 <= path.length_m <= 16.0
    bends = bends_deg(path)
    assert 3 <= len(bends) <= 5
    sharp = [b for b in bends if abs(b) >= 60.0]
    assert len(sharp) == 1 and 100.0 <= abs(sharp[0]) <= 120.0
    # the yaws in the file are the headings of the leaving segments (rounded to 0.1 deg)
    for k in range(path.num_segments):
        ux, uy = path.segment_direction(k)
        assert math.degrees(path.poses[k][2]) == pytest.approx(math.degrees(math.atan2(uy, ux)), abs=0.1)
    # both experiment lane widths are usable from the shelf, in both directions
    for d in (0.25, 0.5):
        assert Lane(path, d).reset(path.poses[0]) == 0
        assert Lane(path.reversed(), d).reset(path.poses[-1]) == 0


def test_straight_demo_geometry() -> None:
    path = load_path(SHIPPED / "straight_demo.toml").path
    bends = bends_deg(path, 1.0)
    assert len(bends) == 1 and abs(bends[0]) < 30.0
    assert path.length_m == pytest.approx(7.16, abs=0.01)


def test_too_many_poses_refused_naming_the_file_and_the_limit(tmp_path: FsPath) -> None:
    text = 'name = "long"\n' + "".join(f"[[pose]]\nx = {0.1 * k}\ny = 0.0\nyaw_deg = 0.0\n" for k in range(12))
    f = write(tmp_path, text, "long.toml")
    assert load_path(f, max_poses=12).path.num_poses == 12
    with pytest.raises(PathError) as exc:
        load_path(f, max_poses=11)
    assert str(f) in str(exc.value) and "12 poses" in str(exc.value) and "maximum of 11" in str(exc.value)
    assert "max_poses" in str(exc.value) and exc.value.file == str(f)
    with pytest.raises(PathError, match="maximum of 11"):
        load_path_files(tmp_path, max_poses=11)
    assert load_paths(tmp_path)["long"].num_poses == 12          # no limit given: none


def test_the_configured_limit_applies_to_the_path_directory(tmp_path: FsPath) -> None:
    from iiwa_comanip.resources import config_dir
    from iiwa_comanip.runtime.config import load_config

    robot = (config_dir() / "robot.toml").read_text()
    assert "max_poses = 10000" in robot
    paths = tmp_path / "paths"
    paths.mkdir()
    write(paths, 'name = "p"\n' + "".join(f"[[pose]]\nx = {k}.0\ny = 0.0\nyaw_deg = 0.0\n" for k in range(4)))
    cfg = tmp_path / "robot.toml"
    for extra in ("profiles.toml", "tools"):
        src = config_dir() / extra
        (tmp_path / extra).symlink_to(src, target_is_directory=src.is_dir())
    cfg.write_text(robot.replace("max_poses = 10000", "max_poses = 3"))
    with pytest.raises(PathError, match="4 poses, more than the maximum of 3"):
        load_config(cfg)
    cfg.write_text(robot.replace("max_poses = 10000", "max_poses = 4"))
    assert load_config(cfg).paths.paths["p"].num_poses == 4

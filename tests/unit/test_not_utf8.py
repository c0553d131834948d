"""#14 problem 6: a file that is not UTF-8 (config, profiles, tool, path, mock-drives config) is one clear
error naming the file and where it stops being UTF-8, never a traceback."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from iiwa_comanip.errors import ConfigError, PathError
from iiwa_comanip.pathfile import load_path
from iiwa_comanip.resources import config_dir
from iiwa_comanip.runtime.config import load_config

LATIN1 = "# Stra\u00dfe f\u00fcr den Pr\u00fcfstand\n".encode("latin-1")   # what an editor in latin-1 writes


@pytest.fixture
def cfg_dir(tmp_path: Path) -> Path:
    d = tmp_path / "config"
    shutil.copytree(config_dir(), d, ignore=shutil.ignore_patterns("runs"))
    return d


def _spoil(file: Path) -> None:
    """Insert a latin-1 comment as the third line."""
    lines = file.read_bytes().split(b"\n")
    file.write_bytes(b"\n".join(lines[:2] + [LATIN1.rstrip(b"\n")] + lines[2:]))


@pytest.mark.parametrize("name", ["robot.toml", "profiles.toml", "tools/left_default.toml"])
def test_config_files_that_are_not_utf8_name_the_file_and_the_line(cfg_dir: Path, name: str) -> None:
    _spoil(cfg_dir / name)
    with pytest.raises(ConfigError) as err:
        load_config(cfg_dir / "robot.toml")
    text = str(err.value)
    assert str(cfg_dir / name) in text and "UTF-8" in text and "line 3" in text and "0xdf" in text, text
    assert "\n" not in text


def test_a_path_file_that_is_not_utf8_is_a_path_error(cfg_dir: Path) -> None:
    f = cfg_dir / "paths" / "paper_route.toml"
    _spoil(f)
    with pytest.raises(PathError) as err:
        load_path(f)
    assert str(f) in str(err.value) and "UTF-8" in str(err.value) and "line 3" in str(err.value)
    with pytest.raises(PathError, match="paper_route.toml: not UTF-8"):
        load_config(cfg_dir / "robot.toml")


@pytest.mark.parametrize("which", ["robot.toml", "paths/paper_route.toml"])
def test_the_command_line_prints_one_line_and_no_traceback(cfg_dir: Path, which: str) -> None:
    _spoil(cfg_dir / which)
    res = subprocess.run([sys.executable, "-m", "iiwa_comanip", "run", "--hw", "mock", "--config",
                          str(cfg_dir / "robot.toml")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1
    assert "Traceback" not in res.stderr
    errors = [ln for ln in res.stderr.splitlines() if "error" in ln]
    assert len(errors) == 1 and str(cfg_dir / which) in errors[0] and "UTF-8" in errors[0], res.stderr


def test_mock_drives_config_that_is_not_utf8(tmp_path: Path) -> None:
    f = tmp_path / "drives.toml"
    f.write_bytes(b"[drives]\n" + LATIN1)
    res = subprocess.run([sys.executable, "-m", "iiwa_comanip", "mock-drives", "--config", str(f)],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 1 and "Traceback" not in res.stderr
    assert str(f) in res.stderr and "UTF-8" in res.stderr and "line 2" in res.stderr, res.stderr


def test_an_arm_parameter_file_that_is_not_utf8(tmp_path: Path) -> None:
    from iiwa_comanip.arm_params import load_arm_params

    f = tmp_path / "left.toml"
    f.write_bytes(b'arm = "left"\n' + LATIN1)
    with pytest.raises(ConfigError) as err:
        load_arm_params(f)
    assert str(f) in str(err.value) and "UTF-8" in str(err.value) and "line 2" in str(err.value), err.value


def test_inspect_of_a_run_whose_trace_is_not_utf8_says_so_in_one_line(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "trace.csv").write_bytes(b"t_s,state\n0.0,IDLE\n" + LATIN1)
    res = subprocess.run([sys.executable, "-m", "iiwa_comanip", "inspect", str(run), "--no-convert"],
                         capture_output=True, text=True, timeout=60)
    assert "Traceback" not in res.stderr, res.stderr
    lines = [ln for ln in res.stdout.splitlines() if "trace.csv" in ln]
    assert len(lines) == 1 and "not UTF-8" in lines[0] and "line 3" in lines[0], res.stdout

"""``iiwa-comanip simulate``: the daemon's controller in lock-step with the simulated world.

Real master + mock CiA 402 drives on a python-can virtual bus, real UDP arm link on loopback; the
runs are short (a few seconds of wall time each).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from iiwa_comanip.cli import main
from iiwa_comanip.resources import config_dir

STRAIGHT = str(config_dir() / "paths" / "straight_demo.toml")


def _trace(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "trace.csv", newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def test_nominal_run_completes_inside_the_lane(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    rc = main(["simulate", "--path", STRAIGHT, "--lane-half-width", "0.25", "--seed", "4", "--quiet",
               "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] is True
    assert summary["end_state"] == "ARRIVED"
    assert summary["faults"] == []
    assert summary["barrier_timeouts"] == 0
    # 7.2 m at a walking pace: more than 7 s, well under the 180 s bound
    assert 7.0 < summary["time_s"] < 60.0
    assert summary["max_deviation_m"] <= 0.25 + 0.01
    assert 0.0 <= summary["mean_deviation_m"] <= summary["max_deviation_m"]
    assert summary["std_deviation_m"] >= 0.0
    rows = _trace(out)
    t = [float(r["t_s"]) for r in rows]
    # 15 Hz on simulated time (the 200 Hz cycle grid rounds each sample up by < 5 ms)
    gaps = [b - a for a, b in zip(t, t[1:])]
    assert min(gaps) >= 1 / 15 - 0.0051 and max(gaps) <= 1 / 15 + 0.0051
    assert abs(len(rows) - summary["time_s"] * 15) <= 2
    assert float(rows[-1]["progress_pct"]) > 95.0
    assert max(float(r["deviation_m"]) for r in rows) <= 0.26
    assert (out / "figure.png").stat().st_size > 10_000
    assert "completed in" in capsys.readouterr().out


def test_same_seed_same_trace_other_seed_other_trace(tmp_path: Path) -> None:
    def run(seed: int, name: str) -> tuple[bytes, dict]:
        out = tmp_path / name
        assert main(["simulate", "--path", "paper_route", "--lane-half-width", "0.5", "--seed", str(seed),
                     "--max-time", "4", "--quiet", "--no-figure", "--out", str(out)]) == 0
        return (out / "trace.csv").read_bytes(), json.loads((out / "summary.json").read_text())

    a, sa = run(7, "a")
    b, sb = run(7, "b")
    c, sc = run(8, "c")
    assert sa["barrier_timeouts"] == sb["barrier_timeouts"] == 0
    assert a == b
    assert sa["mean_deviation_m"] == sb["mean_deviation_m"]
    assert a != c
    assert sa["mean_deviation_m"] != sc["mean_deviation_m"]


def test_time_limit_ends_not_completed(tmp_path: Path) -> None:
    out = tmp_path / "short"
    assert main(["simulate", "--path", "paper_route", "--lane-half-width", "0.25", "--max-time", "2",
                 "--quiet", "--no-figure", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] is False
    assert summary["time_s"] is None
    assert summary["end_state"] == "CANCELLED"
    assert summary["sim_time_s"] == pytest.approx(2.0, abs=0.006)


@pytest.mark.parametrize("argv, message", [
    (["--path", "/nonexistent/route.toml", "--lane-half-width", "0.25"], "/nonexistent/route.toml: cannot read"),
    (["--path", "paper_route", "--lane-half-width", "0"], "lane_half_width_m = 0.0"),
    (["--path", "paper_route", "--lane-half-width", "-0.3"], "lane_half_width_m = -0.3"),
    (["--path", "paper_route", "--lane-half-width", "0.25", "--operator", "lazy"], "operator = 'lazy'"),
])
def test_bad_input_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str],
                                    message: str) -> None:
    assert main(["simulate", *argv, "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err
    assert "iiwa-comanip simulate: error:" in err and message in err
    assert "Traceback" not in err


def test_bad_path_file_names_the_pose(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[[pose]]\nx = 0.0\ny = 0.0\nyaw_deg = 0.0\n'
                   '[[pose]]\nx = "far"\ny = 0.0\nyaw_deg = 0.0\n')
    assert main(["simulate", "--path", str(bad), "--lane-half-width", "0.25", "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err
    assert str(bad) in err and "pose 1" in err


def test_adversarial_operator_keeps_the_platform_in_the_lane(tmp_path: Path) -> None:
    """The must-hold under random pushes at the limits: the TRUE position stays within d + 0.01 m."""
    out = tmp_path / "adv"
    assert main(["simulate", "--path", "paper_route", "--lane-half-width", "0.25", "--operator", "adversarial",
                 "--seed", "3", "--max-time", "8", "--quiet", "--no-figure", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["completed"] is False
    assert summary["max_deviation_m"] <= 0.25 + 0.01, summary["faults"]

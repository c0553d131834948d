"""Must-hold of issue 9 with the REAL controller: the daemon's Runtime/Controller in lock-step with
mock CANopen drives, simulated arms, a nominal operator and the platform plant (``sim.simulate``).

Condition: 2 cm / 1 deg localization noise, 100 ms latency, external poses at 20 Hz, 5 % wheel slip,
the paper route. The controller sees the configured fused estimate (``pose_source="fused"``: the
daemon's :class:`~iiwa_comanip.runtime.pose.FusedPose` on the wheel speeds the master read in the
drives' TPDOs); an odometry-only estimate runs alongside on the same wheel speeds.

Must-hold: the fused pose error stays under 3 cm over the route (from Start, after a 2 s warm-up
standing, as between power-on and Start) while odometry alone drifts beyond that, and the TRUE
deviation of the plant stays within d + 0.01 m.

Seeds 0 and 1 per d run here (a few seconds of wall time each); ``test_must_hold_sweep`` (slow,
``-m slow``) runs seeds 0-7: the true deviation holds on all of them (worst d + 0.006 m), the fused
bound too since ``FusionParams.scale0_sigma`` went from 0.1 to 0.03 (seed 6 had peaked at 3.2 cm while
the slip scale was first learnt the wrong way).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from iiwa_comanip.cli import main
from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.sim.simulate import LANE_TOLERANCE_M, SimOptions, SimResult, simulate

#: the must-hold bound on the fused position error [m]
FUSED_MAX_ERR_M = 0.03
WARMUP_S = 2.0


def _options(d: float, seed: int, **kw: object) -> SimOptions:
    base: dict[str, object] = dict(path="paper_route", lane_half_width_m=d, seed=seed, pose_source="fused",
                                   slip=0.05, localization_sigma_m=0.02, localization_sigma_yaw_deg=1.0,
                                   localization_latency_s=0.1, localization_rate_hz=20.0, warmup_s=WARMUP_S)
    base.update(kw)
    return SimOptions(**base)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def config():  # type: ignore[no-untyped-def]
    return load_config(None)


def _check_must_hold(r: SimResult, d: float) -> None:
    assert r.barrier_timeouts == 0
    assert r.completed and r.end_state == "ARRIVED", r.faults
    assert r.faults == []                                    # never stale, no refused pose
    assert r.max_pose_error_m < FUSED_MAX_ERR_M, (r.max_pose_error_m, r.max_pose_error_t_s)
    assert r.max_odometry_drift_m > FUSED_MAX_ERR_M
    # odometry is never corrected: 5 % of the ~11 m route, give or take the turns
    assert r.final_odometry_drift_m > 0.3
    assert r.max_deviation_m <= d + LANE_TOLERANCE_M, r.max_deviation_m


@pytest.mark.parametrize("d, seed", [(0.25, 0), (0.25, 1), (0.5, 0), (0.5, 1)])
def test_must_hold_with_the_real_controller(config, d: float, seed: int) -> None:  # type: ignore[no-untyped-def]
    r = simulate(config, _options(d, seed))
    _check_must_hold(r, d)
    assert r.pose_source == "fused"
    assert r.max_pose_yaw_error_deg < 1.0


def test_a_pose_margin_keeps_the_true_platform_within_d(config) -> None:  # type: ignore[no-untyped-def]
    """``paths.pose_margin_m`` = 3 cm (above the fused error): the TRUE platform stays within d itself,
    not just d + 0.01 m, and the run still arrives; it did ride the narrowed wall (d - margin)."""
    import dataclasses

    d, margin = 0.25, 0.03
    cfg = dataclasses.replace(config, paths=dataclasses.replace(config.paths, pose_margin_m=margin))
    r = simulate(cfg, _options(d, 0))
    assert r.completed and r.end_state == "ARRIVED" and r.faults == [], r.faults
    assert r.max_pose_error_m < margin
    assert d - margin - 0.01 < r.max_deviation_m <= d, r.max_deviation_m


def test_fused_runs_are_deterministic_and_the_slip_is_real(config) -> None:  # type: ignore[no-untyped-def]
    """Same seed, same numbers (the TPDO wheel speeds are read behind the CAN barrier); without slip
    odometry stays within the TPDO quantisation of the truth, with slip it drifts."""
    a = simulate(config, _options(0.5, 3, max_time_s=4.0))
    b = simulate(config, _options(0.5, 3, max_time_s=4.0))
    assert a.barrier_timeouts == b.barrier_timeouts == 0
    assert a.samples == b.samples
    assert (a.max_pose_error_m, a.max_odometry_drift_m) == (b.max_pose_error_m, b.max_odometry_drift_m)
    no_slip = simulate(config, _options(0.5, 3, max_time_s=4.0, slip=0.0))
    assert no_slip.max_odometry_drift_m < 0.005
    assert a.max_odometry_drift_m > 0.04                     # ~5 % of the ~1.3 m driven in 4 s


def test_a_stalled_bring_up_does_not_fault_the_run(  # type: ignore[no-untyped-def]
        config, monkeypatch: pytest.MonkeyPatch) -> None:
    """A loaded CI machine descheduled the simulator for longer than the drives' 50 ms RPDO timeout
    right after the wall-clock bring-up: the mock drives faulted before lock-step began and every
    barrier timed out. The bring-up now runs with the RPDO timeout suspended: same run as unstalled."""
    from iiwa_comanip.hw.drives import WheelDrives

    opts = _options(0.5, 3, max_time_s=1.0)
    ref = simulate(config, opts)
    real_start = WheelDrives.start

    def stalled_start(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        real_start(self, *args, **kwargs)
        time.sleep(0.3)                     # the helper thread keeps stepping the mock drives meanwhile

    monkeypatch.setattr(WheelDrives, "start", stalled_start)
    r = simulate(config, opts)
    assert r.barrier_timeouts == 0 and r.faults == []
    assert r.samples == ref.samples


def test_cli_reports_pose_error_and_odometry_drift(tmp_path: Path, run_cli) -> None:
    out = tmp_path / "run"
    run = run_cli("simulate", "--path", "paper_route", "--lane-half-width", "0.5", "--seed", "2",
                  "--pose-source", "fused", "--slip", "0.05", "--localization", "0.02,1,0.1", "--warmup", "1",
                  "--max-time", "3", "--quiet", "--no-figure", "--out", str(out))
    assert run.rc == 0, run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pose_source"] == "fused"
    assert 0.0 < summary["max_pose_error_m"] < FUSED_MAX_ERR_M
    assert summary["max_odometry_drift_m"] > 0.0
    assert "pose (fused): max error" in run.out and "odometry alone: max drift" in run.out, run


@pytest.mark.parametrize("argv, code, message", [
    (["--localization", "0.02,1"], 2, "expected SIGMA_M,SIGMA_DEG,LATENCY_S"),      # argparse usage error
    (["--localization", "0.02,-1,0.1"], 1, "localization_sigma_yaw_deg = -1.0"),
    (["--slip", "1.0"], 1, "slip = 1.0"),
    (["--pose-source", "gps"], 1, "pose_source = 'gps'"),
])
def test_bad_pose_options_are_clear_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str],
                                          code: int, message: str) -> None:
    try:
        rc = main(["simulate", "--path", "paper_route", "--lane-half-width", "0.25", *argv,
                   "--out", str(tmp_path / "x")])
    except SystemExit as exc:
        rc = exc.code
    assert rc == code
    err = capsys.readouterr().err
    assert message in err
    assert "Traceback" not in err


@pytest.mark.slow
@pytest.mark.parametrize("d", [0.25, 0.5])
@pytest.mark.parametrize("seed", range(8))
def test_must_hold_sweep(config, d: float, seed: int) -> None:  # type: ignore[no-untyped-def]
    _check_must_hold(simulate(config, _options(d, seed)), d)

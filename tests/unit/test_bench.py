"""The benchmark's plumbing and JSON schema, with tiny durations. No wall-clock number is asserted."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from iiwa_comanip import bench
from iiwa_comanip.cli import main
from iiwa_comanip.errors import BenchError
from iiwa_comanip.hw.busload import frame_bits
from iiwa_comanip.model import RobotModel
from iiwa_comanip.runtime.config import load_config

LOOP_KEYS = {"p50_us", "p99_us", "max_us", "overruns", "skipped", "ticks", "duration_s", "max_overrun_streak",
             "work_p50_us", "work_p99_us", "work_max_us", "realtime", "state", "exceptions", "baseline",
             "bus_load_fraction", "bus_load_limit_lifted", "rate_hz", "fault"}


@pytest.fixture(scope="module")
def config():
    return load_config(None)


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel.from_urdf()


def test_raw_calls_mirror_arm_model_compute(model: RobotModel) -> None:
    """The 'raw Pinocchio' side of the ratio does what ArmModel.compute does (same R, W, s_min)."""
    calls = bench.raw_model_calls(model)
    rng = np.random.default_rng(4)
    for _ in range(10):
        inputs = []
        for a in model.arm_names:
            q = model.hold_q(a) + rng.normal(0.0, 0.2, 7)
            inputs.append((q, model.gravity_torques(a, q) + rng.normal(0.0, 2.0, 7)))
        raw = calls(inputs)
        for a, (q, tau), (R, W, s_min) in zip(model.arm_names, inputs, raw):
            est = model.compute(a, q, tau)
            assert est.sigma_min > 0.05                       # undamped: the raw path is the normal one
            np.testing.assert_allclose(R, est.base_R_tcp, atol=1e-15)
            np.testing.assert_allclose(W, est.tcp_wrench, rtol=1e-12, atol=1e-12)
            assert s_min == pytest.approx(est.sigma_min, rel=1e-14)


def test_step_bench_reports_both_sides(config) -> None:
    r = bench.bench_step(config, iterations=60, warmup=20, blocks=3, ring=8)
    assert r.iterations == 60
    assert r.state == "COMANIPULATING"
    for v in (r.step_median_us, r.step_p99_us, r.pinocchio_median_us, r.pinocchio_p99_us):
        assert math.isfinite(v) and v > 0.0
    assert r.step_p99_us >= r.step_median_us and r.pinocchio_p99_us >= r.pinocchio_median_us
    assert r.ratio == pytest.approx(r.step_median_us / r.pinocchio_median_us)


def test_lane_bench_smoke(config) -> None:
    """The lane benchmark runs on every size and reports each (a smoke run: no time is asserted)."""
    r = bench.bench_lane(config, (10, 200), cycles=40, blocks=2, ring=20)
    assert r.poses == (10, 200) and r.cycles == 40
    for n in (10, 200):
        assert math.isfinite(r.median_us[n]) and r.median_us[n] > 0.0
        assert r.p99_us[n] >= r.median_us[n] and r.prepare_s[n] >= 0.0
    assert r.ratio == pytest.approx(r.median_us[200] / r.median_us[10])
    with pytest.raises(ValueError):
        bench.bench_lane(config, (2,), cycles=10)


def test_lane_bench_paths_share_their_local_geometry() -> None:
    """The sizes differ only in length: the poses of the short path are those of the long one."""
    short, long = bench.lane_bench_path(10), bench.lane_bench_path(1000)
    assert short.num_poses == 10 and long.num_poses == 1000
    for a, b in zip(short.poses[:-1], long.poses):
        assert a == pytest.approx(b, abs=1e-12)
    # a pose every 0.5 m in x, a bend at almost every pose (only the inflections are straight)
    assert long.simplified.path.num_poses > 0.85 * long.num_poses


def test_step_bench_rejects_bad_counts(config) -> None:
    with pytest.raises(ValueError):
        bench.bench_step(config, iterations=0)


def test_bus_load_of_shipped_config_is_the_frame_budget(config) -> None:
    load = bench.bus_load_of(config)
    hz = config.loop.rate_hz
    hb_per_s = 5 / (config.can.heartbeat_period_ms / 1000.0)          # 4 drives + master
    bits = (8 * frame_bits(6) + frame_bits(0)) * hz + hb_per_s * frame_bits(1)
    assert load.fraction == pytest.approx(bits / config.can.bitrate)
    assert load.fraction == pytest.approx(0.19825)                     # 200 Hz, 1 Mbit/s


def test_loop_in_process_counts_ticks_and_reports_its_bus_load(config) -> None:
    r = bench.bench_loop(config, 200.0, 0.1, realtime=False, baseline_s=0.05)
    assert r.ticks >= 1 and r.skipped >= 0 and r.overruns >= 0
    assert r.realtime == {"enabled": False}
    assert r.exceptions == 0
    assert r.baseline["ticks"] >= 1 and r.baseline["duration_s"] == 0.05
    assert not r.bus_load_limit_lifted and r.bus_load_fraction == pytest.approx(0.19825)
    assert set(r.as_dict()) == LOOP_KEYS


def test_loop_at_1000_hz_lifts_the_bus_load_limit_and_says_so(config) -> None:
    r = bench.bench_loop(config, 1000.0, 0.05, realtime=False)
    assert r.bus_load_limit_lifted
    assert r.bus_load_fraction == pytest.approx((8 * 115 + 55) * 1000 / 1e6 + 5 * 10 * 65 / 1e6)
    assert r.bus_load_fraction > config.can.bus_load_limit


def test_loop_child_failure_is_a_bench_error(tmp_path) -> None:
    with pytest.raises(BenchError, match="loop 200 Hz"):
        bench.run_loop_child(200.0, 0.1, config_path=tmp_path / "missing.toml", realtime=False)


def test_cli_json_schema(capsys) -> None:
    rc = main(["bench", "--json", "--rates", "200", "--loop-seconds", "0.1", "--step-iterations", "40",
               "--no-realtime", "--lane-poses", "10,300", "--lane-cycles", "30"])
    assert rc == 0
    out = capsys.readouterr().out
    data = json.loads(out)                                   # stdout is exactly one JSON object
    for key in ("step_median_us", "step_p99_us", "pinocchio_median_us", "step_to_pinocchio_ratio", "loop",
                "bus_load_fraction", "machine", "targets"):
        assert key in data
    assert set(data["loop"]) == {"200"}
    assert set(data["loop"]["200"]) == LOOP_KEYS
    assert data["step_to_pinocchio_ratio"] == pytest.approx(
        data["step_median_us"] / data["pinocchio_median_us"], rel=0.01)
    for key in ("cpu", "cores", "kernel", "python", "numpy", "pinocchio", "load_avg", "load_avg_end",
                "cpu_pressure_avg10", "realtime"):
        assert key in data["machine"]
    assert data["targets"]["skipped_200hz"]["limit"] == 0
    assert isinstance(data["targets"]["bus_load_fraction"]["pass"], bool)
    assert set(data["lane_step_us"]) == set(data["lane_step_p99_us"]) == set(data["lane_prepare_s"]) == {"10", "300"}
    assert data["lane_step_ratio"] == pytest.approx(data["lane_step_us"]["300"] / data["lane_step_us"]["10"], rel=0.01)
    assert data["targets"]["lane_step_ratio"]["limit"] == 1.5 and data["lane_cycles"] == 30


def test_format_report_lists_every_rate_and_the_machine() -> None:
    loop = {"duration_s": 20.0, "ticks": 4000, "p50_us": 1.0, "p99_us": 50.0, "max_us": 900.0, "overruns": 1,
            "skipped": 0, "work_p99_us": 400.0, "baseline": {}}
    r = {"step_median_us": 60.0, "step_p99_us": 90.0, "pinocchio_median_us": 15.0, "pinocchio_p99_us": 20.0,
         "step_to_pinocchio_ratio": 4.0, "loop": {"200": loop, "500": dict(loop, baseline={
             "duration_s": 3.0, "ticks": 1500, "p50_us": 0.5, "p99_us": 30.0, "max_us": 100.0, "overruns": 0,
             "skipped": 0})},
         "bus_load_fraction": 0.198, "bus_load": {"rate_hz": 200.0, "bitrate": 1_000_000, "summary": ""},
         "machine": {"cpu": "Test CPU", "cores": 2, "cpus_allowed": 2, "kernel": "Linux x", "python": "3.11",
                     "numpy": "2", "pinocchio": "4", "load_avg": [0.5, 0.4, 0.3], "load_avg_end": [0.6, 0.4, 0.3],
                     "realtime": {"enabled": True, "applied": ["sched_fifo"], "degraded": ["mlockall"]}},
         "lane_step_us": {"10": 20.0, "100000": 26.0}, "lane_step_p99_us": {"10": 40.0, "100000": 50.0},
         "lane_step_ratio": 1.3}
    r["targets"] = bench._targets(r)
    text = bench.format_report(r)
    assert "| 200 Hz | 20 s | 4000 |" in text and "| 500 Hz, no work | 3 s | 1500 |" in text
    assert "Test CPU" in text and "19.8 %" in text and "refused: mlockall" in text
    assert r["targets"]["skipped_200hz"]["pass"] and r["targets"]["p99_500hz_us"]["pass"]
    assert r["targets"]["step_median_us"]["pass"] and r["targets"]["step_to_pinocchio_ratio"]["pass"]
    assert "| lane step (step + guard + arrow), 100 000 poses | 26.0 | 50.0 |" in text
    assert r["targets"]["lane_step_ratio"]["pass"] and "lane_step_ratio 1.3 <= 1.5: pass" in text

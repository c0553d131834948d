"""Tool calibration (issue 7): regressor, pose plan, sample windows, least squares, tool file, CLI."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from iiwa_comanip import cli
from iiwa_comanip.calib import tool as cal
from iiwa_comanip.calib.sources import ArmLinkSource, SimulatedToolArm, tool_wrench
from iiwa_comanip.errors import ArmLinkError, CalibrationError
from iiwa_comanip.model import RobotModel
from iiwa_comanip.runtime.config import load_tool_file

MODEL = RobotModel.from_urdf(None)
FLANGE_IN_TCP = np.array([0.0, 0.0, -0.1])   # shipped URDF: TCP 0.1 m along the flange z


@pytest.fixture(scope="module")
def plans() -> dict[str, cal.PosePlan]:
    return {arm: cal.plan_poses(MODEL, arm, 12, seed=0) for arm in ("left", "right")}


def _measure(plan: cal.PosePlan, sim: SimulatedToolArm, n: int = 200) -> list[cal.PoseMeasurement]:
    out = []
    for q in plan.q:
        sim.q = q.copy()
        out.append(cal.measure_window(*sim.still(n)))
    return out


# ------------------------------------------------------------------------------ regressor
@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["left", "right"]))
def test_regressor_reproduces_model_joint_torques(seed: int, arm: str) -> None:
    rng = np.random.default_rng(seed)
    lo, hi = MODEL.q_limits(arm)
    q = rng.uniform(lo, hi)
    m = rng.uniform(0.1, 6.0)
    c = rng.uniform(-0.3, 0.3, 3)
    W = tool_wrench(MODEL.tcp_rotation(arm, q), m, c)
    tau = MODEL.joint_torques(arm, q, W)
    A = cal.gravity_regressor(MODEL, arm, q)
    np.testing.assert_allclose(tau - MODEL.gravity_torques(arm, q), A @ np.r_[m, m * c], atol=1e-9)


def test_a1_column_is_zero_for_an_upright_arm() -> None:
    # gravity has no moment about the vertical A1 axis: A1 carries no load information
    q = MODEL.hold_q("left")
    assert np.max(np.abs(cal.gravity_regressor(MODEL, "left", q)[0])) < 1e-9


# ------------------------------------------------------------------------------ pose plan
def test_plan_respects_limits_and_spreads_gravity(plans: dict[str, cal.PosePlan]) -> None:
    lim = cal.PlanLimits()
    for arm, plan in plans.items():
        assert len(plan) == 12 and plan.q.shape == (12, 7)
        lo, hi = MODEL.q_limits(arm)
        side = 1.0 if arm == "left" else -1.0
        for q in plan.q:
            assert np.all(q >= lo + lim.joint_margin_rad) and np.all(q <= hi - lim.joint_margin_rad)
            assert MODEL.conditioning(arm, q) >= lim.min_conditioning
            H = MODEL.base_H_tcp(arm, q)
            assert H[2, 3] >= lim.min_tcp_z_m
            assert side * H[1, 3] >= lim.min_side_y_m
            assert lim.check(MODEL, arm, q, side) is None
        # gravity directions in the TCP frame spread over the sphere: no two within 15 deg,
        # and the scatter matrix far from degenerate (isotropic: eigenvalues 1/3)
        assert plan.min_angle_deg() > 15.0
        ev = np.linalg.eigvalsh(plan.g_tcp.T @ plan.g_tcp / len(plan))
        assert ev[0] > 0.15
        assert np.isfinite(plan.log_det)


def test_plan_is_deterministic_and_better_than_random(plans: dict[str, cal.PosePlan]) -> None:
    again = cal.plan_poses(MODEL, "left", 12, seed=0)
    np.testing.assert_array_equal(again.q, plans["left"].q)
    rng = np.random.default_rng(5)
    qs, As = cal._candidates(MODEL, "left", 12, rng, cal.PlanLimits(), cal.GRAVITY_M_S2)
    random_logdet = np.linalg.slogdet(cal.load_information(As))[1]
    assert plans["left"].log_det > random_logdet + 2.0


def test_plan_refuses_too_few_poses() -> None:
    with pytest.raises(CalibrationError, match="at least 4"):
        cal.plan_poses(MODEL, "left", 3)


# ------------------------------------------------------------------------------ must hold
def _tools(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """CoMs up to 0.2 m from the flange, in random directions (TCP frame); a third exactly at 0.2 m."""
    out = []
    for i in range(n):
        d = rng.standard_normal(3)
        d /= np.linalg.norm(d)
        r = 0.2 if i % 3 == 0 else 0.2 * rng.uniform() ** (1 / 3)
        out.append(FLANGE_IN_TCP + r * d)
    return out


def test_must_hold_accuracy_and_honest_uncertainty(plans: dict[str, cal.PosePlan]) -> None:
    """12 poses, 1 s at 200 Hz, noise 0.5 Nm, offsets up to 1 Nm, 0.5-5 kg, CoM <= 0.2 m from the
    flange, 20 seeds per tool mass and arm: |dm|/m <= 1 %, |dc|*m <= 3.5 mm*kg, truth within 3 sigma
    (mass and each CoM component at once) in >= 95 % of the runs."""
    rng = np.random.default_rng(2024)
    dm_rel, dc_m, inside = [], [], []
    for arm, plan in plans.items():
        for mass in (0.5, 1.0, 2.5, 5.0):
            for seed, com in enumerate(_tools(rng, 20)):
                sim = SimulatedToolArm(MODEL, arm, mass, com, torque_noise_nm=0.5, max_offset_nm=1.0,
                                       rng=np.random.default_rng(10_000 * int(mass * 10) + seed))
                assert np.max(np.abs(sim.offsets_nm)) <= 1.0
                e = cal.estimate_tool(MODEL, arm, _measure(plan, sim), suggest=False)
                assert e.observable and not e.warnings
                dm_rel.append(abs(e.mass_kg - mass) / mass)
                dc_m.append(np.linalg.norm(e.com_m - com) * mass)
                inside.append(abs(e.mass_kg - mass) <= 3 * e.mass_std_kg
                              and bool(np.all(np.abs(e.com_m - com) <= 3 * e.com_std_m)))
    assert len(dm_rel) == 160
    assert max(dm_rel) <= 0.01
    assert max(dc_m) <= 3.5e-3
    assert np.mean(inside) >= 0.95
    # not trivially loose: the errors are at the noise level the sigmas predict
    assert np.median(dc_m) > 0.3e-3


def test_offsets_are_needed_with_1nm_offsets(plans: dict[str, cal.PosePlan]) -> None:
    """Why estimating offsets is the default: without it 1 Nm offsets bias the CoM far beyond 3.5 mm*kg
    (and the fit says so: chi2/dof >> 1)."""
    sim = SimulatedToolArm(MODEL, "left", 2.5, [0.0, 0.05, 0.05], offsets_nm=[0, 1, -1, 1, -1, 1, -1],
                           rng=np.random.default_rng(1))
    ms = _measure(plans["left"], sim)
    without = cal.estimate_tool(MODEL, "left", ms, estimate_offsets=False, suggest=False)
    with_ = cal.estimate_tool(MODEL, "left", ms, estimate_offsets=True, suggest=False)
    true_c = np.array([0.0, 0.05, 0.05])
    assert np.linalg.norm(without.com_m - true_c) * 2.5 > 10e-3
    assert without.chi2_reduced > 100
    assert np.linalg.norm(with_.com_m - true_c) * 2.5 < 3.5e-3
    assert np.all(np.abs(with_.offsets_nm - [0, 1, -1, 1, -1, 1, -1]) <= 5 * with_.offsets_std_nm)
    assert np.all(with_.offsets_std_nm < 0.02)


def test_noise_free_recovers_exactly(plans: dict[str, cal.PosePlan]) -> None:
    sim = SimulatedToolArm(MODEL, "right", 1.7, [0.02, -0.03, 0.11], torque_noise_nm=0.0,
                           offsets_nm=[0.3, -0.2, 0.1, 0.5, -0.4, 0.2, 0.6])
    e = cal.estimate_tool(MODEL, "right", _measure(plans["right"], sim, n=30), suggest=False)
    assert e.mass_kg == pytest.approx(1.7, abs=1e-9)
    np.testing.assert_allclose(e.com_m, [0.02, -0.03, 0.11], atol=1e-9)


# ------------------------------------------------------------------------------ observability
def test_constant_gravity_direction_warns_and_names_com_component() -> None:
    """Poses whose gravity in the TCP frame is nearly the same (tool pointing down): the CoM component
    along it is weak; the warning names com_z and proposes a pose with gravity across the tool axis."""
    rng = np.random.default_rng(3)
    qs, _ = cal._candidates(MODEL, "left", 3000, rng, cal.PlanLimits(), cal.GRAVITY_M_S2)
    g = np.array([cal.gravity_in_tcp(MODEL, "left", q) / cal.GRAVITY_M_S2 for q in qs])
    close = np.argsort(-g[:, 2])[:12]          # gravity along +z_tcp: tool pointing down
    assert np.min(g[close, 2]) > 0.9
    sim = SimulatedToolArm(MODEL, "left", 2.0, [0.01, 0.0, 0.08], rng=np.random.default_rng(4))
    ms = []
    for q in qs[close]:
        sim.q = q.copy()
        ms.append(cal.measure_window(*sim.still(200)))
    e = cal.estimate_tool(MODEL, "left", ms)
    assert e.com_std_m[2] > 5 * max(e.com_std_m[0], e.com_std_m[1])
    text = " ".join(e.warnings)
    assert "com_z" in text and "add a pose with gravity along" in text
    sugg = [w for w in e.warnings if w.startswith("weakest")][0]
    assert "com_z" in sugg and "com_x" not in sugg
    gz = float(sugg.split("gravity along [")[1].split("]")[0].split(",")[2])
    assert abs(gz) < 0.7


def test_rank_deficient_poses_are_reported_and_refused(plans: dict[str, cal.PosePlan], tmp_path: Path) -> None:
    """Only A1 varies: every pose is the same to gravity, so offsets and load cannot be separated."""
    q0 = plans["left"].q[0]
    sim = SimulatedToolArm(MODEL, "left", 2.0, [0.0, 0.0, 0.05], rng=np.random.default_rng(0))
    ms = []
    for a1 in np.linspace(-1.0, 1.0, 6):
        q = q0.copy()
        q[0] = a1
        sim.q = q
        ms.append(cal.measure_window(*sim.still(100)))
    e = cal.estimate_tool(MODEL, "left", ms, suggest=False)
    assert not e.observable and "mass" in " ".join(e.unobservable)
    with pytest.raises(CalibrationError, match="do not determine"):
        cal.write_tool_file(tmp_path / "t.toml", e, "left")
    assert not (tmp_path / "t.toml").exists()


# ------------------------------------------------------------------------------ windows
def test_measure_window_rejects_outliers_and_estimates_scatter() -> None:
    rng = np.random.default_rng(7)
    N = 200
    t = np.arange(N) * 0.005
    q = np.tile(np.linspace(0.1, 0.7, 7), (N, 1))
    tau_true = np.arange(7, dtype=float)
    tau = tau_true + 0.5 * rng.standard_normal((N, 7))
    tau[[10, 50, 51, 120, 199], 3] += 25.0   # spikes (a glitching sensor)
    m = cal.measure_window(t, q, tau)
    assert m.n_outliers >= 5 and m.n_moving == 0 and m.n_used <= 195
    assert np.all(np.abs(m.tau - tau_true) < 4 * 0.5 / math.sqrt(m.n_used))
    np.testing.assert_allclose(m.tau_std, 0.5, rtol=0.2)


def test_measure_window_drops_moving_samples() -> None:
    N = 100
    t = np.arange(N) * 0.005
    q = np.zeros((N, 7))
    q[40:, 2] = 0.05                    # a 0.05 rad jump (10 rad/s) between samples 39 and 40
    tau = np.ones((N, 7))
    tau[39:41] = 50.0                   # dynamic torque during the jump
    m = cal.measure_window(t, q, tau)
    assert m.n_moving == 2 and m.n_used == 98
    np.testing.assert_allclose(m.tau, 1.0)


def test_measure_window_too_few_samples() -> None:
    with pytest.raises(CalibrationError, match="still samples"):
        cal.measure_window(np.arange(5) * 0.005, np.zeros((5, 7)), np.zeros((5, 7)))


def test_collect_pose_uses_no_sample_from_the_motion() -> None:
    sim = SimulatedToolArm(MODEL, "left", 2.0, [0.0, 0.02, 0.06], torque_noise_nm=0.5,
                           rng=np.random.default_rng(11))
    target = cal.plan_poses(MODEL, "left", 4, seed=3, n_candidates=200).q[0]
    t_motion, q_motion, _ = sim.move(target)   # to learn when the move is fast, then redo it from the start
    speed = np.max(np.abs(np.diff(q_motion, axis=0)), axis=1) / 0.005
    t_last_fast = float(t_motion[1:][speed > 0.01][-1])
    sim = SimulatedToolArm(MODEL, "left", 2.0, [0.0, 0.02, 0.06], torque_noise_nm=0.5,
                           rng=np.random.default_rng(11))
    m = cal.collect_pose(sim.move_to(target), target_q=target, window_s=1.0, settle_s=0.25)
    assert m.n_moving > 100
    assert m.t_start_s >= t_last_fast + 0.25 - 1e-9   # after the last fast sample + settle time
    assert m.n_used == 200 and m.t_end_s - m.t_start_s == pytest.approx(0.995)
    true_tau = sim.static_torque(target)
    assert np.all(np.abs(m.tau - true_tau) < 5 * 0.5 / math.sqrt(200))


def test_collect_pose_restarts_after_a_bump_and_waits_for_the_target() -> None:
    dt = 0.005
    target = np.full(7, 0.3)
    elsewhere = target + 0.2
    rows = []
    t = 0.0
    for _i in range(300):                         # still, but not at the planned pose: not used
        t += dt
        rows.append((t, elsewhere, np.full(7, 9.0)))
    for _i in range(150):                         # at the pose, still for 0.75 s (shorter than 0.25 + 1.0)
        t += dt
        rows.append((t, target, np.full(7, 1.0)))
    t += dt
    rows.append((t, target + 0.01, np.full(7, 30.0)))   # a bump: 2 rad/s
    for _i in range(400):
        t += dt
        rows.append((t, target, np.full(7, 2.0)))
    m = cal.collect_pose(iter(rows), target_q=target, window_s=1.0, settle_s=0.25)
    np.testing.assert_allclose(m.tau, 2.0)       # only samples after the bump
    assert m.n_used == 200 and m.n_moving >= 301


def test_collect_pose_times_out_and_source_end() -> None:
    rows = [(i * 0.005, np.full(7, 0.01 * i), np.zeros(7)) for i in range(2000)]   # always moving (2 rad/s)
    with pytest.raises(CalibrationError, match="not still"):
        cal.collect_pose(iter(rows), timeout_s=5.0, label="pose 3/12")
    with pytest.raises(CalibrationError, match="ended"):
        cal.collect_pose(iter(rows[:50]), timeout_s=100.0)


class _FakeSample:
    def __init__(self, seq: int, stamp: float) -> None:
        self.seq, self.stamp_s = seq, stamp
        self.q, self.tau = np.full(7, 0.1), np.full(7, float(seq))


class _FakeReceiver:
    def __init__(self, samples: list[_FakeSample]) -> None:
        self.samples = samples
        self.i = -1
        self.polls = 0

    def poll(self, now_s: float) -> int:
        self.polls += 1
        if self.polls % 3 == 0 and self.i + 1 < len(self.samples):   # a new sample every third poll
            self.i += 1
            return 1
        return 0

    def latest(self, arm: str) -> _FakeSample | None:
        return self.samples[self.i] if self.i >= 0 else None


def test_arm_link_source_yields_each_new_sample_and_times_out() -> None:
    clock = [0.0]

    def sleep(s: float) -> None:
        clock[0] += s

    rx = _FakeReceiver([_FakeSample(k, 0.005 * k) for k in range(5)])
    src = ArmLinkSource(rx, "left", clock=lambda: clock[0], sleep=sleep, timeout_s=0.5)
    got = [next(src) for _ in range(5)]
    assert [s[0] for s in got] == pytest.approx([0.0, 0.005, 0.01, 0.015, 0.02])
    assert [s[2][0] for s in got] == [0, 1, 2, 3, 4]
    with pytest.raises(ArmLinkError, match="no new sample"):
        next(src)


# ------------------------------------------------------------------------------ tool file
def test_tool_file_roundtrip_overwrite_and_plausibility(plans: dict[str, cal.PosePlan], tmp_path: Path) -> None:
    sim = SimulatedToolArm(MODEL, "left", 1.2, [0.0, 0.01, 0.05], rng=np.random.default_rng(2))
    e = cal.estimate_tool(MODEL, "left", _measure(plans["left"], sim), suggest=False)
    path = tmp_path / "tools" / "gripper.toml"
    cal.write_tool_file(path, e, "left")
    tf = load_tool_file(path)
    assert tf.arm == "left"
    assert tf.mass_kg == pytest.approx(e.mass_kg, abs=1e-6)
    np.testing.assert_allclose(tf.com_m, e.com_m, atol=1e-6)
    assert tf.mass_std_kg == pytest.approx(e.mass_std_kg, rel=1e-3)
    np.testing.assert_allclose(tf.com_std_m, e.com_std_m, rtol=1e-3)
    assert tf.date and tf.source.startswith("calibrate-tool, 12 poses")
    assert tf.params().mass_kg == pytest.approx(1.2, rel=0.01)
    before = path.read_text()
    with pytest.raises(CalibrationError, match="--force"):
        cal.write_tool_file(path, e, "left")
    assert path.read_text() == before
    cal.write_tool_file(path, dataclasses.replace(e, mass_kg=1.3), "left", force=True)
    assert load_tool_file(path).mass_kg == pytest.approx(1.3)
    for bad, match in ((dict(mass_kg=0.0), "<= 0"), (dict(mass_kg=-0.4), "<= 0"),
                       (dict(com_m=np.array([0.0, 0.3, 0.3])), "max_com_radius_m"),
                       (dict(mass_kg=9.0), "payload")):
        with pytest.raises(CalibrationError, match=match):
            cal.write_tool_file(tmp_path / "bad.toml", dataclasses.replace(e, **bad), "left")
        assert not (tmp_path / "bad.toml").exists()


# ------------------------------------------------------------------------------ command line
def test_cli_simulated_tool_writes_a_loadable_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "t.toml"
    rc = cli.main(["calibrate-tool", "--arm", "right", "--simulated-tool", "mass=2.5,com=0.03,-0.02,0.08",
                   "--seed", "4", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    assert "error: mass" in text and "mm*kg" in text and f"wrote {out}" in text
    tf = load_tool_file(out)
    assert tf.arm == "right" and abs(tf.mass_kg - 2.5) < 0.025
    assert np.linalg.norm(np.array(tf.com_m) - [0.03, -0.02, 0.08]) * 2.5 < 3.5e-3
    # refused before measuring when the file exists
    rc = cli.main(["calibrate-tool", "--arm", "right", "--simulated-tool", "mass=1,com=0,0,0.1",
                   "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 1 and "--force" in captured.err and "pose" not in captured.out


@pytest.mark.parametrize("spec", ["mass=2", "mass=x,com=0,0,0", "com=0,0,0", "mass=1,com=0,0", "weight=1,com=0,0,0"])
def test_cli_rejects_bad_simulated_tool(spec: str, capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["calibrate-tool", "--arm", "left", "--simulated-tool", spec])
    assert rc == 1
    assert "--simulated-tool" in capsys.readouterr().err


def test_cli_print_plan_and_pose_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["calibrate-tool", "--arm", "left", "--print-plan", "--poses", "6"]) == 0
    text = capsys.readouterr().out
    pose_file = tmp_path / "poses.toml"
    pose_file.write_text(text)
    import tomllib
    rows = tomllib.loads(text)["q_deg"]
    assert len(rows) == 6 and all(len(r) == 7 for r in rows)
    rc = cli.main(["calibrate-tool", "--arm", "left", "--pose-file", str(pose_file), "--simulated-tool",
                   "mass=1,com=0,0,0.05"])
    assert rc == 0 and "poses = 6" in capsys.readouterr().out
    pose_file.write_text("q_deg = [[1, 2, 3]]\n")
    assert cli.main(["calibrate-tool", "--arm", "left", "--pose-file", str(pose_file), "--out",
                     str(tmp_path / "x.toml")]) == 1
    assert "q_deg" in capsys.readouterr().err


def test_cli_unknown_arm(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["calibrate-tool", "--arm", "middle", "--print-plan"]) == 1
    assert "middle" in capsys.readouterr().err


def test_cli_robot_mode_over_the_arm_link(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--external-motion against simulated samples streamed over the real UDP arm link (loopback):
    the command waits for each pose, records it when the arm is still there, writes the file."""
    import socket
    import threading
    import time

    from iiwa_comanip.hw.armlink import ArmLinkSender

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    hold = MODEL.hold_q("left")
    poses = [hold + d for d in (np.r_[0, 0, 0, 0, 0.4, -0.3, 0.5], np.r_[0, 0.2, 0, 0.3, -0.4, 0.3, -0.5],
                                np.r_[0, -0.2, 0.4, 0, 0.4, 0.4, 0], np.r_[0, 0.1, -0.4, -0.2, -0.4, -0.4, 1.0])]
    pose_file = tmp_path / "poses.toml"
    pose_file.write_text("q_deg = [\n" + "\n".join("  [" + ", ".join(f"{math.degrees(v):.6f}" for v in q) + "],"
                                                     for q in poses) + "\n]\n")
    sim = SimulatedToolArm(MODEL, "left", 1.5, [0.0, 0.02, 0.07], torque_noise_nm=0.1, max_offset_nm=0.0,
                           rng=np.random.default_rng(5), max_speed_rad_s=3.0)
    stop = threading.Event()

    def stream() -> None:
        with ArmLinkSender("127.0.0.1", port) as tx:
            seq, start = 0, time.monotonic()
            pose_q = [np.radians(np.round(np.degrees(q), 6)) for q in poses]
            while not stop.is_set():
                for q in pose_q:
                    t1, q1, tau1 = sim.move(q)
                    t2, q2, tau2 = sim.still(400)   # 2 s still per pose: robust on a loaded machine
                    for t, qq, tau in zip(np.r_[t1, t2], np.vstack([q1, q2]), np.vstack([tau1, tau2])):
                        if stop.is_set():
                            return
                        delay = start + t - time.monotonic()
                        if delay > 0:
                            time.sleep(delay)
                        tx.send("left", seq, float(t), qq, tau)
                        tx.send("right", seq, float(t), MODEL.hold_q("right"), np.zeros(7))
                        seq += 1

    th = threading.Thread(target=stream, daemon=True)
    th.start()
    out = tmp_path / "left.toml"
    try:
        rc = cli.main(["calibrate-tool", "--arm", "left", "--external-motion", "--pose-file", str(pose_file),
                       "--arm-link-bind", "127.0.0.1", "--arm-link-port", str(port), "--window-s", "0.3",
                       "--settle-s", "0.05", "--timeout-s", "60", "--out", str(out)])
    finally:
        stop.set()
        th.join(timeout=5)
    text = capsys.readouterr().out
    assert rc == 0, text
    assert text.count("recorded") == 4
    tf = load_tool_file(out)
    assert tf.mass_kg == pytest.approx(1.5, rel=0.02)

"""Arm gravity calibration (issue 18): regressor, base parameters, arm-parameter files, calibrate-arm.

Must hold (issue 18): simulated arms with drawn inertial errors (±20 % per link mass, ±3 cm per CoM
coordinate, offsets up to 1 N·m, uniform), both arms: after ``calibrate-arm`` the residual TCP force
at rest over 50 random reachable poses not used in the calibration is <= 1.5 N (p95, every run),
against >= 10 N before (p95 pooled over the runs, see :func:`_assert_must_hold`); the identified
parameters are within 3 sigma of the truth in >= 95 % of cases; the core's wrench round trip (1e-6)
holds with the arm-parameter file loaded. CI runs 3 seeds per arm; the 20-seed sweep is marked ``slow``.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from iiwa_comanip import cli, resources
from iiwa_comanip.arm_params import load_arm_params, write_arm_params
from iiwa_comanip.calib import arm as ca
from iiwa_comanip.calib import plan as cp
from iiwa_comanip.calib.sources import simulated_arm, tool_wrench
from iiwa_comanip.errors import CalibrationError, ConfigError, ModelError
from iiwa_comanip.layers.force import ToolParams
from iiwa_comanip.model import RobotModel
from iiwa_comanip.runtime.config import load_config

MODEL = RobotModel.from_urdf()
ARMS = ("left", "right")
COMFORTABLE = 0.05


@pytest.fixture(scope="module")
def structures() -> dict[str, ca.BaseStructure]:
    return {arm: ca.base_structure(MODEL, arm) for arm in ARMS}


@pytest.fixture(scope="module")
def pose_files(structures: dict[str, ca.BaseStructure], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The plan calibrate-arm makes by default (30 poses, seed 0), written once per arm as a pose file."""
    d = tmp_path_factory.mktemp("plans")
    out = {}
    for arm in ARMS:
        plan = ca.plan_arm_poses(MODEL, arm, structures[arm], 30, seed=0)
        f = d / f"{arm}.toml"
        f.write_text("q_deg = [\n" + "\n".join("  [" + ", ".join(repr(math.degrees(v)) for v in q) + "],"
                                               for q in plan.q) + "\n]\n")
        out[arm] = f
    return out


def _enable(robot_toml: Path, arm: str) -> str:
    """Uncomment the shipped ``arm_params`` line of ``arm`` in a copied robot.toml; returns the new text."""
    text = robot_toml.read_text().replace(f'# arm_params = "arms/{arm}.toml"', f'arm_params = "arms/{arm}.toml"')
    robot_toml.write_text(text)
    return text


def _joint(text: str, old_xyz: str, new_xyz: str) -> str:
    """The URDF text with the first joint origin ``old_xyz`` replaced (left arm: its joints come first)."""
    return text.replace(f'<origin xyz="{old_xyz}" rpy="0 0 0"/>', f'<origin xyz="{new_xyz}" rpy="0 0 0"/>', 1)


def _plan_q(pose_file: Path) -> np.ndarray:
    import tomllib
    return np.radians(np.array(tomllib.loads(pose_file.read_text())["q_deg"], dtype=float))


# ------------------------------------------------------------------------------ regressor and base parameters
@pytest.mark.parametrize("arm", ARMS)
def test_regressor_reproduces_pinocchio_gravity(arm: str) -> None:
    """Y(q) φ equals Pinocchio's generalized gravity, for the URDF's φ and for any other φ set."""
    a = MODEL.copy().arm(arm)
    rng = np.random.default_rng(3)
    lo, hi = a.q_limits()
    for k, q in enumerate(rng.uniform(lo, hi, (20, 7))):
        if k % 2:
            phi = a.gravity_parameters().reshape(7, 4)
            phi[:, 0] *= rng.uniform(0.5, 1.5, 7)
            phi[:, 1:] += rng.uniform(-0.05, 0.05, (7, 3))
            a.set_gravity_parameters(phi.ravel())
        g = pin.computeGeneralizedGravity(a._model, a._model.createData(), q)   # the oracle: Pinocchio's RNEA
        np.testing.assert_allclose(a.gravity_regressor(q) @ a.gravity_parameters(), g, atol=1e-10)


def test_base_structure_is_the_classical_grouping(structures: dict[str, ca.BaseStructure]) -> None:
    """Upright 7-axis arm: 12 base parameters, two first moments per link from link 2; each carries the
    masses beyond it times the joint offsets of the published frames (hand computation: A2 -> A4 is
    0.74 - 0.34 = 0.4 m, A3 sits 0.2075 m above A2, A6 -> A7 0.091 m, the link_4/6 frames 10.5/70.7 mm
    off the axis)."""
    s = structures["left"]
    assert s.p == 12
    assert s.names == ("link2.mx", "link2.mz", "link3.mx", "link3.my", "link4.mx", "link4.mz", "link5.mx",
                       "link5.my", "link6.mx", "link6.mz", "link7.mx", "link7.my")
    comb = dict(zip(s.names, s.combinations(tol=1e-9)))
    assert comb["link2.mz"] == pytest.approx({"link2.mz": 1.0, "link3.mz": 1.0, "link3.m": 0.2075, "link4.m": 0.4,
                                              "link5.m": 0.4, "link6.m": 0.4, "link7.m": 0.4}, abs=1e-9)
    assert comb["link6.mz"] == pytest.approx({"link6.mz": 1.0, "link7.mz": 1.0, "link7.m": 0.091}, abs=1e-9)
    assert comb["link3.my"] == pytest.approx({"link3.my": 1.0, "link4.my": 1.0, "link4.m": 0.0105}, abs=1e-9)
    assert comb["link5.my"] == pytest.approx({"link5.my": 1.0, "link6.my": 1.0, "link6.m": -0.0707}, abs=1e-9)
    assert comb["link7.mx"] == {"link7.mx": 1.0}
    assert structures["right"].names == s.names


@pytest.mark.parametrize("arm", ARMS)
def test_base_regressor_reproduces_gravity_for_any_parameters(arm: str,
                                                               structures: dict[str, ca.BaseStructure]) -> None:
    s = structures[arm]
    a = MODEL.arm(arm)
    rng = np.random.default_rng(11)
    for q in rng.uniform(*a.q_limits(), (10, 7)):
        phi = rng.normal(0.0, 1.0, 28)
        np.testing.assert_allclose(s.regressor(MODEL, arm, q) @ s.beta(phi), a.gravity_regressor(q) @ phi,
                                   atol=1e-10)


def test_base_structure_of_a_tilted_mount_sees_a1() -> None:
    """Mounted on its side, gravity acts about A1 too: more combinations become identifiable."""
    tilted = RobotModel.from_urdf(mounts={"left": (0.3, 0.25, 0.5, math.pi / 2, 0.0, 0.0)})
    s = ca.base_structure(tilted, "left")
    assert s.p > 12 and any(n.startswith("link1.") for n in s.names)


# ------------------------------------------------------------------------------ g_arm and g_arm+tool
@pytest.mark.parametrize("arm", ARMS)
def test_gravity_with_tool_equals_a_body_appended_to_link_7(arm: str) -> None:
    """g_arm+tool(q) (for the fri team's sunrise_load = "tool") against Pinocchio with the tool as a
    body fixed to the last link at the TCP."""
    tool = ToolParams(1.7, (0.02, -0.01, 0.08))
    a = MODEL.arm(arm)
    pm = a._model.copy()
    fid = pm.getFrameId(a.spec.tcp_frame)
    frame = pm.frames[fid]
    jid = frame.parentJoint
    body = pin.Inertia(tool.mass_kg, np.asarray(tool.com_m), np.zeros((3, 3)))
    pm.appendBodyToJoint(jid, body, frame.placement)
    data = pm.createData()
    rng = np.random.default_rng(5)
    for q in rng.uniform(*a.q_limits(), (10, 7)):
        np.testing.assert_allclose(MODEL.gravity_torques(arm, q, tool), pin.computeGeneralizedGravity(pm, data, q),
                                   atol=1e-9)
        np.testing.assert_allclose(MODEL.gravity_torques(arm, q, ToolParams(0.0, (0.0, 0.0, 0.0))),
                                   MODEL.gravity_torques(arm, q), atol=1e-12)


# ------------------------------------------------------------------------------ arm-parameter files
def _exact_params(arm: str, rng: np.random.Generator, structure: ca.BaseStructure):
    """(truth model, offsets, ArmParams built from the truth's exact β and b)."""
    truth = MODEL.copy()
    truth.arm(arm).set_gravity_parameters(ca.perturbed_parameters(MODEL, arm, rng))
    b = rng.uniform(-1.0, 1.0, 7)
    beta = structure.beta(truth.arm(arm).gravity_parameters())
    from iiwa_comanip.calib.wls import solve_wls

    # an identification from exact torques at 12 reachable poses: the file calibrate-arm would write
    qs = ca.reachable_poses(MODEL, arm, 12, seed=2)
    A = np.vstack([np.hstack([structure.regressor(MODEL, arm, q), np.eye(7)]) for q in qs])
    y = np.concatenate([truth.gravity_torques(arm, q) + b for q in qs])
    sol = solve_wls(A, y, np.full(y.size, 0.01))
    np.testing.assert_allclose(sol.x[:12], beta, atol=1e-9)
    est = ca.ArmIdentification(structure, sol.x[:12], sol.std[:12], sol.x[12:], sol.std[12:], sol.cov, sol, 12,
                               0.0, True)
    return truth, b, est.to_params(MODEL, arm)


@pytest.mark.parametrize("arm", ARMS)
def test_loaded_parameters_give_the_true_gravity(arm: str, structures: dict[str, ca.BaseStructure],
                                                 tmp_path: Path) -> None:
    """A file from exact torques: the loaded model's g(q) is the truth's g(q) + b everywhere (not only at the
    poses it came from), so the wrench at rest is zero and the URDF's is not."""
    rng = np.random.default_rng(17)
    truth, b, params = _exact_params(arm, rng, structures[arm])
    f = write_arm_params(tmp_path / f"{arm}.toml", params)
    loaded = RobotModel.from_urdf(arm_params={arm: f})
    other = "right" if arm == "left" else "left"
    for q in rng.uniform(*MODEL.q_limits(arm), (20, 7)):
        tau = truth.gravity_torques(arm, q) + b
        np.testing.assert_allclose(loaded.gravity_torques(arm, q), tau, atol=1e-9)
        np.testing.assert_allclose(loaded.arm(other).gravity_torques(q), MODEL.gravity_torques(other, q), atol=0)
        if loaded.conditioning(arm, q) > COMFORTABLE:
            np.testing.assert_allclose(loaded.compute(arm, q, tau).tcp_wrench, 0.0, atol=1e-7)
            np.testing.assert_allclose(loaded.estimate_tcp_wrench(arm, q, tau), 0.0, atol=1e-7)
    np.testing.assert_allclose(loaded.arm(arm).torque_offsets(), b, atol=1e-9)
    assert loaded.arm(arm).arm_params is not None and loaded.arm(arm).arm_params.file == f


def test_file_round_trip_is_exact(structures: dict[str, ca.BaseStructure], tmp_path: Path) -> None:
    _, _, params = _exact_params("left", np.random.default_rng(1), structures["left"])
    back = load_arm_params(write_arm_params(tmp_path / "a.toml", params))
    np.testing.assert_array_equal(back.values(), params.values())
    np.testing.assert_array_equal(back.matrix(), params.matrix())
    np.testing.assert_array_equal(back.covariance, params.covariance)
    assert back.check_tau_nm == params.check_tau_nm and back.offsets_nm == params.offsets_nm
    with pytest.raises(CalibrationError, match="exists"):
        write_arm_params(tmp_path / "a.toml", params)
    write_arm_params(tmp_path / "a.toml", params, force=True)


def test_file_follows_link_offsets_and_refuses_other_axes_or_tilt(structures: dict[str, ca.BaseStructure],
                                                                  tmp_path: Path) -> None:
    """The identified g(q) is a function of the joint angles: a URDF with other link offsets (A6/A7 frames on
    the axis, A4 1 cm higher) gives the same torques from the same file; another mount position or yaw too.
    A tilted mount or a flipped joint axis cannot: refused."""
    _, _, params = _exact_params("left", np.random.default_rng(4), structures["left"])
    f = write_arm_params(tmp_path / "left.toml", params)
    ref = RobotModel.from_urdf(arm_params={"left": f})
    text = resources.urdf_path().read_text()
    offsets = _joint(_joint(_joint(text, "0 -0.0707 0.1925", "0 0 0.1925"), "0 0.0707 0.091", "0 0 0.091"),
                     "0 0.0105 0.1925", "0 0.0105 0.2025")
    flipped = text.replace('<axis xyz="0 -1 0"/>', '<axis xyz="0 1 0"/>', 1)
    for name, t in (("offsets.urdf", offsets), ("flipped.urdf", flipped)):
        assert t != text
        (tmp_path / name).write_text(t)
    moved = RobotModel.from_urdf(tmp_path / "offsets.urdf", arm_params={"left": f})
    turned = RobotModel.from_urdf(arm_params={"left": f}, mounts={"left": (0.6, 0.1, 0.7, 0.0, 0.0, 1.2)})
    for q in np.random.default_rng(3).uniform(*MODEL.q_limits("left"), (10, 7)):
        np.testing.assert_allclose(moved.gravity_torques("left", q), ref.gravity_torques("left", q), atol=1e-9)
        np.testing.assert_allclose(turned.gravity_torques("left", q), ref.gravity_torques("left", q), atol=1e-9)
    with pytest.raises(ModelError, match="not this model's base parameters"):
        RobotModel.from_urdf(arm_params={"left": f}, mounts={"left": (0.3, 0.25, 0.5, 0.1, 0.0, 0.0)})
    with pytest.raises(ModelError, match="check pose 1.*joint axes"):
        RobotModel.from_urdf(tmp_path / "flipped.urdf", arm_params={"left": f})
    with pytest.raises(ModelError, match="for arm 'left'"):
        RobotModel.from_urdf(arm_params={"right": f})
    with pytest.raises(ModelError, match="unknown arm 'middle'"):
        RobotModel.from_urdf(arm_params={"middle": f})


@pytest.mark.parametrize("edit,key", [
    (lambda t: t.replace('arm = "left"', 'arm = 3'), "arm"),
    (lambda t: re.sub(r"offsets_nm = \[[^\]]*\]", "offsets_nm = [1.0, 2.0]", t, count=1), "offsets_nm"),
    (lambda t: t.replace('"link2.mx" = 1.0', '"link9.mx" = 1.0', 1), "base[0].combination"),
    (lambda t: t.replace("[[check]]", "[[check]]\nextra = 1", 1), "check[0].extra"),
    (lambda t: t.replace("arm = ", "colour = 1\narm = ", 1), "colour"),
    (lambda t: t.replace("[uncertainty]", "[uncertainty]\nfoo = 1", 1), "uncertainty"),
    (lambda t: t.replace('name = "link2.mx"', 'name = "link2.mx"\nstd = -1.0', 1), "(syntax)"),
    (lambda t: t.replace('name = "link2.mx"', 'name = "link3.mx"', 1), "base[0].name"),
])
def test_file_errors_name_the_file_and_key(edit, key: str, structures: dict[str, ca.BaseStructure],
                                           tmp_path: Path) -> None:
    _, _, params = _exact_params("left", np.random.default_rng(6), structures["left"])
    f = write_arm_params(tmp_path / "left.toml", params)
    f.write_text(edit(f.read_text()))
    with pytest.raises(ConfigError) as e:
        load_arm_params(f)
    assert e.value.key == key and e.value.file == str(f)


def test_config_key_validates_and_the_daemon_model_uses_it(structures: dict[str, ca.BaseStructure],
                                                           tmp_path: Path) -> None:
    import shutil

    truth, b, params = _exact_params("right", np.random.default_rng(8), structures["right"])
    cfgdir = tmp_path / "config"
    shutil.copytree(resources.config_dir(), cfgdir)
    write_arm_params(cfgdir / "arms" / "right.toml", params)
    text = _enable(cfgdir / "robot.toml", "right")
    (cfgdir / "robot.toml").write_text(text)
    cfg = load_config(cfgdir / "robot.toml", env={}, load_paths=False)
    assert cfg.robot.arms["right"].arm_params == cfgdir / "arms" / "right.toml"
    m = RobotModel.from_config(cfg.robot)
    q = MODEL.hold_q("right")
    np.testing.assert_allclose(m.gravity_torques("right", q), truth.gravity_torques("right", q) + b, atol=1e-9)
    np.testing.assert_allclose(RobotModel.from_config(cfg.robot, arm_params=False).gravity_torques("right", q),
                               MODEL.gravity_torques("right", q), atol=0)
    # a file of the other arm, and a missing file, are configuration errors naming what is wrong
    (cfgdir / "robot.toml").write_text(text.replace('# arm_params = "arms/left.toml"',
                                                    'arm_params = "arms/right.toml"'))
    with pytest.raises(ConfigError, match="robot.arms.left.arm_params"):
        load_config(cfgdir / "robot.toml", env={}, load_paths=False)
    (cfgdir / "robot.toml").write_text(text.replace('arm_params = "arms/right.toml"', 'arm_params = "arms/none.toml"'))
    with pytest.raises(ConfigError, match="robot.arms.right.arm_params"):
        load_config(cfgdir / "robot.toml", env={}, load_paths=False)


# ------------------------------------------------------------------------------ simulated arms, plan
@pytest.mark.parametrize("seed", range(5))
def test_drawn_errors_stay_within_their_bounds(seed: int) -> None:
    sim = simulated_arm(MODEL, "left", seed=seed)
    phi0 = MODEL.arm("left").gravity_parameters().reshape(7, 4)
    phi = sim.model.arm("left").gravity_parameters().reshape(7, 4)
    ratio = phi[:, 0] / phi0[:, 0]
    dc = phi[:, 1:] / phi[:, :1] - phi0[:, 1:] / phi0[:, :1]
    assert np.all(np.abs(ratio - 1.0) <= 0.2) and np.abs(ratio - 1.0).max() > 0.05
    assert np.all(np.abs(dc) <= 0.03 + 1e-12) and np.abs(dc).max() > 0.01
    assert np.all(np.abs(sim.offsets_nm) <= 1.0)
    again = simulated_arm(MODEL, "left", seed=seed)
    np.testing.assert_array_equal(again.model.arm("left").gravity_parameters(),
                                  sim.model.arm("left").gravity_parameters())
    np.testing.assert_array_equal(MODEL.arm("left").gravity_parameters(), phi0.ravel())   # the model is untouched


def test_exchange_fast_path_equals_the_direct_criterion(structures: dict[str, ca.BaseStructure]) -> None:
    s = structures["left"]
    rng = np.random.default_rng(2)
    qs, As = cp.candidate_poses(MODEL, "left", 200, rng, cp.PlanLimits(),
                                lambda q: np.hstack([s.regressor(MODEL, "left", q), np.eye(7)]))
    P = np.einsum("cji,cjl->il", As[:10], As[:10])
    W = np.diag(rng.uniform(0.5, 2.0, As.shape[2]))
    fast = cp._a_criterion_added(P, As, W)
    assert fast is not None
    np.testing.assert_allclose(fast, cp.a_criterion(P[None] + np.einsum("cji,cjl->cil", As, As), W), rtol=1e-8)


@pytest.mark.parametrize("arm", ARMS)
def test_plan_respects_the_limits_and_beats_random_poses(arm: str, structures: dict[str, ca.BaseStructure],
                                                         pose_files: dict[str, Path]) -> None:
    q = _plan_q(pose_files[arm])
    side = cp.arm_side(MODEL, arm)
    assert q.shape == (30, 7)
    assert all(cp.PlanLimits().check(MODEL, arm, qi, side) is None for qi in q)
    s = structures[arm]

    def force_std(poses: np.ndarray) -> float:
        A = np.array([np.hstack([s.regressor(MODEL, arm, qi), np.eye(7)]) for qi in poses])
        W = ca._force_weight(MODEL, arm, s, ca.reachable_poses(MODEL, arm, 60, seed=9))
        return math.sqrt(float(np.einsum("ij,ji->", W, np.linalg.inv(cp.information(A, offsets=False)))))

    planned = force_std(q)
    randoms = [force_std(ca.reachable_poses(MODEL, arm, 30, seed=k)) for k in range(3)]
    # random reachable poses already excite gravity well (offsets are explicit unknowns): the plan's gain
    # is modest (2.34 vs 2.55-2.68 N per Nm on the left arm) but it must be there
    assert planned < 0.97 * min(randoms), (planned, randoms)


def test_too_few_poses_are_refused(structures: dict[str, ca.BaseStructure]) -> None:
    with pytest.raises(CalibrationError, match="at least 4"):
        ca.plan_arm_poses(MODEL, "left", structures["left"], 3)


# ------------------------------------------------------------------------------ calibrate-arm (Must hold)
def _calibrate(arm: str, seed: int, pose_file: Path, out: Path, *extra: str) -> str:
    argv = ["calibrate-arm", "--arm", arm, "--simulated-arm", "--seed", str(seed), "--tool", "none",
            "--pose-file", str(pose_file), "--out", str(out), "--force", *extra]
    assert cli.main(argv) == 0
    return out.read_text()


def _must_hold_run(arm: str, seed: int, pose_file: Path, tmp_path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(|F| before, |F| after at 50 reachable poses not in the plan, |error| / sigma of every identified
    parameter) for one simulated arm; the truth is the simulated arm the command drew for that seed."""
    out = tmp_path / f"{arm}_{seed}.toml"
    _calibrate(arm, seed, pose_file, out)
    truth = simulated_arm(MODEL, arm, seed=seed)
    loaded = RobotModel.from_urdf(arm_params={arm: out})
    val = ca.reachable_poses(MODEL, arm, 50, seed=777 + seed, exclude=_plan_q(pose_file))
    tau = [truth.static_torque(q) for q in val]
    before = np.array([np.linalg.norm(MODEL.estimate_tcp_wrench(arm, q, t)[:3]) for q, t in zip(val, tau)])
    after = np.array([np.linalg.norm(loaded.estimate_tcp_wrench(arm, q, t)[:3]) for q, t in zip(val, tau)])
    # parameters: the file's combinations applied to the truth's inertias as Pinocchio holds them
    params = load_arm_params(out)
    a = truth.model.arm(arm)
    phi = np.concatenate([a._model.inertias[j].toDynamicParameters()[:4] for j in a._jids])
    z_beta = np.abs(params.values() - params.matrix() @ phi) / np.array([b.std for b in params.base])
    z_off = np.abs(np.array(params.offsets_nm) - truth.offsets_nm) / np.array(params.offsets_std_nm)
    return before, after, np.concatenate([z_beta, z_off])


def _assert_must_hold(results: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
    """After: p95 <= 1.5 N in every run. Before: the pooled p95 over all runs' poses >= 10 N (a property of
    the drawn errors, not of the calibration: drawn errors cancel in some arms, so about one run in ten
    has a p95 below 10 N on its own). Parameters: >= 95 % of all (beta, b) within 3 sigma."""
    for _, after, _ in results:
        assert np.percentile(after, 95) <= 1.5, np.percentile(after, 95)
    assert np.percentile(np.concatenate([r[0] for r in results]), 95) >= 10.0
    z = np.concatenate([r[2] for r in results])
    assert np.mean(z <= 3.0) >= 0.95, np.mean(z <= 3.0)


@pytest.mark.parametrize("arm", ARMS)
def test_must_hold_ci(arm: str, pose_files: dict[str, Path], tmp_path: Path,
                      capsys: pytest.CaptureFixture[str]) -> None:
    _assert_must_hold([_must_hold_run(arm, seed, pose_files[arm], tmp_path) for seed in range(3)])


@pytest.mark.slow
@pytest.mark.parametrize("arm", ARMS)
def test_must_hold_20_seeds(arm: str, pose_files: dict[str, Path], tmp_path: Path,
                            capsys: pytest.CaptureFixture[str]) -> None:
    results = [_must_hold_run(arm, seed, pose_files[arm], tmp_path) for seed in range(100, 120)]
    _assert_must_hold(results)
    after95 = [np.percentile(r[1], 95) for r in results]
    before95 = [np.percentile(r[0], 95) for r in results]
    z = np.concatenate([r[2] for r in results])
    pooled = np.percentile(np.concatenate([r[0] for r in results]), 95)
    print(f"{arm}: after p95 max {max(after95):.3f} N (median {np.median(after95):.3f}), before p95 pooled "
          f"{pooled:.1f} N (per run {min(before95):.1f}-{max(before95):.1f} N), within 3 sigma "
          f"{100 * np.mean(z <= 3):.1f} % of {z.size}")


@pytest.mark.parametrize("arm", ARMS)
def test_round_trip_with_the_arm_parameter_file_loaded(arm: str, pose_files: dict[str, Path], tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """The core's wrench round trip (1e-6 relative where sigma_min > 0.05) with a calibrate-arm file loaded."""
    out = tmp_path / f"{arm}.toml"
    _calibrate(arm, 5, pose_files[arm], out)
    m = RobotModel.from_urdf(arm_params={arm: out})
    assert np.abs(m.arm(arm).torque_offsets()).max() > 0.1          # offsets and identified gravity are in use
    rng = np.random.default_rng(7)
    lo, hi = m.q_limits(arm)
    worst, count = 0.0, 0
    for q in rng.uniform(lo, hi, (200, 7)):
        w = np.r_[rng.normal(0.0, 50.0, 3), rng.normal(0.0, 10.0, 3)]
        tau = m.joint_torques(arm, q, w)
        est = m.compute(arm, q, tau)
        np.testing.assert_allclose(est.tcp_wrench, m.estimate_tcp_wrench(arm, q, tau), atol=1e-9)
        if est.sigma_min > COMFORTABLE:
            count += 1
            worst = max(worst, float(np.linalg.norm(est.tcp_wrench - w) / np.linalg.norm(w)))
    assert count >= 120 and worst < 1e-6
    # the identified model is not the URDF's: the same torques read differently
    q = m.hold_q(arm)
    assert np.linalg.norm(m.estimate_tcp_wrench(arm, q, MODEL.gravity_torques(arm, q))[:3]) > 1.0


def _perturbed_urdf(tmp_path: Path, seed: int) -> Path:
    """The shipped URDF with every arm link's mass scaled and CoM moved (a truth made without our code)."""
    rng = np.random.default_rng(seed)
    text = resources.urdf_path().read_text()

    def link(m: re.Match[str]) -> str:
        body = m.group(0)
        if "_link_" not in body or "base_link" in body:
            return body
        body = re.sub(r'<mass value="([^"]+)"/>',
                      lambda mm: f'<mass value="{float(mm.group(1)) * rng.uniform(0.8, 1.2):.6f}"/>', body)
        body = re.sub(r'<inertial>\s*<origin xyz="([^"]+)"', lambda mm: mm.group(0).replace(
            mm.group(1), " ".join(f"{float(v) + rng.uniform(-0.03, 0.03):.6f}" for v in mm.group(1).split())), body)
        return body

    text = re.sub(r"<link name=\"[^\"]+\">.*?</link>", link, text, flags=re.S)
    f = tmp_path / "truth.urdf"
    f.write_text(text)
    return f


def test_simulated_arm_urdf_truth(pose_files: dict[str, Path], tmp_path: Path,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    """--simulated-arm-urdf: the truth is another URDF; the residual there is checked with a Pinocchio model
    built from that URDF alone (gravity only: no code of ours in the oracle but the wrench estimate)."""
    truth_urdf = _perturbed_urdf(tmp_path, 3)
    out = tmp_path / "left.toml"
    assert cli.main(["calibrate-arm", "--arm", "left", "--simulated-arm-urdf", str(truth_urdf), "--seed", "2",
                     "--tool", "none", "--pose-file", str(pose_files["left"]), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "within 3 sigma" in text and "after p50" in text
    full = pin.buildModelFromUrdf(str(truth_urdf))
    reduced = pin.buildReducedModel(full, [j for j in range(1, full.njoints) if not full.names[j].startswith("left_")],
                                    pin.neutral(full))
    data = reduced.createData()
    offsets = simulated_arm(MODEL, "left", seed=2, truth_urdf=str(truth_urdf)).offsets_nm
    loaded = RobotModel.from_urdf(arm_params={"left": out})
    val = ca.reachable_poses(MODEL, "left", 50, seed=31, exclude=_plan_q(pose_files["left"]))
    f = [np.linalg.norm(loaded.estimate_tcp_wrench("left", q, pin.computeGeneralizedGravity(reduced, data, q)
                                                   + offsets)[:3]) for q in val]
    f0 = [np.linalg.norm(MODEL.estimate_tcp_wrench("left", q, pin.computeGeneralizedGravity(reduced, data, q)
                                                   + offsets)[:3]) for q in val]
    assert np.percentile(f, 95) <= 1.5 and np.percentile(f0, 95) >= 5.0


def test_tool_held_fixed(pose_files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--tool config: the simulated arm carries the configured tool; its weight is held fixed, not absorbed
    into link 7: with the file loaded and the tool compensated the residual is small, while an identification
    that ignored the tool would leave its weight in the arm's parameters."""
    cfg = load_config(load_paths=False)
    tool = cfg.tools["left"]
    assert tool.mass_kg > 0.5
    out = tmp_path / "left.toml"
    assert cli.main(["calibrate-arm", "--arm", "left", "--simulated-arm", "--seed", "4", "--tool", "config",
                     "--pose-file", str(pose_files["left"]), "--out", str(out)]) == 0
    assert "held fixed" in load_arm_params(out).tool
    sim = simulated_arm(MODEL, "left", seed=4, tool=tool)
    loaded = RobotModel.from_urdf(arm_params={"left": out})
    val = ca.reachable_poses(MODEL, "left", 50, seed=5, exclude=_plan_q(pose_files["left"]))
    w = [loaded.estimate_tcp_wrench("left", q, sim.static_torque(q))
         - tool_wrench(MODEL.tcp_rotation("left", q), tool.mass_kg, tool.com_m) for q in val]
    assert np.percentile(np.linalg.norm(np.array(w)[:, :3], axis=1), 95) <= 1.5
    # the arm's parameters do not depend on the tool: the same arm (seed) without a tool gives the same file
    out2 = tmp_path / "no_tool.toml"
    assert cli.main(["calibrate-arm", "--arm", "left", "--simulated-arm", "--seed", "4", "--tool", "none",
                     "--pose-file", str(pose_files["left"]), "--out", str(out2)]) == 0
    a, b = load_arm_params(out), load_arm_params(out2)
    sigma = np.array([p.std for p in a.base])
    assert np.all(np.abs(a.values() - b.values()) < 0.5 * sigma)


def test_cli_plan_check_and_refusals(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                     pose_files: dict[str, Path]) -> None:
    assert cli.main(["calibrate-arm", "--arm", "right", "--print-plan", "--poses", "8"]) == 0
    text = capsys.readouterr().out
    assert text.count("],") == 8 and "q_deg = [" in text
    # on the robot --out is required; an existing file is refused before measuring
    assert cli.main(["calibrate-arm", "--arm", "left"]) == 1
    assert "--out" in capsys.readouterr().err
    existing = tmp_path / "x.toml"
    existing.write_text("")
    assert cli.main(["calibrate-arm", "--arm", "left", "--simulated-arm", "--out", str(existing)]) == 1
    assert "exists" in capsys.readouterr().err
    assert cli.main(["calibrate-arm", "--arm", "middle", "--print-plan"]) == 1
    # --check on a simulated arm: the URDF's inertials are not good enough -> calibrate the arm
    assert cli.main(["calibrate-arm", "--arm", "left", "--simulated-arm", "--seed", "1", "--tool", "none",
                     "--check"]) == 0
    text = capsys.readouterr().out
    assert "verdict: calibrate the arm" in text
    p95 = float(re.search(r"p95 ([0-9.]+) N", text.split("residual at rest:")[1]).group(1))
    assert p95 > 1.5


def test_cli_check_with_the_identified_model_configured(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                        pose_files: dict[str, Path]) -> None:
    """The bring-up step: with the arm's file named in the config, --check passes on the same simulated arm."""
    import shutil

    cfgdir = tmp_path / "config"
    shutil.copytree(resources.config_dir(), cfgdir)
    _calibrate("left", 1, pose_files["left"], cfgdir / "arms" / "left.toml")
    _enable(cfgdir / "robot.toml", "left")
    capsys.readouterr()
    assert cli.main(["calibrate-arm", "--arm", "left", "--config", str(cfgdir / "robot.toml"), "--simulated-arm",
                     "--seed", "1", "--tool", "none", "--check"]) == 0
    out = capsys.readouterr().out
    assert "verdict: OK" in out and "identified model" in out


def test_cli_robot_mode_check_over_the_arm_link(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--check --external-motion against a simulated arm streamed over the real UDP arm link (loopback): the
    command waits for each check pose, records it when the arm is still there and gives the verdict."""
    import socket
    import threading
    import time

    from iiwa_comanip.hw.armlink import ArmLinkSender

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert cli.main(["calibrate-arm", "--arm", "left", "--check", "--check-poses", "3", "--print-plan"]) == 0
    import tomllib
    poses = np.radians(np.array(tomllib.loads(capsys.readouterr().out)["q_deg"], dtype=float))
    sim = simulated_arm(MODEL, "left", seed=9, torque_noise_nm=0.1)
    sim.max_speed_rad_s = 3.0
    stop = threading.Event()
    hold_r = MODEL.hold_q("right")
    g_r = MODEL.gravity_torques("right", hold_r)

    def stream() -> None:
        with ArmLinkSender("127.0.0.1", port) as tx:
            seq, start = 0, time.monotonic()
            t0 = start
            while not stop.is_set():
                for q in poses:
                    t1, q1, tau1 = sim.move(q)
                    t2, q2, tau2 = sim.still(400)   # 2 s still per pose: robust on a loaded machine
                    for t, qq, tau in zip(np.r_[t1, t2], np.vstack([q1, q2]), np.vstack([tau1, tau2])):
                        if stop.is_set():
                            return
                        delay = start + t - time.monotonic()
                        if delay > 0:
                            time.sleep(delay)
                        elif delay < -0.01:
                            start -= delay      # behind schedule (a loaded machine): shift it, never burst
                        # stamped when sent, as a robot does (the receiver drops samples older than max_age_s)
                        tx.send("left", seq, time.monotonic() - t0, qq, tau)
                        tx.send("right", seq, time.monotonic() - t0, hold_r, g_r)
                        seq += 1

    th = threading.Thread(target=stream, daemon=True)
    th.start()
    try:
        rc = cli.main(["calibrate-arm", "--arm", "left", "--tool", "none", "--check", "--check-poses", "3",
                       "--external-motion", "--arm-link-bind", "127.0.0.1", "--arm-link-port", str(port),
                       "--window-s", "0.3", "--settle-s", "0.05", "--timeout-s", "60"])
    finally:
        stop.set()
        th.join(timeout=5)
    captured = capsys.readouterr()
    text = captured.out
    assert rc == 0, text + captured.err
    assert text.count("recorded") == 3 and "verdict: calibrate the arm" in text
    # the printed residual is the simulated arm's, read with the URDF's model (the oracle: the truth's torques)
    expected = [np.linalg.norm(MODEL.estimate_tcp_wrench("left", q, sim.static_torque(q))[:3]) for q in poses]
    printed = [float(line.split()[1]) for line in text.splitlines() if re.match(r"^\s+[1-3]\s+[0-9.]+\s+\[", line)]
    np.testing.assert_allclose(printed, expected, atol=0.3)


def test_cli_refuses_poses_that_do_not_determine_the_model(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                           pose_files: dict[str, Path]) -> None:
    """Two poses cannot determine 12 base parameters and 7 offsets: no file, the reason named."""
    two = tmp_path / "two.toml"
    q = _plan_q(pose_files["left"])[:2]
    two.write_text("q_deg = [\n" + "\n".join("  [" + ", ".join(repr(math.degrees(v)) for v in qi) + "],"
                                             for qi in q) + "\n]\n")
    out = tmp_path / "left.toml"
    with pytest.raises(ConfigError, match="at least 4 poses"):
        from iiwa_comanip.commands.calibrate_tool import _read_pose_file
        _read_pose_file(str(two), 7)
    four = tmp_path / "four.toml"
    q4 = np.vstack([q, q])                                        # four poses, two distinct: rank-deficient
    four.write_text("q_deg = [\n" + "\n".join("  [" + ", ".join(repr(math.degrees(v)) for v in qi) + "],"
                                              for qi in q4) + "\n]\n")
    assert cli.main(["calibrate-arm", "--arm", "left", "--simulated-arm", "--tool", "none", "--pose-file", str(four),
                     "--out", str(out)]) == 1
    assert "refused: the poses determine only" in capsys.readouterr().err
    assert not out.exists()


def test_simulated_arm_urdf_with_other_link_offsets_or_axes(pose_files: dict[str, Path], tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Other link offsets (A4 1 cm higher, the A2/A3 frames moved along their axes) describe the same kind of
    arm: the truth's parameters are still compared. A flipped joint axis cannot be represented: the command
    says so instead of comparing parameters."""
    text = _perturbed_urdf(tmp_path, 8).read_text()
    offsets = _joint(_joint(text, "0 -0.0105 0.1925", "0 0.02 0.1925"), "0 0.0105 0.1925", "0 0.0105 0.2025")
    flipped = text.replace('<axis xyz="0 -1 0"/>', '<axis xyz="0 1 0"/>', 1)
    assert offsets != text and flipped != text
    for name, t in (("offsets.urdf", offsets), ("flipped.urdf", flipped)):
        (tmp_path / name).write_text(t)
    assert cli.main(["calibrate-arm", "--arm", "left", "--simulated-arm-urdf", str(tmp_path / "offsets.urdf"),
                     "--tool", "none", "--pose-file", str(pose_files["left"])]) == 0
    out = capsys.readouterr().out
    assert "base parameters within 3 sigma" in out
    after = float(re.search(r"after p50 [0-9.]+ N, p95 ([0-9.]+) N", out).group(1))
    assert after <= 1.5
    assert cli.main(["calibrate-arm", "--arm", "left", "--simulated-arm-urdf", str(tmp_path / "flipped.urdf"),
                     "--tool", "none", "--pose-file", str(pose_files["left"])]) == 0
    assert "not in the model's family" in capsys.readouterr().out

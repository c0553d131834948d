"""RobotModel: wrench round trips (shipped iiwa URDF and Baxter), frames, mounts, hold pose, errors."""

from __future__ import annotations

import importlib.util
import math
import sys
from importlib import metadata
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from iiwa_comanip import resources
from iiwa_comanip.errors import ModelError, ModelInputError
from iiwa_comanip.model import ArmEstimate, ArmSpec, Damping, RobotModel, SHIPPED_ARMS

REPO = Path(__file__).resolve().parents[2]
G = 9.81
COMFORTABLE = 0.05  # sigma_min above which the round trip must be exact


def _load_gen_urdf():
    name = "_iiwa_comanip_tools_gen_urdf"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, REPO / "tools" / "gen_urdf.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses need the module registered
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel.from_urdf()


@pytest.fixture(scope="module")
def gen():
    return _load_gen_urdf()


def _baxter_urdf() -> Path:
    try:
        files = metadata.distribution("example-robot-data").files or []
    except metadata.PackageNotFoundError:
        pytest.skip("example-robot-data not installed (dev extra)")
    for f in files:
        if f.name == "baxter.urdf":
            return Path(f.locate()).resolve()
    pytest.skip("baxter.urdf not found in example-robot-data")


def _random_wrenches(rng: np.random.Generator, n: int) -> np.ndarray:
    """Forces ~ 50 N, torques ~ 10 Nm."""
    return np.hstack([rng.normal(0.0, 50.0, (n, 3)), rng.normal(0.0, 10.0, (n, 3))])


def _round_trip(m: RobotModel, arm: str, n: int, seed: int) -> tuple[int, float]:
    """(number of comfortable samples, worst relative error among them)."""
    rng = np.random.default_rng(seed)
    lo, hi = m.q_limits(arm)
    worst, count = 0.0, 0
    for q, w in zip(rng.uniform(lo, hi, (n, lo.size)), _random_wrenches(rng, n)):
        tau = m.joint_torques(arm, q, w)
        est = m.compute(arm, q, tau)
        if est.sigma_min > COMFORTABLE:
            count += 1
            worst = max(worst, float(np.linalg.norm(est.tcp_wrench - w) / np.linalg.norm(w)))
    return count, worst


# --- wrench round trip -------------------------------------------------------------------------

@pytest.mark.parametrize("arm", ["left", "right"])
def test_round_trip_shipped_exact_where_conditioned(model: RobotModel, arm: str) -> None:
    count, worst = _round_trip(model, arm, 200, seed=7)
    assert count >= 120  # ~78 % of uniform samples are comfortable: the test is not vacuous
    assert worst < 1e-6


def test_round_trip_matches_definition(model: RobotModel) -> None:
    """tau = g(q) - J^T W, built here from the Jacobian and gravity, not via joint_torques."""
    rng = np.random.default_rng(3)
    q = model.hold_q("left") + rng.normal(0.0, 0.2, 7)
    w = np.array([10.0, -20.0, 30.0, 1.0, -2.0, 3.0])
    J = model.tcp_jacobian("left", q)
    tau = model.gravity_torques("left", q) - J.T @ w
    np.testing.assert_allclose(model.joint_torques("left", q, w), tau, rtol=0, atol=1e-12)
    np.testing.assert_allclose(model.estimate_tcp_wrench("left", q, tau), w, rtol=1e-9)


def test_near_singularity_bounded_and_flagged(model: RobotModel) -> None:
    """Elbow stretched (A4 = 0) and fully stretched (A2 = A4 = A6 = 0) are singular on the iiwa."""
    rng = np.random.default_rng(11)
    damping = Damping()
    q_elbow = model.hold_q("left")
    q_elbow[3] = 1e-5  # elbow almost stretched
    for q in (np.zeros(7), q_elbow):
        sigma = model.conditioning("left", q)
        assert sigma < 1e-4
        J = model.tcp_jacobian("left", q)
        for w in _random_wrenches(rng, 20):
            tau = model.gravity_torques("left", q) - J.T @ w + rng.normal(0.0, 0.5, 7)  # sensor noise [Nm]
            r = model.gravity_torques("left", q) - tau
            est = model.estimate_tcp_wrench("left", q, tau)
            assert np.all(np.isfinite(est))
            assert np.linalg.norm(est) <= damping.max_gain * np.linalg.norm(r) * (1 + 1e-9)
            assert np.linalg.norm(est) < 5e3  # vs. ~1e5 for the undamped pseudo-inverse below
    # the undamped pseudo-inverse would explode on the same noise
    J = model.tcp_jacobian("left", q_elbow)
    noise = rng.normal(0.0, 0.5, 7)
    assert np.linalg.norm(np.linalg.pinv(J.T, rcond=1e-15) @ noise) > 1e3


def test_damping_gain_bound_is_tight() -> None:
    d = Damping()
    s = np.linspace(0.0, 0.2, 20001)
    eps2 = d.sigma_damping_start ** 2
    lam2 = np.where(s * s >= eps2, 0.0, d.lambda_max ** 2 * (1.0 - s * s / eps2))
    gain = s / (s * s + lam2 + 1e-300)
    assert gain.max() <= d.max_gain * (1 + 1e-9)
    assert gain.max() >= 0.999 * d.max_gain
    assert d.max_gain == pytest.approx(2.0 / (math.sqrt(3.0) * 0.05))
    # continuous at sigma = eps: just below equals 1/eps
    i = np.searchsorted(s, d.sigma_damping_start) - 1
    assert gain[i] == pytest.approx(1.0 / d.sigma_damping_start, rel=1e-3)
    with pytest.raises(ModelError):
        Damping(sigma_damping_start=0.05, lambda_max=0.1)
    # lambda_max = eps: the gain rises monotonically to 1/eps
    assert Damping(sigma_damping_start=0.05, lambda_max=0.05).max_gain == pytest.approx(20.0)


def test_round_trip_baxter() -> None:
    urdf = _baxter_urdf()
    arms = {
        "left": ArmSpec(("left_s0", "left_s1", "left_e0", "left_e1", "left_w0", "left_w1", "left_w2"), "left_gripper"),
        "right": ArmSpec(tuple(f"right_{j}" for j in ("s0", "s1", "e0", "e1", "w0", "w1", "w2")), "right_gripper"),
    }
    m = RobotModel.from_urdf(urdf, arms=arms)
    assert m.arm_names == ("left", "right")
    for arm in m.arm_names:
        count, worst = _round_trip(m, arm, 150, seed=5)
        assert count >= 50
        assert worst < 1e-6
        # gravity only -> zero wrench
        q = np.zeros(7)
        np.testing.assert_allclose(m.estimate_tcp_wrench(arm, q, m.gravity_torques(arm, q)), 0.0, atol=1e-9)
    with pytest.raises(ModelError, match="hold_q"):
        m.hold_q("left")


# --- gravity and the sign convention -----------------------------------------------------------

def test_gravity_only_gives_zero_wrench(model: RobotModel) -> None:
    rng = np.random.default_rng(2)
    lo, hi = model.q_limits("right")
    for q in rng.uniform(lo, hi, (20, 7)):
        est = model.compute("right", q, model.gravity_torques("right", q))
        np.testing.assert_allclose(est.tcp_wrench, 0.0, atol=1e-9)


def test_tool_weight_sign_against_pinocchio_payload(model: RobotModel) -> None:
    """A point mass at the TCP: Pinocchio's own gravity torques of the arm + payload must equal
    g(q) - J^T W with W the payload's weight in the TCP frame, and the estimate returns that W."""
    mass = 4.0
    arm = model.arm("left")
    heavy = arm._model.copy()  # test-only peek: add the payload to the model itself
    fid = arm._tcp_fid
    frame = heavy.frames[fid]
    heavy.appendBodyToJoint(frame.parentJoint, pin.Inertia(mass, frame.placement.translation, np.zeros((3, 3))),
                            pin.SE3.Identity())
    heavy_data = heavy.createData()
    rng = np.random.default_rng(4)
    lo, hi = model.q_limits("left")
    for q in [model.hold_q("left"), *rng.uniform(lo, hi, (5, 7))]:
        tau = pin.computeGeneralizedGravity(heavy, heavy_data, q).copy()
        base_R_tcp = model.tcp_rotation("left", q)
        w_weight = np.concatenate([base_R_tcp.T @ np.array([0.0, 0.0, -mass * G]), np.zeros(3)])
        np.testing.assert_allclose(model.joint_torques("left", q, w_weight), tau, atol=1e-9)
        if model.conditioning("left", q) > COMFORTABLE:
            est = model.estimate_tcp_wrench("left", q, tau)
            np.testing.assert_allclose(est, w_weight, atol=1e-8)
            np.testing.assert_allclose(base_R_tcp @ est[:3], [0.0, 0.0, -mass * G], atol=1e-8)


def test_hold_pose_downward_force(model: RobotModel) -> None:
    """In the hold pose the TCP z axis points down, so a downward force is +z in the TCP frame."""
    q = model.hold_q("left")
    R = model.tcp_rotation("left", q)
    w = np.array([0.0, 0.0, 2.0 * G, 0.0, 0.0, 0.0])  # 2 kg pulling down
    np.testing.assert_allclose(R @ w[:3], [0.0, 0.0, -2.0 * G], atol=1e-4)
    tau = model.joint_torques("left", q, w)
    # pulling the TCP down in front of the arm loads the shoulder (A2) forward: more negative torque
    assert tau[1] < model.gravity_torques("left", q)[1] - 5.0
    np.testing.assert_allclose(model.estimate_tcp_wrench("left", q, tau), w, atol=1e-9)


def test_gravity_sign_leaning_forward(model: RobotModel) -> None:
    q = np.zeros(7)
    q[1] = 0.5  # A2 leans forward
    g = model.gravity_torques("left", q)
    assert g[1] < -20.0  # the joint pulls back against gravity (rnea sign)
    # stretched: only link_7's published CoM is off the axis in x (3 um, 0.259474 kg), which A2, A4
    # (axis -y) and A6 feel; the vertical axes feel nothing (hand computation)
    t = 0.259474 * G * 3.0e-6
    np.testing.assert_allclose(model.gravity_torques("left", np.zeros(7)), [0, -t, 0, t, 0, -t, 0], atol=1e-12)


# --- frames ------------------------------------------------------------------------------------

def test_rotation_orthonormal_and_consistent(model: RobotModel) -> None:
    rng = np.random.default_rng(9)
    for arm in model.arm_names:
        lo, hi = model.q_limits(arm)
        for q in rng.uniform(lo, hi, (20, 7)):
            R = model.tcp_rotation(arm, q)
            H = model.base_H_tcp(arm, q)
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
            assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
            np.testing.assert_allclose(H[:3, :3], R, atol=1e-15)
            np.testing.assert_allclose(H[3], [0, 0, 0, 1])
            tau = rng.normal(0.0, 10.0, 7)
            est = model.compute(arm, q, tau)
            assert isinstance(est, ArmEstimate)
            np.testing.assert_allclose(est.base_R_tcp, R, atol=1e-15)
            np.testing.assert_allclose(est.tcp_wrench, model.estimate_tcp_wrench(arm, q, tau), atol=1e-12)
            assert est.sigma_min == pytest.approx(model.conditioning(arm, q), rel=1e-12, abs=1e-15)


def test_jacobian_is_local_frame(model: RobotModel) -> None:
    """Columns of J = [R^T dp/dq_i ; vee(R^T dR/dq_i)] (TCP frame), by central differences."""
    q = model.hold_q("right") + np.array([0.1, -0.2, 0.3, 0.1, -0.3, 0.2, 0.1])
    J = model.tcp_jacobian("right", q)
    H = model.base_H_tcp("right", q)
    R = H[:3, :3]
    h = 1e-6
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        Hp, Hm = model.base_H_tcp("right", q + dq), model.base_H_tcp("right", q - dq)
        v = R.T @ (Hp[:3, 3] - Hm[:3, 3]) / (2 * h)
        W = R.T @ (Hp[:3, :3] - Hm[:3, :3]) / (2 * h)
        w = np.array([W[2, 1], W[0, 2], W[1, 0]])
        np.testing.assert_allclose(J[:, i], np.concatenate([v, w]), atol=1e-7)


def test_tcp_offset_beyond_flange(model: RobotModel, gen) -> None:
    """TCP = flange + 0.10 m along flange z; flange 1.266 m above the arm base when stretched."""
    H0 = model.base_H_tcp("left", np.zeros(7))
    mount = gen.DEFAULT_MOUNTS["left"]
    np.testing.assert_allclose(H0[:3, 3], [mount[0], mount[1], mount[2] + 1.266 + 0.10], atol=1e-12)
    np.testing.assert_allclose(H0[:3, :3], np.eye(3), atol=1e-12)


def test_joint_axis_heights_from_datasheet(model: RobotModel) -> None:
    """Bending A2 / A4 / A6 by 90 deg from the stretched pose: the TCP height tells the axis height."""
    base_z = 0.5
    for idx, axis_z in ((1, 0.34), (3, 0.74), (5, 1.14)):
        q = np.zeros(7)
        q[idx] = math.pi / 2
        p = model.base_H_tcp("left", q)[:3, 3]
        assert p[2] - base_z == pytest.approx(axis_z, abs=1e-12)
        assert abs(p[0] - 0.30) == pytest.approx(1.366 - axis_z, abs=1e-12)


# --- mounts ------------------------------------------------------------------------------------

def _mount_se3(m) -> pin.SE3:
    return pin.SE3(pin.rpy.rpyToMatrix(*m[3:]), np.array(m[:3]))


def test_mount_override_moves_tcp(model: RobotModel, gen) -> None:
    new = (0.40, 0.35, 0.62, 0.1, -0.2, 0.5)
    moved = RobotModel.from_urdf(mounts={"left": new})
    old = _mount_se3(gen.DEFAULT_MOUNTS["left"])
    delta = (_mount_se3(new) * old.inverse()).homogeneous
    rng = np.random.default_rng(21)
    for q in rng.uniform(*model.q_limits("left"), (10, 7)):
        np.testing.assert_allclose(moved.base_H_tcp("left", q), delta @ model.base_H_tcp("left", q), atol=1e-12)
        np.testing.assert_allclose(moved.base_H_tcp("right", q), model.base_H_tcp("right", q), atol=1e-15)
        # the TCP Jacobian in the TCP frame does not depend on where the arm stands; gravity does
        np.testing.assert_allclose(moved.tcp_jacobian("left", q), model.tcp_jacobian("left", q), atol=1e-12)


def test_mount_override_equals_generated_urdf(gen, tmp_path: Path) -> None:
    """Editing the first joint's placement == writing the URDF with that mount (gravity included)."""
    mounts = {"left": (0.2, 0.3, 0.55, 0.0, math.pi / 2, 0.3), "right": (0.3, -0.25, 0.5, 0.0, 0.4, -0.2)}
    urdf = tmp_path / "robot.urdf"
    urdf.write_text(gen.urdf_text(mounts))
    generated = RobotModel.from_urdf(urdf)
    overridden = RobotModel.from_urdf(mounts=mounts)
    rng = np.random.default_rng(8)
    for arm in ("left", "right"):
        for q in rng.uniform(*generated.q_limits(arm), (10, 7)):
            # the URDF writes 9 significant digits (pi/2 -> 1.57079633, 3e-9 rad off)
            np.testing.assert_allclose(overridden.base_H_tcp(arm, q), generated.base_H_tcp(arm, q), rtol=0,
                                       atol=1e-8)
            np.testing.assert_allclose(overridden.gravity_torques(arm, q), generated.gravity_torques(arm, q),
                                       rtol=0, atol=1e-6)
    # the arm mounted horizontally carries its weight on A2 in its zero pose; upright it does not
    assert abs(overridden.gravity_torques("left", np.zeros(7))[1]) > 20.0
    assert abs(RobotModel.from_urdf().gravity_torques("left", np.zeros(7))[1]) < 1e-5  # link_7 CoM 3 um off


def test_mount_errors() -> None:
    with pytest.raises(ModelError, match="'middle'"):
        RobotModel.from_urdf(mounts={"middle": (0, 0, 0, 0, 0, 0)})
    with pytest.raises(ModelError, match="6 values"):
        RobotModel.from_urdf(mounts={"left": (0, 0, 0)})


# --- shipped description and hold pose --------------------------------------------------------

def test_shipped_urdf_is_generator_output(gen) -> None:
    assert resources.urdf_path().read_text() == gen.urdf_text()


def test_generator_hold_pose_matches_shipped(gen) -> None:
    for arm, spec in SHIPPED_ARMS.items():
        q = gen.hold_pose(gen.DEFAULT_MOUNTS[arm], gen.DEFAULT_HOLD_TCP_M[arm])
        np.testing.assert_allclose(spec.hold_q, q, atol=1e-6)


def test_hold_pose(model: RobotModel) -> None:
    p = {}
    for arm in model.arm_names:
        q = model.hold_q(arm)
        lo, hi = model.q_limits(arm)
        assert np.all(q > lo + 0.2) and np.all(q < hi - 0.2)  # not near a joint stop
        assert model.conditioning(arm, q) > 0.15
        H = model.base_H_tcp(arm, q)
        p[arm] = H[:3, 3]
        assert H[:3, 2] @ np.array([0.0, 0.0, -1.0]) > 0.999999  # tool z down
        assert p[arm][0] > 0.6  # in front of the platform (front edge at x = 0.6 m)
        assert p[arm][2] > 0.5 + 0.3  # above the deck
        # arm torques in the hold pose with a 2 m part of 10 kg shared by the two tools: well inside the limits
        w = np.array([0.0, 0.0, 5.0 * G, 0.0, 0.0, 0.0])
        assert np.all(np.abs(model.joint_torques(arm, q, w)) < 0.5 * model.tau_limits(arm))
    assert np.linalg.norm(p["left"] - p["right"]) == pytest.approx(1.0, abs=1e-3)
    assert p["left"][1] > 0 > p["right"][1]
    np.testing.assert_allclose(p["left"], [0.75, 0.5, 1.0], atol=1e-5)


def test_limits_from_datasheet(model: RobotModel) -> None:
    lo, hi = model.q_limits("left")
    np.testing.assert_allclose(np.degrees(hi), [170, 120, 170, 120, 170, 120, 175], atol=1e-6)
    np.testing.assert_allclose(lo, -hi)
    np.testing.assert_allclose(model.tau_limits("right"), [176, 176, 110, 110, 110, 40, 40])
    full = pin.buildModelFromUrdf(str(resources.urdf_path()))
    arm_mass = sum(full.inertias[j].mass for j in range(1, 8))
    # link_0 (4.855658 kg, LBR-Stack) is merged into the root body, with the platform (300 kg)
    assert arm_mass + 4.855658 == pytest.approx(23.9, abs=1e-6)
    assert full.inertias[0].mass == pytest.approx(300.0 + 2 * 4.855658)


def test_published_inertials_and_frames() -> None:
    """A few of the LBR-Stack figures (urdf/README.md), read back from the shipped URDF by Pinocchio."""
    full = pin.buildModelFromUrdf(str(resources.urdf_path()))
    body = {n: full.inertias[full.getJointId(f"left_joint_a{n}")] for n in range(1, 8)}
    assert body[2].mass == pytest.approx(4.031991, abs=1e-9)
    assert body[7].mass == pytest.approx(0.259474, abs=1e-9)
    np.testing.assert_allclose(body[6].lever, [0.0, 0.07102, 0.00495], atol=1e-12)
    np.testing.assert_allclose(body[1].lever, [0.0, -0.034819, 0.123299], atol=1e-12)
    I4 = body[4].inertia  # about the CoM, link axes
    assert I4[1, 2] == pytest.approx(-0.005889, abs=1e-12) and I4[0, 0] == pytest.approx(0.031695, abs=1e-12)
    placement = {n: full.jointPlacements[full.getJointId(f"left_joint_a{n}")].translation for n in range(2, 8)}
    np.testing.assert_allclose(placement[2], [0.0, -0.0105, 0.1925], atol=1e-12)
    np.testing.assert_allclose(placement[6], [0.0, -0.0707, 0.1925], atol=1e-12)
    np.testing.assert_allclose(placement[7], [0.0, 0.0707, 0.091], atol=1e-12)


# --- generality and errors --------------------------------------------------------------------

def test_joint_order_is_the_specs(model: RobotModel) -> None:
    """A spec listing the joints tip to base gets q, tau and J columns in that order."""
    rev = ArmSpec(tuple(reversed(SHIPPED_ARMS["left"].joint_names)), "left_tcp")
    m = RobotModel.from_urdf(arms={"l": rev})
    assert m.arm_names == ("l",)
    rng = np.random.default_rng(1)
    q = rng.uniform(-1, 1, 7)
    np.testing.assert_allclose(m.tcp_jacobian("l", q[::-1]), model.tcp_jacobian("left", q)[:, ::-1], atol=1e-12)
    np.testing.assert_allclose(m.gravity_torques("l", q[::-1]), model.gravity_torques("left", q)[::-1], atol=1e-12)
    w = _random_wrenches(rng, 1)[0]
    tau = m.joint_torques("l", q[::-1], w)
    np.testing.assert_allclose(tau, model.joint_torques("left", q, w)[::-1], atol=1e-12)
    np.testing.assert_allclose(m.estimate_tcp_wrench("l", q[::-1], tau), w, rtol=1e-8)
    lo, _ = m.q_limits("l")
    np.testing.assert_allclose(m.tau_limits("l"), [40, 40, 110, 110, 110, 176, 176])
    assert lo.shape == (7,)


def test_errors_name_what(model: RobotModel) -> None:
    with pytest.raises(ModelError, match="'middle'"):
        model.compute("middle", np.zeros(7), np.zeros(7))
    with pytest.raises(ModelError, match="'middle'"):
        model.tcp_rotation("middle", np.zeros(7))
    with pytest.raises(ValueError, match=r"7 values.*\(6,\)"):
        model.compute("left", np.zeros(6), np.zeros(7))
    with pytest.raises(ModelInputError, match=r"tau.*\(8,\)"):
        model.estimate_tcp_wrench("left", np.zeros(7), np.zeros(8))
    with pytest.raises(ModelInputError, match="tcp_wrench"):
        model.joint_torques("left", np.zeros(7), np.zeros(3))
    with pytest.raises(ModelError, match="'left_joint_a9'"):
        RobotModel.from_urdf(arms={"left": ArmSpec(("left_joint_a1", "left_joint_a9"), "left_tcp")})
    with pytest.raises(ModelError, match="'left_gripper'"):
        RobotModel.from_urdf(arms={"left": ArmSpec(SHIPPED_ARMS["left"].joint_names, "left_gripper")})
    with pytest.raises(ModelError, match="does not move"):
        RobotModel.from_urdf(arms={"left": ArmSpec(SHIPPED_ARMS["left"].joint_names, "base_link")})
    with pytest.raises(ModelError, match="outside the limits"):
        RobotModel.from_urdf(arms={"left": ArmSpec(SHIPPED_ARMS["left"].joint_names, "left_tcp", (3.0,) * 7)})
    with pytest.raises(ModelError, match="not found"):
        RobotModel.from_urdf("/nonexistent/robot.urdf")


def test_accepts_lists(model: RobotModel) -> None:
    q = list(model.hold_q("left"))
    est = model.compute("left", q, list(model.gravity_torques("left", q)))
    np.testing.assert_allclose(est.tcp_wrench, 0.0, atol=1e-9)
    assert model.arm("left").compute(q, [0.0] * 7).sigma_min == pytest.approx(est.sigma_min)

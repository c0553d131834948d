"""The attacks of #14 problems 2 and 3, rerun against the daemon's Runtime (lock-step rig, ``_lockstep``):
no motion without an operator, no permanent fault, Reset works once the attacker stops.

Each attack runs while a mission is active and the operator has let go (zero force): any motion then
comes from the attacker. Numbers asserted: platform displacement (true pose), faults, reject counters,
the fused estimate's error against the true pose.
"""

from __future__ import annotations

import math

import pytest

from iiwa_comanip.hw.armlink import ArmLinkSender, encode_sample
from iiwa_comanip.hw.pose_stream import PoseStreamSender, encode_pose
from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.runtime.controller import ControllerState
from iiwa_comanip.runtime.supervisor import FaultCode

from _lockstep import LockstepRig

pytestmark = pytest.mark.slow

KEY = bytes(range(7, 39))


@pytest.fixture(scope="module")
def config():
    return load_config(None)


def _started(rig: LockstepRig) -> tuple[float, float]:
    """Start, push for 1 s, let go and stand still for 1 s: the true position then."""
    assert rig.start()["accepted"], rig.ctl.last_command_result
    rig.push_along_path()
    rig.run(1.0)
    rig.wrench = (0.0, 0.0, 0.0)
    rig.run(1.0)
    assert rig.ctl.fault is None and rig.state is ControllerState.COMANIPULATING, rig.ctl.fault
    return rig.plant.true_pose[0], rig.plant.true_pose[1]


def _moved_m(rig: LockstepRig, xy: tuple[float, float]) -> float:
    return math.hypot(rig.plant.true_pose[0] - xy[0], rig.plant.true_pose[1] - xy[1])


def _still_works(rig: LockstepRig) -> None:
    """The operator pushes again: the genuine stream still moves the platform."""
    xy = rig.plant.true_pose[:2]
    rig.push_along_path()
    rig.run(1.0)
    assert rig.ctl.fault is None, rig.ctl.fault
    assert _moved_m(rig, xy) > 0.05


# ------------------------------------------------------------------ arm link
def test_arm_datagram_stamped_1e9_with_seq_plus_5(config) -> None:
    """Problem 2: one datagram, valid CRC, seq + 5, stamp = 1e9. It used to make ARM_STALE permanent."""
    rig = LockstepRig(config)
    try:
        xy = _started(rig)
        q, tau = rig.arms.sample((0.0, 0.0, 0.0))["left"]
        rig.sender.send_raw(encode_sample(0, rig.seq + 5, 1e9, q, tau))
        rig.extra_datagrams += 1
        rig.run(2.0)
        s = rig.link.stats
        assert rig.ctl.fault is None and rig.state is ControllerState.COMANIPULATING, rig.ctl.fault
        assert (s.bad_stamp, s.stale, s.reordered) == (1, 0, 0)
        assert _moved_m(rig, xy) < 1e-3
        _still_works(rig)
    finally:
        rig.close()


@pytest.mark.parametrize("source", ["127.0.0.2", "127.0.0.1"])
def test_arm_forger_jumping_seq_by_2_30(config, source: str) -> None:
    """Problem 3: a forger streams a 60 N push with seq + 2**30 (3 datagrams per arm per cycle, 3 s),
    from another address and from the genuine one. It used to drive the platform 0.81 m."""
    rig = LockstepRig(config)
    forger = ArmLinkSender("127.0.0.1", rig.link.port, arms=rig.ctl.arms, source_host=source)
    try:
        xy = _started(rig)
        ux, uy = rig.path.segment_direction(rig.ctl.mission.lane.segment)
        push = rig.arms.sample((60.0 * ux, 60.0 * uy, 0.0))
        seq = rig.seq + 2**30
        for _ in range(int(3.0 / rig.dt)):
            for _ in range(3):
                seq += 1
                for arm, (q, tau) in push.items():
                    forger.send(arm, seq, rig.t, q, tau)
                    rig.extra_datagrams += 1
            rig.cycle()
        s = rig.link.stats
        assert rig.ctl.fault is None and rig.state is ControllerState.COMANIPULATING, rig.ctl.fault
        assert _moved_m(rig, xy) < 1e-3
        assert max(abs(v) for v in rig.wheel_speeds()) < 1e-6
        n_forged = 3 * 2 * int(3.0 / rig.dt)
        assert (s.bad_sender if source != "127.0.0.1" else s.seq_jump) == n_forged
        _still_works(rig)
    finally:
        forger.close()
        rig.close()


def test_arm_forger_racing_the_sequence_without_the_key(config) -> None:
    """Beyond #14: with HMAC on, a forger on the genuine address sending the next seq first (the one attack
    a sequence check cannot tell apart) is refused outright."""
    rig = LockstepRig(config, arm_key=KEY)
    forger = ArmLinkSender("127.0.0.1", rig.link.port, arms=rig.ctl.arms)
    try:
        xy = _started(rig)
        push = rig.arms.sample((60.0, 0.0, 0.0))
        for _ in range(int(2.0 / rig.dt)):
            for arm, (q, tau) in push.items():
                forger.send(arm, rig.seq + 1, rig.t, q, tau)
                rig.extra_datagrams += 1
            rig.cycle()
        assert rig.ctl.fault is None and _moved_m(rig, xy) < 1e-3
        assert rig.link.stats.bad_auth == 2 * int(2.0 / rig.dt) and rig.link.stats.malformed == 0
        _still_works(rig)
    finally:
        forger.close()
        rig.close()


# ------------------------------------------------------------------ pose stream
def _pose_error_m(rig: LockstepRig) -> float:
    x, y, _ = rig.ctl.pose
    return math.hypot(x - rig.plant.true_pose[0], y - rig.plant.true_pose[1])


def test_pose_datagram_stamped_1e9_with_seq_plus_5(config) -> None:
    """Problem 2 on the pose stream: it used to make POSE_STALE permanent."""
    rig = LockstepRig(config, pose="fused")
    try:
        xy = _started(rig)
        rig.pose_tx.send_raw(encode_pose(rig.pose_tx.seq - 1 + 5, 1e9, 9.0, 9.0, 0.0, (1e-8, 0.0, 1e-8, 1e-8)))
        rig.wait_pose_datagram()
        rig.run(2.0)
        assert rig.ctl.fault is None and rig.state is ControllerState.COMANIPULATING, rig.ctl.fault
        assert rig.pose_rx.stats.bad_stamp == 1 and rig.pose_rx.stats.reordered == 0
        assert _moved_m(rig, xy) < 1e-3 and _pose_error_m(rig) < 0.01
        _still_works(rig)
    finally:
        rig.close()


def test_pose_forger_from_another_address_moves_nothing(config) -> None:
    """Problem 3: a forged pose stream, 0.19 m to the side, claiming 0.1 mm accuracy, while the operator
    walks the path: the estimate stays on the true pose."""
    rig = LockstepRig(config, pose="fused")
    forger = PoseStreamSender("127.0.0.1", rig.pose_rx.port, source_host="127.0.0.2")
    try:
        _started(rig)

        def forge(r: LockstepRig) -> None:
            forger.seq = r.pose_tx.seq
            x, y, yaw = r.plant.true_pose
            forger.send(r.t, x, y + 0.19, yaw, (1e-8, 0.0, 1e-8, 1e-8))

        rig.before_pose = forge
        rig.push_along_path()
        worst = 0.0
        for _ in range(int(3.0 / rig.dt)):
            rig.cycle()
            worst = max(worst, _pose_error_m(rig))
        assert rig.ctl.fault is None, rig.ctl.fault
        assert worst < 0.01 and rig.pose_rx.stats.bad_sender == 60
    finally:
        forger.close()
        rig.close()


def test_pose_forger_racing_the_genuine_sequence(config) -> None:
    """Problem 3, worst case without HMAC: the forger sends each next seq just before the localization,
    from its address. The Mahalanobis gate refuses every forged pose, the streak is a fault
    (POSE_INCONSISTENT), the estimate never moves toward the forgery, and once the forger stops Reset works."""
    rig = LockstepRig(config, pose="fused")
    forger = PoseStreamSender("127.0.0.1", rig.pose_rx.port)
    try:
        _started(rig)

        def forge(r: LockstepRig) -> None:
            forger.seq = r.pose_tx.seq
            x, y, yaw = r.plant.true_pose
            forger.send(r.t, x, y + 0.19, yaw, (1e-8, 0.0, 1e-8, 1e-8))
            r.wait_pose_datagram()

        rig.before_pose = forge
        worst = 0.0
        for _ in range(int(2.0 / rig.dt)):
            rig.cycle()
            worst = max(worst, _pose_error_m(rig))
        assert rig.state is ControllerState.FAULT and rig.ctl.fault.code is FaultCode.POSE_FAULT
        # no genuine pose gets through (stale after 0.2 s) and the forged ones are refused (a streak)
        assert "POSE_INCONSISTENT" in rig.ctl.condition.message and "POSE_STALE" in rig.ctl.condition.message
        assert worst < 0.01 and rig.pose_source.refused_gate >= 5
        rig.before_pose = None
        rig.run(0.5)
        rig.command("reset")
        assert rig.run_until(lambda: rig.state is ControllerState.IDLE, 3.0), rig.rt._last_result
        assert rig.start()["accepted"], rig.ctl.last_command_result
        _still_works(rig)
        assert _pose_error_m(rig) < 0.01
        inputs = rig.rt.status(rig.t)["inputs"]
        assert inputs["pose_stream"]["reordered"] >= 5 and inputs["pose_source"]["refused_gate"] >= 5
        assert inputs["arm_link"]["accepted"] > 0
    finally:
        forger.close()
        rig.close()


def test_mock_hardware_uses_the_configured_keys_on_both_sides(tmp_path) -> None:
    """``--hw mock`` with both key files: the mock world signs, the receivers require it."""
    import os
    import shutil

    from iiwa_comanip import resources
    from iiwa_comanip.runtime.controller import build_controller
    from iiwa_comanip.runtime.hardware import wait_for_arm_samples
    from iiwa_comanip.sim.mock_hardware import MockWorldParams, open_mock_hardware

    cfg_dir = tmp_path / "config"
    shutil.copytree(resources.config_dir(), cfg_dir, ignore=shutil.ignore_patterns("runs"))
    for name in ("arm.key", "pose.key"):
        (cfg_dir / name).write_text(os.urandom(32).hex())
        os.chmod(cfg_dir / name, 0o600)
    robot = cfg_dir / "robot.toml"
    text = robot.read_text()
    text = text.replace('# hmac_key_file = "/etc/iiwa-comanip/arm_link.key"', 'hmac_key_file = "arm.key"')
    text = text.replace('# stream_hmac_key_file = "/etc/iiwa-comanip/pose_stream.key"',
                        'stream_hmac_key_file = "pose.key"')
    text = text.replace('source = "odometry"', 'source = "fused"')
    robot.write_text(text)
    cfg = load_config(robot, env={})
    ctl = build_controller(cfg)
    hw = open_mock_hardware(cfg, model=ctl.model, tools=ctl.tools, geometry=ctl.params.geometry,
                            world=MockWorldParams(start_pose=tuple(ctl.paths["paper_route"].poses[0])))
    try:
        assert hw.arm_link.authenticated and hw.pose_receiver.authenticated
        hw.world.start()
        assert wait_for_arm_samples(hw.arm_link, ctl.arms, 5.0)
        import time
        for _ in range(200):
            hw.world.tick(0.005)
            hw.pose_receiver.poll(time.monotonic())
            if hw.pose_receiver.latest() is not None:
                break
            time.sleep(0.005)
        assert hw.pose_receiver.latest() is not None
        assert hw.inputs["arm_link"].bad_auth == 0 and hw.inputs["pose_stream"].bad_auth == 0
        assert set(hw.inputs) == {"arm_link", "pose_stream"}
    finally:
        hw.close()

"""``iiwa-comanip sim-arms``: decodable arm samples on UDP, the push recoverable from the torques, SIGTERM -> 0."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys

import numpy as np
import pytest

from iiwa_comanip import cli
from iiwa_comanip.hw.armlink import PACKET_SIZE, decode_sample
from iiwa_comanip.timescale import scaled

ARMS = ("left", "right")


@pytest.fixture
def receiver():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.0)
    yield sock
    sock.close()


def _drain(sock: socket.socket) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(sock.recv(4096))
        except BlockingIOError:
            return out


@pytest.fixture(scope="module")
def model_and_tools():
    from iiwa_comanip.runtime.config import load_config
    from iiwa_comanip.runtime.controller import build_controller
    config = load_config(None)
    return build_controller(config).model, config.tools      # the daemon's model, built its own way


def _push_wrench_at_centre(model, samples_by_arm, zero_by_arm):
    """The push recovered from the torques: (fx, fy, tz) about the point between the TCPs, base frame."""
    f = np.zeros(3)
    m = np.zeros(3)
    p = {a: model.base_H_tcp(a, samples_by_arm[a][0])[:3, 3] for a in ARMS}
    centre = 0.5 * (p["left"] + p["right"])
    for arm in ARMS:
        q, tau = samples_by_arm[arm]
        w = model.estimate_tcp_wrench(arm, q, tau) - model.estimate_tcp_wrench(arm, q, zero_by_arm[arm])
        R = model.base_H_tcp(arm, q)[:3, :3]
        f_i, t_i = R @ w[:3], R @ w[3:]
        f += f_i
        m += t_i + np.cross(p[arm] - centre, f_i)
    return np.array((f[0], f[1], m[2]))


def test_streams_decodable_samples_carrying_the_push(receiver, model_and_tools, run_cli):
    model, _tools = model_and_tools
    port = receiver.getsockname()[1]
    run = run_cli("sim-arms", "--port", str(port), "--rate", "200", "--seconds", "0.2", "--push", "20,-10,5")
    assert run.rc == 0, run
    out = run.out
    assert f"sim-arms: streaming left,right to 127.0.0.1:{port} at 200 Hz, push (20, -10, 5)" in out
    datagrams = _drain(receiver)
    assert datagrams, "no datagram received"
    assert all(len(d) == PACKET_SIZE for d in datagrams)
    samples = [decode_sample(d, ARMS) for d in datagrams]          # raises on any malformed datagram
    by_arm = {a: [s for s in samples if s.arm == a] for a in ARMS}
    n = int(out.split("stopped after ")[1].split()[0])
    assert n >= 2
    for arm in ARMS:
        seqs = [s.seq for s in by_arm[arm]]
        assert seqs == list(range(1, n + 1)), (arm, seqs[:5], n)    # one per arm per cycle, in order, none lost
        np.testing.assert_array_equal(by_arm[arm][0].q, model.hold_q(arm))
        assert all(np.array_equal(s.tau, by_arm[arm][0].tau) for s in by_arm[arm])   # constant push, no noise
    # left and right sample of one cycle share the stamp
    assert [s.stamp_s for s in by_arm["left"]] == [s.stamp_s for s in by_arm["right"]]
    # the torques carry the push: remove the no-push torques (tools + part weight), estimate, sum the arms
    from iiwa_comanip.sim.arms import PartParams, SimulatedArms
    zero = {a: tau for a, (_q, tau) in SimulatedArms(model, model_and_tools[1], PartParams()).sample((0, 0, 0)).items()}
    pushed = {a: (by_arm[a][0].q, by_arm[a][0].tau) for a in ARMS}
    np.testing.assert_allclose(_push_wrench_at_centre(model, pushed, zero), (20.0, -10.0, 5.0), atol=1e-6)


def test_tools_of_the_config_are_in_the_torques(receiver, model_and_tools, run_cli):
    """Without push the torques equal gravity + tool + part weight: not the bare gravity torques."""
    model, tools = model_and_tools
    port = receiver.getsockname()[1]
    run = run_cli("sim-arms", "--port", str(port), "--rate", "100", "--seconds", "0.05")
    assert run.rc == 0, run
    samples = [decode_sample(d, ARMS) for d in _drain(receiver)]
    for arm in ARMS:
        s = next(x for x in samples if x.arm == arm)
        w = model.estimate_tcp_wrench(arm, s.q, s.tau)               # TCP frame, what the environment applies
        R = model.base_H_tcp(arm, s.q)[:3, :3]
        f_base = R @ w[:3]
        # tool weight plus half of the 4 kg part, straight down
        expected_z = -9.81 * (tools[arm].mass_kg + 2.0)
        np.testing.assert_allclose(f_base, (0.0, 0.0, expected_z), atol=1e-6)


def test_bad_push_is_one_line_error(capsys):
    assert cli.main(["sim-arms", "--push", "20,0", "--seconds", "0.1"]) == 1
    err = capsys.readouterr().err
    assert "--push" in err and "'20,0'" in err and "FX,FY,TZ" in err


def test_sigterm_ends_it_with_exit_0(receiver):
    port = receiver.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "iiwa_comanip", "sim-arms", "--port", str(port), "--rate", "50"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline()
        assert first.startswith("sim-arms: streaming left,right"), (first, proc.stderr.read() if proc.poll() else "")
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=scaled(20))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert out.startswith("sim-arms: stopped after ")
    assert _drain(receiver)


def test_signs_with_the_configured_key(receiver, tmp_path):
    """With ``arm_link.hmac_key_file`` in the config, every datagram is version 2 with a valid tag."""
    import os
    import shutil

    from iiwa_comanip import resources
    from iiwa_comanip.hw.armlink import AUTH_PACKET_SIZE

    cfg = tmp_path / "config"
    shutil.copytree(resources.config_dir(), cfg, ignore=shutil.ignore_patterns("runs"))
    key = bytes(range(32))
    (cfg / "arm.key").write_text(key.hex() + "\n")
    os.chmod(cfg / "arm.key", 0o600)
    robot = cfg / "robot.toml"
    robot.write_text(robot.read_text().replace('# hmac_key_file = "/etc/iiwa-comanip/arm_link.key"',
                                               'hmac_key_file = "arm.key"'))
    port = receiver.getsockname()[1]
    assert cli.main(["sim-arms", "--config", str(robot), "--port", str(port), "--rate", "100",
                     "--seconds", "0.05"]) == 0
    datagrams = _drain(receiver)
    assert datagrams and all(len(d) == AUTH_PACKET_SIZE and d[4] == 2 for d in datagrams)
    assert {decode_sample(d, ARMS, key=key).arm for d in datagrams} == set(ARMS)
    from iiwa_comanip.errors import ArmPacketError
    with pytest.raises(ArmPacketError, match="bad_auth"):
        decode_sample(datagrams[0], ARMS, key=bytes(32))

"""#14 problem 5: the reject counters of every input reach the daemon's status and summary. The UDP arm
link, the pose stream and the pose source are covered by the daemon tests (test_daemon_ops,
test_daemon_reset); here the KUKA FRI link: both arms' sessions registered as ``fri_left`` and
``fri_right`` (``runtime.hardware.register_inputs``), live counters (a datagram from an address that is not
the robot's shows as ``bad_sender`` at the next poll), in ``Runtime.input_stats`` and ``/metrics``.
"""

from __future__ import annotations

import json
import socket
import time
from types import SimpleNamespace

from prometheus_client.parser import text_string_to_metric_families

from iiwa_comanip.hw.fri_link import FriArmConfig, FriLink
from iiwa_comanip.runtime.daemon import Runtime
from iiwa_comanip.runtime.hardware import register_inputs
from iiwa_comanip.timescale import scaled
from iiwa_comanip.ui.metrics import render_metrics


def test_fri_sessions_are_inputs_with_live_reject_counters() -> None:
    arms = [FriArmConfig(a, "127.0.0.1", 0, "127.0.0.2") for a in ("left", "right")]   # the robot: .2
    with FriLink(arms, max_age_s=0.2, start_timeout_s=scaled(120.0)) as link:
        hw = SimpleNamespace(arm_link=link, pose_receiver=None, inputs={})
        register_inputs(hw)                                             # type: ignore[arg-type]
        assert set(hw.inputs) == {"fri_left", "fri_right"}
        rt = SimpleNamespace(hw=hw, pose_source=None)
        before = Runtime.input_stats(rt)                                # type: ignore[arg-type]
        assert before["fri_left"]["bad_sender"] == before["fri_right"]["bad_sender"] == 0, before
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:     # from 127.0.0.1: not the robot
            for _ in range(5):
                s.sendto(b"\x00" * 64, ("127.0.0.1", link.ports["left"]))
        deadline = time.monotonic() + scaled(10.0)
        seen = before
        while time.monotonic() < deadline:
            link.poll(time.monotonic())
            seen = Runtime.input_stats(rt)                              # type: ignore[arg-type]
            if seen["fri_left"]["bad_sender"] >= 5:
                break
            time.sleep(0.02)
        assert seen["fri_left"]["bad_sender"] == 5 and seen["fri_left"]["accepted"] == 0, seen
        assert seen["fri_right"]["bad_sender"] == 0, seen
        assert all(isinstance(v, int) for c in seen.values() for v in c.values())
        # and /metrics carries them, per input and counter
        text = render_metrics(json.dumps({"inputs": seen}), time.monotonic()).decode()
        samples = {(s.name, tuple(sorted(s.labels.items()))): s.value
                   for fam in text_string_to_metric_families(text) for s in fam.samples}
        hits = {k: v for k, v in samples.items() if ("input", "fri_left") in k[1] and ("counter", "bad_sender") in k[1]}
        assert list(hits.values()) == [5.0], hits

"""Must-hold (issue 9): 2 cm / 1 deg localization noise, 100 ms latency, 5 % wheel slip, paper route.

The fused pose stays within 3 cm of the truth over the route while odometry alone drifts beyond
that, and the platform's TRUE deviation (the lane sees the fused pose) stays within d + 0.01 m.
Closed loop: nominal operator -> simulated arms -> model -> force layer -> filter -> lane ->
limiter -> Mecanum IK -> plant with drive ramps (tests/unit/_pose_sim.py). External poses at 20 Hz.
"""

from __future__ import annotations

import math

import pytest

from _pose_sim import drive
from iiwa_comanip.pathfile import load_path
from iiwa_comanip.resources import config_dir


@pytest.fixture(scope="module")
def paper_route():
    pf = load_path(config_dir() / "paths" / "paper_route.toml")
    return getattr(pf, "path", pf)


@pytest.mark.parametrize("d, seed", [(0.25, 0), (0.5, 1)])
def test_fused_pose_and_lane_on_the_paper_route(paper_route, d: float, seed: int) -> None:
    r = drive(paper_route, d, seed=seed)
    assert r.arrived
    assert r.fused_err_max_m < 0.03, r
    assert r.fused_err_rms_m < 0.012
    assert r.fused_yaw_err_max_rad < math.radians(1.0)
    assert r.odom_err_max_m > 0.03 and r.odom_err_final_m > 0.3     # 5 % of ~13 m, never corrected
    assert r.true_dev_max_m <= d + 0.01
    assert r.faults == []                                            # never stale, no refused pose
    assert r.fused.scales[0] == pytest.approx(0.95, abs=0.01)        # the slip is learnt
    assert r.fused.scales[1] == pytest.approx(0.95, abs=0.01)

"""The controller's cycle and state machine with the real model and layers, a simulated part and platform."""

from __future__ import annotations

import math

import numpy as np
import pytest

from iiwa_comanip.errors import StartRefused
from iiwa_comanip.layers.feedback import FeedbackEvent
from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.runtime.controller import ControllerState, CycleInputs, build_controller
from iiwa_comanip.runtime.supervisor import FaultCode
from iiwa_comanip.sim.arms import PartParams, SimulatedArms
from iiwa_comanip.sim.plant import PlatformParams, PlatformPlant


class Sample:
    def __init__(self, q, tau):
        self.q, self.tau = q, tau


@pytest.fixture(scope="module")
def config():
    return load_config(None)


@pytest.fixture()
def rig(config):
    ctl = build_controller(config)
    path = config.paths.paths["paper_route"]
    plant = PlatformPlant(PlatformParams.from_geometry(ctl.params.geometry), path.poses[0])
    arms = SimulatedArms(ctl.model, config.tools, PartParams(), torque_noise_nm=0.2,
                         rng=np.random.default_rng(3))
    return ctl, plant, arms


def run(ctl, plant, arms, seconds, wrench=(0.0, 0.0, 0.0), t0=0.0, age=0.004, **kw):
    dt = ctl.params.dt_s
    outs = []
    for k in range(int(round(seconds / dt))):
        t = t0 + k * dt
        samples = {a: Sample(q, tau) for a, (q, tau) in arms.sample(wrench).items()}
        out = ctl.step(CycleInputs(t_s=t, arm_samples=samples, arm_ages_s={a: age for a in samples},
                                   pose=plant.true_pose, **kw))
        plant.command(out.wheel_rad_s)
        plant.step(dt)
        outs.append(out)
    return outs


def test_released_part_keeps_the_platform_still(rig) -> None:
    ctl, plant, arms = rig
    start = plant.true_pose
    outs = run(ctl, plant, arms, 1.0)
    assert ctl.state is ControllerState.IDLE and ctl.fault is None
    assert max(abs(w) for o in outs for w in o.wheel_rad_s) == 0.0
    assert plant.true_pose == pytest.approx(start, abs=1e-12)


def test_push_along_the_path_moves_forward_inside_the_lane(rig) -> None:
    ctl, plant, arms = rig
    run(ctl, plant, arms, 0.1)
    ctl.start("paper_route", "forward", "transit", 0.25)
    assert ctl.state is ControllerState.COMANIPULATING
    path = ctl.mission.path
    ux, uy = path.segment_direction(0)
    outs = run(ctl, plant, arms, 3.0, wrench=(60.0 * ux, 60.0 * uy, 0.0), t0=0.1)
    assert outs[0].events == [FeedbackEvent.START]
    x, y, _ = plant.true_pose
    x0, y0, _ = path.poses[0]
    advance = (x - x0) * ux + (y - y0) * uy
    assert advance > 1.0, advance                    # 60 N of push for 3 s moves the part metres
    assert max(o.deviation_m for o in outs) <= 0.25
    assert outs[-1].progress > outs[10].progress > 0.0
    assert any(o.leds.front for o in outs) and not any(o.leds.rear for o in outs)
    # the operator lets go: the platform stops, no fault
    outs = run(ctl, plant, arms, 3.0, t0=3.1)
    assert ctl.state is ControllerState.COMANIPULATING and ctl.fault is None
    assert outs[-1].twist_cmd == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


def test_start_refused_outside_the_lane_with_reason(rig) -> None:
    ctl, plant, arms = rig
    x, y, yaw = plant.true_pose
    plant.__init__(PlatformParams.from_geometry(ctl.params.geometry), (x, y + 1.0, yaw))
    run(ctl, plant, arms, 0.05)
    with pytest.raises(StartRefused, match="outside the lane"):
        ctl.start("paper_route", "forward", "transit", 0.25)
    assert ctl.state is ControllerState.IDLE
    assert ctl.last_command_result["accepted"] is False


def _with_pose_margin(config, margin_m: float):
    import dataclasses

    return dataclasses.replace(config, paths=dataclasses.replace(config.paths, pose_margin_m=margin_m))


def test_pose_margin_narrows_the_enforced_lane_and_is_checked_at_start(config) -> None:
    """``paths.pose_margin_m``: the lane on the estimated pose is d - margin; d stays what the
    operator chose (status, OUTSIDE_LANE); a start that leaves too narrow a lane is refused."""
    ctl = build_controller(_with_pose_margin(config, 0.1))
    path = config.paths.paths["paper_route"]
    x0, y0, yaw0 = path.poses[0]
    ux, uy = path.segment_direction(0)
    plant = PlatformPlant(PlatformParams.from_geometry(ctl.params.geometry), path.poses[0])
    arms = SimulatedArms(ctl.model, config.tools, PartParams(), torque_noise_nm=0.2, rng=np.random.default_rng(3))
    run(ctl, plant, arms, 0.05)
    with pytest.raises(StartRefused, match="minus the pose margin 0.100 m leaves 0.020 m"):
        ctl.start("paper_route", "forward", "transit", 0.12)
    ctl.start("paper_route", "forward", "transit", 0.25)
    assert ctl.mission.lane.half_width_m == pytest.approx(0.15)
    assert ctl.status()["lane_half_width_m"] == 0.25
    # push hard sideways (and a little along the path): the platform stops at the narrowed wall
    push = (20.0 * ux - 80.0 * uy, 20.0 * uy + 80.0 * ux, 0.0)
    outs = run(ctl, plant, arms, 4.0, wrench=push, t0=0.05)
    worst = max(o.deviation_m for o in outs)
    assert 0.14 < worst <= 0.15 + 0.005, worst
    assert ctl.fault is None
    # 0.2 m off the path: inside d = 0.25, outside d - margin
    ctl.cancel("test")
    run(ctl, plant, arms, 2.0, t0=4.05)
    off = (x0 - 0.2 * uy, y0 + 0.2 * ux, yaw0)
    plant.__init__(PlatformParams.from_geometry(ctl.params.geometry), off)
    run(ctl, plant, arms, 0.05, t0=6.05)
    with pytest.raises(StartRefused, match="0.20 m from path .* half-width 0.25 m less the pose margin 0.10 m"):
        ctl.start("paper_route", "forward", "transit", 0.25)


@pytest.mark.parametrize("kw", [dict(path_name="nowhere"), dict(route="sideways"), dict(profile="fast"),
                                dict(lane_half_width_m=0.0), dict(lane_half_width_m=math.nan)])
def test_start_refused_for_bad_arguments(rig, kw) -> None:
    ctl, plant, arms = rig
    run(ctl, plant, arms, 0.05)
    args = dict(path_name="paper_route", route="forward", profile="transit", lane_half_width_m=0.25) | kw
    with pytest.raises(StartRefused):
        ctl.start(**args)
    assert ctl.state is ControllerState.IDLE


def test_cancel_stops_smoothly(rig) -> None:
    ctl, plant, arms = rig
    run(ctl, plant, arms, 0.05)
    ctl.start("paper_route", "forward", "transit", 0.5)
    ux, uy = ctl.mission.path.segment_direction(0)
    run(ctl, plant, arms, 2.0, wrench=(60.0 * ux, 60.0 * uy, 0.0))
    ctl.cancel()
    assert ctl.state is ControllerState.CANCELLED
    outs = run(ctl, plant, arms, 3.0, wrench=(60.0 * ux, 60.0 * uy, 0.0))
    speeds = [math.hypot(*o.twist_cmd[:2]) for o in outs]
    assert speeds[0] > 0.1 and speeds[-1] == pytest.approx(0.0, abs=1e-9)
    assert all(b <= a + 1e-9 for a, b in zip(speeds, speeds[1:]))     # monotonic deceleration
    assert not any(o.quick_stop for o in outs)


def test_stale_arm_latches_a_fault_until_reset(rig) -> None:
    ctl, plant, arms = rig
    run(ctl, plant, arms, 0.05)
    ctl.start("paper_route", "forward", "transit", 0.5)
    ux, uy = ctl.mission.path.segment_direction(0)
    run(ctl, plant, arms, 1.5, wrench=(60.0 * ux, 60.0 * uy, 0.0))
    outs = run(ctl, plant, arms, 1.0, wrench=(60.0 * ux, 60.0 * uy, 0.0), age=0.2)
    assert ctl.state is ControllerState.FAULT and ctl.fault.code is FaultCode.ARM_STALE
    assert outs[0].quick_stop and FeedbackEvent.FAULT in outs[0].events
    assert outs[-1].wheel_rad_s == pytest.approx((0.0,) * 4, abs=1e-9)
    with pytest.raises(StartRefused, match="fault"):
        ctl.start("paper_route", "forward", "transit", 0.5)
    ctl.reset()                                      # condition still present: refused
    assert ctl.state is ControllerState.FAULT and ctl.last_command_result["accepted"] is False
    run(ctl, plant, arms, 0.05)
    ctl.reset()
    assert ctl.state is ControllerState.IDLE and ctl.fault is None


def test_arrival_on_the_short_path(rig, config) -> None:
    ctl, plant, arms = rig
    path = config.paths.paths["straight_demo"]
    plant.__init__(PlatformParams.from_geometry(ctl.params.geometry), path.poses[0])
    run(ctl, plant, arms, 0.05)
    ctl.start("straight_demo", "forward", "transit", 0.5)
    events = []
    t = 0.0
    for _ in range(600):                             # up to 60 s, pushing toward the next path pose (eq. 28)
        out = ctl.last_output
        a = out.arrow.angle_rad if out is not None and out.arrow is not None else 0.0
        outs = run(ctl, plant, arms, 0.1, wrench=(80.0 * math.cos(a), 80.0 * math.sin(a), 0.0), t0=t)
        t += 0.1
        events += [e for o in outs for e in o.events]
        if ctl.state is not ControllerState.COMANIPULATING:
            break
    assert ctl.state is ControllerState.ARRIVED, (ctl.state, ctl.fault)
    assert FeedbackEvent.DESTINATION_REACHED in events


def test_arrival_is_a_stop_at_the_destination(rig, config) -> None:
    """Pushed hard toward the arrow to the end: the platform brakes to a stop at the last pose, ARRIVED
    comes only then (slower than [paths] arrival_speed_m_s, within the radius), the drives are commanded
    zero from that cycle, and the progress shows 100 % from then on (never before)."""
    ctl, plant, arms = rig
    path = config.paths.paths["straight_demo"]
    plant.__init__(PlatformParams.from_geometry(ctl.params.geometry), path.poses[0])
    run(ctl, plant, arms, 0.05)
    ctl.start("straight_demo", "forward", "transit", 0.25)
    outs: list = []
    t = 0.0
    for _ in range(600):
        out = ctl.last_output
        a = out.arrow.angle_rad if out is not None and out.arrow is not None else 0.0
        outs += run(ctl, plant, arms, 0.1, wrench=(80.0 * math.cos(a), 80.0 * math.sin(a), 0.0), t0=t)
        t += 0.1
        if ctl.state is not ControllerState.COMANIPULATING:
            break
    assert ctl.state is ControllerState.ARRIVED, (ctl.state, ctl.fault)
    k = next(i for i, o in enumerate(outs) if o.state is ControllerState.ARRIVED)
    assert math.hypot(*outs[k - 1].twist_cmd[:2]) <= config.paths.arrival_speed_m_s
    assert all(o.wheel_rad_s == (0.0, 0.0, 0.0, 0.0) for o in outs[k:])      # commanded zero: no coasting
    assert all(o.progress < 1.0 for o in outs[:k]) and all(o.progress == 1.0 for o in outs[k:])
    fx, fy, _ = path.poses[-1]
    assert math.hypot(plant.true_pose[0] - fx, plant.true_pose[1] - fy) <= config.paths.arrival_radius_m
    assert ctl.final_distance_m() == pytest.approx(math.hypot(plant.true_pose[0] - fx, plant.true_pose[1] - fy))
    assert ctl.status()["progress_pct"] == 100.0
    # the arrow points at a pose at least lookahead_m ahead (or the last one), never behind
    for o in outs[:k]:
        assert o.next_index >= 1 and o.arrow is not None


def test_vacuum_inputs_gate_start(config) -> None:
    import dataclasses

    ctl = build_controller(config)
    ctl.params = dataclasses.replace(ctl.params, require_vacuum=True)
    path = config.paths.paths["paper_route"]
    plant = PlatformPlant(PlatformParams.from_geometry(ctl.params.geometry), path.poses[0])
    arms = SimulatedArms(ctl.model, config.tools, PartParams())
    run(ctl, plant, arms, 0.05, vacuum_ok=False)
    with pytest.raises(StartRefused, match="vacuum"):
        ctl.start("paper_route", "forward", "transit", 0.25)
    run(ctl, plant, arms, 0.05, vacuum_ok=True)
    ctl.start("paper_route", "forward", "transit", 0.25)
    assert ctl.state is ControllerState.COMANIPULATING


def test_teaching_moves_without_a_lane_and_finishes_idle(rig) -> None:
    ctl, plant, arms = rig
    run(ctl, plant, arms, 0.05)
    ctl.start_teaching("positioning")
    assert ctl.state is ControllerState.TEACHING and ctl.profile_name == "positioning"
    outs = run(ctl, plant, arms, 3.0, wrench=(0.0, 60.0, 0.0))        # sideways: would leave any lane
    x0, y0, _ = ctl.paths["paper_route"].poses[0]
    assert plant.true_pose[1] - y0 > 0.3                               # moved left, no lane to stop it
    assert max(math.hypot(*o.twist_cmd[:2]) for o in outs) <= ctl.profiles["positioning"].max_speed_m_s + 1e-9
    with pytest.raises(StartRefused, match="already teaching"):
        ctl.start("paper_route", "forward", "transit", 0.25)
    ctl.finish_teaching()
    assert ctl.state is ControllerState.IDLE
    outs = run(ctl, plant, arms, 3.0, wrench=(0.0, 60.0, 0.0))
    assert outs[-1].twist_cmd == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


def test_midpoint_torque_option_turns_a_twist_of_the_part_into_rotation(config) -> None:
    """A rigid part twisted by the operator loads the two arms mostly with opposite forces: eq. 6
    alone sees little of it; the profile option torque_about_midpoint adds their moment."""
    import dataclasses

    def mean_wz(midpoint: bool) -> float:
        ctl = build_controller(config)
        prof = dataclasses.replace(ctl.profiles["positioning"], torque_about_midpoint=midpoint)
        ctl.profiles["positioning"] = prof
        path = config.paths.paths["paper_route"]
        plant = PlatformPlant(PlatformParams.from_geometry(ctl.params.geometry), path.poses[0])
        arms = SimulatedArms(ctl.model, config.tools, PartParams())
        ctl.start_teaching("positioning")
        outs = run(ctl, plant, arms, 1.0, wrench=(0.0, 0.0, 30.0))      # 30 Nm about z on the part
        return sum(o.V[2] for o in outs[-50:]) / 50

    without, with_midpoint = mean_wz(False), mean_wz(True)
    assert with_midpoint > 0.0
    assert with_midpoint > 2.0 * max(without, 0.0)

"""The "turn the part" cue through the controller (issue #12 item 7, heading band): on a path with a sharp
bend, the band on and a push that does not twist the part, the platform waits at the bend and the
controller's outputs say which way to turn the part, with one TURN_THE_PART event; without the band, or
turning the other way, nothing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from iiwa_comanip.layers.feedback import FeedbackEvent
from iiwa_comanip.layers.path import Path
from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.runtime.controller import ControllerState, CycleInputs, build_controller
from iiwa_comanip.sim.arms import PartParams, SimulatedArms
from iiwa_comanip.sim.plant import PlatformParams, PlatformPlant


class Sample:
    def __init__(self, q, tau):
        self.q, self.tau = q, tau


@pytest.fixture(scope="module")
def config():
    return load_config(None)


def bend(sign: int) -> Path:
    """4 m straight ahead, then a 90 deg bend to the left (sign +1) or right (-1)."""
    return Path.from_poses([(0.0, 0.0, 0.0), (4.0, 0.0, sign * math.pi / 2), (4.0, sign * 4.0, sign * math.pi / 2)])


def run_push(config, path: Path, band_deg: float | None, seconds: float = 14.0, push_n: float = 60.0,
             operator=None, until=None, seed: int = 5):
    """From the path's start: ``operator(t, ctl, plant) -> wrench`` (fx, fy, tz) at the grip, base frame,
    each cycle (default: a straight push of ``push_n`` along the platform's x from 0.1 s, no twist), until
    ``seconds`` or ``until(plant)``. Returns the controller and its outputs."""
    ctl = build_controller(config)
    path.prepare()
    ctl.paths["bend"] = path
    plant = PlatformPlant(PlatformParams.from_geometry(ctl.params.geometry), path.poses[0])
    arms = SimulatedArms(ctl.model, config.tools, PartParams(), torque_noise_nm=0.2,
                         rng=np.random.default_rng(seed))
    dt = ctl.params.dt_s
    outs = []
    for k in range(int(round(seconds / dt))):
        t = k * dt
        if operator is not None:
            wrench = operator(t, ctl, plant)
        else:
            wrench = (push_n, 0.0, 0.0) if t >= 0.1 else (0.0, 0.0, 0.0)
        samples = {a: Sample(q, tau) for a, (q, tau) in arms.sample(wrench).items()}
        out = ctl.step(CycleInputs(t_s=t, arm_samples=samples, arm_ages_s={a: 0.004 for a in samples},
                                   pose=plant.true_pose))
        if k == int(round(0.05 / dt)):
            ctl.start("bend", "forward", "transit", 0.4, heading_band_deg=band_deg)
        plant.command(out.wheel_rad_s)
        plant.step(dt)
        outs.append(out)
        if until is not None and until(plant):
            break
    return ctl, outs


@pytest.mark.parametrize("sign, word", [(1, "left"), (-1, "right")])
def test_the_band_holds_at_a_bend_and_the_cue_says_which_way(config, sign: int, word: str) -> None:
    ctl, outs = run_push(config, bend(sign), 15.0)
    assert ctl.state is ControllerState.COMANIPULATING and ctl.fault is None
    cued = [k for k, o in enumerate(outs) if o.turn_cue is not None]
    assert cued, "the band held the platform at the bend, but no turn cue"
    assert {outs[k].turn_cue for k in cued} == {word}
    events = [(k, e) for k, o in enumerate(outs) for e in o.events if e is FeedbackEvent.TURN_THE_PART]
    assert [k for k, _ in events] == [cued[0]]                 # once, in the cycle the cue came on
    first = outs[cued[0]]
    # at the bend, waiting: the band cut the speed (the yaw never turned: no twist)
    assert first.heading_ref_rad is not None
    assert math.hypot(outs[-1].twist_cmd[0], outs[-1].twist_cmd[1]) < 0.05
    assert outs[-1].turn_cue == word                           # still waiting, still asking
    assert ctl.status()["turn_cue"] == word
    # a cue never flickers at the cycle rate: once on it stays on while the platform waits
    assert all(o.turn_cue == word for o in outs[cued[0]:])


def test_no_band_no_cue_and_cancel_clears_it(config) -> None:
    ctl, outs = run_push(config, bend(1), 0.0, seconds=10.0)
    assert all(o.turn_cue is None for o in outs)
    assert not any(FeedbackEvent.TURN_THE_PART in o.events for o in outs)
    assert ctl.status()["turn_cue"] is None
    ctl, outs = run_push(config, bend(1), 15.0)
    assert outs[-1].turn_cue == "left"
    ctl.cancel()
    out = ctl.step(CycleInputs(t_s=14.0, arm_samples={}, arm_ages_s={}, pose=ctl.pose))
    assert out.turn_cue is None and ctl.status()["turn_cue"] is None


def test_every_event_has_a_browser_kind_and_a_sound() -> None:
    from iiwa_comanip.hw.audio import TONES
    from iiwa_comanip.runtime.daemon import CUE_KIND

    assert set(CUE_KIND) == set(FeedbackEvent) and CUE_KIND[FeedbackEvent.TURN_THE_PART] == "turn"
    assert FeedbackEvent.TURN_THE_PART.value in TONES


@pytest.mark.parametrize("sign", [1, -1])
def test_turning_the_part_as_cued_clears_the_cue_and_the_platform_goes_on(twisting_config, sign: int) -> None:
    """The operator pushes straight on, waits for the cue, then twists the part the way it says (a torque
    about the vertical of the cue's sign) until the platform faces the next segment, and pushes on: the cue
    goes off, the platform rounds the bend and comes 2 m along the next segment, in the band all the way."""
    band_deg = 15.0
    word = "left" if sign > 0 else "right"
    seen: list[int] = []              # the cycles the operator saw the cue on (the last output)
    errors_deg: list[float] = []      # the true yaw against the band's reference, each cycle
    twisting = [False]

    def operator(t: float, ctl, plant) -> tuple[float, float, float]:
        out = ctl.last_output
        if out is not None and out.heading_ref_rad is not None:
            errors_deg.append(abs(wrap_deg(math.degrees(plant.true_pose[2] - out.heading_ref_rad))))
        if out is not None and out.turn_cue is not None and not seen:
            assert out.turn_cue == word
            seen.append(round(t / ctl.params.dt_s))
            twisting[0] = True
        if twisting[0] and abs(wrap_deg(math.degrees(plant.true_pose[2]) - sign * 90.0)) < 5.0:
            twisting[0] = False                           # facing the next segment: push on, no twist
        # the push along the platform's own x (the operator walks behind the part), a twist while cued
        return (60.0, 0.0, sign * 12.0 if twisting[0] else 0.0) if t >= 0.1 else (0.0, 0.0, 0.0)

    ctl, outs = run_push(twisting_config, bend(sign), band_deg, seconds=30.0, operator=operator, seed=7,
                         until=lambda plant: sign * plant.true_pose[1] > 2.0)
    assert ctl.fault is None
    assert seen, "the platform never waited for a turn at the bend"
    off = [k for k in range(seen[0], len(outs)) if outs[k].turn_cue is None]
    assert off, "the cue stayed on after the part was turned"
    assert {o.turn_cue for o in outs} == {None, word}
    x, y, _ = ctl.pose
    assert sign * y > 1.99 and abs(x - 4.0) <= 0.4 + 0.01   # 2 m along the second segment (the last input), in its lane
    assert max(errors_deg) <= band_deg + 0.5


def wrap_deg(a: float) -> float:
    return math.degrees(math.remainder(math.radians(a), math.tau))

"""The lane holds for the TRUE platform in closed loop (issue 5, first must-hold).

The real controller (``build_controller(load_config(None))``: model, force layer, filter, lane with its
look-ahead margin, motion limiter, post-limiter lane guard, Mecanum IK) drives a simulated platform
whose wheels follow CiA 402 profile-velocity ramps (20 rad/s² at the wheel, as the mock drives) and a
small velocity-loop lag; a simulated operator (nominal subjects, or adversarial wrenches up to the
safety maxima) pushes the part through the simulated arms. The deviation is measured on the true
pose, every cycle, including the stop after arrival or a fault. Must hold: ``max deviation <= d +
0.01 m`` for both lane widths, both routes and every shipped path; nominal runs arrive.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.runtime.controller import ControllerState, CycleInputs, build_controller
from iiwa_comanip.sim.arms import PartParams, SimulatedArms
from iiwa_comanip.sim.operator import AdversarialOperator, NominalOperator, draw_subjects
from iiwa_comanip.sim.plant import DriveRamp, PlatformParams, PlatformPlant

TOLERANCE_M = 0.01
WIDTHS = (0.25, 0.5)
ROUTES = ("forward", "reverse")


class Sample:
    __slots__ = ("q", "tau")

    def __init__(self, q: np.ndarray, tau: np.ndarray) -> None:
        self.q, self.tau = q, tau


@dataclass
class Run:
    state: str
    fault: str | None
    time_s: float                 #: Start -> ARRIVED (or the end of the run)
    max_deviation_m: float        #: true pose, every cycle, until the platform stands still
    mean_deviation_m: float       #: true pose at 15 Hz while co-manipulating (the paper's Figure 7)
    guard_clips: int              #: cycles in which the post-limiter guard clipped the limiter and restarted it


@pytest.fixture(scope="module")
def config():
    return load_config(None)


@pytest.fixture(scope="module")
def model(config):
    return build_controller(config).model


def shipped_paths(config) -> list[str]:
    return sorted(config.paths.paths)


_RUNS: dict[tuple, Run] = {}


def run(config, model, path_name: str, route: str, d: float, operator: str, seed: int,
        t_max_s: float = 60.0, force_scale: float = 1.0) -> Run:
    """One closed-loop run (memoised: the tests share runs). ``operator``: "nominal" (subject 1 of
    ``draw_subjects(seed)``) or "adversarial" (forces up to ``force_scale`` x the supervisor's maximum)."""
    key = (path_name, route, d, operator, seed, t_max_s, force_scale)
    if key not in _RUNS:
        _RUNS[key] = _run(config, model, path_name, route, d, operator, seed, t_max_s, force_scale)
    return _RUNS[key]


def _run(config, model, path_name: str, route: str, d: float, operator: str, seed: int,
         t_max_s: float, force_scale: float) -> Run:
    ctl = build_controller(config, model=model)
    path = config.paths.paths[path_name]
    if route == "reverse":
        path = path.reversed()
    plant = PlatformPlant(PlatformParams.from_geometry(ctl.params.geometry), path.poses[0],
                          ramp=DriveRamp(accel_rad_s2=20.0, decel_rad_s2=20.0, tau_s=0.01))
    arms = SimulatedArms(model, config.tools, PartParams(), torque_noise_nm=0.2, torque_bias_nm=0.05,
                         rng=np.random.default_rng(seed))
    if operator == "nominal":
        op = NominalOperator(draw_subjects(seed, 1)[0], path, d, grip_offset_m=tuple(arms.grip_offset_m[:2]))
    else:   # force_scale 2: each arm sees up to the supervisor's per-arm maximum (half the force each)
        op = AdversarialOperator(seed, force_scale * config.safety.max_force_n, 30.0)
    dt = ctl.params.dt_s
    ages = {a: 0.004 for a in ctl.arms}
    still = {a: Sample(q, tau) for a, (q, tau) in arms.sample((0.0, 0.0, 0.0)).items()}
    ctl.step(CycleInputs(t_s=0.0, arm_samples=still, arm_ages_s=ages, pose=plant.true_pose))
    ctl.start(path_name, route, "transit", d)
    t = 0.0
    worst = 0.0
    devs: list[float] = []
    next_sample = 0.0
    t_end = None
    clips = 0
    reset = ctl.limiter.reset

    def counting_reset(*args, **kwargs) -> None:      # the guard resets the limiter when it clips
        nonlocal clips
        clips += 1
        reset(*args, **kwargs)

    ctl.limiter.reset = counting_reset  # type: ignore[method-assign]
    while t < t_max_s + 5.0:
        w = op.wrench(t, plant.true_pose, plant.true_twist)
        samples = {a: Sample(q, tau) for a, (q, tau) in arms.sample(w).items()}
        out = ctl.step(CycleInputs(t_s=t, arm_samples=samples, arm_ages_s=ages, pose=plant.true_pose))
        plant.command(np.asarray(out.wheel_rad_s))
        plant.step(dt)
        t += dt
        x, y, _ = plant.true_pose
        dev = path.distance_to(x, y)
        worst = max(worst, dev)
        if ctl.state is ControllerState.COMANIPULATING:
            if t >= next_sample:
                devs.append(dev)
                next_sample += 1.0 / 15.0
        elif t_end is None:
            t_end = t
        stopped = not np.any(plant.true_wheel_rad_s) and not any(out.wheel_rad_s)
        if t_end is not None and stopped:
            break
        if t_end is None and t >= t_max_s:
            t_end = t
            ctl.cancel("end of the test run")
    return Run(ctl.state.value, ctl.fault.code.value if ctl.fault else None, t_end or t, worst,
               float(np.mean(devs)) if devs else 0.0, clips)


# ------------------------------------------------------------------------------------------ nominal


@pytest.mark.parametrize("d", WIDTHS)
@pytest.mark.parametrize("route", ROUTES)
def test_nominal_runs_arrive_inside_the_lane(config, model, route: str, d: float) -> None:
    for name in shipped_paths(config):
        r = run(config, model, name, route, d, "nominal", seed=1)
        assert r.state == "ARRIVED", (name, route, d, r)
        assert r.max_deviation_m <= d + TOLERANCE_M, (name, route, d, r)
        assert r.mean_deviation_m < d


def test_the_wider_lane_is_faster(config, model) -> None:
    """The paper's Table 2: the same subjects finish the route sooner with d = 0.5 m than with 0.25 m."""
    narrow = run(config, model, "paper_route", "forward", 0.25, "nominal", seed=1)
    wide = run(config, model, "paper_route", "forward", 0.5, "nominal", seed=1)
    assert wide.state == narrow.state == "ARRIVED"
    assert wide.time_s < 0.95 * narrow.time_s, (narrow.time_s, wide.time_s)
    assert wide.mean_deviation_m > narrow.mean_deviation_m


# ------------------------------------------------------------------------------------- adversarial


@pytest.mark.parametrize("d", WIDTHS)
@pytest.mark.parametrize("route", ROUTES)
def test_adversarial_pushes_never_take_the_platform_out_of_the_lane(config, model, route: str, d: float) -> None:
    """Random wrenches up to the supervisor's maxima, into the walls, the end caps, backwards: the
    supervisor may latch a fault and stop (that is fine), the lane holds anyway."""
    for name in shipped_paths(config):
        r = run(config, model, name, route, d, "adversarial", seed=2, t_max_s=10.0)
        assert r.max_deviation_m <= d + TOLERANCE_M, (name, route, d, r)
        assert r.max_deviation_m > d - 0.01, r          # it was pushed against the wall (not a vacuous run)
        assert r.guard_clips > 0, r                      # and the post-limiter guard had to act


# ------------------------------------------------------------------------------------------ sweeps


@pytest.mark.slow
@pytest.mark.parametrize("operator,force_scale", [("nominal", 1.0), ("adversarial", 1.0), ("adversarial", 2.0)])
def test_sweep_seeds_paths_routes_widths(config, model, operator: str, force_scale: float) -> None:
    """Heavier: more seeds (nominal: other subjects), longer adversarial runs, and forces past the
    supervisor's limit (FORCE_LIMIT latches, the e-stop ramps the platform down inside the lane)."""
    for seed in (3, 4, 5):
        for name in shipped_paths(config):
            for route in ROUTES:
                for d in WIDTHS:
                    r = run(config, model, name, route, d, operator, seed,
                            t_max_s=60.0 if operator == "nominal" else 30.0, force_scale=force_scale)
                    assert r.max_deviation_m <= d + TOLERANCE_M, (seed, name, route, d, r)
                    if operator == "nominal":
                        assert r.state == "ARRIVED", (seed, name, route, d, r)

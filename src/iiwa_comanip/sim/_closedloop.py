"""A closed-loop smoke harness for tuning the operator models (NOT the ``simulate`` command).

operator -> wrench on the part -> SimulatedArms -> tau -> model.compute -> ForceLayer ->
MovingAverage -> Lane -> MotionLimiter -> Mecanum IK + saturation -> PlatformPlant (ramps) -> ...

The layers are composed directly (no controller, no supervisor, no CAN), with the same braking
margin the controller uses (0.8 of the profile's acceleration, its jerk, 30 ms latency).
Scores use the TRUE pose; the lane sees ``plant.measured_pose()``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from iiwa_comanip.kinematics import mecanum
from iiwa_comanip.layers.filter import MovingAverage
from iiwa_comanip.layers.force import ForceLayer, ForceProfile, ToolParams
from iiwa_comanip.layers.path import Braking, Lane, Path
from iiwa_comanip.limiter import MotionLimiter, MotionLimits
from iiwa_comanip.sim.arms import PartParams, SimulatedArms
from iiwa_comanip.sim.plant import DriveRamp, PlatformParams, PlatformPlant

TOOLS = {"left": ToolParams(2.0, (0.0, 0.01, 0.08)), "right": ToolParams(2.0, (0.0, -0.01, 0.08))}


@dataclass
class RunResult:
    arrived: bool
    time_s: float
    max_deviation_m: float
    mean_deviation_m: float          #: over 15 Hz samples, like the paper
    max_force_n: float
    trace: list[tuple[float, float, float, float]] = field(default_factory=list)  #: t, x, y, dev (15 Hz)


def load_profile(name: str = "transit") -> ForceProfile:
    import tomllib

    from iiwa_comanip.resources import config_dir
    with open(config_dir() / "profiles.toml", "rb") as f:
        return ForceProfile.from_mapping(name, tomllib.load(f)["profile"][name])


def run(path: Path, d: float, make_operator: Callable[[SimulatedArms], Any], *, model: Any,
        profile: ForceProfile, dt: float = 0.005, t_max_s: float = 80.0, seed: int = 0,
        torque_noise_nm: float = 0.3, torque_bias_nm: float = 0.1) -> RunResult:
    rng = np.random.default_rng(seed)
    geom = mecanum.MecanumGeometry()
    plant = PlatformPlant(PlatformParams.from_geometry(geom), path.poses[0],
                          ramp=DriveRamp(accel_rad_s2=15.0, decel_rad_s2=25.0, tau_s=0.02))
    arms = SimulatedArms(model, TOOLS, PartParams(), torque_noise_nm=torque_noise_nm,
                         torque_bias_nm=torque_bias_nm, rng=rng)
    op = make_operator(arms)
    force = ForceLayer(TOOLS, profile)
    filt = MovingAverage(profile.filter_size)
    lane = Lane(path, d, braking=Braking(0.8 * profile.max_accel_m_s2, profile.max_jerk_m_s3, 0.03))
    lane.reset(plant.measured_pose())
    limiter = MotionLimiter(dt, MotionLimits.from_profile(profile))
    devs: list[float] = []
    max_dev = 0.0
    max_f = 0.0
    trace = []
    next_rec = 0.0
    t = 0.0
    arrived = False
    while t < t_max_s:
        w = op.wrench(t, plant.true_pose, plant.true_twist)
        max_f = max(max_f, math.hypot(w[0], w[1]))
        samples = arms.sample(w)
        Rs, Ws = {}, {}
        for arm, (q, tau) in samples.items():
            est = model.compute(arm, q, tau)
            Rs[arm], Ws[arm] = est.base_R_tcp, est.tcp_wrench
        V = force.step(Rs, Ws, arms.base_p_tcp).twist
        V_f = filt.update(V)
        ps = lane.step(plant.measured_pose(), V_f, dt)
        cmd = limiter.step(ps.twist)
        wheels, _ = mecanum.saturate(geom, mecanum.ik(geom, *cmd))
        plant.command(np.asarray(wheels))
        plant.step(dt)
        t += dt
        x, y, _ = plant.true_pose
        dev = lane.distance_to_path(x, y)
        max_dev = max(max_dev, dev)
        if t >= next_rec:
            devs.append(dev)
            trace.append((t, x, y, dev))
            next_rec += 1.0 / 15.0
        if ps.arrived:
            arrived = True
            break
    return RunResult(arrived, t, max_dev, float(np.mean(devs)) if devs else 0.0, max_f, trace)

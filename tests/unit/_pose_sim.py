"""Test helper: drive the simulated platform along a path with a pose source in the loop.

operator (true pose) -> wrench -> SimulatedArms -> tau -> RobotModel -> ForceLayer (as
the former layer-level tuning harness) -> MovingAverage -> Lane (sees the
ESTIMATED pose) -> MotionLimiter -> Mecanum IK -> PlatformPlant (drive ramps, slip, noisy delayed
localization). The pose source gets the plant's wheel speeds (the drives' velocity feedback) every
cycle and the plant's ``measured_pose()`` at ``loc_rate_hz``, stamped ``time - latency``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from iiwa_comanip.kinematics import mecanum
from iiwa_comanip.layers.filter import MovingAverage
from iiwa_comanip.layers.force import ForceLayer, ForceProfile, ToolParams
from iiwa_comanip.layers.path import Braking, Lane, Path
from iiwa_comanip.limiter import MotionLimiter, MotionLimits
from iiwa_comanip.runtime.pose import ExternalMeasurement, FusedPose, FusionParams, OdometryPose
from iiwa_comanip.sim.arms import PartParams, SimulatedArms
from iiwa_comanip.sim.operator import NominalOperator, Subject
from iiwa_comanip.sim.plant import DriveRamp, LocalizationParams, PlatformParams, PlatformPlant


#: the simulated tools (2 kg vacuum tools, CoM 8 cm below the TCP)
TOOLS = {"left": ToolParams(2.0, (0.0, 0.01, 0.08)), "right": ToolParams(2.0, (0.0, -0.01, 0.08))}

GEOM = mecanum.MecanumGeometry()
#: the must-hold condition: 2 cm / 1 deg noise, 100 ms latency
LOC = LocalizationParams(latency_s=0.1, sigma_xy_m=0.02, sigma_yaw_rad=math.radians(1.0))
COV = (0.02 ** 2, 0.0, 0.02 ** 2, math.radians(1.0) ** 2)


def load_profile(name: str) -> ForceProfile:
    import tomllib

    from iiwa_comanip.resources import config_dir
    with open(config_dir() / "profiles.toml", "rb") as f:
        return ForceProfile.from_mapping(name, tomllib.load(f)["profile"][name])


@dataclass
class Run:
    arrived: bool = False
    time_s: float = 0.0
    fused_err_max_m: float = 0.0     #: over the route (after the warm-up)
    fused_err_rms_m: float = 0.0
    fused_yaw_err_max_rad: float = 0.0
    odom_err_max_m: float = 0.0
    odom_err_final_m: float = 0.0
    true_dev_max_m: float = 0.0
    max_step_m: float = 0.0          #: largest change of the fused pose in one cycle
    fused_err_max_t_s: float = 0.0   #: when the fused error was largest [s]
    faults: list[str] = field(default_factory=list)
    fused: FusedPose | None = None


_MODEL = None


def model():
    """The shipped robot model, loaded once per test process."""
    global _MODEL
    if _MODEL is None:
        from iiwa_comanip.model import RobotModel
        _MODEL = RobotModel.from_urdf()
    return _MODEL


def drive(path: Path, d: float, *, seed: int = 0, slip: float = 0.05, loc: LocalizationParams = LOC,
          loc_rate_hz: float = 20.0, lane_sees: str = "fused", dt: float = 0.005, t_max_s: float = 60.0,
          profile: str = "transit", params: FusionParams | None = None,
          subject: Subject | None = None, warmup_s: float = 2.0) -> Run:
    """``warmup_s``: the platform stands (operator not yet pushing) while the filter averages the
    first external poses, as on the robot between power-on and Start."""
    prof = load_profile(profile)
    rng = np.random.default_rng(seed)
    start = path.poses[0]
    plant = PlatformPlant(PlatformParams.from_geometry(GEOM), start,
                          ramp=DriveRamp(accel_rad_s2=15.0, decel_rad_s2=25.0, tau_s=0.02),
                          slip=slip, localization=loc, rng=rng)
    arms = SimulatedArms(model(), TOOLS, PartParams(), torque_noise_nm=0.3, torque_bias_nm=0.1, rng=rng)
    op = NominalOperator(subject or Subject(seed=seed), path, d, grip_offset_m=tuple(arms.grip_offset_m[:2]))
    force = ForceLayer(TOOLS, prof)
    filt = MovingAverage(prof.filter_size)
    lane = Lane(path, d, braking=Braking(0.8 * prof.max_accel_m_s2, prof.max_jerk_m_s3, 0.03))
    limiter = MotionLimiter(dt, MotionLimits.from_profile(prof))
    fused = FusedPose(GEOM, params or FusionParams(max_age_s=0.3), start)
    odom = OdometryPose(GEOM, start)
    lane.reset(start)
    out = Run(fused=fused)
    sq = 0.0
    n = 0
    next_loc = 0.0
    t = 0.0
    est = fused.update(0.0, plant.true_wheel_rad_s)
    odom.update(0.0, plant.true_wheel_rad_s)
    prev = est.pose
    while t < t_max_s:
        w = op.wrench(t - warmup_s, plant.true_pose, plant.true_twist) if t >= warmup_s else (0.0, 0.0, 0.0)
        Rs, Ws = {}, {}
        for arm, (q, tau) in arms.sample(w).items():
            e_ = model().compute(arm, q, tau)
            Rs[arm], Ws[arm] = e_.base_R_tcp, e_.tcp_wrench
        V = force.step(Rs, Ws, arms.base_p_tcp).twist
        V_f = filt.update(V)
        seen = est.pose if lane_sees == "fused" else plant.true_pose
        ps = lane.step(seen, V_f, dt)
        cmd = limiter.step(ps.twist)
        wheels, _ = mecanum.saturate(GEOM, mecanum.ik(GEOM, *cmd))
        plant.command(np.asarray(wheels))
        plant.step(dt)
        t = plant.time_s
        wheel_fb = plant.true_wheel_rad_s
        if t + 1e-9 >= next_loc:
            mx, my, myaw = plant.measured_pose()
            fused.add_measurement(ExternalMeasurement(max(0.0, t - loc.latency_s), mx, my, myaw, COV))
            next_loc += 1.0 / loc_rate_hz
        est = fused.update(t, wheel_fb)
        o = odom.update(t, wheel_fb)
        out.faults.extend(est.faults)
        tx, ty, tyaw = plant.true_pose
        e = math.hypot(est.x - tx, est.y - ty)
        if t >= warmup_s and e > out.fused_err_max_m:
            out.fused_err_max_m, out.fused_err_max_t_s = e, t
        out.fused_yaw_err_max_rad = max(out.fused_yaw_err_max_rad,
                                        abs(math.remainder(est.yaw - tyaw, 2 * math.pi)))
        sq += e * e
        n += 1
        eo = math.hypot(o.x - tx, o.y - ty)
        out.odom_err_max_m = max(out.odom_err_max_m, eo)
        out.odom_err_final_m = eo
        out.true_dev_max_m = max(out.true_dev_max_m, lane.distance_to_path(tx, ty))
        out.max_step_m = max(out.max_step_m, math.hypot(est.x - prev[0], est.y - prev[1]))
        prev = est.pose
        if ps.arrived:
            out.arrived = True
            break
    out.time_s = t
    out.fused_err_rms_m = math.sqrt(sq / max(n, 1))
    return out

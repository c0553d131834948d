"""``iiwa-comanip teach-path --out config/paths/NAME.toml``: record a path by guiding the robot.

The operator guides the robot along the route in force control *without a lane* (force layer ->
moving average -> motion limiter -> Mecanum IK), with the slow ``positioning`` profile; the fused
pose (:class:`~iiwa_comanip.runtime.pose.FusedPose`) is recorded at ``--record-hz``. At the end the
recording is thinned (``--min-step``), simplified to a polyline by Douglas-Peucker with
``--tolerance`` (well under the lane half-width d: default 0.05 m, d/5 for the paper's d = 0.25 m),
shown (vertex table, length, largest distance of the recording from the polyline) and written as a
path file that :func:`iiwa_comanip.pathfile.load_path` accepts.

``--hw mock``: the simulated platform (drive ramps, ``--slip``, localization with noise and latency)
and a simulated operator who follows a hidden reference route (``--reference``, default the paper
route) carefully: little wander, small corner cutting. This is how the command is tested.

``--hw real`` is not wired yet: it needs the daemon's hardware backends (arm link, CAN drives, pose
stream) in a teaching mode; the command says so and exits with an error (see hw/bring-up.md for a
by-hand alternative).

The teaching loop here composes the layers directly (like ``sim/_closedloop.py``), not through
``runtime.controller``/``runtime.daemon``: the controller has no lane-less teaching state yet.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import Any

HELP = "record a path by guiding the robot (positioning profile, no lane) and write a path file"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="path file to write, e.g. config/paths/NAME.toml")
    parser.add_argument("--name", default=None, help="path name (default: the file's stem)")
    parser.add_argument("--description", default="", help="shown in the UI")
    parser.add_argument("--hw", choices=("mock", "real"), default="real", help="hardware (default real)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    parser.add_argument("--tolerance", type=float, default=0.05,
                        help="Douglas-Peucker tolerance [m] (default 0.05; keep it well under d)")
    parser.add_argument("--min-step", type=float, default=0.02,
                        help="drop recorded points closer than this to the previous one [m] (default 0.02)")
    parser.add_argument("--record-hz", type=float, default=20.0, help="recording rate [Hz] (default 20)")
    parser.add_argument("--profile", default="positioning", help="force profile (default positioning)")
    sim = parser.add_argument_group("simulation (--hw mock)")
    sim.add_argument("--reference", default=None,
                     help="hidden route the simulated operator follows (default config/paths/paper_route.toml)")
    sim.add_argument("--seed", type=int, default=0, help="seed of noise and operator (default 0)")
    sim.add_argument("--slip", type=float, default=0.05, help="wheel slip fraction (default 0.05)")
    sim.add_argument("--max-time", type=float, default=200.0, help="give up after this simulated time [s]")


@dataclass
class Recording:
    """A teach-in run: fused poses ``(t [s], x [m], y [m], yaw [rad])`` and, in simulation, the truth."""

    samples: list[tuple[float, float, float, float]] = field(default_factory=list)
    truth: list[tuple[float, float, float]] = field(default_factory=list)
    finished: bool = False
    faults: list[str] = field(default_factory=list)


def teach_mock(reference: Any, *, profile: Any, seed: int = 0, slip: float = 0.05, record_hz: float = 20.0,
               dt: float = 0.005, t_max_s: float = 200.0, loc_rate_hz: float = 20.0,
               loc_latency_s: float = 0.1, loc_sigma_xy_m: float = 0.02,
               loc_sigma_yaw_rad: float = math.radians(1.0)) -> Recording:
    """Guide the simulated platform along ``reference`` (a ``layers.path.Path``) with a careful
    simulated operator; record the fused pose. No lane: the operator alone keeps the route."""
    import numpy as np

    from iiwa_comanip.kinematics import mecanum
    from iiwa_comanip.layers.filter import MovingAverage
    from iiwa_comanip.layers.force import ForceLayer, ToolParams
    from iiwa_comanip.limiter import MotionLimiter, MotionLimits
    from iiwa_comanip.model import RobotModel
    from iiwa_comanip.runtime.pose import ExternalMeasurement, FusedPose, FusionParams
    from iiwa_comanip.sim.arms import PartParams, SimulatedArms
    from iiwa_comanip.sim.operator import NominalOperator, Subject
    from iiwa_comanip.sim.plant import DriveRamp, LocalizationParams, PlatformParams, PlatformPlant

    rng = np.random.default_rng(seed)
    geom = mecanum.MecanumGeometry()
    loc = LocalizationParams(loc_latency_s, loc_sigma_xy_m, loc_sigma_yaw_rad)
    start = reference.poses[0]
    plant = PlatformPlant(PlatformParams.from_geometry(geom), start,
                          ramp=DriveRamp(accel_rad_s2=15.0, decel_rad_s2=25.0, tau_s=0.02),
                          slip=slip, localization=loc, rng=rng)
    tools = {"left": ToolParams(2.0, (0.0, 0.01, 0.08)), "right": ToolParams(2.0, (0.0, -0.01, 0.08))}
    model = RobotModel.from_urdf()
    arms = SimulatedArms(model, tools, PartParams(), torque_noise_nm=0.3, torque_bias_nm=0.1, rng=rng)
    # a careful teacher: slow, little wander, small corner cutting (the lane it imagines is 0.1 m)
    subject = Subject(name="teacher", preferred_speed_m_s=0.9 * profile.max_speed_m_s, wander_fraction=0.05,
                      cut_fraction=0.2, lookahead_base_m=0.15, lookahead_per_d=0.5, caution_m=0.0,
                      start_duration_s=2.0, stop_duration_s=3.0, seed=seed)
    # force per operator newton at the arms' mean: F_e = F/2 (two arms); speed per F_e from the profile
    admittance = 0.5 * profile.max_speed_m_s / profile.max_force_n
    op = NominalOperator(subject, reference, 0.1, admittance_m_s_per_n=admittance,
                         grip_offset_m=tuple(arms.grip_offset_m[:2]))
    force = ForceLayer(tools, profile)
    filt = MovingAverage(profile.filter_size)
    limiter = MotionLimiter(dt, MotionLimits.from_profile(profile))
    cov = (loc_sigma_xy_m ** 2, 0.0, loc_sigma_xy_m ** 2, loc_sigma_yaw_rad ** 2)
    fused = FusedPose(geom, FusionParams(max_age_s=0.5), start)
    rec = Recording()
    warmup_s = 2.0
    t = 0.0
    next_loc = 0.0
    next_rec = 0.0
    est = fused.update(0.0, plant.true_wheel_rad_s)
    while t < t_max_s:
        if t >= warmup_s:
            w = op.wrench(t - warmup_s, plant.true_pose, plant.true_twist)
        else:
            w = (0.0, 0.0, 0.0)
        Rs, Ws = {}, {}
        for arm, (q, tau) in arms.sample(w).items():
            e = model.compute(arm, q, tau)
            Rs[arm], Ws[arm] = e.base_R_tcp, e.tcp_wrench
        V_f = filt.update(force.step(Rs, Ws, arms.base_p_tcp).twist)
        cmd = limiter.step(tuple(float(v) for v in V_f))
        wheels, _ = mecanum.saturate(geom, mecanum.ik(geom, *cmd))
        plant.command(np.asarray(wheels))
        plant.step(dt)
        t = plant.time_s
        if t + 1e-9 >= next_loc:
            mx, my, myaw = plant.measured_pose()
            fused.add_measurement(ExternalMeasurement(max(0.0, t - loc_latency_s), mx, my, myaw, cov))
            next_loc += 1.0 / loc_rate_hz
        est = fused.update(t, plant.true_wheel_rad_s)
        rec.faults.extend(est.faults)
        if t >= warmup_s and t + 1e-9 >= next_rec:
            rec.samples.append((t, est.x, est.y, est.yaw))
            rec.truth.append(plant.true_pose)
            next_rec += 1.0 / record_hz
        if op.released and math.hypot(*plant.true_twist[:2]) < 1e-3:
            rec.finished = True
            break
    return rec


def simplify(samples: list[tuple[float, float, float, float]], tolerance_m: float,
             min_step_m: float) -> tuple[list[tuple[float, float, float]], float]:
    """Thin, simplify (Douglas-Peucker) and give headings; returns (poses, largest distance [m] of a
    recorded point from the polyline)."""
    from iiwa_comanip.errors import PathError
    from iiwa_comanip.pathsimplify import douglas_peucker, drop_close_points, hausdorff_m, poses_from_polyline

    xy = [(s[1], s[2]) for s in samples if math.isfinite(s[1]) and math.isfinite(s[2])]
    if len(xy) < 2:
        raise PathError(f"recording has {len(xy)} valid points; guide the robot along the route first")
    thin = [xy[k] for k in drop_close_points(xy, min_step_m)]
    if len(thin) < 2:
        raise PathError(f"the robot moved less than {min_step_m} m: nothing to record")
    kept = [thin[k] for k in douglas_peucker(thin, tolerance_m)]
    return poses_from_polyline(kept), hausdorff_m(thin, kept)


def show(poses: list[tuple[float, float, float]], max_dev_m: float, n_samples: int) -> str:
    """The text shown to the integrator: vertices, turn angles, length."""
    lines = [f"{n_samples} recorded points -> {len(poses)} poses; recording within {max_dev_m:.3f} m of the polyline",
             "  #        x [m]     y [m]   yaw [deg]   turn [deg]"]
    length = 0.0
    for k, (x, y, yaw) in enumerate(poses):
        turn = math.degrees(math.remainder(yaw - poses[k - 1][2], 2 * math.pi)) if k else 0.0
        if k:
            length += math.hypot(x - poses[k - 1][0], y - poses[k - 1][1])
        lines.append(f"{k:3d}  {x:10.3f}{y:10.3f}{math.degrees(yaw):12.1f}{turn:13.1f}")
    lines.append(f"length {length:.2f} m, start-end {math.hypot(poses[-1][0] - poses[0][0], poses[-1][1] - poses[0][1]):.2f} m")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import tomllib

    from iiwa_comanip.errors import ComanipError, ConfigError
    from iiwa_comanip.layers.force import ForceProfile
    from iiwa_comanip.layers.path import Path
    from iiwa_comanip.pathfile import load_path, save_path
    from iiwa_comanip.resources import config_dir

    out = FsPath(args.out)
    if out.exists() and not args.force:
        raise ConfigError(str(out), "--out", str(out), "a file that does not exist yet (or pass --force)")
    if not (0.0 < args.tolerance < 1.0):
        raise ConfigError("<command line>", "--tolerance", args.tolerance, "a number in (0, 1) m, well under d")
    if args.hw == "real":
        raise ComanipError("teach-path --hw real is not wired yet (it needs the daemon's arm link, drives and "
                           "pose stream in a lane-less teaching mode); use --hw mock, or see hw/bring-up.md "
                           "for writing a path file by hand from the localization's poses")
    with open(config_dir() / "profiles.toml", "rb") as f:
        table = tomllib.load(f)["profile"]
    if args.profile not in table:
        raise ConfigError(str(config_dir() / "profiles.toml"), "--profile", args.profile,
                          f"one of {', '.join(sorted(table))}")
    profile = ForceProfile.from_mapping(args.profile, table[args.profile])
    ref_file = args.reference or (config_dir() / "paths" / "paper_route.toml")
    reference = load_path(ref_file).path
    print(f"teach-path: simulated operator guiding along the hidden route {ref_file} ({args.profile} profile)")
    rec = teach_mock(reference, profile=profile, seed=args.seed, slip=args.slip, record_hz=args.record_hz,
                     t_max_s=args.max_time)
    if not rec.finished:
        print(f"teach-path: warning: the operator had not finished after {args.max_time} s")
    if rec.faults:
        print(f"teach-path: warning: {len(rec.faults)} pose faults, first: {rec.faults[0]}")
    poses, max_dev = simplify(rec.samples, args.tolerance, args.min_step)
    print(show(poses, max_dev, len(rec.samples)))
    name = args.name or out.stem
    save_path(out, name, Path.from_poses(poses), args.description or f"taught with teach-path (tolerance {args.tolerance} m)")
    load_path(out)   # what we wrote must load
    print(f"teach-path: wrote {out}")
    return 0

"""``iiwa-comanip calibrate-arm``: identify an arm's gravity model from its joint torques in static poses.

The maths is :mod:`iiwa_comanip.calib.arm`; the result is an arm-parameter file
(``config/arms/<arm>.toml``, :mod:`iiwa_comanip.arm_params`) that the model loads on top of the
URDF when ``robot.arms.<arm>.arm_params`` names it. Ways to get the samples:

* ``--simulated-arm --seed S``: a simulated arm whose true inertials differ from the URDF by
  drawn errors (±20 % per link mass, ±3 cm per CoM coordinate, sensor offsets up to 1 Nm);
  ``--simulated-arm-urdf FILE``: the true inertials are another URDF's (same joint names). Prints
  the estimate, how far it is from the truth in standard deviations, and the residual TCP force
  at rest at 50 reachable poses the calibration did not use, before and after.
* on the robot (default): the arm link streams q and tau; for each planned pose the operator is
  asked to move the arm there and press Enter (``--external-motion``: no prompts, a robot program
  moves it, e.g. taught from ``--print-plan``); each pose is recorded once the arm is still there.

The tool: ``--tool none`` (removed: recommended, then calibrate the tool with the arm model
loaded), ``--tool config`` (default: the tool file the config names for this arm, its weight held
fixed) or ``--tool FILE``.

``--check``: no identification; the arm visits a few reachable poses and the residual TCP force at
rest (after tool compensation, with the model as configured) is printed with the verdict of
``hw/bring-up.md``: at most ``--residual-threshold-n`` (1.5 N, p95), else "calibrate the arm" or,
with an identified model already loaded, "use KUKA's external torque".
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

    from iiwa_comanip.calib.arm import ArmIdentification, BaseStructure
    from iiwa_comanip.calib.plan import PlanLimits
    from iiwa_comanip.calib.samples import PoseMeasurement
    from iiwa_comanip.calib.sources import SimulatedToolArm
    from iiwa_comanip.layers.force import ToolParams
    from iiwa_comanip.model import RobotModel
    from iiwa_comanip.runtime.config import Config

HELP = "identify an arm's gravity model (link masses x CoMs, sensor offsets) and write its arm-parameter file"

#: residual at rest [N] (p95 over the check poses) below which the arm's gravity model is good enough:
#: under a third of the smallest profile threshold (positioning, min_force_n = 5 N)
RESIDUAL_THRESHOLD_N = 1.5


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--arm", required=True, help="arm to calibrate (left or right)")
    parser.add_argument("--out", default=None, help="arm-parameter file to write (e.g. config/arms/left.toml); "
                        "required on the robot")
    parser.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    parser.add_argument("--config", default=None, help="robot configuration (default: the shipped robot.toml)")
    parser.add_argument("--tool", default="config", metavar="none|config|FILE",
                        help="the tool at the flange: none (removed), config (the config's tool file for this "
                             "arm, held fixed; default) or a tool file")
    parser.add_argument("--poses", type=int, default=30, help="number of planned poses (default 30)")
    parser.add_argument("--plan-seed", type=int, default=0, help="seed of the pose plan's candidates (default 0)")
    parser.add_argument("--pose-file", default=None,
                        help="TOML file with q_deg = [[A1..A7], ...] to use instead of the plan")
    parser.add_argument("--print-plan", action="store_true", help="print the pose plan (deg) and exit")
    parser.add_argument("--check", action="store_true",
                        help="measure the residual at rest at a few poses with the configured model and print "
                             "the verdict (no identification)")
    parser.add_argument("--check-poses", type=int, default=6, help="poses of --check (default 6)")
    parser.add_argument("--residual-threshold-n", type=float, default=RESIDUAL_THRESHOLD_N,
                        help=f"--check: largest acceptable p95 residual force [N] ({RESIDUAL_THRESHOLD_N})")
    parser.add_argument("--window-s", type=float, default=1.0, help="settle window averaged per pose [s] (1.0)")
    parser.add_argument("--settle-s", type=float, default=0.25, help="still time dropped before the window [s]")
    parser.add_argument("--max-joint-speed", type=float, default=0.01,
                        help="a joint faster than this is moving [rad/s] (0.01)")
    parser.add_argument("--pose-tolerance-deg", type=float, default=3.0,
                        help="the arm must be this close to the planned pose, every joint [deg] (3)")
    parser.add_argument("--timeout-s", type=float, default=300.0, help="time allowed per pose [s] (300)")
    parser.add_argument("--external-motion", action="store_true",
                        help="robot: do not prompt; record each pose when the arm is still there")
    parser.add_argument("--arm-link-bind", default=None, help="robot: address to bind (default: the config's)")
    parser.add_argument("--arm-link-port", type=int, default=None, help="robot: UDP port (default: the config's)")
    sim = parser.add_argument_group("simulation")
    which = sim.add_mutually_exclusive_group()
    which.add_argument("--simulated-arm", action="store_true",
                       help="a simulated arm with drawn inertial errors (see --mass-error, --com-error-m)")
    which.add_argument("--simulated-arm-urdf", default=None, metavar="FILE",
                       help="a simulated arm whose true inertials are this URDF's (same joint names)")
    sim.add_argument("--seed", type=int, default=0, help="seed of the drawn errors, offsets and noise (default 0)")
    sim.add_argument("--mass-error", type=float, default=0.2, help="link mass errors drawn in +-this fraction (0.2)")
    sim.add_argument("--com-error-m", type=float, default=0.03, help="CoM errors drawn in +-this per axis [m] (0.03)")
    sim.add_argument("--noise-nm", type=float, default=0.5, help="torque noise std per sample [Nm] (0.5)")
    sim.add_argument("--max-offset-nm", type=float, default=1.0, help="joint offsets drawn in +-this [Nm] (1.0)")
    sim.add_argument("--rate-hz", type=float, default=200.0, help="simulated sample rate [Hz] (200)")
    sim.add_argument("--validation-poses", type=int, default=50,
                     help="reachable poses not used by the calibration for the before/after residual (50)")


def _tool(args: argparse.Namespace, cfg: Config) -> tuple[ToolParams | None, str]:
    """(the tool's load or None, its description for the file)."""
    from iiwa_comanip.runtime.config import load_tool_file

    choice = args.tool
    if choice == "none":
        return None, "none (removed)"
    if choice == "config":
        arm_cfg = cfg.robot.arms[args.arm]
        if arm_cfg.tool_params is None:
            return None, "none (the config names no tool file for this arm)"
        tf, path = arm_cfg.tool_params, arm_cfg.tool
    else:
        tf, path = load_tool_file(choice), Path(choice)
    if tf.arm != args.arm:
        from iiwa_comanip.errors import ConfigError
        raise ConfigError(str(path), "arm", tf.arm, f"{args.arm!r} (--arm)")
    p = tf.params()
    return p, (f"held fixed: {path} (mass {p.mass_kg:.4f} kg, com [" + ", ".join(f"{v:.4f}" for v in p.com_m)
               + "] m)")


def _stats(f: np.ndarray) -> str:
    import numpy as np
    return f"p50 {np.percentile(f, 50):.2f} N, p95 {np.percentile(f, 95):.2f} N, max {np.max(f):.2f} N"


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from iiwa_comanip.arm_params import write_arm_params
    from iiwa_comanip.calib import arm as ca
    from iiwa_comanip.calib import plan as cp
    from iiwa_comanip.calib.samples import collect_pose
    from iiwa_comanip.commands.calibrate_tool import _read_pose_file
    from iiwa_comanip.errors import CalibrationError, ConfigError
    from iiwa_comanip.model import RobotModel
    from iiwa_comanip.runtime.config import load_config

    cfg = load_config(args.config, load_paths=False)
    robot = cfg.robot
    arm = args.arm
    if arm not in robot.arms:
        raise ConfigError(str(args.config or "robot.toml"), "--arm", arm, ", ".join(sorted(robot.arms)))
    simulated = args.simulated_arm or args.simulated_arm_urdf is not None
    if args.out is None and not (simulated or args.print_plan or args.check):
        raise ConfigError("<command line>", "--out", None, "an arm-parameter file path (required on the robot)")
    if args.window_s <= 0 or args.max_joint_speed <= 0 or args.timeout_s <= 0 or args.settle_s < 0:
        raise ConfigError("<command line>", "--window-s/--max-joint-speed/--timeout-s/--settle-s",
                          (args.window_s, args.max_joint_speed, args.timeout_s, args.settle_s), "> 0 (settle >= 0)")
    if not (0.0 <= args.mass_error < 1.0 and args.com_error_m >= 0.0 and args.noise_nm >= 0.0):
        raise ConfigError("<command line>", "--mass-error/--com-error-m/--noise-nm",
                          (args.mass_error, args.com_error_m, args.noise_nm), "[0, 1), >= 0, >= 0")
    if args.out is not None and not args.force and Path(args.out).exists() and not args.check:
        raise CalibrationError(f"{args.out}: exists; use --force to overwrite (checked before measuring)")
    model = RobotModel.from_config(robot)                      # as configured (arm parameters if named)
    urdf_model = RobotModel.from_config(robot, arm_params=False)
    tool, tool_text = _tool(args, cfg)
    limits = cp.PlanLimits(min_conditioning=max(cp.PlanLimits().min_conditioning, 2 * cfg.safety.min_conditioning))
    structure = ca.base_structure(urdf_model, arm)
    n = urdf_model.arm(arm).nq
    if args.check:
        poses = ca.reachable_poses(urdf_model, arm, args.check_poses, seed=args.plan_seed + 7, limits=limits)
    elif args.pose_file:
        poses = _read_pose_file(args.pose_file, n)
    else:
        poses = ca.plan_arm_poses(urdf_model, arm, structure, args.poses, seed=args.plan_seed, limits=limits).q
    if args.print_plan:
        what = "check" if args.check else "calibration"
        print(f"# {what} poses for the {arm} arm ({len(poses)} poses), joint angles [deg]")
        print("q_deg = [")
        for q in poses:
            print("  [" + ", ".join(f"{math.degrees(v):.2f}" for v in q) + "],")
        print("]")
        return 0
    collect = dict(window_s=args.window_s, settle_s=args.settle_s, max_joint_speed_rad_s=args.max_joint_speed,
                   pose_tolerance_rad=math.radians(args.pose_tolerance_deg), timeout_s=args.timeout_s)
    print(f"{arm} arm: {structure.p} base parameters + {n} offsets; tool {tool_text}")
    sim = None
    if simulated:
        from iiwa_comanip.calib.sources import simulated_arm

        mounts = {name: tuple(a.mount) for name, a in robot.arms.items() if a.mount is not None}
        sim = simulated_arm(urdf_model, arm, seed=args.seed, truth_urdf=args.simulated_arm_urdf, mounts=mounts,
                            mass_error=args.mass_error, com_error_m=args.com_error_m,
                            max_offset_nm=args.max_offset_nm, tool=tool, torque_noise_nm=args.noise_nm,
                            rate_hz=args.rate_hz)
        src = (f"URDF {args.simulated_arm_urdf}" if args.simulated_arm_urdf else
               f"drawn errors (masses +-{100 * args.mass_error:g} %, CoMs +-{100 * args.com_error_m:g} cm)")
        print(f"simulated {arm} arm (seed {args.seed}): true inertials from {src}, noise {args.noise_nm} Nm, "
              "offsets [" + ", ".join(f"{v:+.3f}" for v in sim.offsets_nm) + "] Nm")
        measurements = []
        for i, q in enumerate(poses):
            m = collect_pose(sim.move_to(q), target_q=q, label=f"pose {i + 1}/{len(poses)}", **collect)
            measurements.append(m)
        print(f"{len(measurements)} poses measured: {sum(m.n_used for m in measurements)} samples used, "
              f"{sum(m.n_moving for m in measurements)} moving and {sum(m.n_outliers for m in measurements)} "
              "outliers rejected")
    else:
        measurements = _measure_on_robot(args, cfg, model, arm, poses, collect)
    if args.check:
        return _report_check(args, model, arm, measurements, tool)
    est = ca.estimate_arm(urdf_model, arm, structure, measurements, tool=tool)
    print(est.summary())
    params = est.to_params(urdf_model, arm, tool=tool_text, source=(
        f"calibrate-arm, {est.n_poses} poses, "
        + (f"simulated arm (seed {args.seed})" if simulated else "arm torque sensors") + f", tool {tool_text}"))
    identified = RobotModel.from_config(robot, arm_params=False)
    identified.arm(arm).apply_arm_params(params)
    if sim is not None:
        _report_simulation(args, sim, urdf_model, identified, arm, structure, est, poses, tool, limits)
    else:
        before = ca.residual_wrenches(model, arm, [m.q for m in measurements], [m.tau for m in measurements], tool)
        after = ca.residual_wrenches(identified, arm, [m.q for m in measurements], [m.tau for m in measurements],
                                     tool)
        print("residual TCP force at the calibration poses (in-sample; run --check for poses it did not use): "
              f"before {_stats(np.linalg.norm(before[:, :3], axis=1))}; after "
              f"{_stats(np.linalg.norm(after[:, :3], axis=1))}")
    if args.out is not None:
        if not est.identifiable:
            raise CalibrationError("refused: " + "; ".join(est.warnings))
        path = write_arm_params(args.out, params, force=args.force, comment=est.summary())
        print(f"wrote {path}; name it in robot.arms.{arm}.arm_params of the robot config")
    return 0


def _measure_on_robot(args: argparse.Namespace, cfg: Config, model: RobotModel, arm: str, poses: np.ndarray,
                      collect: dict[str, Any]) -> list[PoseMeasurement]:
    from iiwa_comanip.calib.samples import collect_pose
    from iiwa_comanip.calib.sources import ArmLinkSource, open_calibration_receiver
    from iiwa_comanip.commands.calibrate_tool import _fmt_q

    out = []
    with open_calibration_receiver(cfg, model.arm_names, args.arm_link_bind, args.arm_link_port) as rx:
        source = ArmLinkSource(rx, arm, timeout_s=5.0)
        for i, q in enumerate(poses):
            label = f"pose {i + 1}/{len(poses)}"
            if args.external_motion:
                print(f"waiting for the {arm} arm at {label}: {_fmt_q(q)} deg", flush=True)
            else:
                input(f"move the {arm} arm to {label}: {_fmt_q(q)} deg, let go of it, press Enter when there ")
            m = collect_pose(iter(source), target_q=q, label=label, **collect)
            out.append(m)
            print(f"{label}: recorded {m.n_used} samples ({m.n_outliers} outliers dropped)", flush=True)
    return out


def _report_check(args: argparse.Namespace, model: RobotModel, arm: str, measurements: Sequence[PoseMeasurement],
                  tool: ToolParams | None) -> int:
    import numpy as np

    from iiwa_comanip.calib import arm as ca

    w = ca.residual_wrenches(model, arm, [m.q for m in measurements], [m.tau for m in measurements], tool)
    f = np.linalg.norm(w[:, :3], axis=1)
    print("pose  |F| [N]   F (TCP frame) [N]            T [Nm]")
    for i, wi in enumerate(w):
        print(f"{i + 1:4d}  {f[i]:6.2f}   [" + ", ".join(f"{v:+6.2f}" for v in wi[:3]) + "]   ["
              + ", ".join(f"{v:+5.2f}" for v in wi[3:]) + "]")
    p95 = float(np.percentile(f, 95))
    loaded = model.arm(arm).arm_params is not None
    print(f"residual at rest: {_stats(f)} ({'identified model' if loaded else 'URDF inertials'})")
    thr = args.residual_threshold_n
    if p95 <= thr:
        print(f"verdict: OK (p95 {p95:.2f} N <= {thr} N)")
    elif not loaded:
        print(f"verdict: calibrate the arm (p95 {p95:.2f} N > {thr} N): iiwa-comanip calibrate-arm --arm {arm} "
              f"--out config/arms/{arm}.toml, then name it in robot.arms.{arm}.arm_params")
    else:
        print(f"verdict: use KUKA's external torque (p95 {p95:.2f} N > {thr} N with the identified model "
              "loaded): recalibrate once after warm-up; if it stays, take tau from FRI's external torque "
              "([arm_link.fri] sunrise_load)")
    return 0


def _report_simulation(args: argparse.Namespace, sim: SimulatedToolArm, urdf_model: RobotModel,
                       identified: RobotModel, arm: str, structure: BaseStructure, est: ArmIdentification,
                       poses: np.ndarray, tool: ToolParams | None, limits: PlanLimits) -> None:
    import numpy as np

    from iiwa_comanip.calib import arm as ca

    # the truth's base parameters: its gravity projected on the model's base regressor over random poses
    # (exact, whatever its link offsets, when its gravity is in the model's family; else the fit says so)
    truth = sim.model.arm(arm)
    rng = np.random.default_rng(12345)
    lo, hi = urdf_model.q_limits(arm)
    qs = rng.uniform(lo, hi, (200, structure.n))
    Y = np.vstack([structure.regressor(urdf_model, arm, q) for q in qs])
    g = np.concatenate([truth.gravity_torques(q) for q in qs])
    beta_true = np.linalg.lstsq(Y, g, rcond=None)[0]
    fit_rms = float(np.sqrt(np.mean((Y @ beta_true - g) ** 2)))
    if fit_rms < 1e-6:
        z = np.abs(est.beta - beta_true) / est.beta_std
        zo = np.abs(est.offsets_nm - sim.offsets_nm) / est.offsets_std_nm
        print(f"truth: base parameters within 3 sigma: {int((z <= 3).sum())}/{z.size} (largest {z.max():.1f} "
              f"sigma), offsets {int((zo <= 3).sum())}/{zo.size} (largest {zo.max():.1f} sigma)")
    else:
        print(f"truth: the simulated arm's gravity is not in the model's family (other kinematics: fit RMS "
              f"{fit_rms:.3g} Nm): no parameter comparison")
    val = ca.reachable_poses(urdf_model, arm, args.validation_poses, seed=10_000 + args.seed, limits=limits,
                             exclude=poses)
    taus = [sim.static_torque(q) for q in val]
    before = np.linalg.norm(ca.residual_wrenches(urdf_model, arm, val, taus, tool)[:, :3], axis=1)
    after = np.linalg.norm(ca.residual_wrenches(identified, arm, val, taus, tool)[:, :3], axis=1)
    print(f"residual TCP force at rest, {len(val)} reachable poses not used: before {_stats(before)}; "
          f"after {_stats(after)}")

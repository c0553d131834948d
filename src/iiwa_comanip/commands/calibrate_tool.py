"""``iiwa-comanip calibrate-tool``: measure a tool's mass and centre of mass with the arm's torque sensors.

Three ways to get the samples (the maths is :mod:`iiwa_comanip.calib.tool`):

* ``--simulated-tool mass=M,com=X,Y,Z --seed S``: a simulated arm with that true tool, torque
  noise and joint offsets drives itself through the plan; prints estimate, error and uncertainty.
* on the robot (default): the arm link (``[arm_link]`` of ``--config``) streams q and tau; for
  each planned pose the operator is asked to move the arm there and press Enter; the tool then
  waits until the arm is still at the pose and records the settle window.
* ``--external-motion``: no prompts; the arm is moved through the plan by other means (e.g. a
  robot program taught from ``--print-plan``); each pose is recorded when the arm is still there.

``--out`` receives the tool file (refused if it exists, unless ``--force``; refused if the result
is implausible or not observable).
"""

from __future__ import annotations

import argparse
import math
from typing import Any

HELP = "measure a tool's mass and centre of mass from joint torques and write its tool file"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--arm", required=True, help="arm carrying the tool (left or right)")
    parser.add_argument("--out", default=None, help="tool file to write (e.g. config/tools/NAME.toml); "
                        "required except with --simulated-tool or --print-plan")
    parser.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    parser.add_argument("--config", default=None, help="robot configuration (default: the shipped robot.toml)")
    parser.add_argument("--poses", type=int, default=12, help="number of planned poses (default 12)")
    parser.add_argument("--plan-seed", type=int, default=0, help="seed of the pose plan's candidates (default 0)")
    parser.add_argument("--pose-file", default=None,
                        help="TOML file with q_deg = [[A1..A7], ...] to use instead of the plan")
    parser.add_argument("--print-plan", action="store_true", help="print the pose plan (deg) and exit")
    parser.add_argument("--window-s", type=float, default=1.0, help="settle window averaged per pose [s] (1.0)")
    parser.add_argument("--settle-s", type=float, default=0.25, help="still time dropped before the window [s]")
    parser.add_argument("--max-joint-speed", type=float, default=0.01,
                        help="a joint faster than this is moving [rad/s] (0.01)")
    parser.add_argument("--pose-tolerance-deg", type=float, default=3.0,
                        help="the arm must be this close to the planned pose, every joint [deg] (3)")
    parser.add_argument("--timeout-s", type=float, default=300.0, help="time allowed per pose [s] (300)")
    parser.add_argument("--no-offsets", action="store_true",
                        help="do not estimate a constant torque offset per joint (not recommended)")
    parser.add_argument("--max-com-radius", type=float, default=0.4,
                        help="refuse a CoM farther than this from the TCP origin [m] (0.4)")
    parser.add_argument("--external-motion", action="store_true",
                        help="robot: do not prompt; record each pose when the arm is still there")
    parser.add_argument("--arm-link-bind", default=None, help="robot: address to bind (default: the config's)")
    parser.add_argument("--arm-link-port", type=int, default=None, help="robot: UDP port (default: the config's)")
    sim = parser.add_argument_group("simulation")
    sim.add_argument("--simulated-tool", default=None, metavar="mass=M,com=X,Y,Z",
                     help="run against a simulated arm carrying this tool [kg, m in the TCP frame]")
    sim.add_argument("--seed", type=int, default=0, help="seed of noise and offsets (default 0)")
    sim.add_argument("--noise-nm", type=float, default=0.5, help="torque noise std per sample [Nm] (0.5)")
    sim.add_argument("--max-offset-nm", type=float, default=1.0, help="joint offsets drawn in +-this [Nm] (1.0)")
    sim.add_argument("--rate-hz", type=float, default=200.0, help="simulated sample rate [Hz] (200)")


def parse_simulated_tool(text: str) -> tuple[float, tuple[float, float, float]]:
    """``"mass=M,com=X,Y,Z"`` -> ``(M, (X, Y, Z))``; :class:`ConfigError` naming the option otherwise."""
    from iiwa_comanip.errors import ConfigError

    allowed = "mass=M,com=X,Y,Z (kg, m), e.g. mass=2.5,com=0.01,0,0.08"
    mass: float | None = None
    com: list[float] = []
    key = None
    try:
        for part in text.replace(" ", "").split(","):
            if "=" in part:
                key, val = part.split("=", 1)
            else:
                val = part
            if key == "mass" and mass is None:
                mass = float(val)
            elif key == "com":
                com.append(float(val))
            else:
                raise ValueError(part)
    except ValueError:
        raise ConfigError("<command line>", "--simulated-tool", text, allowed) from None
    if mass is None or len(com) != 3 or not all(math.isfinite(v) for v in [mass, *com]):
        raise ConfigError("<command line>", "--simulated-tool", text, allowed)
    return mass, (com[0], com[1], com[2])


def _model_and_config(args: argparse.Namespace) -> tuple[Any, Any]:
    from iiwa_comanip.errors import ConfigError
    from iiwa_comanip.model import RobotModel
    from iiwa_comanip.runtime.config import load_config

    cfg = load_config(args.config, load_paths=False)
    robot = cfg.robot
    if args.arm not in robot.arms:
        raise ConfigError(str(args.config or "robot.toml"), "--arm", args.arm, ", ".join(sorted(robot.arms)))
    return RobotModel.from_config(robot), cfg


def _read_pose_file(path: str, n_joints: int) -> Any:
    import tomllib

    import numpy as np

    from iiwa_comanip.errors import ConfigError, not_utf8_detail

    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ConfigError(path, "(file)", path, "a readable TOML file", str(exc)) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "(syntax)", path, "valid TOML", str(exc)) from None
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "(encoding)", path, "UTF-8 text", not_utf8_detail(exc)) from None
    rows = data.get("q_deg")
    allowed = f"a list of poses, each {n_joints} numbers [deg]"
    if not isinstance(rows, list) or len(rows) < 4:
        raise ConfigError(path, "q_deg", rows, allowed + ", at least 4 poses")
    for i, r in enumerate(rows):
        if not (isinstance(r, list) and len(r) == n_joints
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in r)):
            raise ConfigError(path, f"q_deg[{i}]", r, allowed)
    return np.radians(np.array(rows, dtype=float))


def _fmt_q(q: Any) -> str:
    return ", ".join(f"A{j + 1}={math.degrees(v):.1f}" for j, v in enumerate(q))


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from iiwa_comanip.calib import tool as cal
    from iiwa_comanip.errors import CalibrationError, ConfigError

    model, cfg = _model_and_config(args)
    arm = args.arm
    offsets = not args.no_offsets
    if args.out is None and args.simulated_tool is None and not args.print_plan:
        raise ConfigError("<command line>", "--out", None, "a tool file path (required on the robot)")
    if args.window_s <= 0 or args.max_joint_speed <= 0 or args.timeout_s <= 0 or args.settle_s < 0:
        raise ConfigError("<command line>", "--window-s/--max-joint-speed/--timeout-s/--settle-s",
                          (args.window_s, args.max_joint_speed, args.timeout_s, args.settle_s), "> 0 (settle >= 0)")
    if args.out is not None and not args.force and Path(args.out).exists():
        raise CalibrationError(f"{args.out}: exists; use --force to overwrite (checked before measuring)")
    limits = cal.PlanLimits(min_conditioning=max(cal.PlanLimits().min_conditioning, 2 * cfg.safety.min_conditioning))
    if args.pose_file:
        poses = _read_pose_file(args.pose_file, len(model.q_limits(arm)[0]))
    else:
        poses = cal.plan_poses(model, arm, args.poses, seed=args.plan_seed, offsets=offsets, limits=limits).q
    if args.print_plan:
        print(f"# pose plan for the {arm} arm ({len(poses)} poses), joint angles [deg]; gravity in the TCP frame")
        print("q_deg = [")
        for q in poses:
            g = cal.gravity_in_tcp(model, arm, q) / cal.GRAVITY_M_S2
            print("  [" + ", ".join(f"{math.degrees(v):.2f}" for v in q) + f"],  # g_tcp = [{g[0]:+.2f}, "
                  f"{g[1]:+.2f}, {g[2]:+.2f}]")
        print("]")
        return 0
    collect = dict(window_s=args.window_s, settle_s=args.settle_s, max_joint_speed_rad_s=args.max_joint_speed,
                   pose_tolerance_rad=math.radians(args.pose_tolerance_deg), timeout_s=args.timeout_s)
    measurements = []
    truth = None
    if args.simulated_tool is not None:
        from iiwa_comanip.calib.sources import SimulatedToolArm

        mass, com = parse_simulated_tool(args.simulated_tool)
        truth = (mass, np.array(com))
        sim = SimulatedToolArm(model, arm, mass, com, rate_hz=args.rate_hz, torque_noise_nm=args.noise_nm,
                               max_offset_nm=args.max_offset_nm, rng=np.random.default_rng(args.seed))
        print(f"simulated {arm} arm: tool mass {mass} kg, com {list(com)} m, noise {args.noise_nm} Nm, "
              f"offsets [" + ", ".join(f"{v:+.3f}" for v in sim.offsets_nm) + "] Nm")
        for i, q in enumerate(poses):
            m = cal.collect_pose(sim.move_to(q), target_q=q, label=f"pose {i + 1}/{len(poses)}", **collect)
            measurements.append(m)
            print(f"pose {i + 1:2d}/{len(poses)}: {m.n_used} samples, {m.n_moving} moving and "
                  f"{m.n_outliers} outliers rejected")
    else:
        from iiwa_comanip.calib.sources import ArmLinkSource, open_calibration_receiver

        with open_calibration_receiver(cfg, model.arm_names, args.arm_link_bind, args.arm_link_port) as rx:
            source = ArmLinkSource(rx, arm, timeout_s=5.0)
            for i, q in enumerate(poses):
                label = f"pose {i + 1}/{len(poses)}"
                if args.external_motion:
                    print(f"waiting for the {arm} arm at {label}: {_fmt_q(q)} deg", flush=True)
                else:
                    input(f"move the {arm} arm to {label}: {_fmt_q(q)} deg, let go of it, press Enter when there ")
                m = cal.collect_pose(iter(source), target_q=q, label=label, **collect)
                measurements.append(m)
                print(f"{label}: recorded {m.n_used} samples ({m.n_outliers} outliers dropped)", flush=True)
    est = cal.estimate_tool(model, arm, measurements, estimate_offsets=offsets)
    print(est.summary())
    if truth is not None:
        mass_true, com_true = truth
        dm = est.mass_kg - mass_true
        dc = est.com_m - com_true
        print(f"error: mass {dm * 1e3:+.2f} g ({abs(dm) / mass_true * 100:.3f} %, {abs(dm) / est.mass_std_kg:.1f} "
              f"sigma), com [" + ", ".join(f"{v * 1e3:+.2f}" for v in dc) + f"] mm, |com error|*mass "
              f"{np.linalg.norm(dc) * mass_true * 1e3:.2f} mm*kg")
    if args.out is not None:
        source_text = (f"calibrate-tool, {est.n_poses} poses, "
                       + (f"simulated arm (seed {args.seed:d})" if truth is not None else "arm torque sensors")
                       + (", joint offsets estimated" if offsets else ""))
        path = cal.write_tool_file(args.out, est, arm, force=args.force, source=source_text,
                                   max_com_radius_m=args.max_com_radius)
        print(f"wrote {path}")
    else:
        try:
            cal.check_plausible(est, max_com_radius_m=args.max_com_radius)
        except CalibrationError as exc:
            print(f"note: {exc}")
    return 0

"""``iiwa-comanip simulate``: one run of the daemon's controller against a simulated world."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

HELP = ("simulate one co-manipulation run (the daemon's controller, mock CAN drives, simulated arms, "
        "platform and operator), faster than real time; writes summary.json, trace.csv, run.mcap, figure.png")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--path", required=True, metavar="FILE",
                   help="path file (config/paths/*.toml), or the name of a configured path (e.g. paper_route)")
    p.add_argument("--lane-half-width", type=float, default=None, metavar="D",
                   help="lane half-width d [m], > 0 (default: the config's paths.lane_half_width_m)")
    p.add_argument("--heading-band", type=float, default=None, metavar="DEG",
                   help="heading band: the platform's yaw stays within ±DEG of the path's tangent; 0: off "
                        "(default: the path file's heading_band_deg, else the config's paths.heading_band_deg)")
    p.add_argument("--operator", default="nominal", metavar="KIND",
                   help="nominal (a path-aware subject: knows the path and d), guided (a subject who knows only "
                        "the robot's cues: the projected arrow, the LEDs, the destination once in sight, and "
                        "what the part does) or adversarial (random pushes at the limits in any direction); "
                        "default nominal")
    p.add_argument("--no-arrow", action="store_true",
                   help="guided operator: the projector shows no arrow (the A/B 'arrow cue off')")
    p.add_argument("--destination-profile", default=None, metavar="PROFILE",
                   help="guided operator: the profile it selects on the tablet once the destination is in sight "
                        "(e.g. positioning); default none")
    p.add_argument("--no-twist", action="store_true",
                   help="the operator never turns the part at bends (default: nominal and guided operators do)")
    p.add_argument("--tool-error", default="calibrated", choices=("none", "calibrated", "datasheet"),
                   help="the simulated tools differ from the tool files by a drawn error with the spread of a "
                        "calibration (default), of the tool files' stated uncertainty, or not at all")
    p.add_argument("--arm-link", type=_arm_link, default=(0.005, 0.005), metavar="LATENCY_S,LOSS",
                   help="arm link latency [s] (whole cycles) and datagram loss fraction, e.g. 0.01,0.02; "
                        "default 0.005,0.005")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the subject / adversary and the sensor noise (default 0)")
    p.add_argument("--route", choices=("forward", "reverse"), default="forward", help="direction along the path")
    p.add_argument("--max-time", type=float, default=180.0, metavar="SECONDS",
                   help="bound on the simulated time after Start [s]; reaching it ends with completed: false "
                        "(default 180)")
    p.add_argument("--realtime", action="store_true", help="pace the simulation at the loop rate (wall clock)")
    p.add_argument("--profile", default=None, help="force profile (default: the config's default)")
    p.add_argument("--pose-source", default="plant", metavar="SOURCE",
                   help="what the controller's pose comes from: plant (the simulated localization directly), "
                        "odometry, external or fused (the daemon's [pose] source on the drives' TPDO wheel "
                        "speeds and the simulated localization); default plant")
    p.add_argument("--slip", type=float, default=0.0, metavar="FRACTION",
                   help="wheel slip: fraction of the platform twist lost, in [0, 1) (odometry does not see it); "
                        "default 0")
    p.add_argument("--localization", type=_localization, default=(0.0, None, 0.0),
                   metavar="SIGMA_M,SIGMA_DEG,LATENCY_S",
                   help="localization noise std [m], yaw noise std [deg] and latency [s], e.g. 0.02,1,0.1 "
                        "(external poses at 20 Hz); default no noise, no latency")
    p.add_argument("--warmup", type=float, default=0.0, metavar="SECONDS",
                   help="simulated time the platform stands before Start while the pose source takes its first "
                        "external poses [s] (default 0)")
    p.add_argument("--mcap", choices=("off", "fault", "always"), default="always",
                   help="full-rate MCAP record in the output directory: always (run.mcap, the whole run; default), "
                        "fault (the seconds around each fault), off")
    p.add_argument("--foxglove", metavar="HOST:PORT", default=None,
                   help="serve the run live to Foxglove on this WebSocket address (e.g. 127.0.0.1:8765; off by "
                        "default); combine with --realtime to watch at the loop's pace")
    p.add_argument("--config", type=Path, default=None, help="robot config TOML (default: the shipped one)")
    p.add_argument("--no-figure", action="store_true", help="do not draw figure.png")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory (created)")


def _arm_link(text: str) -> tuple[float, float]:
    """``LATENCY_S,LOSS`` -> two floats (checked by ``SimOptions.validate``)."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        a, b = (float(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected LATENCY_S,LOSS, e.g. 0.01,0.02") from None
    return a, b


def _localization(text: str) -> tuple[float, float, float]:
    """``SIGMA_M,SIGMA_DEG,LATENCY_S`` -> three floats (checked by ``SimOptions.validate``)."""
    parts = text.split(",")
    try:
        if len(parts) != 3:
            raise ValueError
        a, b, c = (float(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected SIGMA_M,SIGMA_DEG,LATENCY_S, e.g. 0.02,1,0.1") from None
    return a, b, c


def progress_bar(total_label: str, quiet: bool) -> tuple[Any, Callable[[float, float, str], None]]:
    """A tqdm bar on stderr (disabled when not a TTY or quiet) and its update callback."""
    from tqdm import tqdm

    bar = tqdm(total=100.0, unit="%", desc=total_label, file=sys.stderr, leave=False,
               disable=quiet or not sys.stderr.isatty(),
               bar_format="{desc} {percentage:3.0f}%|{bar}| {postfix}")
    state = {"pct": 0.0}

    def update(t_s: float, pct: float, ctl_state: str) -> None:
        if pct > state["pct"]:
            bar.update(pct - state["pct"])
            state["pct"] = pct
        bar.set_postfix_str(f"t = {t_s:5.1f} s {ctl_state}", refresh=False)

    return bar, update


def run(args: argparse.Namespace) -> int:
    from iiwa_comanip.errors import require_extra

    require_extra("simulate", "sim", "matplotlib", "tqdm")
    from iiwa_comanip.runtime.config import load_config
    from iiwa_comanip.sim.simulate import SimOptions, simulate

    config = load_config(args.config)
    d = config.paths.lane_half_width_m if args.lane_half_width is None else args.lane_half_width
    options = SimOptions(path=args.path, lane_half_width_m=d, operator=args.operator,
                         seed=args.seed, route=args.route, max_time_s=args.max_time, realtime=args.realtime,
                         profile=args.profile, pose_source=args.pose_source, slip=args.slip,
                         localization_sigma_m=args.localization[0], localization_sigma_yaw_deg=args.localization[1],
                         localization_latency_s=args.localization[2], warmup_s=args.warmup, mcap=args.mcap,
                         foxglove=args.foxglove,
                         arrow=not args.no_arrow, destination_profile=args.destination_profile,
                         twist=not args.no_twist, tool_error=args.tool_error, arm_latency_s=args.arm_link[0],
                         arm_loss=args.arm_link[1], heading_band_deg=args.heading_band)
    options.validate()                     # bad d / operator / time before anything starts
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    bar, update = progress_bar(f"{Path(str(args.path)).stem} {args.route} d={d:g}", args.quiet)
    try:
        result = simulate(config, options, out, progress=update)
    finally:
        bar.close()
    if not args.no_figure:
        from iiwa_comanip.sim.figures import run_figure

        run_figure(result, out / "figure.png")
    status = f"completed in {result.time_s:.2f} s" if result.completed else f"NOT completed ({result.end_state})"
    print(f"{result.path_name} {result.route}, {result.operator}{' ' + result.subject if result.subject else ''}, "
          f"d = {result.lane_half_width_m:g} m, seed {result.seed}: {status}; deviation max "
          f"{result.max_deviation_m:.3f} m, mean {result.mean_deviation_m:.3f} m, std {result.std_deviation_m:.3f} m"
          f"{'' if result.lane_excess_m <= 0.01 else f'; LANE EXCEEDED by {result.lane_excess_m:.3f} m'}"
          f"; at the lane border {result.wall_contact_s:.1f} s; peak push {result.peak_force_n:.0f} N"
          f"; faults: {', '.join(f['code'] for f in result.faults) or 'none'}; "
          f"{result.sim_time_s:.1f} s simulated in {result.wall_time_s:.1f} s")
    if result.pose_source != "plant" or args.slip or args.localization[0] or args.localization[2]:
        print(f"pose ({result.pose_source}): max error {result.max_pose_error_m:.4f} m / "
              f"{result.max_pose_yaw_error_deg:.2f} deg; odometry alone: max drift "
              f"{result.max_odometry_drift_m:.4f} m, "
              f"final {result.final_odometry_drift_m:.4f} m")
    files = ["summary.json", "trace.csv"] + sorted(p.name for p in out.glob("*.mcap")) + (
        [] if args.no_figure else ["figure.png"])
    print(f"results in {out}/ ({', '.join(files)})")
    return 0

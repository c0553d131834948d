"""``iiwa-comanip experiment``: the paper's protocol on the simulator (Tables 1-2, Figure 8) and its A/B tests."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from iiwa_comanip.sim.experiment import RunSpec
    from iiwa_comanip.sim.simulate import SimResult

HELP = ("the paper's experiment on the simulator with cue-following simulated subjects: both routes x d = 0.25 / "
        "0.5 m (Tables 1-2, Figure 8), and with --compare the A/B tests of the paper's claims (same subjects and "
        "seeds on both sides, bootstrap intervals); writes experiment.md, CSV tables and figures")

_COMPARE_NAMES = ("width", "arrow", "arrow-wide", "lane-mode", "profile")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory (created)")
    p.add_argument("--path", default="paper_route", help="path name or file (default paper_route)")
    p.add_argument("--seed", type=int, default=0, help="seed of the subjects (default 0)")
    p.add_argument("--subjects", type=int, default=None,
                   help="number of simulated subjects (default 5, the paper's; 20 with --compare)")
    p.add_argument("--widths", default="0.25,0.5", metavar="D,D",
                   help="the narrow and the wide lane half-width [m] (default 0.25,0.5)")
    p.add_argument("--compare", nargs="?", const="all", default=None, metavar="NAMES",
                   help="also run the A/B comparisons: all (default) or some of "
                        f"{', '.join(_COMPARE_NAMES)}, comma-separated")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="worker processes (default 1; at most the machine's cores, e.g. 2)")
    p.add_argument("--max-time", type=float, default=180.0, metavar="SECONDS", help="per run (default 180)")
    p.add_argument("--no-runs", action="store_true", help="do not write each run's directory (runs/...)")
    p.add_argument("--config", type=Path, default=None, help="robot config TOML (default: the shipped one)")


def _compare_names(text: str | None) -> list[str]:
    from iiwa_comanip.errors import ConfigError

    if text is None:
        return []
    names = list(_COMPARE_NAMES) if text == "all" else [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in _COMPARE_NAMES]
    if bad or not names:
        raise ConfigError("--compare", "compare", text, f"all or names among {', '.join(_COMPARE_NAMES)}")
    return names


def run(args: argparse.Namespace) -> int:
    import os

    from iiwa_comanip.errors import require_extra

    require_extra("experiment", "sim", "matplotlib")
    from iiwa_comanip.errors import ConfigError
    from iiwa_comanip.runtime.config import load_config
    from iiwa_comanip.sim.experiment import run_experiment
    from iiwa_comanip.sim.simulate import LANE_TOLERANCE_M

    try:
        widths = tuple(float(w) for w in args.widths.split(","))
    except ValueError:
        raise ConfigError("--widths", "widths", args.widths, "two comma-separated numbers > 0 [m]") from None
    if len(widths) != 2 or any(not w > 0 for w in widths):
        raise ConfigError("--widths", "widths", args.widths, "two comma-separated numbers > 0 [m]")
    compare = _compare_names(args.compare)
    n_subjects = args.subjects if args.subjects is not None else (20 if compare else 5)
    if n_subjects < 1:
        raise ConfigError("--subjects", "subjects", n_subjects, "an integer >= 1")
    cores = os.cpu_count() or 1
    if not 1 <= args.jobs <= cores:
        raise ConfigError("--jobs", "jobs", args.jobs, f"an integer in [1, {cores}] (this machine's cores)")
    config = load_config(args.config)

    def on_run(n: int, total: int, spec: RunSpec, res: SimResult) -> None:
        if args.quiet:
            return
        done = res.completed and res.time_s is not None
        status = f"{res.time_s:6.2f} s" if done else f"NOT completed ({res.end_state})"
        print(f"[{n:3d}/{total}] {spec.condition:13s} {res.subject:4s} {res.route:7s} d = {res.lane_half_width_m:<4g}: "
              f"{status}, max dev {res.max_deviation_m:.3f} m, mean {res.mean_deviation_m:.3f} m, wall "
              f"{res.wall_contact_s:.1f} s, push {res.peak_force_n:.0f} N ({res.wall_time_s:.1f} s wall)",
              file=sys.stderr, flush=True)

    result = run_experiment(config, args.out, path=args.path, seed=args.seed, n_subjects=n_subjects,
                            widths=widths, max_time_s=args.max_time, compare=compare, jobs=args.jobs,
                            on_run=on_run, keep_runs=not args.no_runs)
    print((args.out / "experiment.md").read_text(encoding="utf-8"))
    files = "table1.csv, table2.csv, runs.csv, experiment.md, figure8.png" + (", compare.csv, compare.png"
                                                                             if compare else "")
    print(f"results in {args.out}/ ({files}{'' if args.no_runs else ', runs/'}); "
          f"{result.wall_time_s / 60.0:.1f} min")
    runs = result.all_runs()
    if any(r.lane_excess_m > LANE_TOLERANCE_M for r in runs):
        return 3
    protocol = list(result.runs["base"].values()) + list(result.runs["wide"].values())
    return 0 if compare or all(r.completed for r in protocol) else 3

"""``iiwa-comanip experiment``: the paper's protocol on the simulator (Tables 1-2, Figure 8)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

HELP = ("the paper's experiment on the simulator: 5 subjects x both routes x d = 0.25 / 0.5 m; writes "
        "table1.csv, table2.csv, experiment.md (ours beside the paper's) and figure8.png")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory (created)")
    p.add_argument("--path", default="paper_route", help="path name or file (default paper_route)")
    p.add_argument("--seed", type=int, default=0, help="seed of the subjects (default 0)")
    p.add_argument("--subjects", type=int, default=5, help="number of simulated subjects (default 5)")
    p.add_argument("--widths", default="0.25,0.5", metavar="D,D", help="lane half-widths [m] (default 0.25,0.5)")
    p.add_argument("--max-time", type=float, default=180.0, metavar="SECONDS", help="per run (default 180)")
    p.add_argument("--config", type=Path, default=None, help="robot config TOML (default: the shipped one)")


def run(args: argparse.Namespace) -> int:
    from iiwa_comanip.errors import require_extra

    require_extra("experiment", "sim", "matplotlib")
    from iiwa_comanip.errors import ConfigError
    from iiwa_comanip.runtime.config import load_config
    from iiwa_comanip.sim.experiment import run_experiment

    try:
        widths = tuple(float(w) for w in args.widths.split(","))
    except ValueError:
        raise ConfigError("--widths", "widths", args.widths, "comma-separated numbers > 0 [m]") from None
    if not widths or any(not w > 0 for w in widths):
        raise ConfigError("--widths", "widths", args.widths, "comma-separated numbers > 0 [m]")
    if args.subjects < 1:
        raise ConfigError("--subjects", "subjects", args.subjects, "an integer >= 1")
    config = load_config(args.config)

    def on_run(n: int, total: int, res: Any) -> None:
        if args.quiet:
            return
        status = f"{res.time_s:6.2f} s" if res.completed else f"NOT completed ({res.end_state})"
        print(f"[{n:2d}/{total}] {res.subject} {res.route:7s} d = {res.lane_half_width_m:<4g}: {status}, "
              f"max dev {res.max_deviation_m:.3f} m, mean {res.mean_deviation_m:.3f} m"
              f" ({res.wall_time_s:.1f} s wall)", file=sys.stderr, flush=True)

    results = run_experiment(config, args.out, path=args.path, seed=args.seed, n_subjects=args.subjects,
                             widths=widths, max_time_s=args.max_time, on_run=on_run)
    print((args.out / "experiment.md").read_text(encoding="utf-8"))
    print(f"results in {args.out}/ (table1.csv, table2.csv, experiment.md, figure8.png, runs/)")
    return 0 if all(r.completed for r in results) else 3

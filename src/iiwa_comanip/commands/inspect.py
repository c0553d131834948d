"""``iiwa-comanip inspect RUN_DIR``: a run's summary, its records, and each fault with the seconds before it.

A run of an older version that has only ``trace.csv`` is converted to ``run.mcap`` first (15 Hz, the
channels the trace holds), so it opens in Foxglove like a new one; ``--no-convert`` leaves it alone.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = ("print a run's summary, its MCAP channels and rates, and each fault with the seconds before it; "
        "converts CSV-only runs of older versions to run.mcap")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run directory (summary.json, trace.csv, *.mcap)")
    p.add_argument("--before", type=float, default=3.0, metavar="SECONDS",
                   help="how far before each fault to show the run (default 3)")
    p.add_argument("--step", type=float, default=0.5, metavar="SECONDS", help="row spacing of that table (default 0.5)")
    p.add_argument("--no-convert", action="store_true", help="do not write run.mcap for a CSV-only run")


def run(args: argparse.Namespace) -> int:
    from iiwa_comanip.errors import ConfigError
    from iiwa_comanip.inspect_run import csv_to_mcap, describe, load_run

    d: Path = args.run_dir
    if not d.is_dir():
        raise ConfigError(str(d), "RUN_DIR", str(d), "an existing run directory")
    if not (args.before > 0 and args.step > 0):
        raise ConfigError("--before/--step", "seconds", f"{args.before}/{args.step}", "numbers > 0")
    run_info = load_run(d)
    if not run_info.mcaps and run_info.trace and not args.no_convert:
        target = csv_to_mcap(d)
        print(f"{d}: CSV-only run (older version): converted trace.csv to {target.name}")
        run_info = load_run(d)
    print(describe(run_info, before_s=args.before, step_s=args.step))
    return 0

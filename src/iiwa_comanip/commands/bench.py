"""``iiwa-comanip bench``: controller step vs raw Pinocchio, loop lateness with mock hardware, CAN bus load.

See :mod:`iiwa_comanip.bench` for what is measured and how. The default run takes about 100 s
(a few seconds of step timing, about 15 s of lane step timing with the 100 000-pose path's
preparation, 3 x 20 s of loop, one child process per rate); ``--quick`` runs each loop for 3 s and
fewer lane cycles. With ``--json`` the only thing on stdout is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HELP = ("benchmark: full controller step vs its raw Pinocchio calls, loop lateness at 200/500/1000 Hz "
        "with mock hardware, CAN bus load, lane step at 10/1000/100000 poses (--json for one JSON object)")


def _rates(text: str) -> tuple[float, ...]:
    try:
        rates = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--rates {text!r}: comma-separated rates in Hz, e.g. 200,500,1000") from None
    if not rates or any(not 10.0 <= r <= 2000.0 for r in rates):
        raise argparse.ArgumentTypeError(f"--rates {text!r}: each rate in [10, 2000] Hz")
    return rates


def _counts(text: str) -> tuple[int, ...]:
    try:
        counts = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--lane-poses {text!r}: comma-separated pose counts, e.g. 10,1000,100000"
                                         ) from None
    if not counts or any(not 10 <= n <= 1_000_000 for n in counts):
        raise argparse.ArgumentTypeError(f"--lane-poses {text!r}: each count in [10, 1000000]")
    return counts


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object instead of tables")
    p.add_argument("--quick", action="store_true", help="3 s per loop rate instead of 20 s, 2000 lane cycles per size")
    p.add_argument("--config", type=Path, default=None, help="robot config TOML (default: the shipped one)")
    p.add_argument("--rates", type=_rates, default=None, metavar="HZ,HZ,...",
                   help="loop rates to run (default 200,500,1000)")
    p.add_argument("--loop-seconds", type=float, default=None, metavar="S",
                   help="duration of each loop run [s] (overrides --quick; default 20)")
    p.add_argument("--step-iterations", type=int, default=None, metavar="N",
                   help="timed iterations of the step and of the raw calls (default 20000)")
    p.add_argument("--lane-poses", type=_counts, default=None, metavar="N,N,...",
                   help="path sizes of the lane step benchmark [poses] (default 10,1000,100000)")
    p.add_argument("--lane-cycles", type=int, default=None, metavar="N",
                   help="timed lane cycles per path size (default 6000, --quick 2000)")
    p.add_argument("--baseline-seconds", type=float, default=0.0, metavar="S",
                   help="before each loop run, run the same loop S seconds with no work (the machine's own "
                        "wake-up jitter); default 0 (off)")
    p.add_argument("--no-realtime", action="store_true",
                   help="skip the real-time setup in the loop runs (default: as [loop.realtime] says)")


def run(args: argparse.Namespace) -> int:
    from iiwa_comanip import bench

    loop_s = args.loop_seconds if args.loop_seconds is not None else (
        bench.QUICK_LOOP_S if args.quick else bench.DEFAULT_LOOP_S)
    if not loop_s > 0.0:
        print(f"iiwa-comanip bench: --loop-seconds {loop_s!r}: a number > 0", file=sys.stderr)
        return 2
    iterations = args.step_iterations if args.step_iterations is not None else bench.DEFAULT_STEP_ITERATIONS
    if iterations < 1:
        print(f"iiwa-comanip bench: --step-iterations {iterations}: at least 1", file=sys.stderr)
        return 2

    lane_cycles = args.lane_cycles if args.lane_cycles is not None else (
        bench.QUICK_LANE_CYCLES if args.quick else bench.DEFAULT_LANE_CYCLES)
    if lane_cycles < 1:
        print(f"iiwa-comanip bench: --lane-cycles {lane_cycles}: at least 1", file=sys.stderr)
        return 2

    def progress(text: str) -> None:
        print(f"bench: {text}", file=sys.stderr, flush=True)

    result = bench.run_bench(args.config, rates_hz=args.rates or bench.DEFAULT_RATES_HZ, loop_s=loop_s,
                             step_iterations=iterations, realtime=False if args.no_realtime else None,
                             baseline_s=max(0.0, args.baseline_seconds), progress=progress,
                             lane_poses=args.lane_poses or bench.LANE_POSES, lane_cycles=lane_cycles)
    if args.json:
        print(json.dumps(result))
    else:
        print(bench.format_report(result))
    return 0

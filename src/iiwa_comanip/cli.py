"""The ``iiwa-comanip`` console script: one subcommand per module in :mod:`iiwa_comanip.commands`."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from iiwa_comanip import __version__
from iiwa_comanip.errors import ComanipError
from iiwa_comanip.logsetup import configure_logging

#: subcommand name -> module under iiwa_comanip.commands (loaded when the parser is built;
#: modules keep heavy imports inside ``run``).
COMMANDS: dict[str, str] = {
    "run": "run",
    "demo": "demo",
    "simulate": "simulate",
    "experiment": "experiment",
    "mock-drives": "mock_drives",
    "sim-arms": "sim_arms",
    "fri-robot": "fri_robot",
    "calibrate-tool": "calibrate_tool",
    "calibrate-arm": "calibrate_arm",
    "teach-path": "teach_path",
    "bench": "bench",
    "twist": "twist",
    "inspect": "inspect",
}


def _verbosity_options(p: argparse.ArgumentParser, default: object) -> None:
    p.add_argument("-v", "--verbose", action="count", default=default,
                   help="more log output (-v debug, -vv also CANopen's NMT chatter)")
    p.add_argument("-q", "--quiet", action="count", default=default,
                   help="less output: -q warnings and errors only (simulate: no progress bar; experiment: no "
                        "per-run lines), -qq errors only")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="iiwa-comanip",
        description="Path-driven dual-arm mobile co-manipulation controller for two KUKA LBR iiwa "
                    "on a Mecanum platform.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    _verbosity_options(parser, 0)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        try:
            module = importlib.import_module(f"iiwa_comanip.commands.{module_name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"iiwa_comanip.commands.{module_name}":
                continue  # not built yet
            raise
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        _verbosity_options(p, argparse.SUPPRESS)      # -v / -q also after the command name
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(args.verbose, args.quiet)   # syslog priorities when stderr is the journal
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except ComanipError as exc:
        print(f"iiwa-comanip {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""``iiwa-comanip run``: the controller service (systemd ``Type=notify``)."""

from __future__ import annotations

import argparse
import errno
from pathlib import Path

#: errors opening the CAN socket that mean "this machine has no such bus": the hint to --hw mock applies
NO_CAN_ERRNOS = (errno.EAFNOSUPPORT, errno.ENODEV)

HELP = "run the co-manipulation controller (the systemd service; --hw mock runs it without a robot)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=None,
                   help="robot config TOML (default: the shipped config/robot.toml)")
    p.add_argument("--hw", choices=("mock", "real"), default=None,
                   help="real: the [can] bus (SocketCAN), the UDP arm link, LEDs and audio as configured "
                        "([leds] backend, [audio] backend); mock: emulated drives on a virtual CAN bus, simulated "
                        "arms and platform, recording LEDs and audio (default: real; on a machine without the "
                        "robot's CAN interface the error says so and points to --hw mock)")
    p.add_argument("--arms", choices=("udp", "fri"), default=None,
                   help="where the arm samples come from: udp (the arm link, [arm_link] bind_host/port) or fri "
                        "(KUKA FRI sessions with the Sunrise controllers, [arm_link.fri]; with --hw mock: to real "
                        "robots or to 'iiwa-comanip fri-robot'); default: [arm_link] protocol with --hw real, "
                        "the simulated arms with --hw mock")
    p.add_argument("--ui-bind", metavar="HOST:PORT", default=None,
                   help="serve the operator interface here instead of the config's ui.bind_host:ui.port "
                        "(the token comes from the config or $IIWA_COMANIP_UI_TOKEN)")
    p.add_argument("--no-ui", action="store_true", help="do not start the operator interface")
    p.add_argument("--no-realtime", action="store_true", help="skip the real-time setup (SCHED_FIFO, mlockall)")
    p.add_argument("--run-dir", type=Path, default=None,
                   help="write the trace and summary here (default: a new directory under recorder.directory, "
                        "else $STATE_DIRECTORY/runs under systemd, else ./runs)")
    p.add_argument("--max-time", type=float, default=None, metavar="SECONDS",
                   help="stop by itself after this long (controlled stop, exit 0; 3 if the run's record could "
                        "not be written)")
    p.add_argument("--mcap", choices=("off", "fault", "always"), default=None,
                   help="full-rate MCAP record in the run directory (default: recorder.mcap, 'fault' on the robot: "
                        "the seconds before and after each fault; 'always': the whole run as run.mcap)")
    p.add_argument("--foxglove", metavar="HOST:PORT", default=None,
                   help="serve the live channels to Foxglove over WebSocket on HOST:PORT (':8765' or '8765' = "
                        "loopback; off by default); the server runs on its own threads and never waits the loop")
    p.add_argument("--inject", action="append", default=[], metavar="KIND@SECONDS",
                   help="--hw mock only: inject a fault SECONDS after READY, for tests and demos; KIND is one of "
                        "arm-link-cut, arm-link-garbage, drive-fault (EMCY on the second drive), drive-silent, "
                        "push (a constant 60 N push on the part); may be repeated")


def run(args: argparse.Namespace) -> int:
    from iiwa_comanip.errors import CanOpenError, ConfigError, HardwareError
    from iiwa_comanip.runtime.config import load_config
    from iiwa_comanip.runtime.daemon import Daemon, DaemonOptions
    from iiwa_comanip.runtime.hardware import RealHardware
    from iiwa_comanip.runtime.interfaces import HardwareFactory
    from iiwa_comanip.sim.mock_hardware import INJECTIONS, Injector, MockHardware

    injections = []
    for item in args.inject:
        kind, sep, when = item.partition("@")
        try:
            t = float(when) if sep else 0.0
        except ValueError:
            t = -1.0
        if kind not in INJECTIONS or not t >= 0.0:
            raise ConfigError("--inject", "inject", item, f"KIND@SECONDS with KIND in {', '.join(INJECTIONS)}")
        injections.append((kind, t))
    config = load_config(args.config)
    mode = args.hw or "real"
    if injections and mode != "mock":
        raise HardwareError("--inject works only with --hw mock")
    realtime = False if args.no_realtime else None
    hardware: HardwareFactory = (MockHardware(arms=args.arms) if mode == "mock"
                                 else RealHardware(arms=args.arms, realtime=realtime))
    options = DaemonOptions(hardware=hardware, ui_bind=args.ui_bind, ui=False if args.no_ui else None,
                            realtime=False if args.no_realtime else None, max_time_s=args.max_time,
                            run_dir=args.run_dir, on_cycle=Injector(tuple(injections)) if injections else None,
                            mcap=args.mcap, foxglove=args.foxglove)
    try:
        return Daemon(config, options).run()
    except CanOpenError as exc:
        if args.hw is None and exc.errno in NO_CAN_ERRNOS:    # --hw not given, and no robot bus here
            raise CanOpenError(exc.interface, exc.channel, f"{exc.reason}. No robot here? "
                               "`iiwa-comanip run --hw mock` runs the same service on mock drives", exc.errno) from exc
        raise

"""``iiwa-comanip mock-drives``: four emulated CiA 402 wheel drives on a CAN interface.

Runs until SIGTERM or SIGINT, then stops the drives (heartbeats end) and exits 0. Prints
``mock-drives: ready ...`` on stdout once the drives have booted, for scripts to wait on.
"""

from __future__ import annotations

import argparse

HELP = "emulate the four CiA 402 wheel drives on a CAN bus (e.g. socketcan vcan0) until SIGTERM"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--interface", default="socketcan", help="python-can interface (default socketcan)")
    parser.add_argument("--channel", default="vcan0", help="CAN channel (default vcan0)")
    parser.add_argument("--bitrate", type=int, default=None, help="bitrate [bit/s] (default: the config's)")
    parser.add_argument("--nodes", default=None, help="node ids in wheel order FL,FR,RR,RL (default 1,2,3,4)")
    parser.add_argument("--config", default=None,
                        help="TOML file with a [drives] table (DriveConfig fields); default: built-in defaults")
    parser.add_argument("--eds", default=None, help="EDS file (default: the shipped hw/canopen/wheel_drive.eds)")
    parser.add_argument("--tick", type=float, default=0.002, help="emulation tick [s] (default 0.002)")


def _load_config(args: argparse.Namespace):  # -> DriveConfig
    import tomllib

    from iiwa_comanip.errors import ConfigError, not_utf8_detail
    from iiwa_comanip.hw.drives import DriveConfig

    data: dict = {}
    source = "<command line>"
    if args.config:
        source = str(args.config)
        try:
            with open(args.config, "rb") as f:
                data = dict(tomllib.load(f).get("drives", {}))
        except OSError as exc:
            raise ConfigError(source, "drives", None, "a readable TOML file", str(exc)) from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(source, "drives", None, "valid TOML", str(exc)) from exc
        except UnicodeDecodeError as exc:
            raise ConfigError(source, "(encoding)", None, "UTF-8 text", not_utf8_detail(exc)) from None
    if args.nodes:
        try:
            data["node_ids"] = tuple(int(x, 0) for x in args.nodes.split(","))
        except ValueError as exc:
            raise ConfigError(source, "--nodes", args.nodes, "comma-separated node ids, e.g. 1,2,3,4") from exc
    if args.bitrate:
        data["bitrate"] = args.bitrate
    return DriveConfig.from_mapping(data, source)


def run(args: argparse.Namespace) -> int:
    import logging
    import signal
    import threading

    import can

    from iiwa_comanip.errors import CanBusError
    from iiwa_comanip.hw.mock_drives import MockDrives

    if getattr(args, "verbose", 0) < 2:
        logging.getLogger("canopen").setLevel(logging.WARNING)   # canopen logs every NMT/SDO at INFO
    config = _load_config(args)
    try:
        bus = can.Bus(interface=args.interface, channel=args.channel, bitrate=config.bitrate)
    except (can.CanError, OSError, ValueError) as exc:
        raise CanBusError(f"{args.interface}:{args.channel}", f"cannot open: {exc}") from exc
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
    mock = MockDrives(bus, config, args.eds, tick_s=args.tick)
    try:
        mock.start()
        nodes = ",".join(str(n) for n in config.node_ids)
        print(f"mock-drives: ready nodes={nodes} on {args.interface}:{args.channel} "
              f"({config.bitrate} bit/s)", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        mock.stop()
        bus.shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("mock-drives: stopped", flush=True)
    return 0

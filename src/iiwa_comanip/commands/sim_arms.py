"""``iiwa-comanip sim-arms``: simulated arms streaming to the daemon's UDP arm link.

Bring-up without the arms: run ``iiwa-comanip run --hw real`` against the real (or mock) wheel
drives and let this command stand in for the two iiwa controllers. Every ``1 / --rate`` seconds it
sends one datagram per arm (``hw/armlink.md``) to ``--host:--port`` (default: the config's
``[arm_link]``), exactly what the real arms send:

* ``q``: each arm's holding pose (``model.hold_q``), the arms do not move;
* ``tau = g(q) - J(q)^T W_tcp``: the weights of the config's tools and of the part, plus an
  optional constant operator push ``--push FX,FY,TZ`` ([N, N, N·m], base frame, at the middle of
  the part) shared by the two grasps (:class:`iiwa_comanip.sim.arms.SimulatedArms`).

The daemon then estimates ``(FX, FY, TZ)`` from the torques as it would on the robot. Runs until
SIGTERM or SIGINT (or ``--seconds``), then exits 0. Prints ``sim-arms: streaming ...`` on stdout
once the first samples are sent, for scripts to wait on, and ``sim-arms: stopped ...`` at the end.
"""

from __future__ import annotations

import argparse
import math

HELP = ("stream simulated arm samples (holding pose, the config's tools, optional constant push) to the "
        "daemon's UDP arm link until SIGTERM: bring-up and HIL tests of 'iiwa-comanip run' without the arms")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None,
                        help="robot config TOML: arms, tools, [arm_link] (default: the shipped config/robot.toml)")
    parser.add_argument("--host", default=None,
                        help="daemon address (default: the config's arm_link.bind_host; 127.0.0.1 for 0.0.0.0)")
    parser.add_argument("--port", type=int, default=None, help="daemon UDP port (default: the config's arm_link.port)")
    parser.add_argument("--rate", type=float, default=None, metavar="HZ",
                        help="samples per second per arm (default: the config's loop.rate_hz)")
    parser.add_argument("--push", default="0,0,0", metavar="FX,FY,TZ",
                        help="constant operator wrench on the part [N, N, N·m], base frame (default 0,0,0)")
    parser.add_argument("--noise-nm", type=float, default=0.0,
                        help="white joint torque noise std [N·m] (default 0)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the torque noise (default 0)")
    parser.add_argument("--seconds", type=float, default=None, metavar="S",
                        help="stop by itself after this long [s] (default: run until SIGTERM/SIGINT)")


def parse_push(text: str) -> tuple[float, float, float]:
    """``"FX,FY,TZ"`` -> three finite floats; :class:`~iiwa_comanip.errors.ConfigError` naming ``--push``."""
    from iiwa_comanip.errors import ConfigError

    allowed = "FX,FY,TZ: three finite numbers [N, N, N·m], e.g. 20,0,0"
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError("<command line>", "--push", text, allowed) from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ConfigError("<command line>", "--push", text, allowed)
    return values[0], values[1], values[2]


def _positive(name: str, value: float | None) -> None:
    from iiwa_comanip.errors import ConfigError

    if value is not None and not (math.isfinite(value) and value > 0.0):
        raise ConfigError("<command line>", name, value, "a finite number > 0")


def run(args: argparse.Namespace) -> int:
    import signal
    import threading
    import time

    import numpy as np

    from iiwa_comanip.errors import ConfigError
    from iiwa_comanip.hw.armlink import ArmLinkSender
    from iiwa_comanip.model import RobotModel
    from iiwa_comanip.runtime.config import load_config
    from iiwa_comanip.runtime.loop import RateLoop
    from iiwa_comanip.sim.arms import PartParams, SimulatedArms

    push = parse_push(args.push)
    _positive("--rate", args.rate)
    _positive("--seconds", args.seconds)
    if not (math.isfinite(args.noise_nm) and args.noise_nm >= 0.0):
        raise ConfigError("<command line>", "--noise-nm", args.noise_nm, "a finite number >= 0 [N·m]")
    config = load_config(args.config)
    host = args.host or config.arm_link.bind_host
    if host in ("0.0.0.0", ""):
        host = "127.0.0.1"
    port = config.arm_link.port if args.port is None else args.port
    if not 1 <= port <= 65535:
        raise ConfigError("<command line>", "--port", port, "1..65535")
    rate_hz = float(args.rate or config.loop.rate_hz)

    model = RobotModel.from_config(config.robot)   # the daemon's model and holding poses
    arms = SimulatedArms(model, config.tools, PartParams(), torque_noise_nm=args.noise_nm,
                         rng=np.random.default_rng(args.seed) if args.noise_nm > 0 else None)
    names = tuple(config.robot.arms)                    # the receiver's arm ids: index in this order
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
    sender = ArmLinkSender(host, port, arms=names)
    loop = RateLoop(rate_hz, sleep=stop.wait, busy_wait_s=0.0)   # a signal ends the wait at once
    t_end = math.inf if args.seconds is None else args.seconds
    seq = 0
    try:
        for tick in loop:
            if stop.is_set() or tick.index * loop.period_s >= t_end:
                break
            seq += 1
            stamp = time.monotonic()
            for arm, (q, tau) in arms.sample(push).items():
                sender.send(arm, seq, stamp, q, tau)
            if seq == 1:
                print(f"sim-arms: streaming {','.join(names)} to {host}:{port} at {rate_hz:g} Hz, push "
                      f"({push[0]:g}, {push[1]:g}, {push[2]:g}) [N, N, N·m]", flush=True)
    finally:
        sender.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(f"sim-arms: stopped after {seq} samples per arm ({sender.send_errors} send errors)", flush=True)
    return 0


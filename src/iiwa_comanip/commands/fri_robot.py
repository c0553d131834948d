"""``iiwa-comanip fri-robot``: two emulated Sunrise controllers speaking KUKA FRI to the daemon.

Stands in for the two iiwa arms when the daemon runs with ``[arm_link] protocol = "fri"`` or
``run --hw mock --arms fri``: from the config it takes the client's address and ports
(``[arm_link.fri] bind_host``, ``left_port``, ``right_port``), the addresses to send from
(``left_robot_host``, ``right_robot_host``: addresses of this machine, e.g. 127.0.0.1), the load data of
the Sunrise side (``sunrise_load``), the arms, tools and model. The physics are those of ``sim-arms``
(holding pose, tools, part, optional push); the FRI side is :mod:`iiwa_comanip.sim.fri_robot`: session
states, quality from the client's answers, every command checked (``violations``).

``--inject KIND@SECONDS[:ARM]`` (repeatable; ARM default left) applies a fault SECONDS after the start:
``safety-stop``, ``quality-drop``, ``silence``, ``session-idle``. On standard input, one command per line
(for scripts): ``inject KIND [ARM]``, ``clear [ARM]``, ``push FX,FY,TZ``, ``status`` (one JSON line on
stdout), ``quit``. Prints ``fri-robot: sending ...`` once the first messages are out, and at the end
``fri-robot: stopped ...`` and the final status as one JSON line. Runs until SIGTERM/SIGINT, ``quit``
or ``--seconds``; exits 0.
"""

from __future__ import annotations

import argparse
from typing import Any

HELP = ("emulate both arms' Sunrise controllers over KUKA FRI (session states, quality, fault injection) "
        "from the simulated arms, for 'run' with [arm_link] protocol = \"fri\" or 'run --hw mock --arms fri'")

_MODES = ("position", "torque", "wrench")
_CONTROL = ("position", "joint_impedance", "cartesian_impedance")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None,
                        help="robot config TOML: arms, tools, [arm_link.fri] (default: the shipped config/robot.toml)")
    parser.add_argument("--send-period-ms", type=int, default=5, metavar="MS",
                        help="FRI send period [ms], 1..100 (default 5)")
    parser.add_argument("--receive-multiplier", type=int, default=1, metavar="N",
                        help="the client answers every N-th message (default 1)")
    parser.add_argument("--command-mode", choices=_MODES, default="position",
                        help="client command mode of the emulated application (default position)")
    parser.add_argument("--control-mode", choices=_CONTROL, default="joint_impedance",
                        help="control mode reported (default joint_impedance)")
    parser.add_argument("--client-host", default=None,
                        help="the daemon's address (default: [arm_link.fri] bind_host; 127.0.0.1 for 0.0.0.0)")
    parser.add_argument("--ports", default=None, metavar="LEFT,RIGHT",
                        help="the daemon's FRI ports (default: [arm_link.fri] left_port, right_port)")
    parser.add_argument("--robot-host", default=None, metavar="HOST",
                        help="send both arms from this address (default: [arm_link.fri] left_robot_host, "
                             "right_robot_host)")
    parser.add_argument("--push", default="0,0,0", metavar="FX,FY,TZ",
                        help="constant operator wrench on the part [N, N, N·m], base frame (default 0,0,0)")
    parser.add_argument("--noise-nm", type=float, default=0.0, help="white joint torque noise std [N·m] (default 0)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the torque noise (default 0)")
    parser.add_argument("--quality-window", type=float, default=0.25, metavar="S",
                        help="window of the quality computation [s] (default 0.25)")
    parser.add_argument("--answer-deadline-ms", type=float, default=None, metavar="MS",
                        help="an answer later than this counts as missed (default: receive multiplier x send period, "
                             "as the robot; more for test rigs under software emulation)")
    parser.add_argument("--seconds", type=float, default=None, metavar="S",
                        help="stop by itself after this long [s] (default: until SIGTERM/SIGINT or 'quit')")
    parser.add_argument("--inject", action="append", default=[], metavar="KIND@SECONDS[:ARM]",
                        help="fault injection: safety-stop, quality-drop, silence or session-idle, SECONDS after the "
                             "start, on ARM (default left); may be repeated")


def parse_inject(item: str, arms: tuple[str, ...]) -> tuple[str, float, str]:
    """``KIND@SECONDS[:ARM]`` -> ``(kind, seconds, arm)``; ConfigError naming ``--inject``."""
    import math

    from iiwa_comanip.errors import ConfigError
    from iiwa_comanip.sim.fri_robot import INJECTIONS

    allowed = f"KIND@SECONDS[:ARM], KIND in {', '.join(INJECTIONS)}, SECONDS >= 0, ARM in {', '.join(arms)}"
    kind, sep, rest = item.partition("@")
    when, _, arm = rest.partition(":")
    try:
        t = float(when)
    except ValueError:
        t = math.nan
    arm = arm or arms[0]
    if kind not in INJECTIONS or not sep or not (math.isfinite(t) and t >= 0.0) or arm not in arms:
        raise ConfigError("<command line>", "--inject", item, allowed)
    return kind, t, arm


def run(args: argparse.Namespace) -> int:
    import json
    import math
    import queue
    import signal
    import sys
    import threading

    import numpy as np

    from iiwa_comanip.commands.sim_arms import parse_push
    from iiwa_comanip.errors import ConfigError
    from iiwa_comanip.hw.fri import ClientCommandMode, ControlMode
    from iiwa_comanip.model import RobotModel
    from iiwa_comanip.runtime.config import load_config
    from iiwa_comanip.sim.arms import PartParams, SimulatedArms
    from iiwa_comanip.sim.fri_robot import Endpoint, FriRobot, FriRobotParams

    push = parse_push(args.push)
    if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 0):
        raise ConfigError("<command line>", "--seconds", args.seconds, "a finite number > 0")
    if not (math.isfinite(args.noise_nm) and args.noise_nm >= 0.0):
        raise ConfigError("<command line>", "--noise-nm", args.noise_nm, "a finite number >= 0 [N·m]")
    config = load_config(args.config)
    arm_names = tuple(config.robot.arms)
    if set(arm_names) != {"left", "right"}:
        raise ConfigError(str(config.file), "robot.arms", list(arm_names), "arms named left and right (FRI ports)")
    injections = [parse_inject(i, arm_names) for i in args.inject]
    f = config.arm_link.fri
    params = FriRobotParams(send_period_ms=args.send_period_ms, receive_multiplier=args.receive_multiplier,
                            control_mode=ControlMode[args.control_mode.upper()],
                            client_command_mode=ClientCommandMode[args.command_mode.upper()],
                            sunrise_load=f.sunrise_load, quality_window_s=args.quality_window,
                            answer_deadline_ms=args.answer_deadline_ms)
    client = args.client_host or f.bind_host
    if client in ("0.0.0.0", ""):
        client = "127.0.0.1"
    ports = (f.left_port, f.right_port)
    if args.ports is not None:
        try:
            lp, rp = (int(v) for v in args.ports.split(","))
        except ValueError:
            lp = rp = 0
        if not (1 <= lp <= 65535 and 1 <= rp <= 65535):
            raise ConfigError("<command line>", "--ports", args.ports, "LEFT,RIGHT: two UDP ports in 1..65535")
        ports = (lp, rp)
    hosts = (args.robot_host, args.robot_host) if args.robot_host else (f.left_robot_host, f.right_robot_host)
    endpoints = [Endpoint("left", hosts[0], client, ports[0]), Endpoint("right", hosts[1], client, ports[1])]
    model: Any = RobotModel.from_config(config.robot)
    arms = SimulatedArms(model, config.tools, PartParams(), torque_noise_nm=args.noise_nm,
                         rng=np.random.default_rng(args.seed) if args.noise_nm > 0 else None)
    robot = FriRobot(arms, model, endpoints, params, push=push)

    commands: queue.SimpleQueue[str] = queue.SimpleQueue()

    def read_stdin() -> None:
        for line in sys.stdin:
            commands.put(line.strip())
        commands.put("eof")

    threading.Thread(target=read_stdin, name="fri-robot-stdin", daemon=True).start()

    def say(obj: Any) -> None:
        print(json.dumps(obj), flush=True)

    def on_idle(r: FriRobot) -> None:
        while True:
            try:
                line = commands.get_nowait()
            except queue.Empty:
                return
            words = line.split()
            if not words or words[0] == "eof":
                continue
            cmd, rest = words[0], words[1:]
            try:
                if cmd == "quit":
                    r.stop()
                elif cmd == "status":
                    say(r.status())
                elif cmd == "inject" and rest:
                    arm = rest[1] if len(rest) > 1 else arm_names[0]
                    r.controllers[arm].inject(rest[0])
                    say({"ok": line})
                elif cmd == "clear":
                    for arm in (rest or list(r.controllers)):
                        r.controllers[arm].clear()
                    say({"ok": line})
                elif cmd == "push" and rest:
                    r.push = parse_push(rest[0])
                    say({"ok": line})
                else:
                    say({"error": f"unknown command {line!r}: inject KIND [ARM], clear [ARM], push FX,FY,TZ, "
                                  "status, quit"})
            except (ConfigError, KeyError) as exc:
                say({"error": f"{line!r}: {exc}"})

    def on_start(r: FriRobot) -> None:
        dest = ", ".join(f"{e.arm} {e.robot_host} -> {e.client_host}:{e.client_port}" for e in endpoints)
        print(f"fri-robot: sending {','.join(arm_names)} every {params.send_period_ms} ms ({dest}), push "
              f"({push[0]:g}, {push[1]:g}, {push[2]:g}) [N, N, N·m], sunrise_load {params.sunrise_load}",
              flush=True)

    previous = {sig: signal.signal(sig, lambda *_: robot.stop()) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        robot.run(math.inf if args.seconds is None else args.seconds, injections=injections, on_idle=on_idle,
                  on_start=on_start)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        robot.close()
    status = robot.status()
    print(f"fri-robot: stopped after {robot.ticks} periods", flush=True)
    say(status)
    return 0

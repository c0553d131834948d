"""``iiwa-comanip demo``: the main job on the embedded default configuration.

The daemon (``iiwa-comanip run --hw mock``: the CANopen master with four mock CiA 402 drives on a
virtual CAN bus, simulated arms on the UDP arm link, the simulated platform) with a nominal simulated
operator carrying the part along the first shipped path (forward, d = the config's default), the
operator interface on localhost, a Start issued once the daemon is READY, a live one-line status
(rewritten in place on a terminal, a plain line about every second otherwise), and a summary at the
end. It ends a second after ARRIVED (or after a fault / cancel), or at ``--max-time``.

Unlike ``simulate``, this runs in real time on the wall clock: it is the daemon itself.
Deviation in the status and the summary is the TRUE platform position's distance to the path; the
final distance is the TRUE position's distance to the path's last pose at the end (``summary.json``
holds the controller's, from the pose it was given).
"""

from __future__ import annotations

import argparse
import errno
import logging
import math
import socket
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:
    from iiwa_comanip.layers.path import Path as RoutePath
    from iiwa_comanip.runtime.daemon import Runtime
    from iiwa_comanip.ui.bridge import UiBridge

HELP = ("the main job: the daemon with mock drives, simulated arms and a simulated operator carrying the "
        "part along the first shipped path, the UI on localhost, a live status line and a summary")

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--max-time", type=float, default=90.0, metavar="SECONDS",
                   help="stop after this long in any case (default 90)")
    p.add_argument("--no-ui", action="store_true", help="do not start the operator interface")
    p.add_argument("--ui-bind", metavar="HOST:PORT", default=None,
                   help="serve the operator interface here (default: the config's ui.bind_host:ui.port, "
                        "127.0.0.1:8080; 0.0.0.0:8080 to reach it from a tablet, with a real token in "
                        "$IIWA_COMANIP_UI_TOKEN)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated operator (default 0)")
    p.add_argument("--heading-band", type=float, default=None, metavar="DEG",
                   help="start with the heading band: the yaw stays within ±DEG of the path's tangent (the "
                        "simulated operator then turns the part at bends); default: the path's / config's")
    p.add_argument("--config", type=Path, default=None, help="robot config TOML (default: the shipped one)")
    p.add_argument("--run-dir", type=Path, default=None,
                   help="trace, summary and run.mcap here (default: a new directory under the recorder directory)")
    p.add_argument("--mcap", choices=("off", "fault", "always"), default="always",
                   help="full-rate MCAP record: always (run.mcap, default), fault, off")
    p.add_argument("--foxglove", metavar="HOST:PORT", default=None,
                   help="also serve the run live to Foxglove over WebSocket (e.g. 127.0.0.1:8765; off by default)")


def port_problem(host: str, port: int) -> str | None:
    """Why the operator interface could not listen on ``host:port`` now, or None if it can.

    The probe binds the way the UI server does (``SO_REUSEADDR``), so connections an earlier run left
    in TIME_WAIT do not count as "in use": only a program listening there, or a host / port this
    machine cannot bind, is a problem."""
    if port == 0:
        return None
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return (f"another program listens on port {port} of {host} (an earlier demo or daemon still "
                        f"running? `ss -ltnp 'sport = :{port}'` shows which)")
            if exc.errno == errno.EACCES:
                return f"port {port} needs privileges on this machine"
            return f"cannot listen on {host}:{port}: {exc.strerror or exc}"
    return None


class StatusLine:
    """The live status: rewritten in place on a TTY (10 Hz), a plain line every second otherwise.

    Also scores the run on the TRUE pose of the simulated platform (15 Hz samples), and tells the
    daemon to stop (:meth:`done`, the daemon's ``stop_when``) one second after ARRIVED, a fault or
    a cancel.
    """

    def __init__(self, path: RoutePath, stream: TextIO | None = None, settle_s: float = 1.0,
                 ui_wanted: bool = True) -> None:
        self.path = path
        # sys.stdout now, not when the module was imported (a test's captured stream may be closed since)
        self.stream = stream if stream is not None else sys.stdout
        self.ui_wanted = ui_wanted
        self.tty = self.stream.isatty()
        self.period_s = 0.1 if self.tty else 1.0
        self.settle_s = settle_s
        self._next_print = 0.0
        self._next_sample = 0.0
        self.devs: list[float] = []
        self.max_dev = 0.0
        self.t_start: float | None = None
        self.t_arrived: float | None = None
        self.t_end: float | None = None
        self.end_state = ""
        self.final_distance_m = math.nan        #: TRUE position to the last pose of the path [m], latest
        self.stop_requested = False
        self.ui_url_shown = False
        self.width = 0

    def __call__(self, runtime: Runtime, t: float) -> None:
        from iiwa_comanip.runtime.controller import ControllerState
        from iiwa_comanip.sim.mock_hardware import MockWorld

        ctl = runtime.controller
        out = runtime.last
        world = runtime.hw.world
        state = ctl.state
        if not self.ui_url_shown:
            self.ui_url_shown = True
            self.show_ui(runtime.ui)
        if state is ControllerState.COMANIPULATING and self.t_start is None:
            self.t_start = t
        dev = math.nan
        if isinstance(world, MockWorld):
            x, y, _ = world.plant.true_pose
            dev = self.path.distance_to(x, y)
            self.final_distance_m = math.hypot(x - self.path.poses[-1][0], y - self.path.poses[-1][1])
            if self.t_start is not None and self.t_end is None:
                self.max_dev = max(self.max_dev, dev)
                if t >= self._next_sample:
                    self._next_sample = t + 1.0 / 15.0
                    self.devs.append(dev)
        if self.t_end is None and self.t_start is not None and state in (
                ControllerState.ARRIVED, ControllerState.FAULT, ControllerState.CANCELLED):
            self.t_end = t
            self.end_state = state.value
            if state is ControllerState.ARRIVED:
                self.t_arrived = t
        if self.t_end is not None and not self.stop_requested and t - self.t_end >= self.settle_s:
            self.stop_requested = True
        if t >= self._next_print and out is not None:
            self._next_print = t + self.period_s
            vx, vy, _ = out.twist_cmd
            forces = " ".join(f"{a} {math.hypot(f[0], f[1]):4.1f} N" for a, f in out.forces_n.items())
            text = (f"{t:6.1f} s  {state.value:<14s} {100 * out.progress:5.1f} %  dev {dev:5.3f} m  "
                    f"speed {math.hypot(vx, vy):4.2f} m/s  {forces}")
            if ctl.fault is not None:
                text += f"  fault {ctl.fault.code.value}: {ctl.fault.message}"
            self._line(text)

    def show_ui(self, ui: UiBridge | None) -> None:
        """Where the operator interface is, with the tablet's token, and what each page is for."""
        if ui is not None and ui.url:
            self._line("operator interface (open in a browser on this machine):", final=True)
            self._line(f"  tablet     {ui.tablet_url}", final=True)
            self._line("             the operator's screen: Start, Cancel, the map; the token in the link "
                       "authorizes its commands", final=True)
            self._line(f"  projector  {ui.url}/projector", final=True)
            self._line("             the arrow projected on the floor in front of the robot", final=True)
        elif self.ui_wanted:
            self._line("operator interface: not running (the warning above says why)", final=True)

    def _line(self, text: str, final: bool = False) -> None:
        if self.tty:
            pad = max(0, self.width - len(text))
            self.stream.write("\r" + text + " " * pad + ("\n" if final else ""))
            self.width = 0 if final else len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def done(self, runtime: Runtime, t: float) -> bool:
        """The daemon's ``stop_when``: true once the run is over (and shown for a second)."""
        return self.stop_requested

    def finish(self) -> None:
        if self.tty and self.width:
            self.stream.write("\n")
            self.stream.flush()
            self.width = 0


def run(args: argparse.Namespace) -> int:
    from iiwa_comanip.errors import ConfigError
    from iiwa_comanip.runtime.config import load_config
    from iiwa_comanip.runtime.daemon import Daemon, DaemonOptions
    from iiwa_comanip.runtime.recorder import default_runs_dir, make_run_dir
    from iiwa_comanip.sim.mock_hardware import MockHardware
    from iiwa_comanip.sim.operator import NominalOperator, draw_subjects
    from iiwa_comanip.ui.bridge import parse_bind

    if not (math.isfinite(args.max_time) and args.max_time > 0):
        raise ConfigError("--max-time", "max_time", args.max_time, "a finite number > 0 [s]")
    if not args.verbose:
        logging.getLogger().setLevel(logging.WARNING)     # the status line is the output
    config = load_config(args.config)
    paths = config.paths.paths
    if not paths:
        raise ConfigError(str(config.file), "paths.directory", config.paths.directory, "a directory with path files")
    name = sorted(paths)[0]              # the daemon's mock platform starts at the first pose of this one
    path = paths[name]
    d = float(config.paths.lane_half_width_m)
    profile = config.default_profile
    subject = draw_subjects(args.seed, 1)[0]
    run_dir = args.run_dir or make_run_dir(config.recorder.directory or default_runs_dir(), "demo")

    def options() -> DaemonOptions:
        operator = NominalOperator(subject, path, d,
                                   admittance_m_s_per_n=profile.max_speed_m_s / (2.0 * profile.max_force_n),
                                   twist=args.heading_band is not None and args.heading_band > 0.0)
        ui_bind = args.ui_bind
        host, port = parse_bind(ui_bind) if ui_bind else (config.ui.bind_host, config.ui.port)
        problem = None if args.no_ui else port_problem(host, port)
        if problem is not None:
            print(f"demo: the operator interface cannot use port {port}: {problem}; "
                  "it goes on a free port instead (below)", file=sys.stderr, flush=True)
            ui_bind = f"[{host}]:0" if ":" in host else f"{host}:0"
        return DaemonOptions(hardware=MockHardware(operator), ui=False if args.no_ui else None, ui_optional=True,
                             ui_bind=ui_bind, realtime=False, max_time_s=args.max_time, run_dir=run_dir,
                             on_cycle=status, stop_when=status.done, mcap=args.mcap, foxglove=args.foxglove,
                             auto_start={"path": name, "route": "forward", "lane_half_width_m": d,
                                         **({} if args.heading_band is None
                                            else {"heading_band_deg": float(args.heading_band)})})

    print(f"demo: path {name} forward, d = {d:g} m, simulated operator {subject.name} (seed {args.seed}), "
          f"mock drives on a virtual CAN bus; up to {args.max_time:g} s")
    status = StatusLine(path, ui_wanted=not args.no_ui)
    t0 = time.monotonic()
    try:
        daemon = Daemon(config, options())
        rc = daemon.run()
    finally:
        status.finish()
    wall = time.monotonic() - t0
    devs = status.devs
    mean = sum(devs) / len(devs) if devs else math.nan
    summary = daemon.summary
    faults = []
    if summary is not None:
        faults = summary.extra.get("faults", [])
    if status.t_arrived is not None and status.t_start is not None:
        outcome = f"ARRIVED in {status.t_arrived - status.t_start:.1f} s"
    elif status.end_state:
        outcome = f"ended in {status.end_state}"
    else:
        outcome = f"not finished within {args.max_time:g} s"
    fault_text = "; ".join(f"{f.get('code')}: {f.get('message')}" for f in faults) or "none"
    print(f"summary: {outcome}; deviation of the true platform position: max {status.max_dev:.3f} m, "
          f"mean {mean:.3f} m (d = {d:g} m); final distance to the destination {status.final_distance_m:.3f} m "
          f"(arrival radius {config.paths.arrival_radius_m:g} m); faults: {fault_text}")
    files = sorted(p.name for p in Path(run_dir).iterdir()) if Path(run_dir).is_dir() else []
    print(f"run directory: {run_dir} ({', '.join(files)}; `iiwa-comanip inspect {run_dir}`)  ({wall:.0f} s)")
    if rc != 0:
        return rc
    return 0 if status.t_arrived is not None else 3

"""A fake controller for the UI: consumes bridge commands and publishes statuses.

It stands in for the real controller in the UI's tests and for trying the pages by hand
(``python -m iiwa_comanip.ui.fake --port 8080 --token demo``). The platform stays at a known
pose (or moves at ``speed_m_s`` along its heading, or along the path with ``follow_path``); the
arrow is eq. 28 computed here from that pose and the next path pose; progress grows at
``progress_pct_s`` while comanipulating (with ``follow_path``: the arc length travelled), and
reaching 100 % is "destination reached". :class:`FakeLoop` can go silent or freeze its status
(the stamp stops advancing) to show the pages' "no link" screens. Nothing here is used by the robot.
"""

from __future__ import annotations

import argparse
import itertools
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from iiwa_comanip.runtime.supervisor import Fault, FaultCode
from iiwa_comanip.ui.bridge import ProfileInfo, UiBridge, UiCatalog, UiCommand, UiConfig


def eq28(pose: tuple[float, float, float], next_xy: tuple[float, float]) -> tuple[float, float]:
    """Eq. 28: ``D = map_H_base^-1 * map_T_path[i+1]`` -> ``(angle_rad, distance_m)`` in the base frame."""
    x, y, yaw = pose
    dx_map, dy_map = next_xy[0] - x, next_xy[1] - y
    c, s = math.cos(yaw), math.sin(yaw)
    dX = c * dx_map + s * dy_map
    dY = -s * dx_map + c * dy_map
    return math.atan2(dY, dX), math.hypot(dX, dY)


@dataclass
class FakeController:
    """Explicit state, one :meth:`step` per tick; ``refuse_start`` makes Start fail with that reason.

    ``turn_cue`` (``"left"`` / ``"right"`` / None) is published as the status' ``turn_cue`` while
    comanipulating (the controller's "turn the part" cue); :meth:`set_turn_cue` also emits its ``turn``
    event as the daemon does when the cue comes on. ``start_args``: the arguments of the last Start taken
    (what the tablet sent, e.g. ``heading_band_deg`` only when the operator filled it in)."""
    paths: dict[str, list[tuple[float, float]]]
    profiles: list[str]
    pose: tuple[float, float, float] = (1.0, 2.0, 0.5)
    speed_m_s: float = 0.0
    progress_pct_s: float = 0.0
    refuse_start: str = ""
    follow_path: bool = False
    state: str = "IDLE"
    path: str | None = None
    route: str | None = None
    profile: str | None = None
    lane_half_width_m: float = 0.5
    progress_pct: float = 0.0
    faults: list[dict[str, object]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    last_command_result: dict[str, Any] | None = None
    t_s: float = 0.0
    travelled_m: float = 0.0
    arm_samples: int = 0
    turn_cue: str | None = None
    start_args: dict[str, Any] | None = None
    _event_seq: int = 0

    def _event(self, kind: str) -> None:
        self._event_seq += 1
        self.events = (self.events + [{"seq": self._event_seq, "kind": kind, "stamp": self.t_s}])[-8:]

    def _result(self, cmd: UiCommand, reason: str = "") -> None:
        self.last_command_result = {"id": cmd.id, "kind": cmd.kind, "accepted": not reason, "reason": reason}

    def apply(self, cmd: UiCommand) -> None:
        if cmd.kind == "start":
            if self.state in ("COMANIPULATING", "FAULT"):
                return self._result(cmd, f"cannot start in {self.state}")
            if self.refuse_start:
                return self._result(cmd, self.refuse_start)
            self.start_args = dict(cmd.args)
            self.state, self.path, self.route = "COMANIPULATING", cmd.args["path"], cmd.args["route"]
            self.profile = cmd.args.get("profile") or self.profile or self.profiles[0]
            if cmd.args.get("lane_half_width_m") is not None:
                self.lane_half_width_m = float(cmd.args["lane_half_width_m"])
            self.progress_pct = 0.0
            self.travelled_m = 0.0
            if self.follow_path:
                route = self.route_points()
                self.pose = (*route[0], _heading(route[0], route[1]))
            self._event("start")
        elif cmd.kind == "cancel":
            if self.state == "COMANIPULATING":
                self.state = "CANCELLED"
                self._event("cancelled")
        elif cmd.kind == "reset":
            if self.state != "FAULT":
                return self._result(cmd, f"nothing to reset in {self.state}")
            self.state, self.faults = "IDLE", []
        elif cmd.kind == "profile":
            self.profile = cmd.args["profile"]
        self._result(cmd)

    def set_turn_cue(self, cue: str | None) -> None:
        """The "turn the part" cue on (``"left"`` / ``"right"``, with its ``turn`` event) or off (None)."""
        if cue is not None and cue != self.turn_cue:
            self._event("turn")
        self.turn_cue = cue

    def inject_fault(self, code: str, message: str) -> None:
        """Latch a fault as the controller would (``code`` a :class:`FaultCode` value; the operator's
        text comes from ``supervisor.FAULT_TEXTS``)."""
        self.state = "FAULT"
        self.faults = [Fault(FaultCode(code), message, self.t_s).as_dict()]
        self._event("fault")

    def route_points(self) -> list[tuple[float, float]]:
        poses = list(self.paths.get(self.path or "", [(0.0, 0.0), (1.0, 0.0)]))
        return poses[::-1] if self.route == "reverse" else poses

    def next_xy(self) -> tuple[float, float]:
        if self.follow_path:
            return self._along()[1]
        poses = self.route_points()
        return poses[min(1, len(poses) - 1)]

    def _along(self) -> tuple[tuple[float, float], tuple[float, float], float]:
        """With ``follow_path``: the point at ``travelled_m`` along the route, the next route pose after
        it and the heading of its segment [rad]."""
        pts = self.route_points()
        s = self.travelled_m
        for a, b in itertools.pairwise(pts):
            seg = math.hypot(b[0] - a[0], b[1] - a[1])
            if s <= seg:
                f = s / seg
                return (a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])), b, _heading(a, b)
            s -= seg
        return pts[-1], pts[-1], _heading(pts[-2], pts[-1])

    def _route_length_m(self) -> float:
        return sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(self.route_points()))

    def _move(self, vx: float, dt: float) -> None:
        if self.follow_path:
            self.travelled_m = min(self._route_length_m(), self.travelled_m + vx * dt)
            (x, y), _, yaw = self._along()
            self.pose = (x, y, yaw)
            self.progress_pct = 100.0 * self.travelled_m / self._route_length_m()
        else:
            x, y, yaw = self.pose
            self.pose = (x + vx * math.cos(yaw) * dt, y + vx * math.sin(yaw) * dt, yaw)
            self.progress_pct = min(100.0, self.progress_pct + self.progress_pct_s * dt)

    def step(self, dt: float) -> dict[str, Any]:
        self.t_s += dt
        self.arm_samples += 2
        moving = self.state == "COMANIPULATING"
        vx = self.speed_m_s if moving else 0.0
        if moving:
            self._move(vx, dt)
            if self.progress_pct >= 100.0:
                self.state = "ARRIVED"
                self._event("arrived")
        angle, dist = eq28(self.pose, self.next_xy())
        at_rest = self.state in ("IDLE", "ARRIVED", "CANCELLED")
        return {
            "state": self.state, "path": self.path, "route": self.route, "profile": self.profile,
            "lane_half_width_m": self.lane_half_width_m, "progress_pct": self.progress_pct,
            "deviation_m": 0.012,
            "pose": {"x": self.pose[0], "y": self.pose[1], "yaw": self.pose[2]},
            "twist": {"vx": vx, "vy": 0.0, "wz": 0.0},
            "forces": ({"left": [9.5, 1.5, -11.0], "right": [8.5, -0.5, -12.0]} if moving
                       else {"left": [0.3, 0.1, -0.4], "right": [-0.2, 0.2, -0.3]}),
            "arrow": {"angle_rad": angle, "distance_m": dist, "next_index": 1},
            "turn_cue": self.turn_cue if moving else None,
            "movement": {"angle_rad": 0.0, "speed_m_s": abs(vx)},
            "leds": {"front": moving and vx > 0, "rear": False, "left": False, "right": False},
            "faults": list(self.faults),
            "loop": {"rate_hz": 200.0, "p50_us": 40.0, "p99_us": 180.0, "max_us": 600.0, "overruns": 0, "skipped": 0},
            "events": list(self.events),
            "last_command_result": self.last_command_result,
            "inputs": {"arm_link": {"received": self.arm_samples + 3, "accepted": self.arm_samples, "bad_sender": 0,
                                    "bad_crc": 0, "stale": 3, "resyncs": 1, "malformed": 0, "rejected": 3},
                       "pose_stream": {"received": self.arm_samples // 10, "accepted": self.arm_samples // 10,
                                       "bad_auth": 0}},
            "arm_residual": ({"left": {"force_n": [0.4, -0.2, 0.3], "torque_nm": [0.05, 0.02, -0.01],
                                       "force_norm_n": 0.539, "samples": 200},
                              "right": {"force_n": [-0.3, 0.1, 0.6], "torque_nm": [-0.03, 0.04, 0.0],
                                        "force_norm_n": 0.678, "samples": 200}}
                             if at_rest else {"left": None, "right": None}),
            "stamp": self.t_s,
        }


def _heading(a: tuple[float, float], b: tuple[float, float]) -> float:
    return math.atan2(b[1] - a[1], b[0] - a[0])


class FakeLoop:
    """Runs a :class:`FakeController` against a :class:`UiBridge` in a thread at ``rate_hz``.

    ``hold`` (set it under :attr:`lock`): ``None`` runs normally; ``"silent"`` publishes nothing
    (a loop that hangs); ``"frozen"`` keeps publishing the last status unchanged (its stamp does not
    advance). Commands are not taken while held."""

    def __init__(self, bridge: UiBridge, ctrl: FakeController, rate_hz: float = 100.0) -> None:
        self.bridge = bridge
        self.ctrl = ctrl
        self.period_s = 1.0 / rate_hz
        self.lock = threading.Lock()   #: hold it to change ``ctrl`` or ``hold`` from a test
        self.hold: str | None = None
        self._last: dict[str, Any] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ui-fake-loop", daemon=True)

    def start(self) -> FakeLoop:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            with self.lock:
                if self.hold == "silent":
                    continue
                if self.hold == "frozen" and self._last is not None:
                    status = self._last
                else:
                    for cmd in self.bridge.poll_commands():
                        self.ctrl.apply(cmd)
                    status = self._last = self.ctrl.step(self.period_s)
            self.bridge.publish(status)


DEMO_PATHS: dict[str, list[tuple[float, float]]] = {
    "hall-a": [(0.0, 0.0), (3.0, 4.0), (6.0, 4.0)],
    "hall-b": [(0.0, 0.0), (-2.0, 1.0)],
}
DEMO_PROFILES = ["normal", "slow"]


def demo_catalog(paths: dict[str, list[tuple[float, float]]], profiles: list[str],
                 lane_half_width_m: float = 0.5) -> UiCatalog:
    """A :class:`UiCatalog` for the fake: the paths (yaw = heading of the leaving segment), profiles
    starting to move at 5 N (normal) or 3 N, a 1.0 m x 0.8 m platform, a 150 N force limit."""
    def poses(pts: list[tuple[float, float]]) -> tuple[tuple[float, float, float], ...]:
        heads = [_heading(a, b) for a, b in itertools.pairwise(pts)]
        return tuple((x, y, heads[min(i, len(heads) - 1)]) for i, (x, y) in enumerate(pts))

    info = [ProfileInfo(5.0, 40.0, 0.8), ProfileInfo(3.0, 25.0, 0.2)]
    return UiCatalog(paths={n: poses(p) for n, p in paths.items()},
                     profiles={n: info[min(i, 1)] for i, n in enumerate(profiles)},
                     default_profile=profiles[0], default_lane_half_width_m=lane_half_width_m,
                     footprint_length_m=1.0, footprint_width_m=0.8, max_arm_force_n=150.0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Serve the UI pages over a fake controller (no robot).")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--token", default="demo-token")
    p.add_argument("--rotation", type=int, default=0)
    p.add_argument("--flip", action="store_true")
    args = p.parse_args(argv)
    bridge = UiBridge()
    bridge.start(UiConfig(token=args.token, bind_host=args.host, port=args.port,
                          projector_rotation_deg=args.rotation, projector_flip=args.flip),
                 list(DEMO_PATHS), DEMO_PROFILES, catalog=demo_catalog(DEMO_PATHS, DEMO_PROFILES))
    loop = FakeLoop(bridge, FakeController(DEMO_PATHS, DEMO_PROFILES, pose=(0.0, 0.0, 0.9), speed_m_s=0.2,
                                           follow_path=True)).start()
    print(f"tablet: {bridge.tablet_url}\nprojector: {bridge.url}/projector", flush=True)
    try:
        while bridge.is_alive():
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        loop.stop()
        bridge.stop()
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())

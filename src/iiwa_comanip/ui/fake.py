"""A fake controller for the UI: consumes bridge commands and publishes statuses.

It stands in for the real controller in the UI's tests and for trying the pages by hand
(``python -m iiwa_comanip.ui.fake --port 8080 --token demo``). The platform stays at a known
pose (or moves at ``speed_m_s`` along x); the arrow is eq. 28 computed here from that pose and
the next path pose; progress grows at ``progress_pct_s`` while comanipulating, and reaching 100 %
is "destination reached". Nothing here is used by the robot.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from iiwa_comanip.ui.bridge import UiBridge, UiCommand, UiConfig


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
    """Explicit state, one :meth:`step` per tick; ``refuse_start`` makes Start fail with that reason."""
    paths: dict[str, list[tuple[float, float]]]
    profiles: list[str]
    pose: tuple[float, float, float] = (1.0, 2.0, 0.5)
    speed_m_s: float = 0.0
    progress_pct_s: float = 0.0
    refuse_start: str = ""
    state: str = "IDLE"
    path: str | None = None
    route: str | None = None
    profile: str | None = None
    lane_half_width_m: float = 0.5
    progress_pct: float = 0.0
    faults: list[dict[str, str]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    last_command_result: dict[str, Any] | None = None
    t_s: float = 0.0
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
            self.state, self.path, self.route = "COMANIPULATING", cmd.args["path"], cmd.args["route"]
            self.profile = cmd.args.get("profile") or self.profile or self.profiles[0]
            if cmd.args.get("lane_half_width_m") is not None:
                self.lane_half_width_m = float(cmd.args["lane_half_width_m"])
            self.progress_pct = 0.0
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

    def inject_fault(self, code: str, message: str) -> None:
        self.state = "FAULT"
        self.faults = [{"code": code, "message": message}]
        self._event("fault")

    def next_xy(self) -> tuple[float, float]:
        poses = self.paths.get(self.path or "", [(0.0, 0.0)])
        if self.route == "reverse":
            poses = poses[::-1]
        return poses[min(1, len(poses) - 1)]

    def step(self, dt: float) -> dict[str, Any]:
        self.t_s += dt
        moving = self.state == "COMANIPULATING"
        vx = self.speed_m_s if moving else 0.0
        if moving:
            x, y, yaw = self.pose
            self.pose = (x + vx * math.cos(yaw) * dt, y + vx * math.sin(yaw) * dt, yaw)
            self.progress_pct = min(100.0, self.progress_pct + self.progress_pct_s * dt)
            if self.progress_pct >= 100.0:
                self.state = "ARRIVED"
                self._event("arrived")
        angle, dist = eq28(self.pose, self.next_xy())
        return {
            "state": self.state, "path": self.path, "route": self.route, "profile": self.profile,
            "lane_half_width_m": self.lane_half_width_m, "progress_pct": self.progress_pct,
            "deviation_m": 0.012,
            "pose": {"x": self.pose[0], "y": self.pose[1], "yaw": self.pose[2]},
            "twist": {"vx": vx, "vy": 0.0, "wz": 0.0},
            "forces": {"left": [4.0 if moving else 0.0, 0.5, -1.0], "right": [3.5 if moving else 0.0, -0.5, -1.0]},
            "arrow": {"angle_rad": angle, "distance_m": dist, "next_index": 1},
            "movement": {"angle_rad": 0.0, "speed_m_s": abs(vx)},
            "leds": {"front": moving and vx > 0, "rear": False, "left": False, "right": False},
            "faults": list(self.faults),
            "loop": {"rate_hz": 200.0, "p50_us": 40.0, "p99_us": 180.0, "max_us": 600.0, "overruns": 0, "skipped": 0},
            "events": list(self.events),
            "last_command_result": self.last_command_result,
            "arm_residual": ({"left": {"force_n": [0.4, -0.2, 0.3], "torque_nm": [0.05, 0.02, -0.01],
                                       "force_norm_n": 0.539, "samples": 200},
                              "right": {"force_n": [-0.3, 0.1, 0.6], "torque_nm": [-0.03, 0.04, 0.0],
                                        "force_norm_n": 0.678, "samples": 200}}
                             if self.state == "IDLE" else {"left": None, "right": None}),
            "stamp": self.t_s,
        }


class FakeLoop:
    """Runs a :class:`FakeController` against a :class:`UiBridge` in a thread at ``rate_hz``."""

    def __init__(self, bridge: UiBridge, ctrl: FakeController, rate_hz: float = 100.0) -> None:
        self.bridge = bridge
        self.ctrl = ctrl
        self.period_s = 1.0 / rate_hz
        self.lock = threading.Lock()   #: hold it to change ``ctrl`` from a test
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
                for cmd in self.bridge.poll_commands():
                    self.ctrl.apply(cmd)
                status = self.ctrl.step(self.period_s)
            self.bridge.publish(status)


DEMO_PATHS: dict[str, list[tuple[float, float]]] = {
    "hall-a": [(0.0, 0.0), (3.0, 4.0), (6.0, 4.0)],
    "hall-b": [(0.0, 0.0), (-2.0, 1.0)],
}
DEMO_PROFILES = ["normal", "slow"]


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
                 list(DEMO_PATHS), DEMO_PROFILES)
    loop = FakeLoop(bridge, FakeController(DEMO_PATHS, DEMO_PROFILES, speed_m_s=0.2, progress_pct_s=5.0)).start()
    print(f"tablet: {bridge.url}/tablet#token={args.token}\nprojector: {bridge.url}/projector", flush=True)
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

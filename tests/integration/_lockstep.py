"""The daemon's Runtime around the real CANopen master and four mock CiA 402 drives on a python-can
``virtual`` bus, the UDP arm link (and pose stream) on loopback, in lock-step on simulated time.

Same construction as ``iiwa-comanip simulate`` (``sim/simulate.py``: a ``SimClock`` for the master and
the mock drives, barriers on the CAN frames and the datagrams), without its operator and scoring: a test
drives the cycles itself, injects faults and attacks between them and reads the plant's true pose. No
wall-clock timeout of the controller or the drives can fire because the machine is slow: they all run on
the simulated clock (heartbeats, produced on wall-clock threads, are relaxed as in ``simulate``). The
barrier waits are the only wall-clock limits, generous and scaled by the machine-speed factor
(``iiwa_comanip.timescale``).
"""

from __future__ import annotations

import dataclasses
import math
import select
import threading
import time
from typing import Any

from iiwa_comanip.hw.armlink import ArmLinkReceiver, ArmLinkSender
from iiwa_comanip.hw.audio import RecordingAudioBackend
from iiwa_comanip.hw.drives import WheelDrives
from iiwa_comanip.hw.leds import RecordingLedBackend
from iiwa_comanip.hw.mock_drives import MockDrives
from iiwa_comanip.hw.pose_stream import PoseStreamReceiver, PoseStreamSender
from iiwa_comanip.runtime.controller import ControllerState, build_controller
from iiwa_comanip.runtime.daemon import Runtime
from iiwa_comanip.runtime.hardware import drive_config
from iiwa_comanip.runtime.pose import OdometryPose, make_pose_source
from iiwa_comanip.sim.arms import PartParams, SimulatedArms
from iiwa_comanip.sim.mock_hardware import MockDevices
from iiwa_comanip.sim.plant import PlatformParams, PlatformPlant
from iiwa_comanip.sim.simulate import SIM_TIMING, CountingVirtualBus, SimClock, _FrameCounter
from iiwa_comanip.timescale import timeout_scale

#: one factor on every wall-clock wait of the rig (a loaded or emulated machine sets it > 1)
TIME_SCALE = timeout_scale()
BARRIER_S = 10.0 * TIME_SCALE
T0 = 30.0
_SYNC, _TPDO, _EMCY = 0x80, 0x180, 0x80
#: localization covariance sent by the rig's genuine localization (2 cm, 1 deg)
LOC_COV = (4e-4, 0.0, 4e-4, math.radians(1.0) ** 2)


class LockstepRig:
    """See the module docstring. ``pose``: ``"odometry"`` or ``"fused"`` (then a localization sends the
    plant's true pose at 20 Hz on the pose stream)."""

    def __init__(self, config: Any, *, pose: str = "odometry", path: str = "paper_route",
                 arm_key: bytes | None = None, pose_key: bytes | None = None) -> None:
        self.cfg = config
        self.ctl = build_controller(config)
        self.path_name = path
        self.path = self.ctl.paths[path]
        geom = self.ctl.params.geometry
        self.pose0 = tuple(float(v) for v in self.path.poses[0])
        self.dt = self.ctl.params.dt_s
        self.clock = SimClock()
        dcfg = drive_config(config, **SIM_TIMING)
        self.node_ids = tuple(dcfg.node_ids)
        channel = f"lockstep-{id(self):x}-{time.monotonic_ns()}"
        self.bus = CountingVirtualBus(channel)
        self.mock_bus = CountingVirtualBus(channel)
        self.mock = MockDrives(self.mock_bus, dcfg, clock=self.clock, tick_s=None).start()
        self.drives = WheelDrives(self.bus, dcfg, clock=self.clock)
        arms = self.ctl.arms
        self.link = ArmLinkReceiver("127.0.0.1", 0, arms=arms, max_age_s=config.safety.arm_sample_max_age_s,
                                    max_seq_jump=config.arm_link.max_seq_jump,
                                    resync_count=config.arm_link.resync_datagrams, key=arm_key)
        self.hw = MockDevices(self.bus, self.drives, self.link, RecordingLedBackend(clock=self.clock),
                              RecordingAudioBackend(clock=self.clock), "sim", mock_bus=self.mock_bus,
                              mock_drives=self.mock)
        self.hw.inputs["arm_link"] = self.link.stats
        self.plant = PlatformPlant(PlatformParams.from_geometry(geom), self.pose0)
        self.model = self.ctl.model
        self.arms = self.genuine_arms = SimulatedArms(self.model, self.ctl.tools, PartParams())
        self.sender = ArmLinkSender("127.0.0.1", self.link.port, arms=arms, key=arm_key)
        self.wrench: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.arm_link_enabled = True
        self.localization_enabled = True
        self.extra_datagrams = 0        # attack datagrams sent to the arm link this cycle (barrier A)
        self.before_pose: Any = None    # called before each localization datagram (an attacker racing it)
        self.seq = 0
        self.pose_rx: PoseStreamReceiver | None = None
        self.pose_tx: PoseStreamSender | None = None
        if pose == "fused":
            ps = config.pose
            self.pose_rx = PoseStreamReceiver("127.0.0.1", 0, max_seq_jump=ps.stream_max_seq_jump,
                                              resync_count=ps.stream_resync_datagrams,
                                              max_delay_s=ps.external_max_age_s, key=pose_key)
            self.pose_tx = PoseStreamSender("127.0.0.1", self.pose_rx.port, key=pose_key)
            self.hw.pose_receiver = self.pose_rx
            self.hw.inputs["pose_stream"] = self.pose_rx.stats
            source = make_pose_source(dataclasses.replace(ps, source="fused"), geom, self.pose_rx)
        else:
            source = OdometryPose(geom, self.pose0)
        source.reset(self.pose0)
        self.pose_source = source
        self.rt = Runtime(config, self.ctl, self.hw, source)
        tpdo_ids = [_TPDO + n for n in self.node_ids]
        self.emcy_ids = [_EMCY + n for n in self.node_ids]
        self.counter = _FrameCounter(self.drives.network, tpdo_ids + self.emcy_ids)
        self.barrier_timeouts = 0
        self.k = 0
        self._start()

    # ------------------------------------------------------------------ bring-up
    def _start(self) -> None:
        """The blocking bring-up on the free-running clock (as simulate does), then lock-step from T0."""
        self.mock.set_rpdo_monitoring(False)
        stop = threading.Event()

        def tick() -> None:
            while not stop.wait(0.002):
                self.mock.step()

        th = threading.Thread(target=tick, name="lockstep-startup", daemon=True)
        th.start()
        try:
            self.drives.start()
        finally:
            stop.set()
            th.join(2.0)
        assert self.clock() < T0 - 1.0, f"bring-up took {self.clock():.1f} s"
        self.clock.set(T0)
        self.mock.set_rpdo_monitoring(True)
        self._sync_seen = self.bus.sent(_SYNC)
        self._tpdo_target = {c: self.counter.counts[c] for c in self.counter.counts if c >= _TPDO}
        self.drives.send((0.0,) * 4)
        self._wait_drives()
        self.mock.step(T0)
        self._wait_emcy()
        self._prime_inputs()

    def _prime_inputs(self, seconds: float = 0.5) -> None:
        """What the daemon does before its loop (``wait_for_arm_samples``, ``_warm_up_pose``): the arm
        link and the localization stream for ``seconds`` before T0, the platform standing."""
        n = int(round(seconds / self.dt))
        for j in range(n):
            t = T0 - (n - j) * self.dt
            self.seq += 1
            expected = self.link.stats.received
            for arm, (q, tau) in self.arms.sample(self.wrench).items():
                self.sender.send(arm, self.seq, t, q, tau)
                expected += 1
            deadline = time.monotonic() + BARRIER_S
            while self.link.stats.received < expected and time.monotonic() < deadline:
                self.link.poll(t)
            if self.pose_tx is not None:
                if j % 10 == 0:
                    x, y, yaw = self.plant.true_pose
                    self.pose_tx.send(t, x, y, yaw, LOC_COV)
                    self.wait_pose_datagram()
                self.pose_source.update(t, (0.0,) * 4)

    # ------------------------------------------------------------------ one cycle
    @property
    def t(self) -> float:
        return T0 + self.k * self.dt

    def cycle(self) -> Any:
        self.k += 1
        t = self.t
        self.clock.set(t)
        self.plant.step(self.dt, tuple(self.mock.velocity_rad_s(n) for n in self.node_ids))
        self._feed_arms(t)
        if self.pose_tx is not None and self.localization_enabled and self.k % 10 == 0:
            if self.before_pose is not None:
                self.before_pose(self)
            x, y, yaw = self.plant.true_pose
            self.pose_tx.send(t, x, y, yaw, LOC_COV)
            self.wait_pose_datagram()
        out = self.rt.cycle(t)
        self._wait_drives()                                  # barrier B: TPDOs of this cycle's SYNC
        self.mock.step(t)
        self._wait_emcy()                                    # barrier C: EMCYs the step sent
        return out

    def _feed_arms(self, t: float) -> None:
        """This cycle's arm samples on the arm link, and barrier A: they (and the attacks) are in."""
        expected = self.link.stats.received + self.extra_datagrams
        self.extra_datagrams = 0
        if self.arm_link_enabled:
            self.seq += 1
            for arm, (q, tau) in self.arms.sample(self.wrench).items():
                self.sender.send(arm, self.seq, t, q, tau)
                expected += 1
        deadline = time.monotonic() + BARRIER_S
        while self.link.stats.received < expected:
            self.link.poll(t)
            if time.monotonic() > deadline:
                self.barrier_timeouts += 1
                break

    def wait_pose_datagram(self) -> None:
        """Until the pose receiver's socket is readable (loopback delivery), so the cycle's poll sees it."""
        assert self.pose_rx is not None
        if not select.select([self.pose_rx.fileno()], [], [], BARRIER_S)[0]:
            self.barrier_timeouts += 1

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds / self.dt))):
            self.cycle()

    def run_until(self, predicate: Any, max_seconds: float) -> bool:
        for _ in range(int(round(max_seconds / self.dt))):
            self.cycle()
            if predicate():
                return True
        return bool(predicate())

    def _wait_drives(self) -> None:
        sync_now = self.bus.sent(_SYNC)
        n_sync = sync_now - self._sync_seen
        self._sync_seen = sync_now
        for node in self.node_ids:
            d = self.mock.drive(node)
            if not d.silent and d.node.nmt.state == "OPERATIONAL":
                self._tpdo_target[_TPDO + node] += n_sync
        targets = dict(self._tpdo_target)
        targets.update({c: self.mock_bus.sent(c) for c in self.emcy_ids})
        if not self.counter.wait_at_least(targets, BARRIER_S):
            self.barrier_timeouts += 1
            for c in self._tpdo_target:
                self._tpdo_target[c] = self.counter.counts[c]

    def _wait_emcy(self) -> None:
        if not self.counter.wait_at_least({c: self.mock_bus.sent(c) for c in self.emcy_ids}, BARRIER_S):
            self.barrier_timeouts += 1

    # ------------------------------------------------------------------ operator
    def command(self, kind: str, **args: Any) -> dict[str, Any]:
        self.rt.apply_command(kind, args, self.k)
        return dict(self.rt._last_result or {})

    def start(self, **overrides: Any) -> dict[str, Any]:
        args = {"path": self.path_name, "route": "forward", "profile": "transit", "lane_half_width_m": 0.5}
        args.update(overrides)
        return self.command("start", **args)

    def push_along_path(self, force_n: float = 60.0) -> None:
        ux, uy = self.path.segment_direction(self.ctl.mission.lane.segment if self.ctl.mission else 0)
        self.wrench = (force_n * ux, force_n * uy, 0.0)

    def wheel_speeds(self) -> list[float]:
        return [self.mock.velocity_rad_s(n) for n in self.node_ids]

    @property
    def state(self) -> ControllerState:
        return self.ctl.state

    def close(self) -> None:
        self.clock.release()
        for closer in (self.sender.close, self.hw.close,
                       *( (self.pose_tx.close, self.pose_rx.close) if self.pose_tx and self.pose_rx else ())):
            try:
                closer()
            except Exception:  # noqa: BLE001 - best effort
                pass

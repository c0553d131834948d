"""Performance benchmark: the controller step, the fixed-rate loop with mock hardware, the CAN bus load.

Three measurements, made in one run on one machine (``iiwa-comanip bench``):

1. **Step** (:func:`bench_step`): one full controller cycle as the loop runs it --
   :meth:`Controller.step` (both arms' model, force layer, filter, lane, supervisor, limiter,
   Mecanum IK, feedback) plus :meth:`WheelDrives.send` encoding the four RPDOs and the SYNC into
   their preallocated frames, on a master whose bus ``send`` does nothing (the drives were brought
   up to OPERATION ENABLED against the mock drives first, so the encoding path is the real one).
   Against it, the **raw calls** the step makes into Pinocchio and the SVD, for both arms, on the
   same inputs (:func:`raw_model_calls`, a mirror of :meth:`ArmModel.compute` without its Python
   around them). The ratio ``step / raw`` is what the Python around the libraries costs.
   Both are timed with ``time.perf_counter_ns`` per iteration, after a warm-up, with the cyclic GC
   disabled, interleaved in blocks so a change of machine load hits both alike. Inputs are a
   ring of pre-built cycles (noisy simulated arm samples decoded from real arm-link datagrams,
   a 40 N push along the first path segment, poses advancing along it), so the controller is
   co-manipulating and every layer does its work.
2. **Loop** (:func:`bench_loop`, one child process per rate, :func:`run_loop_child`): the daemon's
   wiring with ``--hw mock`` (mock CiA 402 drives on a python-can virtual bus, the mock world with
   simulated arms streaming over UDP loopback, a simulated operator pushing along the path),
   the real-time setup of ``[loop.realtime]`` applied after the devices are open (as the daemon
   does; each refused step degrades to a warning, reported), then the
   :class:`~iiwa_comanip.runtime.loop.RateLoop` for ``duration_s``: lateness p50/p99/max,
   overruns and skipped ticks from :meth:`RateLoop.stats`. The CAN cycle runs at the loop rate; where
   that exceeds the config's bus-load limit (1000 Hz needs 98 % of 1 Mbit/s), the limit is lifted
   for the virtual bus and the result says so.
3. **Bus load** (:func:`bus_load_of`): :func:`~iiwa_comanip.hw.busload.bus_load` of the shipped
   config's drive cycle (worst-case bit stuffing) at the configured rate and bitrate.
4. **Lane step** (:func:`bench_lane`): what the controller does with the path every cycle --
   :meth:`Lane.step` (tracking, braking margins, projection, ray cast), :meth:`Lane.guard` with the
   drives' braking, :meth:`LookAhead.update` and eq. 28's direction -- on paths of 10, 1 000 and
   100 000 poses with the same local geometry (:func:`lane_bench_path`: a serpentine with a pose
   every 0.5 m), the platform walking back and forth in the middle of each, pushed toward the walls.
   The sizes are timed interleaved in blocks (a change of machine load hits all alike); the target
   is the 100 000-pose median within 1.5x of the 10-pose one (the cost does not grow with the path).

:func:`run_bench` runs all four and returns one JSON-ready dict (schema in its docstring).
Nothing here asserts a number: the targets are reported with ``pass`` flags, the caller decides.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import logging
import math
import os
import platform
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from iiwa_comanip.errors import BenchError

if TYPE_CHECKING:
    from iiwa_comanip.hw.busload import BusLoad
    from iiwa_comanip.model import RobotModel
    from iiwa_comanip.runtime.config import Config

log = logging.getLogger(__name__)

__all__ = [
    "LANE_POSES", "LaneResult", "LoopResult", "StepResult", "TARGETS", "bench_lane", "bench_loop", "bench_step",
    "bus_load_of", "format_report", "lane_bench_path", "machine_info", "raw_model_calls", "run_bench",
    "run_loop_child",
]

#: The issue's targets on the 2-core development machine.
TARGETS: dict[str, float] = {
    "step_median_us": 100.0,
    "step_to_pinocchio_ratio": 15.0,
    "skipped_200hz": 0,
    "p99_500hz_us": 300.0,
    "bus_load_fraction": 0.30,
    "lane_step_ratio": 1.5,
}

#: path sizes of the lane benchmark [poses]
LANE_POSES: tuple[int, ...] = (10, 1_000, 100_000)
DEFAULT_LANE_CYCLES = 6_000
QUICK_LANE_CYCLES = 2_000

DEFAULT_RATES_HZ: tuple[float, ...] = (200.0, 500.0, 1000.0)
DEFAULT_LOOP_S = 20.0
QUICK_LOOP_S = 3.0
DEFAULT_STEP_ITERATIONS = 20_000


# --------------------------------------------------------------------------- statistics
def _pct_us(samples_ns: Sequence[int] | np.ndarray, q: float) -> float:
    """Percentile ``q`` (0..100) of durations given in [ns], in [us]."""
    a = np.asarray(samples_ns, dtype=np.float64)
    if a.size == 0:
        return math.nan
    return float(np.percentile(a, q)) * 1e-3


# --------------------------------------------------------------------------- step
@dataclass(frozen=True)
class StepResult:
    """The step benchmark [us]; ``state`` is the controller state at the end (COMANIPULATING if valid)."""

    iterations: int
    step_median_us: float
    step_p99_us: float
    pinocchio_median_us: float
    pinocchio_p99_us: float
    state: str

    @property
    def ratio(self) -> float:
        """``step_median_us / pinocchio_median_us``."""
        return self.step_median_us / self.pinocchio_median_us if self.pinocchio_median_us > 0 else math.inf


def raw_model_calls(model: RobotModel) -> Callable[[Sequence[tuple[np.ndarray, np.ndarray]]], list[tuple[Any, ...]]]:
    """A function doing exactly the library calls of :meth:`ArmModel.compute` for every arm, nothing else.

    Per arm: ``computeGeneralizedGravity`` and the residual ``g - tau``, ``computeJointJacobians``,
    ``updateFramePlacement`` (+ the rotation copy), ``getFrameJacobian`` (LOCAL), the Jacobi SVD of
    ``J^T`` and its least-squares ``solve`` (the undamped case, which is the normal one). The
    returned function takes ``[(q, tau), ...]`` in :attr:`RobotModel.arm_names` order, already in
    the reduced model's joint order, and returns ``[(base_R_tcp, wrench, s_min), ...]`` so a test
    can check that the mirror still matches :meth:`ArmModel.compute`.
    """
    import pinocchio as pin

    # white box on purpose: the same model, data and SVD objects the step uses
    arms = [(a._model, a._data, a._tcp_fid, a._svd) for a in (model.arm(n) for n in model.arm_names)]
    gravity, jacobians, placement = pin.computeGeneralizedGravity, pin.computeJointJacobians, pin.updateFramePlacement
    frame_jacobian, local = pin.getFrameJacobian, pin.LOCAL

    def calls(inputs: Sequence[tuple[np.ndarray, np.ndarray]]) -> list[tuple[Any, ...]]:
        out = []
        for (m, d, fid, svd), (q, tau) in zip(arms, inputs):
            r = gravity(m, d, q) - tau
            jacobians(m, d, q)
            R = placement(m, d, fid).rotation.copy()
            J = frame_jacobian(m, d, fid, local)
            svd.compute(J.T)
            s_min = svd.singularValues()[-1]
            out.append((R, svd.solve(r), s_min))
        return out

    return calls


class _Sample:
    """What the controller reads from an arm sample (``q``, ``tau``)."""

    __slots__ = ("q", "tau")

    def __init__(self, q: np.ndarray, tau: np.ndarray) -> None:
        self.q, self.tau = q, tau


def _discard(msg: Any, timeout: float | None = None) -> None:
    """A bus ``send`` that does nothing (the step benchmark times the encoding, not the bus)."""


def bench_step(config: Config, iterations: int = DEFAULT_STEP_ITERATIONS, warmup: int = 2000, blocks: int = 10,
               ring: int = 64, seed: int = 0) -> StepResult:
    """Time the full step (controller + RPDO encoding) and the raw model calls; see the module docstring.

    ``iterations`` of each, in ``blocks`` interleaved blocks, after ``warmup`` steps. Builds the
    controller from ``config`` and brings four mock drives up on a private virtual bus (about a
    second). Raises :class:`BenchError` if the controller is not co-manipulating when timed.
    """
    import can

    from iiwa_comanip.hw.armlink import decode_sample, encode_sample
    from iiwa_comanip.hw.drives import WheelDrives
    from iiwa_comanip.hw.mock_drives import MockDrives
    from iiwa_comanip.runtime.controller import ControllerState, CycleInputs, build_controller
    from iiwa_comanip.runtime.hardware import drive_config
    from iiwa_comanip.sim.arms import PartParams, SimulatedArms

    if iterations < 1 or warmup < 0 or blocks < 1 or ring < 1:
        raise ValueError("bench_step: iterations >= 1, warmup >= 0, blocks >= 1, ring >= 1")
    ctl = build_controller(config)
    model = ctl.model
    arms_sim = SimulatedArms(model, config.tools, PartParams(), torque_noise_nm=0.2,
                             rng=np.random.default_rng(seed))
    if not ctl.paths:
        raise BenchError("step", f"no paths in {config.paths.directory}: the step needs a lane")
    path_name = sorted(ctl.paths)[0]
    path = ctl.paths[path_name]
    x0, y0, yaw0 = path.poses[0]
    ux, uy = path.segment_direction(0)
    advance = min(0.3, 0.5 * path.segment_length_m(0))
    names = tuple(model.arm_names)
    dt = ctl.params.dt_s
    inputs = []
    perm = [model.arm(a)._perm for a in names]
    raw_inputs = []
    for k in range(ring):
        sim = arms_sim.sample((40.0 * ux, 40.0 * uy, 0.0))
        samples = {}
        raw = []
        for i, a in enumerate(names):
            q, tau = sim[a]
            s = decode_sample(encode_sample(i, k, k * dt, q, tau), arms=names)   # read-only arrays, as received
            samples[a] = _Sample(s.q, s.tau)
            p = perm[i]
            raw.append((s.q.copy(), s.tau.copy()) if p is None else (_to_model(s.q, p), _to_model(s.tau, p)))
        frac = k / ring
        pose = (x0 + advance * frac * ux, y0 + advance * frac * uy, yaw0)
        inputs.append(CycleInputs(t_s=k * dt, arm_samples=samples, arm_ages_s={a: 0.004 for a in names}, pose=pose))
        raw_inputs.append(raw)
    ctl.step(inputs[0])
    ctl.start(path_name, "forward", None, config.paths.lane_half_width_m)

    channel = f"iiwa-comanip-bench-{uuid.uuid4().hex}"
    dcfg = drive_config(config, rpdo_timeout_s=60.0, master_heartbeat_timeout_s=60.0,
                        drive_heartbeat_timeout_s=60.0, tpdo_timeout_s=60.0)
    master_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    mock_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    mock = MockDrives(mock_bus, dcfg).start()
    drives = WheelDrives(master_bus, dcfg)
    raw_calls = raw_model_calls(model)
    try:
        drives.start()
        master_bus.send = _discard  # type: ignore[method-assign]  # instance attribute: WheelDrives.send looks it up each cycle
        step, send = ctl.step, drives.send
        clock = time.perf_counter_ns
        for k in range(warmup):
            send(step(inputs[k % ring]).wheel_rad_s)
            raw_calls(raw_inputs[k % ring])
        step_ns = np.empty(iterations, dtype=np.int64)
        raw_ns = np.empty(iterations, dtype=np.int64)
        per_block = -(-iterations // blocks)
        gc.collect()
        gc_was_enabled = gc.isenabled()
        gc.disable()
        try:
            i = 0
            while i < iterations:
                end = min(i + per_block, iterations)
                for k in range(i, end):
                    inp = inputs[k % ring]
                    t0 = clock()
                    send(step(inp).wheel_rad_s)
                    step_ns[k] = clock() - t0
                for k in range(i, end):
                    inp_raw = raw_inputs[k % ring]
                    t0 = clock()
                    raw_calls(inp_raw)
                    raw_ns[k] = clock() - t0
                i = end
        finally:
            if gc_was_enabled:
                gc.enable()
        state = ctl.state
    finally:
        if master_bus.__dict__.get("send") is _discard:
            del master_bus.send
        drives.close()
        mock.stop()
        master_bus.shutdown()
        mock_bus.shutdown()
    if state is not ControllerState.COMANIPULATING:
        reason = ctl.fault.message if ctl.fault else ctl.last_reason
        raise BenchError("step", f"controller left COMANIPULATING during the benchmark ({state.value}: {reason})")
    return StepResult(iterations=iterations, step_median_us=_pct_us(step_ns, 50), step_p99_us=_pct_us(step_ns, 99),
                      pinocchio_median_us=_pct_us(raw_ns, 50), pinocchio_p99_us=_pct_us(raw_ns, 99),
                      state=state.value)


def _to_model(v: np.ndarray, perm: np.ndarray) -> np.ndarray:
    out = np.empty(len(v))
    out[perm] = v
    return out


# --------------------------------------------------------------------------- lane
@dataclass(frozen=True)
class LaneResult:
    """The lane benchmark, per path size [poses]: median and p99 of one cycle [us], preparation [s]."""

    poses: tuple[int, ...]
    median_us: dict[int, float]
    p99_us: dict[int, float]
    prepare_s: dict[int, float]
    cycles: int

    @property
    def ratio(self) -> float:
        """Median at the most poses over the median at the fewest."""
        lo, hi = min(self.poses), max(self.poses)
        return self.median_us[hi] / self.median_us[lo] if self.median_us[lo] > 0 else math.inf


def lane_bench_path(n_poses: int, spacing_m: float = 0.5, amplitude_m: float = 1.0, wavelength_m: float = 8.0) -> Any:
    """A serpentine ``y = A sin(2 pi x / wavelength)`` with a pose every ``spacing_m`` in x: the same
    local geometry (a bend at every pose, the tightest of 1.6 m radius) whatever ``n_poses``."""
    from iiwa_comanip.layers.path import Path

    if n_poses < 2:
        raise ValueError(f"lane_bench_path: n_poses = {n_poses}: at least 2")
    k = 2.0 * math.pi / wavelength_m
    xy = [(i * spacing_m, amplitude_m * math.sin(k * i * spacing_m)) for i in range(n_poses)]
    poses = []
    for i, (x, y) in enumerate(xy):
        a, b = (xy[i], xy[i + 1]) if i + 1 < n_poses else (xy[i - 1], xy[i])
        poses.append((x, y, math.atan2(b[1] - a[1], b[0] - a[0])))
    return Path.from_poses(poses)


def bench_lane(config: Any, pose_counts: Sequence[int] = LANE_POSES, cycles: int = DEFAULT_LANE_CYCLES,
               blocks: int = 10, ring: int = 600) -> LaneResult:
    """Time the lane's work per cycle on paths of ``pose_counts`` poses (module docstring, item 4).

    Per size: :func:`lane_bench_path`, its index built first (``prepare_s``: the simplified polyline
    and its grid), a :class:`Lane` of the config's default half-width with the controller's braking
    models, a :class:`LookAhead`. A ring of ``ring`` cycles walks the platform 1.2 m forward and back in
    the middle of the path at 0.8 m/s (5 ms cycles), offset up to 0.8 d toward the walls and pushed
    toward them; ``cycles`` timed cycles per size, in ``blocks`` interleaved blocks, GC off.
    """
    from iiwa_comanip.layers.feedback import LookAhead, direction_to_next
    from iiwa_comanip.layers.path import Lane
    from iiwa_comanip.runtime.controller import build_controller

    counts = tuple(int(n) for n in pose_counts)
    if not counts or min(counts) < 10 or cycles < 1 or blocks < 1 or ring < 2:
        raise ValueError("bench_lane: pose counts >= 10, cycles >= 1, blocks >= 1, ring >= 2")
    ctl = build_controller(config)
    lane_braking = ctl._braking(ctl.profiles[ctl.profile_name])
    guard_braking = ctl._guard_braking
    p = ctl.params
    d = float(config.paths.lane_half_width_m)
    dt = p.dt_s
    period = 16                      # poses per wavelength (8 m / 0.5 m): the walk starts at the same phase
    setups = []
    prepare_s: dict[int, float] = {}
    for n in counts:
        t0 = time.perf_counter()
        path = lane_bench_path(n)
        corners = path.simplified
        corners.path._index()
        prepare_s[n] = time.perf_counter() - t0
        lane = Lane(path, d, mode="paper" if p.lane_mode == "paper" else "projection",
                    arrival_radius_m=p.arrival_radius_m, braking=lane_braking,
                    arrival_speed_m_s=p.arrival_speed_m_s)
        arrow = LookAhead(corners.arc_m, corners.heading_rad, p.lookahead_m, math.radians(p.sharp_bend_deg))
        mid = path.pose_arc_m((n // 2) // period * period + 4 if n >= 2 * period else min(4, n - 2))
        cyc = []
        half = ring // 2
        for i in range(ring):
            u = i if i < half else ring - i
            s = mid - 0.6 + 1.2 * u / half
            x, y = path.point_at(s)
            tx, ty = path.segment_direction(path.locate(s)[0])
            off = 0.8 * d * math.sin(s / 0.7)
            x, y = x - ty * off, y + tx * off
            yaw = 0.3 * math.sin(s)
            sign = 1.0 if i < half else -1.0
            mx = sign * 0.8 * tx - ty * 0.4 * math.cos(s / 0.7)
            my = sign * 0.8 * ty + tx * 0.4 * math.cos(s / 0.7)
            c, sn = math.cos(yaw), math.sin(yaw)
            cyc.append(((x, y, yaw), (c * mx + sn * my, -sn * mx + c * my, 0.1)))
        lane.reset(cyc[0][0])
        setups.append((n, lane, arrow, corners.path.poses, cyc, np.empty(cycles, dtype=np.int64)))
    clock = time.perf_counter_ns
    per_block = -(-cycles // blocks)
    gc.collect()
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        i = 0
        while i < cycles:
            end = min(i + per_block, cycles)
            for _n, lane, arrow, vertices, cyc, out in setups:
                step, guard, update = lane.step, lane.guard, arrow.update
                for k in range(i, end):
                    pose, V = cyc[k % ring]
                    t0 = clock()
                    ps = step(pose, V, dt, 0.8)
                    guard(pose, ps.twist, dt, guard_braking)
                    direction_to_next(pose, vertices[update(ps.progress_m)][:2])
                    out[k] = clock() - t0
            i = end
    finally:
        if gc_was_enabled:
            gc.enable()
    return LaneResult(poses=counts, median_us={n: _pct_us(out, 50) for n, *_, out in setups},
                      p99_us={n: _pct_us(out, 99) for n, *_, out in setups}, prepare_s=prepare_s, cycles=cycles)


# --------------------------------------------------------------------------- loop
@dataclass(frozen=True)
class LoopResult:
    """One loop run: lateness [us], counters, the real-time steps applied and the controller's end state."""

    rate_hz: float
    duration_s: float
    ticks: int
    p50_us: float
    p99_us: float
    max_us: float
    overruns: int
    skipped: int
    max_overrun_streak: int
    work_p50_us: float
    work_p99_us: float
    work_max_us: float
    realtime: dict[str, Any]
    state: str
    exceptions: int
    #: the same RateLoop with no work for ``baseline_s`` after the run (the machine's own wake-up jitter), or {}
    baseline: dict[str, Any] = dataclasses.field(default_factory=dict)
    #: worst-case CAN load of the drive cycle at this rate, and whether the config's limit was lifted to
    #: run it on the virtual bus (a real 1 Mbit/s bus could not carry it)
    bus_load_fraction: float = math.nan
    bus_load_limit_lifted: bool = False
    #: the controller's latched fault at the end (code, message, seconds after the loop started), or None
    fault: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _with_rate(config: Config, rate_hz: float) -> Config:
    return dataclasses.replace(config, loop=dataclasses.replace(config.loop, rate_hz=float(rate_hz)))


def bench_loop(config: Config, rate_hz: float, duration_s: float, *, realtime: bool | None = None,
               operator_seed: int = 1, baseline_s: float = 0.0) -> LoopResult:
    """Run the daemon's cycle with ``--hw mock`` at ``rate_hz`` for ``duration_s`` and report the loop stats.

    The wiring is that of :meth:`Daemon.run` / ``Daemon._loop`` without UI, recorder and systemd
    notifications: the config relaxed for ``--hw mock``, mock hardware (world started, arm samples
    awaited), a :class:`Runtime` with wheel odometry, the real-time setup, the :class:`RateLoop` with
    the configured busy-wait, the drives started last; each tick refreshes the loop info every 50
    ticks, ticks the world and runs :meth:`Runtime.cycle` at the clock read after it, as the
    daemon does. A nominal simulated
    operator pushes along the first path from the start (co-manipulating). ``realtime``: None =
    as configured. ``baseline_s`` > 0: afterwards (devices closed, real-time setup still applied) run
    the same :class:`RateLoop` that long with no work, to show the machine's own wake-up jitter. Applies
    SCHED_FIFO / mlockall / a frozen GC to the calling thread and process: run it in a child
    process (:func:`run_loop_child`).
    """
    from iiwa_comanip.errors import HardwareError
    from iiwa_comanip.runtime.controller import build_controller
    from iiwa_comanip.runtime.daemon import Runtime
    from iiwa_comanip.runtime.pose import OdometryPose
    from iiwa_comanip.runtime.hardware import wait_for_arm_samples
    from iiwa_comanip.runtime.loop import RateLoop
    from iiwa_comanip.runtime.rt import restore_gc, setup_realtime
    from iiwa_comanip.sim.mock_hardware import MockWorldParams, open_mock_hardware, relax_for_mock
    from iiwa_comanip.sim.operator import NominalOperator, draw_subjects

    if not (duration_s > 0.0 and math.isfinite(duration_s)):
        raise ValueError(f"bench_loop duration_s = {duration_s!r}: a finite number > 0 [s]")
    cfg = _with_rate(config, rate_hz)
    cfg = relax_for_mock(cfg)                                # the daemon's --hw mock timing limits
    load = bus_load_of(cfg)
    lifted = load.fraction > cfg.can.bus_load_limit
    if lifted:
        log.warning("loop %g Hz: the drive cycle needs %.1f %% of the CAN bus, above the limit %.0f %%; "
                    "lifted for the virtual bus of this benchmark", rate_hz, 100 * load.fraction,
                    100 * cfg.can.bus_load_limit)
    controller = build_controller(cfg)
    pose0 = (cfg.pose.initial_x_m, cfg.pose.initial_y_m, math.radians(cfg.pose.initial_yaw_deg))
    operator = None
    start_args = None
    if controller.paths:
        path_name = sorted(controller.paths)[0]
        path = controller.paths[path_name]
        p0 = path.poses[0]
        pose0 = (p0[0], p0[1], p0[2])
        d = cfg.paths.lane_half_width_m
        operator = NominalOperator(draw_subjects(operator_seed, 1)[0], path, d)
        start_args = {"path": path_name, "route": "forward", "lane_half_width_m": d}
    hw = open_mock_hardware(cfg, model=controller.model, tools=controller.tools,
                            geometry=controller.params.geometry, world=MockWorldParams(start_pose=pose0),
                            operator=operator, drive_overrides={"max_bus_load": 1.0} if lifted else None)
    rt_report: dict[str, Any] = {"enabled": False}
    froze_gc = False
    baseline: dict[str, Any] = {}
    try:
        try:
            if hw.world is not None:
                hw.world.start()
            if not wait_for_arm_samples(hw.arm_link, controller.arms, 5.0):
                raise HardwareError("bench loop: no arm samples from the mock world within 5 s")
            runtime = Runtime(cfg, controller, hw, OdometryPose(controller.params.geometry, pose0))
            rt = cfg.loop.realtime
            if rt.enabled if realtime is None else realtime:
                report = setup_realtime(priority=rt.priority, cpus=tuple(rt.cpus) or None, lock_memory=rt.lock_memory,
                                        timer_slack_ns=rt.timer_slack_ns, freeze_gc=rt.freeze_gc)
                froze_gc = rt.freeze_gc
                rt_report = {"enabled": True, "applied": list(report.applied), "degraded": list(report.degraded),
                             "preempt_rt": report.preempt_rt,
                             "detail": {s.name: s.detail for s in report.steps}}
            loop = RateLoop(cfg.loop.rate_hz, busy_wait_s=cfg.loop.busy_wait_us * 1e-6)
            hw.drives.start()                                   # last, as in the daemon (RPDO timeout)
            if start_args is not None:
                runtime.apply_command("start", start_args)
            t0 = None
            for tick in loop:                                   # Daemon._loop, minus UI and stop handling
                if t0 is None:
                    t0 = tick.t_s
                runtime.loop_cycle(tick, loop)                  # the daemon's loop iteration
                if tick.t_s - t0 >= duration_s:
                    break
            st = loop.stats()
            state = controller.state.value
            exceptions = runtime.exceptions
            fault = None
            if controller.fault is not None:
                fault = controller.fault.as_dict()
                fault["t_s"] = round(controller.fault.t_s - (t0 if t0 is not None else 0.0), 3)
        finally:
            hw.close()
        if baseline_s > 0.0:        # after the run: no RPDOs would reach the drives meanwhile
            baseline = _idle_loop(cfg, baseline_s)
    finally:
        if froze_gc:
            restore_gc()
    return LoopResult(rate_hz=float(rate_hz), duration_s=float(duration_s), ticks=st.ticks,
                      p50_us=st.lateness_p50_us, p99_us=st.lateness_p99_us, max_us=st.lateness_max_us,
                      overruns=st.overruns, skipped=st.skipped, max_overrun_streak=st.max_overrun_streak,
                      work_p50_us=st.work_p50_us, work_p99_us=st.work_p99_us, work_max_us=st.work_max_us,
                      realtime=rt_report, state=state, exceptions=exceptions, baseline=baseline,
                      bus_load_fraction=load.fraction, bus_load_limit_lifted=lifted, fault=fault)


def _idle_loop(cfg: Config, duration_s: float) -> dict[str, Any]:
    """The configured :class:`RateLoop` for ``duration_s`` with no work: the machine's own wake-up jitter."""
    from iiwa_comanip.runtime.loop import RateLoop

    probe = RateLoop(cfg.loop.rate_hz, busy_wait_s=cfg.loop.busy_wait_us * 1e-6)
    for tick in probe:
        if tick.index * probe.period_s >= duration_s:
            break
    b = probe.stats()
    return {"duration_s": float(duration_s), "ticks": b.ticks, "p50_us": b.lateness_p50_us,
            "p99_us": b.lateness_p99_us, "max_us": b.lateness_max_us, "overruns": b.overruns, "skipped": b.skipped}


def run_loop_child(rate_hz: float, duration_s: float, *, config_path: str | os.PathLike[str] | None = None,
                   realtime: bool | None = None, baseline_s: float = 0.0,
                   timeout_s: float | None = None) -> LoopResult:
    """:func:`bench_loop` in a fresh ``python -m iiwa_comanip.bench`` process (its own RT setup and GC).

    Raises :class:`BenchError` if the child fails, times out or prints no result.
    """
    cmd = [sys.executable, "-m", "iiwa_comanip.bench", "--rate", repr(float(rate_hz)),
           "--duration", repr(float(duration_s))]
    if config_path is not None:
        cmd += ["--config", str(config_path)]
    if realtime is not None:
        cmd += ["--realtime" if realtime else "--no-realtime"]
    if baseline_s > 0.0:
        cmd += ["--baseline", repr(float(baseline_s))]
    part = f"loop {rate_hz:g} Hz"
    timeout = timeout_s if timeout_s is not None else duration_s + baseline_s + 60.0
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        raise BenchError(part, f"no result within {timeout:g} s") from None
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
        raise BenchError(part, f"child exited with {proc.returncode}: {tail}")
    try:
        data = json.loads(proc.stdout.strip().splitlines()[-1])
        return LoopResult(**data)
    except (IndexError, ValueError, TypeError) as exc:
        raise BenchError(part, f"unreadable result {proc.stdout[-200:]!r}: {exc}") from None


# --------------------------------------------------------------------------- bus load, machine
def bus_load_of(config: Config) -> BusLoad:
    """Worst-case :class:`~iiwa_comanip.hw.busload.BusLoad` of the configured drive cycle (rate, bitrate)."""
    from iiwa_comanip.hw.busload import bus_load
    from iiwa_comanip.runtime.hardware import drive_config

    return bus_load(drive_config(config))


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict[str, Any]:
    """CPU, cores, kernel, Python, numpy and Pinocchio versions, load average now."""
    import pinocchio

    try:
        load = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        load = []
    try:
        cpus_allowed = len(os.sched_getaffinity(0))
    except AttributeError:
        cpus_allowed = os.cpu_count() or 0
    u = platform.uname()
    return {"cpu": _cpu_model(), "cores": os.cpu_count() or 0, "cpus_allowed": cpus_allowed,
            "kernel": f"{u.system} {u.release} {u.version}", "python": platform.python_version(),
            "numpy": np.__version__, "pinocchio": pinocchio.__version__, "load_avg": load,
            "cpu_pressure_avg10": _cpu_pressure()}


def _cpu_pressure() -> float | None:
    """``some avg10`` of ``/proc/pressure/cpu`` [%]: share of the last 10 s some task waited for a CPU."""
    try:
        first = Path("/proc/pressure/cpu").read_text().splitlines()[0]
        return float(first.split("avg10=")[1].split()[0])
    except (OSError, IndexError, ValueError):
        return None


# --------------------------------------------------------------------------- all of it
def _rate_key(rate_hz: float) -> str:
    return f"{rate_hz:g}"


def run_bench(config_path: str | os.PathLike[str] | None = None, *, rates_hz: Sequence[float] = DEFAULT_RATES_HZ,
              loop_s: float = DEFAULT_LOOP_S, step_iterations: int = DEFAULT_STEP_ITERATIONS,
              realtime: bool | None = None, baseline_s: float = 0.0,
              progress: Callable[[str], None] | None = None, lane_poses: Sequence[int] = LANE_POSES,
              lane_cycles: int = DEFAULT_LANE_CYCLES) -> dict[str, Any]:
    """Step, loop (one child per rate), bus load and lane step; one JSON-ready dict.

    Keys: ``step_median_us``, ``step_p99_us``, ``pinocchio_median_us``, ``pinocchio_p99_us``,
    ``step_to_pinocchio_ratio``, ``step_iterations``, ``loop`` (rate in Hz as a string ->
    ``p50_us``, ``p99_us``, ``max_us``, ``overruns``, ``skipped``, ``ticks``, ``duration_s``,
    ``max_overrun_streak``, ``work_p50_us``, ``work_p99_us``, ``work_max_us``, ``realtime``,
    ``state``, ``fault``, ``exceptions``, ``baseline``, ``bus_load_fraction``,
    ``bus_load_limit_lifted``), ``bus_load_fraction``, ``bus_load`` (``rate_hz``, ``bitrate``,
    ``summary``), ``machine`` (:func:`machine_info` at the start, plus ``load_avg_end``, ``realtime``
    = the RT steps applied in the loop children), ``lane_step_us`` / ``lane_step_p99_us`` /
    ``lane_prepare_s`` (path size in poses as a string -> median / p99 [us], preparation [s]),
    ``lane_step_ratio`` (median at the most poses over the fewest), ``lane_cycles``, ``targets``
    (each with ``limit``, ``value``, ``pass``).
    """
    from iiwa_comanip.runtime.config import load_config

    say = progress or (lambda text: None)
    machine = machine_info()
    config = load_config(config_path)
    say(f"step: {step_iterations} iterations of the controller step and of the raw model calls")
    step = bench_step(config, iterations=step_iterations)
    say(f"lane: {lane_cycles} cycles on paths of {', '.join(str(n) for n in lane_poses)} poses")
    lane = bench_lane(config, lane_poses, cycles=lane_cycles)
    loops: dict[str, dict[str, Any]] = {}
    for rate in rates_hz:
        say(f"loop: {rate:g} Hz for {loop_s:g} s with mock hardware")
        res = run_loop_child(rate, loop_s, config_path=config_path, realtime=realtime, baseline_s=baseline_s)
        d = res.as_dict()
        loops[_rate_key(rate)] = d
    load = bus_load_of(config)
    try:
        machine["load_avg_end"] = [round(v, 2) for v in os.getloadavg()]
    except OSError:
        machine["load_avg_end"] = []
    rts = [v["realtime"] for v in loops.values()]
    machine["realtime"] = rts[0] if rts else {"enabled": False}
    out: dict[str, Any] = {
        "step_median_us": round(step.step_median_us, 2),
        "step_p99_us": round(step.step_p99_us, 2),
        "pinocchio_median_us": round(step.pinocchio_median_us, 2),
        "pinocchio_p99_us": round(step.pinocchio_p99_us, 2),
        "step_to_pinocchio_ratio": round(step.ratio, 2),
        "step_iterations": step.iterations,
        "loop": loops,
        "bus_load_fraction": round(load.fraction, 4),
        "bus_load": {"rate_hz": float(config.loop.rate_hz), "bitrate": load.bitrate, "summary": load.summary()},
        "machine": machine,
        "lane_step_us": {str(n): round(v, 2) for n, v in lane.median_us.items()},
        "lane_step_p99_us": {str(n): round(v, 2) for n, v in lane.p99_us.items()},
        "lane_prepare_s": {str(n): round(v, 3) for n, v in lane.prepare_s.items()},
        "lane_step_ratio": round(lane.ratio, 3),
        "lane_cycles": lane.cycles,
    }
    out["targets"] = _targets(out)
    return out


def _targets(r: dict[str, Any]) -> dict[str, dict[str, Any]]:
    t: dict[str, dict[str, Any]] = {
        "step_median_us": {"limit": TARGETS["step_median_us"], "value": r["step_median_us"]},
        "step_to_pinocchio_ratio": {"limit": TARGETS["step_to_pinocchio_ratio"], "value": r["step_to_pinocchio_ratio"]},
        "bus_load_fraction": {"limit": TARGETS["bus_load_fraction"], "value": r["bus_load_fraction"]},
    }
    if "200" in r["loop"]:
        t["skipped_200hz"] = {"limit": TARGETS["skipped_200hz"], "value": r["loop"]["200"]["skipped"]}
    if "500" in r["loop"]:
        t["p99_500hz_us"] = {"limit": TARGETS["p99_500hz_us"], "value": round(r["loop"]["500"]["p99_us"], 1)}
    if "lane_step_ratio" in r:
        t["lane_step_ratio"] = {"limit": TARGETS["lane_step_ratio"], "value": r["lane_step_ratio"]}
    for v in t.values():
        v["pass"] = bool(v["value"] <= v["limit"])
    return t


def machine_line(m: dict[str, Any], rt_text: str) -> str:
    """One sentence describing the machine of a :func:`machine_info` dict."""
    load = " ".join(f"{v:.2f}" for v in m.get("load_avg", []))
    load_end = " ".join(f"{v:.2f}" for v in m.get("load_avg_end", []))
    pressure = m.get("cpu_pressure_avg10")
    return (f"Machine: {m['cpu']}, {m['cores']} cores ({m['cpus_allowed']} allowed), {m['kernel']}; "
            f"Python {m['python']}, numpy {m['numpy']}, Pinocchio {m['pinocchio']}; load average at start "
            f"{load}, at end {load_end}" + (f" (CPU pressure {pressure:.0f} %)" if pressure is not None else "")
            + f"; real-time setup {rt_text}.")


def format_report(r: dict[str, Any]) -> str:
    """The result as Markdown tables (for the terminal and the README)."""
    m = r["machine"]
    rt = m.get("realtime", {})
    rt_text = ("applied: " + ", ".join(rt.get("applied", [])) + ("; refused: " + ", ".join(rt["degraded"])
               if rt.get("degraded") else "")) if rt.get("enabled") else "not requested"
    lines = [
        "| measurement | median [us] | p99 [us] |",
        "|---|---:|---:|",
        f"| full step (controller + RPDO encoding) | {r['step_median_us']:.1f} | {r['step_p99_us']:.1f} |",
        f"| raw Pinocchio + SVD calls of the step | {r['pinocchio_median_us']:.1f} | {r['pinocchio_p99_us']:.1f} |",
        f"| ratio step / raw | {r['step_to_pinocchio_ratio']:.2f} | |",
    ]
    for n, med in r.get("lane_step_us", {}).items():
        size = f"{int(n):,}".replace(",", " ")
        lines.append(f"| lane step (step + guard + arrow), {size} poses | {med:.1f} | {r['lane_step_p99_us'][n]:.1f} |")
    if "lane_step_ratio" in r:
        lines.append(f"| ratio lane step most / fewest poses | {r['lane_step_ratio']:.2f} | |")
    lines += [
        "",
        "| loop rate | duration | ticks | lateness p50 [us] | p99 [us] | max [us] | overruns | skipped | "
        "work p99 [us] |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    notes: list[str] = []
    for key, v in r["loop"].items():
        lines.append(f"| {key} Hz | {v['duration_s']:g} s | {v['ticks']} | {v['p50_us']:.1f} | {v['p99_us']:.0f} | "
                     f"{v['max_us']:.0f} | {v['overruns']} | {v['skipped']} | {v['work_p99_us']:.0f} |")
        f = v.get("fault")
        if f:
            notes.append(f"{key} Hz: the controller latched {f['code']} at {f['t_s']:g} s ({f['message']}); "
                         f"end state {v['state']}")
        if v.get("bus_load_limit_lifted"):
            notes.append(f"{key} Hz: the drive cycle needs {100 * v['bus_load_fraction']:.0f} % of the CAN bus, "
                         "above the configured limit; lifted for the virtual bus")
    for key, v in r["loop"].items():
        b = v.get("baseline") or {}
        if b:
            lines.append(f"| {key} Hz, no work | {b['duration_s']:g} s | {b['ticks']} | {b['p50_us']:.1f} | "
                         f"{b['p99_us']:.0f} | {b['max_us']:.0f} | {b['overruns']} | {b['skipped']} | |")
    if notes:
        lines.append("")
    lines += [f"- {n}" for n in notes]
    bl = r["bus_load"]
    lines += [
        "",
        f"CAN bus load (worst case) at {bl['rate_hz']:g} Hz and {bl['bitrate'] / 1e6:g} Mbit/s: "
        f"{100 * r['bus_load_fraction']:.1f} %",
        "",
        machine_line(m, rt_text),
    ]
    if "targets" in r:
        lines += ["", "Targets: " + "; ".join(
            f"{k} {v['value']} <= {v['limit']}: {'pass' if v['pass'] else 'MISS'}" for k, v in r["targets"].items())]
    return "\n".join(lines)


# --------------------------------------------------------------------------- child process entry
def _child_main(argv: Sequence[str] | None = None) -> int:
    """``python -m iiwa_comanip.bench --rate HZ --duration S``: one loop run, its result as one JSON line."""
    import argparse

    from iiwa_comanip.errors import ComanipError
    from iiwa_comanip.runtime.config import load_config

    p = argparse.ArgumentParser(prog="python -m iiwa_comanip.bench", description=_child_main.__doc__)
    p.add_argument("--rate", type=float, required=True)
    p.add_argument("--duration", type=float, required=True)
    p.add_argument("--config", default=None)
    p.add_argument("--baseline", type=float, default=0.0)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--realtime", dest="realtime", action="store_true", default=None)
    g.add_argument("--no-realtime", dest="realtime", action="store_false")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        res = bench_loop(load_config(args.config), args.rate, args.duration, realtime=args.realtime,
                         baseline_s=args.baseline)
    except ComanipError as exc:
        print(f"bench loop {args.rate:g} Hz: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(res.as_dict()), flush=True)
    return 0


if __name__ == "__main__":  # pragma: no cover - run by run_loop_child
    sys.exit(_child_main())

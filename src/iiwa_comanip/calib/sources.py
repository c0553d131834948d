"""Where calibration samples ``(t [s], q (n,) [rad], tau (n,) [Nm])`` come from.

* :class:`SimulatedToolArm`: one simulated arm carrying a known tool (the ground truth of a
  test), with white torque noise and constant joint torque offsets; it moves itself through the
  poses (:meth:`SimulatedToolArm.move_to` yields the motion, then still samples forever).
* :func:`simulated_arm`: the same with an arm whose *own* inertials are not the model's (drawn
  errors, or another URDF's): the rehearsal of ``calibrate-arm``.
* :class:`ArmLinkSource`: the real arm's stream from :class:`iiwa_comanip.hw.armlink.ArmLinkReceiver`.

Simulated torques::

    tau = g(q) − J(q)ᵀ [m·g_tcp; (m c) × g_tcp] + b + e,   e ~ N(0, σ²) per joint and sample

(``model.joint_torques`` with the tool's weight at the TCP). While moving (minimum-jerk
interpolation between poses) the quasi-static torque is taken at the moving ``q`` (computed on
every 10th sample and interpolated) plus an inertial-like term ``k·q̈`` (``k = 2 kg·m²``): samples
from motion are biased, so a calibration that used them would be visibly wrong.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from iiwa_comanip.calib.tool import GRAVITY_M_S2, Sample
from iiwa_comanip.errors import ArmLinkError, CalibrationError

if TYPE_CHECKING:
    from iiwa_comanip.hw.armlink import ArmLinkReceiver
    from iiwa_comanip.model import RobotModel, ToolLoad
    from iiwa_comanip.runtime.config import Config

__all__ = ["SimulatedToolArm", "ArmLinkSource", "tool_wrench", "simulated_arm", "CALIBRATION_MAX_AGE_S",
           "open_calibration_receiver"]

#: transit delay [s] up to which the calibration commands accept an arm-link sample. They time the
#: samples by the sender's stamps, so delay does not matter to them; only the control loop needs the
#: link's 50 ms (a calibration PC that polls late, being loaded, must not turn every sample stale)
CALIBRATION_MAX_AGE_S = 1.0


def open_calibration_receiver(config: Config, arms: Sequence[str], bind_host: str | None = None,
                              port: int | None = None) -> ArmLinkReceiver:
    """The arm-link receiver of ``calibrate-tool`` / ``calibrate-arm`` on the robot: ``[arm_link]``'s address
    (or ``bind_host`` / ``port``), sender list, key and sequence checks, samples up to
    :data:`CALIBRATION_MAX_AGE_S` in transit."""
    from iiwa_comanip.hw.armlink import ArmLinkReceiver as Receiver
    from iiwa_comanip.hw.udp import load_key_file

    link = config.arm_link
    key = load_key_file(link.hmac_key_file) if link.hmac_key_file is not None else None
    return Receiver(bind_host or link.bind_host, port or link.port, arms=tuple(arms),
                    max_age_s=CALIBRATION_MAX_AGE_S, allowed_senders=link.allowed_senders, key=key,
                    max_seq_jump=link.max_seq_jump, resync_count=link.resync_datagrams)


def tool_wrench(base_R_tcp: np.ndarray, mass_kg: float, com_m: npt.ArrayLike,
                gravity_m_s2: float = GRAVITY_M_S2) -> np.ndarray:
    """(6,) ``[F; T]`` the tool's weight applies at the TCP, TCP frame [N, Nm]."""
    g_t = np.asarray(base_R_tcp, dtype=float).T @ np.array((0.0, 0.0, -gravity_m_s2))
    F = mass_kg * g_t
    return np.concatenate([F, np.cross(np.asarray(com_m, dtype=float), F)])


class SimulatedToolArm:
    """A simulated arm carrying a tool, sampled at ``rate_hz``.

    Args:
        model: :class:`iiwa_comanip.model.RobotModel`.
        arm: arm name.
        mass_kg, com_m: the true tool (CoM in the TCP frame [m]).
        torque_noise_nm: white noise std per joint and sample [Nm].
        offsets_nm: constant joint torque offsets (n,) [Nm]; None: drawn uniform in
            ``[−max_offset_nm, max_offset_nm]`` from ``rng``.
        rng: generator for noise and offsets.
        q0: start pose (default the model's holding pose).
        max_speed_rad_s: peak joint speed of the moves.
    """

    def __init__(self, model: RobotModel, arm: str, mass_kg: float, com_m: Sequence[float], *, rate_hz: float = 200.0,
                 torque_noise_nm: float = 0.5, offsets_nm: Sequence[float] | None = None,
                 max_offset_nm: float = 1.0, rng: np.random.Generator | None = None,
                 q0: Sequence[float] | None = None, max_speed_rad_s: float = 0.8,
                 gravity_m_s2: float = GRAVITY_M_S2) -> None:
        if rate_hz <= 0 or torque_noise_nm < 0 or max_offset_nm < 0:
            raise CalibrationError(f"simulated arm: rate_hz = {rate_hz}, torque_noise_nm = {torque_noise_nm}, "
                                   f"max_offset_nm = {max_offset_nm}: need > 0, >= 0, >= 0")
        self.model = model
        self.arm = arm
        self.mass_kg = float(mass_kg)
        self.com_m = np.asarray(com_m, dtype=float)
        self.dt_s = 1.0 / rate_hz
        self.noise_nm = float(torque_noise_nm)
        self.rng = rng or np.random.default_rng(0)
        q_start = np.asarray(q0 if q0 is not None else model.hold_q(arm), dtype=float)
        self.n = q_start.shape[0]
        self.offsets_nm = (np.asarray(offsets_nm, dtype=float) if offsets_nm is not None
                           else np.asarray(self.rng.uniform(-max_offset_nm, max_offset_nm, self.n), dtype=float))
        self.q = q_start
        self.t_s = 0.0
        self.max_speed_rad_s = float(max_speed_rad_s)
        self.gravity_m_s2 = gravity_m_s2

    def static_torque(self, q: npt.ArrayLike) -> np.ndarray:
        """(n,) noise-free torque at rest at ``q``, offsets included [Nm]."""
        R = self.model.tcp_rotation(self.arm, q)
        W = tool_wrench(R, self.mass_kg, self.com_m, self.gravity_m_s2)
        return np.asarray(self.model.joint_torques(self.arm, q, W), dtype=float) + self.offsets_nm

    def still(self, n_samples: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``n_samples`` at the current pose, vectorized: ``(t (N,), q (N, n), tau (N, n))``."""
        tau0 = self.static_torque(self.q)
        t = self.t_s + self.dt_s * np.arange(1, n_samples + 1)
        tau = tau0 + self.noise_nm * self.rng.standard_normal((n_samples, self.n))
        self.t_s = float(t[-1])
        return t, np.broadcast_to(self.q, (n_samples, self.n)).copy(), tau

    def move(self, q_target: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The motion to ``q_target`` (minimum jerk, peak speed ``max_speed_rad_s``) as arrays."""
        qt = np.asarray(q_target, dtype=float)
        d = qt - self.q
        dist = float(np.max(np.abs(d)))
        T = max(0.5, 1.875 * dist / self.max_speed_rad_s)   # min-jerk peak speed = 1.875 dist / T
        N = max(2, int(math.ceil(T / self.dt_s)))
        s = np.arange(1, N + 1) / N
        shape = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
        acc = (60 * s - 180 * s ** 2 + 120 * s ** 3) / T ** 2
        q = self.q + shape[:, None] * d
        knots = np.unique(np.r_[np.arange(0, N, 10), N - 1])
        tau_k = np.array([self.static_torque(q[i]) for i in knots])
        tau = np.empty((N, self.n))
        for j in range(self.n):
            tau[:, j] = np.interp(np.arange(N), knots, tau_k[:, j])
        tau += 2.0 * acc[:, None] * d + self.noise_nm * self.rng.standard_normal((N, self.n))
        t = self.t_s + self.dt_s * np.arange(1, N + 1)
        self.t_s = float(t[-1])
        self.q = qt.copy()
        return t, q, tau

    def move_to(self, q_target: Sequence[float], chunk: int = 200) -> Iterator[Sample]:
        """Yield the move to ``q_target``, then still samples there without end."""
        for row in zip(*self.move(q_target)):
            yield row
        while True:
            for row in zip(*self.still(chunk)):
                yield row


def simulated_arm(model: RobotModel, arm: str, *, seed: int, truth_urdf: str | None = None,
                  mounts: Mapping[str, Sequence[float]] | None = None, mass_error: float = 0.2,
                  com_error_m: float = 0.03, max_offset_nm: float = 1.0, tool: ToolLoad | None = None,
                  torque_noise_nm: float = 0.5, rate_hz: float = 200.0) -> SimulatedToolArm:
    """A simulated arm whose true gravity differs from ``model``'s (deterministic for a ``seed``).

    The truth is a copy of ``model`` whose links' masses and centres of mass are drawn around the
    model's (:func:`iiwa_comanip.calib.arm.perturbed_parameters`: each mass times ``1 + U(±mass_error)``,
    each CoM coordinate ``+ U(±com_error_m)`` [m]) or, with ``truth_urdf``, that URDF's arm (same
    joint and TCP names, ``mounts`` as for ``model``). The sensors get constant offsets
    ``U(±max_offset_nm)`` [Nm] per joint and white noise ``torque_noise_nm``. ``tool``: a load the
    arm carries at the TCP (``mass_kg``, ``com_m``; None: no tool). Draw order from
    ``numpy.random.default_rng(seed)``: the inertial errors, then the offsets, then the noise. The
    returned arm's ``model`` is the truth.
    """
    from iiwa_comanip.calib.arm import perturbed_parameters
    from iiwa_comanip.model import RobotModel

    rng = np.random.default_rng(seed)
    a = model.arm(arm)
    if truth_urdf is not None:
        truth = RobotModel.from_urdf(truth_urdf, arms={arm: a.spec},
                                     mounts={arm: mounts[arm]} if mounts and arm in mounts else None)
    else:
        truth = model.copy()
        truth.arm(arm).set_gravity_parameters(perturbed_parameters(model, arm, rng, mass_error=mass_error,
                                                                   com_error_m=com_error_m))
    mass = float(tool.mass_kg) if tool is not None else 0.0
    com = tuple(tool.com_m) if tool is not None else (0.0, 0.0, 0.0)
    return SimulatedToolArm(truth, arm, mass, com, rate_hz=rate_hz, torque_noise_nm=torque_noise_nm,
                            max_offset_nm=max_offset_nm, rng=rng)


class ArmLinkSource:
    """Samples of one arm from an :class:`~iiwa_comanip.hw.armlink.ArmLinkReceiver` (an iterator).

    Polls the receiver every ``poll_period_s`` and yields each new sample as
    ``(stamp_s, q, tau)`` (the sender's clock, so speeds are computed from the arm's own time
    stamps). Raises :class:`~iiwa_comanip.errors.ArmLinkError` when no new sample arrives for
    ``timeout_s``.
    """

    def __init__(self, receiver: ArmLinkReceiver, arm: str, *, poll_period_s: float = 0.001, timeout_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep) -> None:
        self.receiver = receiver
        self.arm = arm
        self.poll_period_s = poll_period_s
        self.timeout_s = timeout_s
        self.clock = clock
        self.sleep = sleep
        self._last_seq: int | None = None

    def __iter__(self) -> Iterator[Sample]:
        return self

    def __next__(self) -> Sample:
        start = self.clock()
        while True:
            now = self.clock()
            self.receiver.poll(now)
            s = self.receiver.latest(self.arm)
            if s is not None and s.seq != self._last_seq:
                self._last_seq = s.seq
                return float(s.stamp_s), np.array(s.q, dtype=float), np.array(s.tau, dtype=float)
            if now - start > self.timeout_s:
                raise ArmLinkError(f"arm link: no new sample of the {self.arm} arm for {self.timeout_s:.1f} s")
            self.sleep(self.poll_period_s)

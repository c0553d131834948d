"""What differs between the simulated robot and the controller's idea of it (issue #15, item 2).

Every operator runs against the same disturbances, drawn from the run's seed:

* **Tool error** (:func:`plant_tools`): the simulated arms carry tools whose mass and centre of mass
  differ from the tool files the controller compensates with (eq. 1-4) by a drawn error,
  ``m = m_file + N(0, σ_m)``, ``c = c_file + N(0, σ_c)`` per axis. Presets (:data:`TOOL_ERRORS`):

  - ``"calibrated"`` (default): the spread ``calibrate-tool`` measured on simulated arms
    (README "Tool calibration", ``tests/unit/test_calibration.py``): σ_m = 1.4 g and
    σ(m·c) = 0.85 mm·kg per axis, i.e. σ_c = 0.85 mm·kg / m;
  - ``"datasheet"``: the uncertainty the tool file states (``mass_std_kg``, ``com_std_m``; the shipped
    nominal files: 0.1 kg and 1 cm);
  - ``"none"``: the plant's tools are the files'.

  A tool's weight acts along gravity, so a wrong mass or CoM changes only ``f_z``, ``t_x`` and ``t_y``
  of the compensated wrench in the base frame (eq. 1-4: ``δF = δm·G``, ``δT = δ(m·R c) × G``): eq. 8-10
  use ``f_x``, ``f_y`` and ``t_z``, so tool errors do not move the platform (tested), but they do
  reach the supervisor's force checks.
* **Torque sensors**: white noise per joint and sample and a constant offset per joint
  (``SimOptions.torque_noise_nm``, ``torque_bias_nm``; :class:`~iiwa_comanip.sim.arms.SimulatedArms`).
* **Arm link** (:class:`ArmLinkChannel`): each arm's datagram reaches the controller ``latency``
  cycles after it was measured (stamped with its measurement time) and is lost with probability
  ``loss`` (independently per arm and cycle; the controller keeps the last sample, the supervisor
  faults ``ARM_STALE`` when none arrives for ``arm_sample_max_age_s``).
* **Part twist**: the operators turn the part at bends (:mod:`iiwa_comanip.sim.turning`).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from iiwa_comanip.errors import ConfigError

if TYPE_CHECKING:
    from iiwa_comanip.layers.force import ToolParams
    from iiwa_comanip.runtime.config import ToolFile

__all__ = ["ToolErrorName", "TOOL_ERRORS", "CALIBRATED_MASS_STD_KG", "CALIBRATED_MASS_COM_STD_KG_M",
           "tool_error_std", "plant_tools", "ArmLinkChannel", "Datagram"]

ToolErrorName = Literal["none", "calibrated", "datasheet"]
TOOL_ERRORS: tuple[ToolErrorName, ...] = ("none", "calibrated", "datasheet")
#: calibrate-tool's measured spread (README "Tool calibration"): mass [kg] and mass x CoM [kg m] per axis
CALIBRATED_MASS_STD_KG = 0.0014
CALIBRATED_MASS_COM_STD_KG_M = 0.85e-3


def tool_error_std(kind: ToolErrorName, tool: ToolParams, file: ToolFile | None) -> tuple[float, float]:
    """``(σ_m [kg], σ_c [m])`` of the drawn tool error for the preset ``kind`` (module docstring)."""
    if kind == "none":
        return 0.0, 0.0
    if kind == "calibrated":
        m = max(float(tool.mass_kg), 0.05)
        return CALIBRATED_MASS_STD_KG, CALIBRATED_MASS_COM_STD_KG_M / m
    if kind == "datasheet":
        if file is None:
            return 0.0, 0.0
        return float(file.mass_std_kg), float(max(file.com_std_m))
    raise ConfigError("--tool-error", "tool_error", kind, f"one of {', '.join(TOOL_ERRORS)}")


def plant_tools(tools: Mapping[str, ToolParams], files: Mapping[str, ToolFile | None], kind: ToolErrorName,
                rng: np.random.Generator) -> dict[str, ToolParams]:
    """The tools the simulated arms really carry: the controller's ``tools`` plus a drawn error.

    Four normal draws per arm, in the order of ``tools``, whatever ``kind`` (so the rest of the run's
    random stream does not depend on the preset). The mass stays >= 0.
    """
    from iiwa_comanip.layers.force import ToolParams

    out = {}
    for arm, tool in tools.items():
        z = rng.standard_normal(4)
        s_m, s_c = tool_error_std(kind, tool, files.get(arm))
        com = tuple(float(c) + s_c * float(e) for c, e in zip(tool.com_m, z[1:]))
        out[arm] = ToolParams(mass_kg=max(0.0, float(tool.mass_kg) + s_m * float(z[0])),
                              com_m=(com[0], com[1], com[2]))
    return out


@dataclass(frozen=True, slots=True)
class Datagram:
    """One arm sample on its way to the controller: measured in cycle ``seq`` at ``t_s`` [s]."""

    arm: str
    seq: int
    t_s: float
    q: np.ndarray
    tau: np.ndarray


class ArmLinkChannel:
    """Latency (whole cycles) and loss of the arm link's datagrams (module docstring).

    :meth:`send` takes this cycle's samples and returns those due now, oldest first. One uniform draw
    per datagram whatever ``loss`` is, so the random stream does not depend on it. The stream runs
    before the first cycle (the arms stream from power-on): the first call also delivers the first
    samples as if measured ``1..latency`` cycles of ``period_s`` earlier (seq ``k − j``).
    """

    def __init__(self, latency_cycles: int, loss: float, rng: np.random.Generator, period_s: float = 0.005) -> None:
        if latency_cycles < 0:
            raise ConfigError("--arm-link", "latency_cycles", latency_cycles, "an integer >= 0")
        if not (math.isfinite(loss) and 0.0 <= loss < 1.0):
            raise ConfigError("--arm-link", "loss", loss, "a fraction in [0, 1)")
        self.latency_cycles = int(latency_cycles)
        self.loss = float(loss)
        self._rng = rng
        self._queue: deque[tuple[int, Datagram]] = deque()
        self._period_s = float(period_s)
        self._primed = False
        self.sent = 0
        self.lost = 0

    def send(self, k: int, samples: Mapping[str, tuple[np.ndarray, np.ndarray]], t_s: float) -> list[Datagram]:
        """Cycle ``k``'s samples ``{arm: (q, tau)}`` measured at ``t_s``; returns the datagrams due in cycle ``k``."""
        if not self._primed:
            self._primed = True
            for j in range(self.latency_cycles, 0, -1):
                for arm, (q, tau) in samples.items():
                    self._queue.append((k + self.latency_cycles - j,
                                        Datagram(arm, k - j, t_s - j * self._period_s, q.copy(), tau.copy())))
        for arm, (q, tau) in samples.items():
            lost = float(self._rng.uniform()) < self.loss
            if lost:
                self.lost += 1
                continue
            self._queue.append((k + self.latency_cycles, Datagram(arm, k, t_s, q, tau)))
        due = []
        while self._queue and self._queue[0][0] <= k:
            due.append(self._queue.popleft()[1])
        self.sent += len(due)
        return due

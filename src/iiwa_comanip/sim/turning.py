"""How a simulated person turns the part at bends (the twist that exercises eq. 6 and 10).

People carrying a long part with a partner turn it to keep it square to where they walk: the 2 m part
is held across the robot (along its y axis), so the robot's forward axis should follow the walking
direction. :class:`PartTurner` is that habit as a small controller on what the person perceives:

* the heading error ``e = wrap(ψ_walk − ψ − e₀)`` between the walking direction ``ψ_walk`` and the
  part's (the robot's) heading ``ψ``, less an accepted offset ``e₀`` (below);
* errors within ``dead_band_rad`` are left alone (nobody corrects a few degrees);
* a wanted turn rate ``ω_d = clip(gain · e, ±max_rate)`` and a couple that pushes harder while the
  part turns slower than wanted (PI on the rate error, by feel: no knowledge of the controller's
  eq. 10 gain or threshold) ``M = Kp (ω_d − ω) + I``, ``İ = Ki (ω_d − ω)``, ``|M| <= max_couple``;
* **resistance**: if the part does not turn (``|ω| < 0.02 rad/s``) while the person twists at 80 % of
  their limit or more for ``patience_s``, they stop twisting and accept the current error as the new
  offset ``e₀`` (the part "does not want to turn" there); the offset is forgotten once the walking
  direction has changed by more than ``retry_rad`` since, i.e. at the next bend.

All angles in radians, rates in rad/s, couples in N·m about the vertical at the grip, time in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from iiwa_comanip.errors import ConfigError

__all__ = ["TurnHabit", "PartTurner", "wrap"]


def wrap(a: float) -> float:
    """Angle ``a`` [rad] wrapped to ``(−π, π]``."""
    return math.atan2(math.sin(a), math.cos(a))


@dataclass(frozen=True)
class TurnHabit:
    """One person's way of turning the part (SI units; see the module docstring)."""

    gain_1_s: float = 1.0
    max_rate_rad_s: float = 0.3
    dead_band_rad: float = math.radians(10.0)
    kp_nm_s: float = 40.0
    ki_nm: float = 40.0
    max_couple_nm: float = 20.0
    patience_s: float = 3.0
    retry_rad: float = math.radians(30.0)

    def __post_init__(self) -> None:
        for key in ("gain_1_s", "max_rate_rad_s", "dead_band_rad", "kp_nm_s", "ki_nm", "max_couple_nm",
                    "patience_s", "retry_rad"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError("<TurnHabit>", key, v, "a finite value >= 0")


class PartTurner:
    """The couple a person applies to turn the part toward where they walk (module docstring).

    ``enabled = False`` gives a couple of zero always (the operator never twists the part).
    """

    def __init__(self, habit: TurnHabit, *, enabled: bool = True) -> None:
        self.habit = habit
        self.enabled = bool(enabled)
        self._integral = 0.0
        self._offset = 0.0
        self._offset_walk: float | None = None     # walking direction when the offset was accepted
        self._stuck_s = 0.0

    def reset(self) -> None:
        self._integral = 0.0
        self._offset = 0.0
        self._offset_walk = None
        self._stuck_s = 0.0

    def couple(self, dt: float, walk_rad: float, heading_rad: float, wz_rad_s: float) -> float:
        """The couple [N·m] for the walking direction ``walk_rad``, the part's heading ``heading_rad`` and
        turn rate ``wz_rad_s`` as perceived, after ``dt`` [s] since the last call."""
        if not self.enabled:
            return 0.0
        h = self.habit
        if self._offset_walk is not None and abs(wrap(walk_rad - self._offset_walk)) > h.retry_rad:
            self._offset, self._offset_walk = 0.0, None          # a new bend: try again
        err = wrap(walk_rad - heading_rad - self._offset)
        want = 0.0 if abs(err) <= h.dead_band_rad else max(-h.max_rate_rad_s, min(h.max_rate_rad_s, h.gain_1_s * err))
        rate_err = want - wz_rad_s
        if want == 0.0:
            self._integral *= math.exp(-dt / 0.3) if dt > 0.0 else 1.0     # ease off when content
        else:
            self._integral += h.ki_nm * rate_err * dt
        lim = h.max_couple_nm
        self._integral = max(-lim, min(lim, self._integral))
        m = max(-lim, min(lim, h.kp_nm_s * rate_err + self._integral))
        if abs(m) >= 0.8 * lim > 0.0 and abs(wz_rad_s) < 0.02:
            self._stuck_s += dt
            if self._stuck_s >= h.patience_s:                 # it will not turn: accept the offset
                self._offset = wrap(walk_rad - heading_rad)
                self._offset_walk = walk_rad
                self._integral = 0.0
                self._stuck_s = 0.0
                return 0.0
        else:
            self._stuck_s = 0.0
        return m

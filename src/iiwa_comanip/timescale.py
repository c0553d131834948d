"""One factor for every timeout that depends on the machine's speed: ``$IIWA_COMANIP_TIMEOUT_SCALE``.

A number in [1, 1000] (default 1) that slow or loaded machines and emulated test rigs set. It
stretches:

- every wall-clock timeout of the test suite (waiting for a process, a socket, a page, a state,
  and pytest-timeout's limit per test), through :func:`scaled`;
- the HIL rig's durations (divides its loop rates); ``tools/vcan-run`` multiplies it by 20 under
  qemu's software emulation;
- the CAN master's *blocking* timeouts in the daemon (boot-up, SDO, state transition, stop:
  :func:`iiwa_comanip.runtime.hardware.blocking_timeout_overrides`), never the drives' own
  communication timeouts, which come from ``[can]``.

It never changes what the robot does on a real-time kernel with the factor unset. The older names
``IIWA_HIL_TIME_SCALE`` (HIL harness) and ``IIWA_COMANIP_CAN_TIMEOUT_SCALE`` (CAN master) are still
read, in that order, when the new one is unset.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping

from iiwa_comanip.errors import ConfigError

__all__ = ["TIMEOUT_SCALE_ENV", "LEGACY_ENVS", "MAX_SCALE", "scale_source", "timeout_scale", "scaled"]

TIMEOUT_SCALE_ENV = "IIWA_COMANIP_TIMEOUT_SCALE"
#: older names of the same factor, read when :data:`TIMEOUT_SCALE_ENV` is unset (first set wins)
LEGACY_ENVS = ("IIWA_HIL_TIME_SCALE", "IIWA_COMANIP_CAN_TIMEOUT_SCALE")
MAX_SCALE = 1000.0


def scale_source(environ: Mapping[str, str] | None = None) -> tuple[str, float] | None:
    """``(variable, factor)`` of the first of :data:`TIMEOUT_SCALE_ENV`, :data:`LEGACY_ENVS` that is set
    and not empty, or None. A value outside [1, :data:`MAX_SCALE`] is a :class:`ConfigError` naming
    the variable."""
    env = os.environ if environ is None else environ
    for name in (TIMEOUT_SCALE_ENV, *LEGACY_ENVS):
        text = env.get(name, "")
        if not text:
            continue
        try:
            scale = float(text)
        except ValueError:
            scale = math.nan
        if not (math.isfinite(scale) and 1.0 <= scale <= MAX_SCALE):
            raise ConfigError("environment", name, text, f"a number in [1, {MAX_SCALE:g}]")
        return name, scale
    return None


def timeout_scale(environ: Mapping[str, str] | None = None) -> float:
    """The factor (1 when no variable is set)."""
    found = scale_source(environ)
    return 1.0 if found is None else found[1]


def scaled(seconds: float, environ: Mapping[str, str] | None = None) -> float:
    """``seconds`` [s] times the factor: a timeout that depends on the machine's speed."""
    return seconds * timeout_scale(environ)

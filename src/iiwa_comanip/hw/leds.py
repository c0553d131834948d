"""LED backends: four light groups (front, rear, left, right) on GPIO lines.

The feedback layer (:class:`iiwa_comanip.layers.feedback.LedPattern`) computes, on the loop's
clock, which groups are lit this cycle (blinking included); a backend only sets lines::

    backend.set(state)      # state has bool attributes front, rear, left, right
    backend.close()         # all off, lines released

- :class:`GpiodLedBackend` drives GPIO lines through libgpiod v2's Python bindings
  (``gpiod.request_lines``, ``gpiod.LineSettings``, ``gpiod.line.Value``); it writes only when
  the state changes. ``gpiod`` is imported when the backend is made, so the package works
  without it (``pip install 'iiwa-comanip[gpio]'`` on the robot).
- :class:`RecordingLedBackend` records ``(t_s, LedLights)`` at each change (tests, simulation, demo).
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

from iiwa_comanip.errors import HardwareError

LIGHTS = ("front", "rear", "left", "right")


class LedStateLike(Protocol):
    """Any object with the four lights' on/off (``layers.feedback.LedState``, :class:`LedLights`)."""

    @property
    def front(self) -> bool: ...

    @property
    def rear(self) -> bool: ...

    @property
    def left(self) -> bool: ...

    @property
    def right(self) -> bool: ...


class LedLights(NamedTuple):
    """An immutable copy of an LED state (what the recording backend stores)."""

    front: bool
    rear: bool
    left: bool
    right: bool


def lights_of(state: LedStateLike) -> LedLights:
    return LedLights(bool(state.front), bool(state.rear), bool(state.left), bool(state.right))


class LedBackend(Protocol):
    def set(self, state: LedStateLike) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True, slots=True)
class LedGpioConfig:
    """Where the lights are wired (see ``hw/gpio.md``).

    ``chip_path`` is the GPIO character device; ``front`` .. ``right`` are line offsets on it.
    ``active_low``: the light is on when the line is driven low (sinking driver).
    """

    chip_path: str = "/dev/gpiochip0"
    front: int = 17
    rear: int = 27
    left: int = 22
    right: int = 23
    active_low: bool = False
    consumer: str = "iiwa-comanip-leds"

    @classmethod
    def from_section(cls, leds: Any) -> LedGpioConfig:
        """From the ``[leds]`` config section (``runtime.config.LedsSection``: chip, active_low, lines)."""
        ln = leds.lines
        return cls(chip_path=str(leds.chip), front=ln.front, rear=ln.rear, left=ln.left, right=ln.right,
                   active_low=bool(leds.active_low))

    def offsets(self) -> tuple[int, int, int, int]:
        return (self.front, self.rear, self.left, self.right)


class GpiodLedBackend:
    """LEDs on GPIO lines via libgpiod v2. Lines are requested as outputs, initially off.

    Active-low wiring is handled by the kernel (``LineSettings(active_low=True)``): the backend
    always writes logical values, ``Value.ACTIVE`` = lit. Errors (no ``gpiod``, wrong version,
    chip missing, line busy, a failed write) raise :class:`HardwareError` naming the chip and lines.
    """

    def __init__(self, config: LedGpioConfig = LedGpioConfig()) -> None:
        offsets = config.offsets()
        if len(set(offsets)) != len(offsets) or min(offsets) < 0:
            raise HardwareError(f"LED GPIO: line offsets {dict(zip(LIGHTS, offsets))}: must be distinct and >= 0")
        self.config = config
        try:
            gpiod = importlib.import_module("gpiod")
            gpiod_line = importlib.import_module("gpiod.line")
        except ImportError as exc:
            raise HardwareError(
                "LED GPIO: the Python package 'gpiod' (libgpiod v2 bindings) is not installed "
                "(pip install 'iiwa-comanip[gpio]'), or use the recording LED backend") from exc
        if not hasattr(gpiod, "request_lines"):
            raise HardwareError(f"LED GPIO: gpiod {getattr(gpiod, '__version__', '?')} is not libgpiod v2 "
                                "(no gpiod.request_lines); install gpiod>=2.1")
        self._value_on = gpiod_line.Value.ACTIVE
        self._value_off = gpiod_line.Value.INACTIVE
        settings = gpiod.LineSettings(direction=gpiod_line.Direction.OUTPUT, output_value=self._value_off,
                                      active_low=bool(config.active_low))
        try:
            self._request: Any = gpiod.request_lines(config.chip_path, consumer=config.consumer,
                                                     config={offsets: settings})
        except (OSError, ValueError) as exc:
            raise HardwareError(f"LED GPIO: cannot request lines {dict(zip(LIGHTS, offsets))} "
                                f"on {config.chip_path}: {exc}") from exc
        self._offsets = offsets
        self._last: LedLights | None = LedLights(False, False, False, False)
        self.writes = 0

    def set(self, state: LedStateLike) -> None:
        lights = lights_of(state)
        if lights == self._last:
            return
        if self._request is None:
            raise HardwareError(f"LED GPIO: {self.config.chip_path}: backend is closed")
        on, off = self._value_on, self._value_off
        values = {offset: (on if lit else off) for offset, lit in zip(self._offsets, lights)}
        try:
            self._request.set_values(values)
        except OSError as exc:
            self._last = None  # unknown: write again next time
            raise HardwareError(f"LED GPIO: writing lines {values} on {self.config.chip_path}: {exc}") from exc
        self._last = lights
        self.writes += 1

    def close(self) -> None:
        if self._request is None:
            return
        try:
            self.set(LedLights(False, False, False, False))
        finally:
            self._request.release()
            self._request = None


class RecordingLedBackend:
    """Records each change as ``(t_s, LedLights)`` in :attr:`changes`.

    ``clock`` gives ``t_s`` (pass the loop's clock in simulation; default ``time.monotonic``).
    Starts with every light off; a ``set`` that changes nothing records nothing.
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self.changes: list[tuple[float, LedLights]] = []
        self.current = LedLights(False, False, False, False)
        self.closed = False

    def set(self, state: LedStateLike) -> None:
        lights = lights_of(state)
        if lights != self.current:
            self.current = lights
            self.changes.append((self._clock(), lights))

    def close(self) -> None:
        self.set(LedLights(False, False, False, False))
        self.closed = True

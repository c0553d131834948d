"""LED backends: the gpiod (libgpiod v2) backend against an injected fake ``gpiod``, and the recorder."""

from __future__ import annotations

import enum
import sys
import types
from dataclasses import dataclass

import pytest

from iiwa_comanip.errors import HardwareError
from iiwa_comanip.hw.leds import GpiodLedBackend, LedGpioConfig, LedLights, RecordingLedBackend
from iiwa_comanip.layers.feedback import LedPattern, LedState


# ------------------------------------------------------------------ a fake libgpiod v2 module
class _Value(enum.Enum):
    INACTIVE = 0
    ACTIVE = 1


class _Direction(enum.Enum):
    AS_IS = 1
    INPUT = 2
    OUTPUT = 3


@dataclass
class _LineSettings:
    direction: _Direction = _Direction.AS_IS
    output_value: _Value = _Value.INACTIVE
    active_low: bool = False


class _FakeRequest:
    """Holds logical values; ``physical`` applies active-low like the kernel does."""

    def __init__(self, path: str, consumer: str, config: dict) -> None:
        self.path, self.consumer, self.released = path, consumer, False
        self.settings: dict[int, _LineSettings] = {}
        for key, settings in config.items():
            for offset in (key if isinstance(key, tuple) else (key,)):
                self.settings[offset] = settings
        self.values = {o: s.output_value for o, s in self.settings.items()}
        self.calls: list[dict[int, _Value]] = []

    def set_values(self, values: dict[int, _Value]) -> None:
        assert not self.released
        assert set(values) <= set(self.settings)
        self.calls.append(dict(values))
        self.values.update(values)

    def physical(self, offset: int) -> int:
        level = self.values[offset] is _Value.ACTIVE
        return int(level != self.settings[offset].active_low)

    def release(self) -> None:
        self.released = True


@pytest.fixture
def fake_gpiod(monkeypatch):
    requests: list[_FakeRequest] = []
    chips = {"/dev/gpiochip0"}

    def request_lines(path, consumer=None, config=None):
        if path not in chips:
            raise FileNotFoundError(2, "No such file or directory", path)
        req = _FakeRequest(path, consumer, config)
        requests.append(req)
        return req

    gpiod = types.ModuleType("gpiod")
    line = types.ModuleType("gpiod.line")
    line.Value, line.Direction = _Value, _Direction
    gpiod.line = line
    gpiod.LineSettings = _LineSettings
    gpiod.request_lines = request_lines
    monkeypatch.setitem(sys.modules, "gpiod", gpiod)
    monkeypatch.setitem(sys.modules, "gpiod.line", line)
    return requests


CFG = LedGpioConfig(chip_path="/dev/gpiochip0", front=5, rear=6, left=13, right=19)


def test_requests_four_outputs_initially_off(fake_gpiod):
    GpiodLedBackend(CFG)
    (req,) = fake_gpiod
    assert req.path == "/dev/gpiochip0" and req.consumer == "iiwa-comanip-leds"
    assert sorted(req.settings) == [5, 6, 13, 19]
    assert all(s.direction is _Direction.OUTPUT and s.output_value is _Value.INACTIVE and not s.active_low
               for s in req.settings.values())
    assert [req.physical(o) for o in (5, 6, 13, 19)] == [0, 0, 0, 0]


def test_lights_map_to_their_offsets(fake_gpiod):
    leds = GpiodLedBackend(CFG)
    req = fake_gpiod[0]
    leds.set(LedState(front=True, rear=False, left=False, right=True))
    assert req.calls == [{5: _Value.ACTIVE, 6: _Value.INACTIVE, 13: _Value.INACTIVE, 19: _Value.ACTIVE}]
    assert [req.physical(o) for o in (5, 6, 13, 19)] == [1, 0, 0, 1]


def test_active_low_inverts_the_physical_level(fake_gpiod):
    leds = GpiodLedBackend(LedGpioConfig(front=5, rear=6, left=13, right=19, active_low=True))
    req = fake_gpiod[0]
    assert all(s.active_low for s in req.settings.values())
    assert [req.physical(o) for o in (5, 6, 13, 19)] == [1, 1, 1, 1]      # all off = all high
    leds.set(LedState(left=True))
    assert req.values[13] is _Value.ACTIVE
    assert [req.physical(o) for o in (5, 6, 13, 19)] == [1, 1, 0, 1]


def test_writes_only_on_change(fake_gpiod):
    leds = GpiodLedBackend(CFG)
    req = fake_gpiod[0]
    leds.set(LedState())                       # same as the initial all-off: no write
    for _ in range(5):
        leds.set(LedState(front=True))
    leds.set(LedState())
    assert len(req.calls) == 2 and leds.writes == 2


def test_close_turns_off_and_releases(fake_gpiod):
    leds = GpiodLedBackend(CFG)
    req = fake_gpiod[0]
    leds.set(LedState(rear=True))
    leds.close()
    assert req.released and all(v is _Value.INACTIVE for v in req.values.values())
    leds.close()                                # idempotent
    with pytest.raises(HardwareError, match="closed"):
        leds.set(LedState(rear=True))


def test_missing_chip_is_a_hardware_error_naming_it(fake_gpiod):
    with pytest.raises(HardwareError, match="/dev/gpiochip9"):
        GpiodLedBackend(LedGpioConfig(chip_path="/dev/gpiochip9"))


def test_duplicate_offsets_are_refused(fake_gpiod):
    with pytest.raises(HardwareError, match="distinct"):
        GpiodLedBackend(LedGpioConfig(front=1, rear=1, left=2, right=3))


def test_missing_gpiod_is_a_clear_hardware_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "gpiod", None)     # import gpiod -> ImportError
    with pytest.raises(HardwareError, match=r"'gpiod'.*not installed"):
        GpiodLedBackend(CFG)


def test_gpiod_v1_is_refused(monkeypatch):
    old = types.ModuleType("gpiod")
    old.__version__ = "1.5.4"
    monkeypatch.setitem(sys.modules, "gpiod", old)
    monkeypatch.setitem(sys.modules, "gpiod.line", types.ModuleType("gpiod.line"))
    with pytest.raises(HardwareError, match="not libgpiod v2"):
        GpiodLedBackend(CFG)


def test_config_from_the_leds_section():
    from iiwa_comanip.runtime.config import LedLinesSection, LedsSection
    section = LedsSection(backend="gpiod", chip="/dev/gpiochip2", active_low=True,
                          lines=LedLinesSection(front=1, rear=2, left=3, right=4))
    cfg = LedGpioConfig.from_section(section)
    assert (cfg.chip_path, cfg.offsets(), cfg.active_low) == ("/dev/gpiochip2", (1, 2, 3, 4), True)


# ------------------------------------------------------------------ recording backend
def test_recorder_keeps_changes_on_the_given_clock():
    t = [0.0]
    rec = RecordingLedBackend(clock=lambda: t[0])
    pattern = LedPattern(dead_band_m_s=0.01, blink_period_s=0.5)
    for k in range(200):                     # 1 s at 200 Hz, moving forward-left: blink front+left
        t[0] = k * 0.005
        rec.set(pattern.update((0.2, 0.1, 0.0), t[0]))
    rec.close()
    on = LedLights(True, False, True, False)
    off = LedLights(False, False, False, False)
    assert [s for _, s in rec.changes] == [on, off, on, off]        # close() changes nothing more
    assert [round(ts, 3) for ts, _ in rec.changes] == [0.0, 0.25, 0.5, 0.75]
    assert rec.closed and rec.current == off

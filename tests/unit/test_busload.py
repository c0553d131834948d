"""Worst-case CAN bus load of the wheel-drive cycle."""

from __future__ import annotations

import pytest

from iiwa_comanip.errors import BusLoadError
from iiwa_comanip.hw.busload import bus_load, check_bus_load, frame_bits
from iiwa_comanip.hw.drives import DriveConfig


@pytest.mark.parametrize("n,bits", [(0, 55), (1, 65), (2, 75), (6, 115), (8, 135)])
def test_worst_case_frame_bits(n: int, bits: int) -> None:
    # 47 + 8n + floor((34 + 8n - 1) / 4)
    assert frame_bits(n) == bits


def test_frame_bits_rejects_more_than_8_bytes() -> None:
    with pytest.raises(ValueError):
        frame_bits(9)


def test_shipped_config_load() -> None:
    load = bus_load(DriveConfig())      # 200 Hz, 1 Mbit/s, heartbeats every 50 ms
    assert load.bits_per_cycle == 4 * 115 + 55 + 4 * 115 == 975
    by_name = {i.name: i for i in load.detail}
    assert by_name["RPDO"].frames_per_second == 800
    assert by_name["TPDO"].frames_per_second == 800
    assert by_name["SYNC"].frames_per_second == 200
    assert by_name["drive heartbeat"].frames_per_second == pytest.approx(80)
    assert by_name["master heartbeat"].frames_per_second == pytest.approx(20)
    assert load.frames_per_second == pytest.approx(1900)
    # 975 * 200 + 100 * 65 = 201500 bit/s
    assert load.fraction == pytest.approx(0.2015)
    assert load.fraction <= 0.30
    assert check_bus_load(DriveConfig()) == load


def test_half_bitrate_still_allowed_and_slow_bus_refused() -> None:
    assert bus_load(DriveConfig(bitrate=500_000)).fraction == pytest.approx(0.403)
    with pytest.raises(BusLoadError) as info:
        check_bus_load(DriveConfig(bitrate=250_000))
    assert info.value.load_fraction == pytest.approx(0.806)
    assert info.value.limit_fraction == 0.70


def test_fast_cycle_refused_above_limit() -> None:
    # 975 bit * 1000 Hz = 97.5 % + heartbeats
    with pytest.raises(BusLoadError):
        check_bus_load(DriveConfig(cycle_hz=1000.0))
    assert bus_load(DriveConfig(cycle_hz=700.0)).fraction == pytest.approx((975 * 700 + 6500) / 1e6)


def test_custom_limit() -> None:
    with pytest.raises(BusLoadError):
        check_bus_load(DriveConfig(), limit_fraction=0.2)

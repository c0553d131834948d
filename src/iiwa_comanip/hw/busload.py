"""Worst-case CAN bus load of the wheel-drive cycle.

A CAN 2.0A (11-bit identifier) data frame with ``n`` data bytes has

* ``44 + 8n`` bits from start-of-frame to end-of-frame (SOF 1, identifier 11, RTR 1, IDE 1,
  r0 1, DLC 4, data 8n, CRC 15, CRC delimiter 1, ACK slot 1, ACK delimiter 1, EOF 7),
* plus the 3-bit intermission (interframe space): ``47 + 8n`` bits on the wire,
* plus at most ``floor((34 + 8n - 1) / 4)`` stuff bits: the ``34 + 8n`` bits from SOF to
  the end of the CRC are stuffed, and in the worst case every 4th bit after the first
  is a stuff bit (Davis, Burns, Bril, Lukkien: "Controller Area Network (CAN)
  schedulability analysis", Real-Time Systems 35, 2007, eq. 2).

So a full 8-byte frame costs 135 bits, a SYNC (0 bytes) 55, a heartbeat (1 byte) 65.

One cycle of :class:`~iiwa_comanip.hw.drives.WheelDrives` is ``N`` RPDOs (controlword +
target velocity, 6 bytes), one SYNC, ``N`` TPDOs (statusword + velocity actual, 6 bytes);
heartbeats (1 byte) of the ``N`` drives and of the master come on top at their own
periods. Sporadic traffic (SDO, EMCY, NMT) is not cyclic and is not counted.

    load = (bits_per_cycle * cycle_hz + sum(heartbeat bits / period)) / bitrate
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

from iiwa_comanip.errors import BusLoadError

if TYPE_CHECKING:
    from iiwa_comanip.hw.drives import DriveConfig

#: Start refusing a configuration above this fraction of the bitrate.
MAX_LOAD_FRACTION: Final[float] = 0.70

RPDO_BYTES: Final[int] = 6   # controlword (u16) + target velocity (i32)
TPDO_BYTES: Final[int] = 6   # statusword (u16) + velocity actual (i32)
SYNC_BYTES: Final[int] = 0
HEARTBEAT_BYTES: Final[int] = 1


def frame_bits(n_bytes: int) -> int:
    """Worst-case bits on the wire for one CAN 2.0A data frame with ``n_bytes`` of data.

    ``47 + 8n + floor((34 + 8n - 1) / 4)`` (frame, intermission, worst-case stuffing).
    """
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"CAN 2.0 frames carry 0..8 data bytes, not {n_bytes}")
    return 47 + 8 * n_bytes + (34 + 8 * n_bytes - 1) // 4


@dataclass(frozen=True)
class LoadItem:
    """One kind of frame in the budget."""

    name: str
    data_bytes: int
    bits_each: int
    frames_per_second: float

    @property
    def bits_per_second(self) -> float:
        return self.bits_each * self.frames_per_second


@dataclass(frozen=True)
class BusLoad:
    """Worst-case bus load of a configuration."""

    #: Fraction of the bitrate used, worst case [0..].
    fraction: float
    #: Bits of one control cycle (RPDOs + SYNC + TPDOs), without heartbeats.
    bits_per_cycle: int
    #: All cyclic frames per second (cycle frames and heartbeats).
    frames_per_second: float
    #: One line per kind of frame.
    detail: tuple[LoadItem, ...]
    bitrate: int

    def summary(self) -> str:
        rows = [f"{i.name}: {i.frames_per_second:g}/s x {i.bits_each} bit = {i.bits_per_second:g} bit/s"
                for i in self.detail]
        return (f"{self.fraction:.1%} of {self.bitrate} bit/s ({self.bits_per_cycle} bit per cycle; "
                + "; ".join(rows) + ")")


def bus_load(config: DriveConfig) -> BusLoad:
    """Worst-case load of the configured cycle (see the module docstring for the formula)."""
    n = len(config.node_ids)
    hz = float(config.cycle_hz)
    items = (
        LoadItem("RPDO", RPDO_BYTES, frame_bits(RPDO_BYTES), n * hz),
        LoadItem("SYNC", SYNC_BYTES, frame_bits(SYNC_BYTES), hz),
        LoadItem("TPDO", TPDO_BYTES, frame_bits(TPDO_BYTES), n * hz),
        LoadItem("drive heartbeat", HEARTBEAT_BYTES, frame_bits(HEARTBEAT_BYTES),
                 n / config.drive_heartbeat_period_s),
        LoadItem("master heartbeat", HEARTBEAT_BYTES, frame_bits(HEARTBEAT_BYTES),
                 1.0 / config.master_heartbeat_period_s),
    )
    bits_per_cycle = n * frame_bits(RPDO_BYTES) + frame_bits(SYNC_BYTES) + n * frame_bits(TPDO_BYTES)
    bits_per_second = sum(i.bits_per_second for i in items)
    return BusLoad(
        fraction=bits_per_second / float(config.bitrate),
        bits_per_cycle=bits_per_cycle,
        frames_per_second=sum(i.frames_per_second for i in items),
        detail=items,
        bitrate=int(config.bitrate),
    )


def check_bus_load(config: DriveConfig, limit_fraction: float = MAX_LOAD_FRACTION) -> BusLoad:
    """:func:`bus_load`, raising :class:`~iiwa_comanip.errors.BusLoadError` above ``limit_fraction``."""
    load = bus_load(config)
    if load.fraction > limit_fraction:
        raise BusLoadError(load.fraction, limit_fraction, load.summary())
    return load

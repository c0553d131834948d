"""EMCY error codes (CiA 301 table 21, CiA 402 annex) -> readable reason.

:func:`describe` finds the most specific entry: the exact code first, then the code with
the low nibble, the low byte and the low 12 bits cleared (the classes of CiA 301).
"""

from __future__ import annotations

from typing import Final

#: EMCY error code -> reason. Classes (``0xX000``, ``0xXX00``) and the specific codes a
#: CiA 402 drive reports.
EMCY_REASONS: Final[dict[int, str]] = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2000: "current",
    0x2100: "current, device input side",
    0x2200: "current inside the device",
    0x2300: "current, device output side",
    0x2310: "continuous over-current",
    0x2320: "short circuit / earth leakage",
    0x2330: "earth leakage",
    0x2340: "short circuit",
    0x3000: "voltage",
    0x3100: "mains voltage",
    0x3110: "mains over-voltage",
    0x3120: "mains under-voltage",
    0x3200: "voltage inside the device",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x3300: "output voltage",
    0x4000: "temperature",
    0x4100: "ambient temperature",
    0x4200: "device temperature",
    0x4210: "excess temperature device",
    0x4300: "drive temperature",
    0x4310: "excess temperature drive",
    0x5000: "device hardware",
    0x5500: "data storage",
    0x6000: "device software",
    0x6100: "internal software",
    0x6200: "user software",
    0x6300: "data set",
    0x7000: "additional modules",
    0x7100: "power",
    0x7120: "motor",
    0x7121: "motor blocked",
    0x7300: "sensor",
    0x7305: "incremental sensor 1 fault",
    0x8000: "monitoring",
    0x8100: "communication",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard error or heartbeat error",
    0x8140: "recovered from bus off",
    0x8150: "CAN-ID collision",
    0x8200: "protocol error",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8240: "unexpected SYNC data length",
    0x8250: "RPDO timeout",
    0x8400: "velocity speed controller",
    0x8500: "position controller",
    0x8600: "positioning controller",
    0x8611: "following error",
    0x9000: "external error",
    0xF000: "additional functions",
    0xFF00: "device specific",
}

_MASKS: Final = (0xFFFF, 0xFFF0, 0xFF00, 0xF000)


def describe(code: int) -> str:
    """Readable reason for an EMCY error code, e.g. ``0x2311 -> "continuous over-current"``.

    Unknown codes give ``"unknown error 0xXXXX"`` (manufacturer codes ``0xFFxx`` give
    ``"device specific"``).
    """
    for mask in _MASKS:
        reason = EMCY_REASONS.get(code & mask)
        if reason is not None and (code & mask or code == 0):
            return reason
    return f"unknown error 0x{code:04X}"


def error_register_for(code: int) -> int:
    """The error register (object 0x1001) bits a drive sets with an EMCY code.

    Bit 0 generic (always), 1 current, 2 voltage, 3 temperature, 4 communication,
    5 device profile specific, 7 manufacturer specific.
    """
    if code == 0:
        return 0
    cls = code >> 12
    bit = {0x2: 1, 0x3: 2, 0x4: 3, 0x8: 4 if code & 0xFF00 in (0x8100, 0x8200) else 5,
           0xF: 7}.get(cls, 5 if cls in (0x7,) else 0)
    return 0x01 | (1 << bit if bit else 0)

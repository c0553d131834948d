"""An independent protobuf wire writer and reader for the FRI tests (test oracle only).

Written from the protobuf encoding specification (varints, zig-zag not needed, tags =
``field << 3 | wire_type``; wire types 0 varint, 1 fixed64, 2 length-delimited, 5 fixed32), not from
the product's code or the ``protobuf`` package, so that the codec is checked against bytes built
another way: a robot-side encoder that is not ours.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable

VARINT, FIXED64, LEN, FIXED32 = 0, 1, 2, 5


def varint(n: int) -> bytes:
    if n < 0:
        n += 1 << 64                      # negative int32/int64: ten-byte two's complement
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def tag(field: int, wire_type: int) -> bytes:
    return varint(field << 3 | wire_type)


def f_varint(field: int, n: int) -> bytes:
    return tag(field, VARINT) + varint(n)


def f_double(field: int, x: float) -> bytes:
    return tag(field, FIXED64) + struct.pack("<d", x)


def f_len(field: int, payload: bytes) -> bytes:
    return tag(field, LEN) + varint(len(payload)) + payload


def doubles_unpacked(field: int, xs: Iterable[float]) -> bytes:
    """One tag + 8 bytes per element (what KUKA's side writes for JointValues)."""
    return b"".join(f_double(field, x) for x in xs)


def doubles_packed(field: int, xs: Iterable[float]) -> bytes:
    return f_len(field, b"".join(struct.pack("<d", x) for x in xs))


def read_varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = n = 0
    while True:
        if i >= len(buf):
            raise ValueError("truncated varint")
        b = buf[i]
        i += 1
        n |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return n, i
        if shift > 63:
            raise ValueError("varint too long")


def walk(buf: bytes) -> list[tuple[int, int, object]]:
    """``[(field, wire_type, value)]`` of one message level: varint -> int, fixed64 -> the 8 raw bytes,
    length-delimited -> the payload bytes, fixed32 -> the 4 raw bytes."""
    out: list[tuple[int, int, object]] = []
    i = 0
    while i < len(buf):
        key, i = read_varint(buf, i)
        field, wt = key >> 3, key & 7
        if wt == VARINT:
            v, i = read_varint(buf, i)
            out.append((field, wt, v))
        elif wt == FIXED64:
            out.append((field, wt, buf[i:i + 8]))
            i += 8
        elif wt == LEN:
            n, i = read_varint(buf, i)
            out.append((field, wt, buf[i:i + n]))
            i += n
        elif wt == FIXED32:
            out.append((field, wt, buf[i:i + 4]))
            i += 4
        else:
            raise ValueError(f"wire type {wt}")
        if i > len(buf):
            raise ValueError("truncated")
    return out


def fields(buf: bytes) -> dict[int, list[object]]:
    """Field number -> the values in order (see :func:`walk`)."""
    d: dict[int, list[object]] = {}
    for f, _wt, v in walk(buf):
        d.setdefault(f, []).append(v)
    return d


def repeated_doubles(buf: bytes, field: int = 1) -> tuple[list[float], str]:
    """The doubles of a repeated-double field in ``buf`` and how they were written ("packed"/"unpacked")."""
    vals: list[float] = []
    kinds = set()
    for f, wt, v in walk(buf):
        if f != field:
            continue
        assert isinstance(v, bytes)
        if wt == FIXED64:
            vals.append(struct.unpack("<d", v)[0])
            kinds.add("unpacked")
        elif wt == LEN:
            vals.extend(struct.unpack(f"<{len(v) // 8}d", v))
            kinds.add("packed")
    return vals, "/".join(sorted(kinds))

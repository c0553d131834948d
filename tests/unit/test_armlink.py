"""Arm link: byte-exact format, validation, and the receiver over a real loopback UDP socket."""

from __future__ import annotations

import math
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from iiwa_comanip.errors import ArmLinkError, ArmPacketError
from iiwa_comanip.hw.armlink import (
    PACKET_FORMAT, PACKET_SIZE, ArmLinkReceiver, ArmLinkSender, decode_sample, encode_sample, seq_newer,
)

Q = [0.1 * (i + 1) for i in range(7)]
TAU = [-1.5 * (i + 1) for i in range(7)]


def test_format_is_136_little_endian_bytes():
    assert PACKET_FORMAT == "<4sBBHId7d7dI"
    assert PACKET_SIZE == 136


def test_encode_is_byte_exact():
    data = encode_sample(1, 0x01020304, 2.5, Q, TAU)
    assert len(data) == 136
    assert data[:4] == b"IIWA"
    assert data[4] == 1 and data[5] == 1               # version, arm id
    assert data[6:8] == b"\x00\x00"                      # reserved
    assert data[8:12] == bytes([4, 3, 2, 1])             # seq little-endian
    assert data[12:20] == struct.pack("<d", 2.5) == bytes.fromhex("0000000000000440")
    assert data[20:28] == struct.pack("<d", 0.1)
    assert data[76:84] == struct.pack("<d", -1.5)
    assert struct.unpack("<I", data[132:])[0] == zlib.crc32(data[:132])


def test_encode_decode_round_trip():
    s = decode_sample(encode_sample(0, 7, 1.25, Q, TAU), recv_s=3.0)
    assert (s.arm, s.arm_id, s.seq, s.stamp_s, s.recv_s) == ("left", 0, 7, 1.25, 3.0)
    np.testing.assert_array_equal(s.q, Q)
    np.testing.assert_array_equal(s.tau, TAU)
    assert s.q.shape == (7,) and not s.q.flags.writeable


def test_seq_wraps_modulo_2_32():
    data = encode_sample(0, 2**32 + 5, 0.0, Q, TAU)
    assert decode_sample(data).seq == 5


@pytest.mark.parametrize("mutate, reason", [
    (lambda d: d[:-1], "bad_size"),
    (lambda d: d + b"\x00", "bad_size"),
    (lambda d: b"XIWA" + d[4:], "bad_magic"),
    (lambda d: d[:4] + b"\x02" + d[5:], "bad_version"),
    (lambda d: d[:30] + bytes([d[30] ^ 0x01]) + d[31:], "bad_crc"),
])
def test_decode_rejects_malformed(mutate, reason):
    with pytest.raises(ArmPacketError) as exc:
        decode_sample(mutate(encode_sample(0, 1, 0.0, Q, TAU)))
    assert exc.value.reason == reason


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_decode_rejects_non_finite_with_valid_crc(bad):
    with pytest.raises(ArmPacketError) as exc:
        decode_sample(encode_sample(0, 1, 0.0, Q, TAU[:6] + [bad]))
    assert exc.value.reason == "non_finite"


def test_decode_rejects_unknown_arm():
    with pytest.raises(ArmPacketError) as exc:
        decode_sample(encode_sample(2, 1, 0.0, Q, TAU))
    assert exc.value.reason == "unknown_arm"


@given(st.integers(0, 2**32 - 1), st.integers(1, 2**31 - 1))
def test_seq_newer_is_serial_number_order(last, step):
    assert seq_newer((last + step) % 2**32, last)
    assert not seq_newer(last, (last + step) % 2**32)
    assert not seq_newer(last, last)


@settings(max_examples=50)
@given(st.lists(st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=14, max_size=14),
       st.floats(allow_nan=False, allow_infinity=False), st.integers(0, 2**32 - 1), st.integers(0, 1))
def test_round_trip_property(values, stamp, seq, arm_id):
    s = decode_sample(encode_sample(arm_id, seq, stamp, values[:7], values[7:]))
    assert s.seq == seq and s.stamp_s == stamp and s.arm_id == arm_id
    assert list(s.q) == values[:7] and list(s.tau) == values[7:]


# ------------------------------------------------------------------ receiver over loopback
@pytest.fixture
def link():
    rx = ArmLinkReceiver("127.0.0.1", 0, max_age_s=0.05)
    tx = ArmLinkSender("127.0.0.1", rx.port)
    yield rx, tx
    rx.close()
    tx.close()


def _drain(rx: ArmLinkReceiver, now_s: float, expected_received: int) -> None:
    """Poll until the kernel has delivered the datagrams (loopback is fast but not synchronous)."""
    for _ in range(1000):
        rx.poll(now_s)
        if rx.stats.received >= expected_received:
            return
    raise AssertionError(f"only {rx.stats.received} of {expected_received} datagrams arrived")


def test_receiver_keeps_latest_per_arm(link):
    rx, tx = link
    assert rx.latest("left") is None and rx.age_s("left", 0.0) == math.inf
    for seq in range(1, 4):
        tx.send("left", seq, 10.0 + 0.005 * seq, Q, TAU)
    tx.send("right", 100, 10.02, Q, [t * 2 for t in TAU])
    _drain(rx, 1.0, 4)
    left, right = rx.latest("left"), rx.latest("right")
    assert left.seq == 3 and left.stamp_s == pytest.approx(10.015) and left.recv_s == 1.0
    assert right.seq == 100 and right.tau[0] == -3.0
    assert rx.age_s("left", 1.2) == pytest.approx(0.2)
    assert rx.stats.accepted == 4 and rx.stats.accepted_by_arm == {"left": 3, "right": 1}
    assert rx.poll(1.3) == 0  # nothing pending, does not block


def test_receiver_counts_every_kind_of_reject_and_never_raises(link):
    rx, tx = link
    good = encode_sample(0, 10, 0.0, Q, TAU)
    tx.send_raw(good)
    tx.send_raw(good[:-3])                                       # bad_size
    tx.send_raw(b"ABCD" + good[4:])                             # bad_magic
    tx.send_raw(good[:4] + b"\x09" + good[5:])                   # bad_version
    tx.send_raw(good[:50] + b"\xff" + good[51:])                 # bad_crc
    tx.send_raw(encode_sample(0, 11, 0.0, [math.nan] * 7, TAU))  # non_finite
    tx.send_raw(encode_sample(5, 11, 0.0, Q, TAU))               # unknown_arm
    tx.send_raw(encode_sample(0, 10, 0.0, Q, TAU))               # reordered (duplicate)
    tx.send_raw(encode_sample(0, 9, 0.0, Q, TAU))                # reordered (late)
    tx.send_raw(b"")                                             # bad_size
    _drain(rx, 0.0, 10)
    s = rx.stats
    assert (s.accepted, s.bad_size, s.bad_magic, s.bad_version, s.bad_crc, s.non_finite, s.unknown_arm,
            s.reordered) == (1, 2, 1, 1, 1, 1, 1, 2)
    assert s.rejected == 9
    assert rx.latest("left").seq == 10


def test_receiver_accepts_wrap_around(link):
    rx, tx = link
    tx.send("left", 2**32 - 1, 0.0, Q, TAU)
    tx.send("left", 0, 0.005, Q, TAU)
    tx.send("left", 1, 0.010, Q, TAU)
    _drain(rx, 0.0, 3)
    assert rx.stats.accepted == 3 and rx.latest("left").seq == 1


def test_sender_restart_resyncs_after_silence(link):
    rx, tx = link
    tx.send("left", 500, 100.0, Q, TAU)
    _drain(rx, 1.0, 1)
    tx.send("left", 1, 200.0, Q, TAU)     # restarted sender, within max_age: reordered
    _drain(rx, 1.01, 2)
    assert rx.stats.reordered == 1 and rx.latest("left").seq == 500
    tx.send("left", 2, 200.2, Q, TAU)     # the link was silent for 0.2 s > max_age: accept
    _drain(rx, 1.2, 3)
    assert rx.stats.resyncs == 1 and rx.latest("left").seq == 2


def test_stale_datagram_is_rejected_by_transit_delay(link):
    rx, tx = link
    # sender clock = receiver clock + 1000 s; transit delay 1 ms, then a datagram delayed by 0.3 s
    tx.send("left", 1, -999.0 - 0.001, Q, TAU)
    _drain(rx, 1.0, 1)
    tx.send("left", 2, -999.0 + 0.004, Q, TAU)
    _drain(rx, 1.005, 2)
    tx.send("left", 3, -999.0 + 0.009 - 0.3, Q, TAU)   # stamped 0.3 s before it should have been
    _drain(rx, 1.010, 3)
    assert rx.stats.stale == 1 and rx.latest("left").seq == 2
    tx.send("left", 4, -999.0 + 0.014, Q, TAU)
    _drain(rx, 1.015, 4)
    assert rx.latest("left").seq == 4


def test_offset_follows_slow_clock_drift(link):
    rx, tx = link
    # the sender's clock runs 200 ppm slow: recv - stamp grows by 0.2 ms per second
    for k in range(50):
        t = 10.0 * k                       # one sample every 10 s of receiver time, 500 s in all
        tx.send("left", k + 1, t * (1 - 200e-6), Q, TAU)
        _drain(rx, t, k + 1)
    assert rx.stats.stale == 0 and rx.stats.accepted == 50


def test_unknown_arm_name_is_a_clear_error(link):
    rx, tx = link
    with pytest.raises(ArmLinkError, match="unknown arm 'middle'"):
        rx.latest("middle")
    with pytest.raises(ArmLinkError, match="unknown arm"):
        tx.send("middle", 1, 0.0, Q, TAU)


def test_bind_failure_names_the_address():
    with ArmLinkReceiver("127.0.0.1", 0) as rx:
        with pytest.raises(ArmLinkError, match=f"127.0.0.1:{rx.port}"):
            ArmLinkReceiver("127.0.0.1", rx.port)

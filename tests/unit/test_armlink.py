"""Arm link: byte-exact format, validation, and the receiver over a real loopback UDP socket."""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from iiwa_comanip.errors import ArmLinkError, ArmPacketError
from iiwa_comanip.hw.armlink import (
    AUTH_PACKET_SIZE, PACKET_FORMAT, PACKET_SIZE, ArmLinkReceiver, ArmLinkSender, decode_sample, encode_sample,
    seq_newer,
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
    for seq in range(1, 5):
        tx.send("left", seq, 10.0 + 0.005 * seq, Q, TAU)
    for seq in range(100, 103):
        tx.send("right", seq, 10.02, Q, [t * 2 for t in TAU])
    _drain(rx, 1.0, 7)
    left, right = rx.latest("left"), rx.latest("right")
    assert left.seq == 4 and left.stamp_s == pytest.approx(10.02) and left.recv_s == 1.0
    assert right.seq == 102 and right.tau[0] == -3.0
    assert rx.age_s("left", 1.2) == pytest.approx(0.2)
    # each arm's first position is adopted on the 3rd datagram in order (resync_count = 3)
    assert rx.stats.resync_pending == 4
    assert rx.stats.accepted == 3 and rx.stats.accepted_by_arm == {"left": 2, "right": 1}
    assert rx.poll(1.3) == 0  # nothing pending, does not block


def test_receiver_counts_every_kind_of_reject_and_never_raises(link):
    rx, tx = link
    good = encode_sample(0, 10, 0.0, Q, TAU)
    tx.send_raw(encode_sample(0, 8, 0.0, Q, TAU))                # 8, 9: resync_pending
    tx.send_raw(encode_sample(0, 9, 0.0, Q, TAU))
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
    tx.send_raw(encode_sample(0, 10 + 101, 0.0, Q, TAU))         # seq_jump (max_seq_jump = 100)
    tx.send_raw(encode_sample(0, 12, -1.0, Q, TAU))              # stale: stamped 1 s before the others
    tx.send_raw(encode_sample(0, 13, 1.0, Q, TAU))               # bad_stamp: 1 s in the future
    _drain(rx, 0.0, 15)
    s = rx.stats
    assert (s.accepted, s.bad_size, s.bad_magic, s.bad_version, s.bad_crc, s.non_finite, s.unknown_arm,
            s.reordered, s.seq_jump, s.bad_stamp, s.stale, s.resync_pending) == (1, 2, 1, 1, 1, 1, 1, 2, 1, 1, 1, 2)
    assert s.malformed == 7 and s.rejected == 14
    assert rx.latest("left").seq == 10
    d = s.as_dict()
    assert d["received"] == 15 and d["rejected"] == 14 and d["accepted_left"] == 1 and d["accepted_right"] == 0
    assert all(isinstance(v, int) for v in d.values())


def test_receiver_accepts_wrap_around(link):
    rx, tx = link
    for seq in (2**32 - 2, 2**32 - 1, 0, 1, 2):
        tx.send("left", seq, 0.0, Q, TAU)
    _drain(rx, 0.0, 5)
    assert rx.stats.accepted == 3 and rx.latest("left").seq == 2


def test_sender_restart_resyncs_after_silence(link):
    rx, tx = link
    for k in range(3):
        tx.send("left", 500 + k, 100.0, Q, TAU)
    _drain(rx, 1.0, 3)
    tx.send("left", 1, 200.0, Q, TAU)     # restarted sender (new clock), within max_age: reordered
    _drain(rx, 1.01, 4)
    assert rx.stats.reordered == 1 and rx.latest("left").seq == 502
    # the link was silent for 0.2 s > max_age: the new numbering is adopted once 3 arrived in order
    tx.send("left", 2, 200.2, Q, TAU)
    tx.send("left", 3, 200.2, Q, TAU)
    _drain(rx, 1.2, 6)
    assert rx.stats.resyncs == 1 and rx.latest("left").seq == 3 and rx.stats.stale == 0
    assert rx.clock_offset_s("left") == pytest.approx(1.2 - 200.2)


def test_stale_datagram_is_rejected_by_transit_delay(link):
    rx, tx = link
    # sender clock = receiver clock - 1000 s; transit delay 1 ms, then a datagram delayed by 0.3 s
    for k in range(3):
        tx.send("left", k, -999.0 - 0.001 + 0.005 * k, Q, TAU)
        _drain(rx, 1.0 + 0.005 * k, k + 1)
    tx.send("left", 3, -999.0 + 0.014 - 0.3, Q, TAU)   # stamped 0.3 s before it should have been
    _drain(rx, 1.015, 4)
    assert rx.stats.stale == 1 and rx.latest("left").seq == 2
    tx.send("left", 4, -999.0 + 0.019, Q, TAU)
    _drain(rx, 1.020, 5)
    assert rx.latest("left").seq == 4


def test_offset_follows_slow_clock_drift(link):
    rx, tx = link
    # the sender's clock runs 200 ppm slow: recv - stamp grows by 0.2 ms per second
    for k in range(50):
        t = 10.0 * k                       # one sample every 10 s of receiver time, 500 s in all
        tx.send("left", k + 1, t * (1 - 200e-6), Q, TAU)
        _drain(rx, t, k + 1)
    assert rx.stats.stale == 0 and rx.stats.accepted == 48 and rx.stats.resync_pending == 2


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


# ------------------------------------------------------------------ authentic inputs (#14 items 2, 3)
KEY = bytes.fromhex("000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f")


def test_authenticated_datagram_is_the_plain_one_plus_its_tag():
    plain = encode_sample(1, 0x01020304, 2.5, Q, TAU)
    auth = encode_sample(1, 0x01020304, 2.5, Q, TAU, key=KEY)
    assert len(auth) == AUTH_PACKET_SIZE == 168
    assert auth[4] == 2 and plain[4] == 1                       # version 2 = authenticated
    assert auth[:4] == plain[:4] and auth[5:132] == plain[5:132]
    assert struct.unpack("<I", auth[132:136])[0] == zlib.crc32(auth[:132])
    assert auth[136:] == hmac.new(KEY, auth[:136], hashlib.sha256).digest()
    assert decode_sample(auth, key=KEY).seq == 0x01020304


@pytest.mark.parametrize("make, reason", [
    (lambda: encode_sample(0, 1, 0.0, Q, TAU), "bad_auth"),                        # unauthenticated
    (lambda: encode_sample(0, 1, 0.0, Q, TAU, key=bytes(32)), "bad_auth"),         # another key
    (lambda: encode_sample(0, 1, 0.0, Q, TAU, key=KEY)[:-1], "bad_auth"),
    (lambda: b"\x00" * 17, "bad_auth"),                                          # garbage: not malformed
    (lambda: (lambda d: d[:30] + bytes([d[30] ^ 1]) + d[31:])(encode_sample(0, 1, 0.0, Q, TAU, key=KEY)),
     "bad_auth"),                                                                  # tampered
])
def test_keyed_decode_checks_the_tag_first(make, reason):
    with pytest.raises(ArmPacketError) as exc:
        decode_sample(make(), key=KEY)
    assert exc.value.reason == reason


def test_unkeyed_receiver_refuses_authenticated_datagrams():
    with pytest.raises(ArmPacketError) as exc:
        decode_sample(encode_sample(0, 1, 0.0, Q, TAU, key=KEY))
    assert exc.value.reason == "bad_auth"


def test_keyed_receiver_over_loopback():
    with ArmLinkReceiver("127.0.0.1", 0, key=KEY) as rx, ArmLinkSender("127.0.0.1", rx.port, key=KEY) as tx, \
            ArmLinkSender("127.0.0.1", rx.port) as plain:
        for k in range(3):
            tx.send("left", k, 0.0, Q, TAU)
        plain.send("left", 3, 0.0, Q, TAU)                       # a forger without the key
        plain.send_raw(b"\x01" * 40)
        _drain(rx, 0.0, 5)
        assert rx.latest("left").seq == 2
        assert (rx.stats.accepted, rx.stats.bad_auth, rx.stats.malformed) == (1, 2, 0)


def test_sender_address_is_checked(caplog):
    with ArmLinkReceiver("127.0.0.1", 0, allowed_senders=["127.0.0.1"]) as rx, \
            ArmLinkSender("127.0.0.1", rx.port, source_host="127.0.0.2") as other:
        for k in range(5):
            other.send("left", k, 0.0, Q, TAU)
        _drain(rx, 0.0, 5)
        assert rx.stats.bad_sender == 5 and rx.latest("left") is None and rx.stats.malformed == 0
    # one log line for the integrator, naming the address and the config key; the rest only counted
    lines = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
    assert len(lines) == 1 and "127.0.0.2" in lines[0] and "arm_link.allowed_senders" in lines[0]
    with pytest.raises(ArmLinkError, match="not an IP address"):
        ArmLinkReceiver("127.0.0.1", 0, allowed_senders=["arm-controller.local"])


def _genuine(tx, rx, seq0: int, n: int, t0: float, received0: int, forge=None):
    """n genuine samples one every 5 ms (sender clock 100 s behind), ``forge(k)`` sent after each."""
    for k in range(n):
        t = t0 + 0.005 * k
        tx.send("left", seq0 + k, t - 100.0, Q, TAU)
        extra = forge(k, t) if forge else 0
        received0 += 1 + extra
        _drain(rx, t + 0.0005, received0)
    return received0


def test_attack_one_datagram_with_a_stamp_of_1e9_changes_nothing():
    """#14 problem 2 rerun: a valid datagram, seq + 5, stamp = 1e9 (from the genuine address)."""
    with ArmLinkReceiver("127.0.0.1", 0) as rx, ArmLinkSender("127.0.0.1", rx.port) as tx:
        n = _genuine(tx, rx, 0, 40, 0.0, 0)
        offset = rx.clock_offset_s("left")
        tx.send_raw(encode_sample(0, 39 + 5, 1e9, Q, [99.0] * 7))
        n = _genuine(tx, rx, 40, 200, 0.2, n + 1)
        s = rx.stats
        assert s.bad_stamp == 1 and s.stale == 0 and s.reordered == 0
        assert s.accepted_by_arm["left"] == 240 - 2                # every genuine sample after the first two
        assert rx.clock_offset_s("left") == pytest.approx(offset, abs=2e-3)
        assert list(rx.latest("left").tau) == TAU


@pytest.mark.parametrize("source", ["127.0.0.1", "127.0.0.2"])
def test_attack_forger_jumping_seq_by_2_30_never_takes_over(source):
    """#14 problem 3 rerun: a forger streaming with seq + 2**30, from another and from the genuine address."""
    with ArmLinkReceiver("127.0.0.1", 0) as rx, ArmLinkSender("127.0.0.1", rx.port) as tx, \
            ArmLinkSender("127.0.0.1", rx.port, source_host=source) as forger:
        n = _genuine(tx, rx, 0, 20, 0.0, 0)

        def forge(k, t):
            for j in range(3):                                     # 3 in order per genuine one
                forger.send("left", 2**30 + 3 * k + j, t - 100.0, Q, [50.0] * 7)
            return 3

        _genuine(tx, rx, 20, 200, 0.1, n, forge)
        s = rx.stats
        assert s.accepted_by_arm["left"] == 218 and list(rx.latest("left").tau) == TAU
        assert (s.bad_sender if source != "127.0.0.1" else s.seq_jump) == 600

"""External pose stream: byte layout, validation, receiver counters and clock offset on loopback."""

from __future__ import annotations

import math
import struct
import zlib

import pytest
from hypothesis import given
from hypothesis import strategies as st

from iiwa_comanip.errors import PosePacketError
from iiwa_comanip.hw import pose_stream as ps

GOLDEN = bytes.fromhex(
    "49504f530101000007000000000000000000f83f7b14ae47e17a943f0000000000000040000000000000f0bf"
    "000000000000e03f2d431cebe2363a3ff168e388b5f8e43e92cb7f48bf7d4d3f613255302aa9333f0000403f"
    "ee639197")


def test_size_and_golden_bytes() -> None:
    assert ps.PACKET_SIZE == 92
    data = ps.encode_pose(7, 1.5, 2.0, -1.0, 0.5, (4e-4, 1e-5, 9e-4, 3e-4), 0.75, age_s=0.02)
    assert data == GOLDEN


def test_field_offsets_by_hand() -> None:
    data = ps.encode_pose(0x01020304, 1.5, 2.0, -1.0, 0.5, (4e-4, 1e-5, 9e-4, 3e-4), 0.75, age_s=0.02)
    assert data[0:4] == b"IPOS"
    assert data[4] == 1 and data[5] == 0x01 and data[6:8] == b"\0\0"
    assert data[8:12] == bytes([4, 3, 2, 1])                       # little-endian uint32
    assert struct.unpack_from("<d", data, 12)[0] == 1.5           # stamp
    assert struct.unpack_from("<d", data, 20)[0] == 0.02          # age
    assert struct.unpack_from("<3d", data, 28) == (2.0, -1.0, 0.5)
    assert struct.unpack_from("<4d", data, 52) == (4e-4, 1e-5, 9e-4, 3e-4)
    assert struct.unpack_from("<f", data, 84)[0] == 0.75
    assert struct.unpack_from("<I", data, 88)[0] == zlib.crc32(data[:88])


def test_decode_roundtrip_wraps_yaw() -> None:
    s = ps.decode_pose(ps.encode_pose(5, 10.0, 1.0, 2.0, 3 * math.pi / 2, age_s=0.01))
    assert (s.seq, s.stamp_s, s.age_s, s.x, s.y) == (5, 10.0, 0.01, 1.0, 2.0)
    assert s.yaw == pytest.approx(-math.pi / 2)
    assert s.localized and math.isnan(s.t_s)


@given(st.integers(0, 2**32 - 1), st.floats(-1e6, 1e6), st.floats(-1e3, 1e3), st.floats(-1e3, 1e3),
       st.floats(-3.14, 3.14), st.floats(0, 1))
def test_roundtrip_property(seq: int, stamp: float, x: float, y: float, yaw: float, q: float) -> None:
    s = ps.decode_pose(ps.encode_pose(seq, stamp, x, y, yaw, (1e-4, 0.0, 1e-4, 1e-4), q))
    assert (s.seq, s.stamp_s, s.x, s.y) == (seq, stamp, x, y)
    assert s.yaw == pytest.approx(yaw, abs=1e-12)
    assert s.quality == pytest.approx(q, abs=1e-7)


def _corrupt_crc(data: bytes) -> bytes:
    body = data[:88]
    return body + struct.pack("<I", zlib.crc32(body))


@pytest.mark.parametrize("make, reason", [
    (lambda: ps.encode_pose(1, 0, 0, 0, 0)[:-1], "bad_size"),
    (lambda: _corrupt_crc(b"XPOS" + ps.encode_pose(1, 0, 0, 0, 0)[4:88]), "bad_magic"),
    (lambda: _corrupt_crc(b"IPOS\x02" + ps.encode_pose(1, 0, 0, 0, 0)[5:88]), "bad_version"),
    (lambda: ps.encode_pose(1, 0, 0, 0, 0)[:-1] + b"\0", "bad_crc"),
    (lambda: ps.encode_pose(1, 0, math.nan, 0, 0), "non_finite"),
    (lambda: ps.encode_pose(1, 0, 0, 0, math.inf), "non_finite"),
    (lambda: ps.encode_pose(1, 0, 0, 0, 0, (-1e-4, 0.0, 1e-4, 1e-4)), "bad_covariance"),
    (lambda: ps.encode_pose(1, 0, 0, 0, 0, (1e-4, 2e-4, 1e-4, 1e-4)), "bad_covariance"),   # not PSD
    (lambda: ps.encode_pose(1, 0, 0, 0, 0, quality=1.5), "bad_covariance"),
    (lambda: ps.encode_pose(1, 0, 0, 0, 0, age_s=-0.1), "bad_covariance"),
])
def test_decode_rejects(make, reason: str) -> None:
    with pytest.raises(PosePacketError) as exc:
        ps.decode_pose(make())
    assert exc.value.reason == reason


def test_not_localized_is_decoded_not_refused() -> None:
    assert ps.decode_pose(ps.encode_pose(1, 0, 0, 0, 0, localized=False)).localized is False


@pytest.fixture()
def link():
    rx = ps.PoseStreamReceiver("127.0.0.1", 0)
    tx = ps.PoseStreamSender("127.0.0.1", rx.port)
    yield rx, tx
    rx.close()
    tx.close()


def _poll_until(rx: ps.PoseStreamReceiver, now_s: float, n_received: int) -> None:
    for _ in range(2000):
        rx.poll(now_s)
        if rx.stats.received >= n_received:
            return
    raise AssertionError(f"only {rx.stats.received} of {n_received} datagrams arrived")


def test_receiver_counts_and_keeps_newest(link) -> None:
    rx, tx = link
    assert rx.poll(0.0) == 0 and rx.latest() is None and not rx.new
    n = 0

    def arrive(send, now_s: float) -> None:      # each datagram polled when it arrives (sender clock + 95 s)
        nonlocal n
        send()
        n += 1
        _poll_until(rx, now_s, n)

    arrive(lambda: tx.send(99.9, 0.8, 2.0, 0.1), 4.9)           # seq 0, 1: held until the 3rd in order
    arrive(lambda: tx.send(99.95, 0.9, 2.0, 0.1), 4.95)
    arrive(lambda: tx.send(100.0, 1.0, 2.0, 0.1), 5.0)
    arrive(lambda: tx.send(100.05, 1.1, 2.0, 0.1), 5.05)
    arrive(lambda: tx.send_raw(b"junk"), 5.05)
    arrive(lambda: tx.send_raw(ps.encode_pose(0, 100.0, 9.0, 9.0, 0.0)), 5.06)   # seq 0 again: reordered
    arrive(lambda: tx.send(100.1, 1.2, 2.0, 0.1, localized=False), 5.1)         # lost: counted, not used
    arrive(lambda: tx.send(100.15, 1.3, 2.0, 0.1), 5.15)
    s = rx.latest()
    assert s is not None and rx.new
    assert (s.seq, s.x) == (5, 1.3)            # send_raw does not use the sender's seq
    st_ = rx.stats
    assert (st_.accepted, st_.resync_pending, st_.bad_size, st_.reordered, st_.not_localized) == (3, 2, 1, 1, 1)
    assert st_.rejected == 5
    assert st_.as_dict()["received"] == 8 and st_.as_dict()["rejected"] == 5
    # every datagram arrived equally fast: the offset is 5.0 - 100.0, the pose is placed at its arrival
    assert rx.clock_offset_s == pytest.approx(5.0 - 100.0)
    assert s.t_s == pytest.approx(5.15) and s.recv_s == 5.15
    rx.poll(5.16)
    assert not rx.new and rx.latest() is s


def test_receiver_puts_measurement_time_on_its_clock(link) -> None:
    """stamp + age = send time; the offset comes from the fastest datagram; t = stamp + offset - extra."""
    rx, tx = link
    rx.extra_latency_s = 0.01
    for k in range(5):                        # measured at 49.6 + 0.1 k, sent 0.1 s later, arrives at once
        tx.send(49.6 + 0.1 * k, 0, 0, 0, age_s=0.1)
        _poll_until(rx, 999.7 + 0.1 * k, k + 1)
    assert rx.clock_offset_s == pytest.approx(950.0)
    assert rx.latest().t_s == pytest.approx(1000.0 - 0.01)
    tx.send(50.2, 0, 0, 0, age_s=0.1)         # sent at 50.3, arrives 20 ms late
    _poll_until(rx, 1000.32, 6)
    assert rx.clock_offset_s == pytest.approx(950.0, abs=1e-3)   # kept the fastest (+ drift 1e-3 * 0.22 s)
    assert rx.latest().t_s == pytest.approx(1000.2 - 0.01, abs=1e-3)


def test_resync_after_silence(link) -> None:
    rx, tx = link
    tx.seq = 1000
    for _ in range(3):
        tx.send(10.0, 1, 0, 0)
    _poll_until(rx, 0.0, 3)
    tx.seq = 0                                # sender restarted
    tx.send(0.5, 2, 0, 0)
    _poll_until(rx, 0.5, 4)
    assert rx.stats.reordered == 1            # within resync_after_s: refused
    tx.send(2.0, 3, 0, 0)                     # seq 1, 2 < 1000 but the stream was silent for 2 s: adopted
    tx.send(2.0, 3, 0, 0)                     # on the third in order (seq 0, 1, 2)
    _poll_until(rx, 2.0, 6)
    assert rx.stats.resyncs == 1 and rx.latest().x == 3 and rx.latest().seq == 2


def test_sender_to_closed_port_counts_errors() -> None:
    with ps.PoseStreamSender("127.0.0.1", 9) as tx:
        for _ in range(3):
            tx.send(0.0, 0, 0, 0)
        assert tx.sent + tx.send_errors == 3
        assert tx.seq == 3


# ------------------------------------------------------------------ authentic inputs (#14 items 2, 3)
KEY = bytes(range(100, 132))


def test_authenticated_pose_is_the_plain_one_plus_its_tag() -> None:
    import hashlib
    import hmac

    auth = ps.encode_pose(7, 1.5, 2.0, -1.0, 0.5, (4e-4, 1e-5, 9e-4, 3e-4), 0.75, age_s=0.02, key=KEY)
    assert len(auth) == ps.AUTH_PACKET_SIZE == 124
    assert auth[4] == 2 and auth[:4] == GOLDEN[:4] and auth[5:88] == GOLDEN[5:88]
    assert struct.unpack("<I", auth[88:92])[0] == zlib.crc32(auth[:88])
    assert auth[92:] == hmac.new(KEY, auth[:92], hashlib.sha256).digest()
    assert ps.decode_pose(auth, key=KEY).x == 2.0
    for bad in (GOLDEN, auth[:-1], ps.encode_pose(7, 1.5, 2.0, -1.0, 0.5, key=bytes(32)), b"\x00" * 92):
        with pytest.raises(PosePacketError) as exc:
            ps.decode_pose(bad, key=KEY)
        assert exc.value.reason == "bad_auth"
    with pytest.raises(PosePacketError) as exc:
        ps.decode_pose(auth)
    assert exc.value.reason == "bad_auth"


def _stream(rx, tx, t0: float, n: int, received: int, forge=None) -> int:
    """n genuine poses at 20 Hz (sender clock 95 s ahead), each polled on arrival; ``forge`` after each."""
    for k in range(n):
        t = t0 + 0.05 * k
        tx.send(t + 95.0, 1.0 + 0.01 * k, 2.0, 0.1)
        received += 1 + (forge(k, t) if forge else 0)
        _poll_until(rx, t + 0.001, received)
    return received


def test_attack_one_pose_stamped_1e9_changes_nothing() -> None:
    """#14 problem 2 rerun on the pose stream: seq + 5, stamp 1e9, valid CRC."""
    with ps.PoseStreamReceiver("127.0.0.1", 0) as rx, ps.PoseStreamSender("127.0.0.1", rx.port) as tx:
        n = _stream(rx, tx, 0.0, 20, 0)
        offset = rx.clock_offset_s
        tx.send_raw(ps.encode_pose(tx.seq - 1 + 5, 1e9, 9.0, 9.0, 0.0, (1e-8, 0.0, 1e-8, 1e-8)))
        _stream(rx, tx, 1.0, 40, n + 1)
        assert rx.stats.bad_stamp == 1 and rx.stats.reordered == 0
        assert rx.stats.accepted == 60 - 2 and rx.latest().x == pytest.approx(1.39)
        assert rx.clock_offset_s == pytest.approx(offset, abs=1e-3)


@pytest.mark.parametrize("source", ["127.0.0.1", "127.0.0.2"])
def test_attack_pose_forger_jumping_seq_never_takes_over(source) -> None:
    with ps.PoseStreamReceiver("127.0.0.1", 0) as rx, ps.PoseStreamSender("127.0.0.1", rx.port) as tx, \
            ps.PoseStreamSender("127.0.0.1", rx.port, source_host=source) as forger:
        n = _stream(rx, tx, 0.0, 10, 0)
        forger.seq = tx.seq + 2**30

        def forge(k, t) -> int:
            for _ in range(3):
                forger.send(t + 95.0, 1.19, 2.0, 0.1, (1e-8, 0.0, 1e-8, 1e-8))
            return 3

        _stream(rx, tx, 0.5, 60, n, forge)
        s = rx.stats
        assert s.accepted == 68 and rx.latest().x == pytest.approx(1.59)
        assert (s.bad_sender if source != "127.0.0.1" else s.seq_jump) == 180


def test_keyed_pose_receiver_rejects_the_unkeyed_sender() -> None:
    with ps.PoseStreamReceiver("127.0.0.1", 0, key=KEY) as rx, \
            ps.PoseStreamSender("127.0.0.1", rx.port, key=KEY) as tx, ps.PoseStreamSender("127.0.0.1", rx.port) as bad:
        for _ in range(3):
            tx.send(10.0, 1.0, 2.0, 0.0)
            bad.send(10.0, 5.0, 5.0, 0.0)
        _poll_until(rx, 0.0, 6)
        assert (rx.stats.accepted, rx.stats.bad_auth, rx.latest().x) == (1, 3, 1.0)

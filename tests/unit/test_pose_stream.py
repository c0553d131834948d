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
    tx.send(100.0, 1.0, 2.0, 0.1, age_s=0.0)
    tx.send(100.05, 1.1, 2.0, 0.1, age_s=0.0)
    tx.send_raw(b"junk")
    tx.send_raw(ps.encode_pose(0, 100.0, 9.0, 9.0, 0.0))      # seq 0 again: reordered
    tx.send(100.1, 1.2, 2.0, 0.1, localized=False)            # lost: counted, not used
    tx.send(100.15, 1.3, 2.0, 0.1, age_s=0.0)
    _poll_until(rx, 5.0, 6)
    s = rx.latest()
    assert s is not None and rx.new
    assert (s.seq, s.x) == (3, 1.3)            # send_raw does not use the sender's seq
    st_ = rx.stats
    assert (st_.accepted, st_.bad_size, st_.reordered, st_.not_localized) == (3, 1, 1, 1)
    assert st_.rejected == 3
    # all polled at receiver time 5.0: the offset is 5.0 - 100.15 (the datagram sent latest
    # arrived equally fast), so the newest pose is placed at t = 5.0
    assert rx.clock_offset_s == pytest.approx(5.0 - 100.15)
    assert s.t_s == pytest.approx(5.0) and s.recv_s == 5.0
    rx.poll(5.01)
    assert not rx.new and rx.latest() is s


def test_receiver_puts_measurement_time_on_its_clock(link) -> None:
    """stamp + age = send time; the offset comes from the fastest datagram; t = stamp + offset - extra."""
    rx, tx = link
    rx.extra_latency_s = 0.01
    tx.send(50.0, 0, 0, 0, age_s=0.1)         # measured at 50.0, sent at 50.1
    _poll_until(rx, 1000.1, 1)                # arrives at once: offset = 950
    assert rx.latest().t_s == pytest.approx(1000.0 - 0.01)
    tx.send(50.2, 0, 0, 0, age_s=0.1)         # sent at 50.3, arrives 20 ms late
    _poll_until(rx, 1000.32, 2)
    assert rx.clock_offset_s == pytest.approx(950.0, abs=1e-3)   # kept the fastest (+ drift 1e-3 * 0.22 s)
    assert rx.latest().t_s == pytest.approx(1000.2 - 0.01, abs=1e-3)


def test_resync_after_silence(link) -> None:
    rx, tx = link
    tx.seq = 1000
    tx.send(10.0, 1, 0, 0)
    _poll_until(rx, 0.0, 1)
    tx.seq = 0                                # sender restarted
    tx.send(0.5, 2, 0, 0)
    _poll_until(rx, 0.5, 2)
    assert rx.stats.reordered == 1            # within resync_after_s: refused
    tx.send(2.0, 3, 0, 0)                     # seq 1 < 1000 but the stream was silent for 2 s
    _poll_until(rx, 2.0, 3)
    assert rx.stats.resyncs == 1 and rx.latest().x == 3


def test_sender_to_closed_port_counts_errors() -> None:
    with ps.PoseStreamSender("127.0.0.1", 9) as tx:
        for _ in range(3):
            tx.send(0.0, 0, 0, 0)
        assert tx.sent + tx.send_errors == 3
        assert tx.seq == 3

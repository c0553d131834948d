"""hw.udp: the authenticity checks both UDP inputs share (sender filter, key file and HMAC tag,
robust clock offset, sequence continuity) -- pure, no sockets."""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import random

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from iiwa_comanip.errors import KeyFileError
from iiwa_comanip.hw import udp
from iiwa_comanip.hw.udp import RESYNCED, ClockOffset, SenderFilter, StreamGuard


# ------------------------------------------------------------------------------------------ senders
def test_sender_filter_addresses_and_networks() -> None:
    f = SenderFilter(["127.0.0.1", "10.1.2.0/24", "fd00::5"])
    assert f.allows("127.0.0.1") and f.allows("10.1.2.77") and f.allows("fd00::5")
    assert not f.allows("127.0.0.2") and not f.allows("10.1.3.1") and not f.allows("fd00::6")
    assert not f.allows("not-an-address")
    assert SenderFilter(["0.0.0.0/0"]).allows("192.0.2.9")


@pytest.mark.parametrize("bad", [[], ["10.0.0.300"], ["localhost"]])
def test_sender_filter_refuses_bad_lists(bad) -> None:
    with pytest.raises(ValueError):
        SenderFilter(bad)
    with pytest.raises(TypeError):
        SenderFilter("127.0.0.1")      # a string is not a list of addresses


def test_sender_filter_cache_is_bounded() -> None:
    f = SenderFilter(["10.0.0.1"])
    for i in range(2000):
        assert not f.allows(f"10.0.{i // 256}.{i % 256 + 2}" if i % 256 < 250 else "10.9.9.9")
    assert len(f._cache) <= 256 and f.allows("10.0.0.1")


# ------------------------------------------------------------------------------------------ keys and tags
def _key_file(tmp_path, text: str, mode: int = 0o600):
    p = tmp_path / "link.key"
    p.write_text(text)
    os.chmod(p, mode)
    return p


def test_key_file_hex_with_comments(tmp_path) -> None:
    key = bytes(range(32))
    p = _key_file(tmp_path, f"# arm link key, 2026-12-15\n{key[:16].hex()}\n  {key[16:].hex()}  \n")
    assert udp.load_key_file(p) == key


@pytest.mark.parametrize("text, mode, match", [
    ("00" * 32, 0o644, "chmod 600"),
    ("00" * 32, 0o660, "chmod 600"),
    ("00" * 15, 0o600, "at least 16 bytes"),
    ("zz" * 32, 0o600, "not hexadecimal"),
    ("0" * 63, 0o600, "not hexadecimal"),
])
def test_key_file_problems_are_named(tmp_path, text, mode, match) -> None:
    p = _key_file(tmp_path, text, mode)
    with pytest.raises(KeyFileError, match=match) as exc:
        udp.load_key_file(p)
    assert exc.value.file == str(p)


def test_missing_key_file(tmp_path) -> None:
    with pytest.raises(KeyFileError, match="No such file"):
        udp.load_key_file(tmp_path / "absent.key")


def test_tag_is_hmac_sha256_rfc4231_case_2() -> None:
    # RFC 4231 test case 2 (key "Jefe")
    expected = "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"
    assert udp.tag(b"Jefe", b"what do ya want for nothing?").hex() == expected
    assert udp.tag_ok(b"Jefe", b"what do ya want for nothing?", bytes.fromhex(expected))
    assert not udp.tag_ok(b"Jefe", b"what do ya want for nothing!", bytes.fromhex(expected))
    assert hmac.new(b"k" * 16, b"x", hashlib.sha256).digest() == udp.tag(b"k" * 16, b"x")


# ------------------------------------------------------------------------------------------ clock offset
def test_clock_offset_is_the_agree_th_smallest_of_the_window() -> None:
    c = ClockOffset(drift_rate=0.0, window=6, agree=3)
    assert c.offset_s == math.inf
    assert c.update(0.0, 10.0) == 10.0          # rank min(3, ceil(n / 2)): 1st of {10}
    assert c.update(0.1, 12.0) == 10.0          # 1st of {10, 12}
    assert c.update(0.2, 9.0) == 10.0           # 2nd of {9, 10, 12}: the median
    assert c.update(0.3, 8.0) == 9.0            # 2nd of {8, 9, 10, 12}
    assert c.update(0.4, 13.0) == 10.0          # 3rd of {8, 9, 10, 12, 13}: established from here on
    assert c.update(0.5, 14.0) == 10.0          # 3rd of {8, 9, 10, 12, 13, 14} = 10
    assert c.update(0.6, 15.0) == 10.0          # 3rd of {8, 9, 12, 13, 14, 15} = 12, but rises at drift 0
    assert c.update(0.7, 7.0) == 9.0            # 3rd of {7, 8, 9, 13, 14, 15}


def test_one_far_off_stamp_moves_nothing() -> None:
    c = ClockOffset()
    for k in range(40):
        c.update(0.005 * k, 3.0 + 0.0005 * (k % 3))
    before = c.offset_s
    c.update(0.2, -1e9)                          # stamp = 1e9 on a clock 3 s behind
    c.update(0.205, 3.0001)
    assert c.offset_s == pytest.approx(before, abs=1e-3)


def test_offset_rises_only_at_the_drift_rate_and_relearns() -> None:
    c = ClockOffset(drift_rate=1e-3, window=4, agree=2)
    for k in range(4):
        c.update(float(k), 0.0)
    for k in range(4, 8):
        c.update(float(k), 0.5)                  # every datagram 0.5 s later: the estimate creeps
    # k = 4, 5: the 2nd smallest of the window is still 0; k = 6, 7: it is 0.5, the rise limit 1 ms/s wins
    assert c.offset_s == pytest.approx(2e-3)
    assert c.relearn() == 0.5


@settings(max_examples=200, deadline=None)
@given(offset=st.floats(-1e6, 1e6), jitter=st.floats(0.0, 0.01),
       outliers=st.lists(st.tuples(st.integers(0, 199), st.floats(-1e12, 1e12)), max_size=40),
       seed=st.integers(0, 2**32 - 1))
@example(offset=0.0, jitter=0.0, outliers=[(50, -1e9), (51, -1e9)], seed=0)
def test_fewer_than_agree_outliers_per_window_keep_the_estimate_in_the_genuine_range(offset, jitter, outliers,
                                                                                    seed) -> None:
    """Genuine raw offsets lie in [offset, offset + jitter]; outliers anywhere, at most agree - 1 per
    window: after the first window the estimate never leaves [offset, offset + jitter]."""
    rng = random.Random(seed)
    c = ClockOffset(drift_rate=1e-3, window=16, agree=3)
    by_k = {}
    for k, v in outliers:
        by_k.setdefault(k, v)
    ks = sorted(by_k)
    kept: list[int] = []
    for k in ks:                       # at most 2 outliers in any 17 consecutive datagrams
        if sum(1 for j in kept if k - j <= 16) < 2:
            kept.append(k)
    t = 0.0
    n = 0
    for k in range(200):
        t += 0.005
        if k in kept:
            c.update(t, by_k[k])
            n += 1
        c.update(t, offset + rng.uniform(0.0, jitter))
        n += 1
        if n > 16:
            assert offset - 1e-9 <= c.offset_s <= offset + jitter + 1e-9, (k, c.offset_s)


# ------------------------------------------------------------------------------------------ stream guard
def _guard(**kw) -> StreamGuard:
    args = dict(max_jump=100, resync_count=3, resync_after_s=0.05, max_early_s=0.05, max_delay_s=0.05)
    args.update(kw)
    return StreamGuard(**args)


def _genuine(g: StreamGuard, seq0: int, t0: float, n: int, *, offset: float = 7.0, dt: float = 0.005,
             delay: float = 0.0005) -> list[str | None]:
    """n in-order datagrams, one every dt, stamp = t - offset - delay (a sender clock ``offset`` behind)."""
    out = []
    for k in range(n):
        t = t0 + k * dt
        out.append(g.admit((seq0 + k) % 2**32, t, offset + delay))
    return out


def test_first_position_needs_resync_count_datagrams_in_order() -> None:
    g = _guard()
    assert _genuine(g, 10, 0.0, 4) == [udp.RESYNC_PENDING, udp.RESYNC_PENDING, None, None]
    assert g.synced and g.last_seq == 13


def test_bounded_forward_jump_and_reorder() -> None:
    g = _guard()
    _genuine(g, 0, 0.0, 3)
    assert g.admit(2, 0.02, 7.0) == udp.REORDERED          # duplicate
    assert g.admit(1, 0.02, 7.0) == udp.REORDERED          # late
    assert g.admit(2 + 100, 0.02, 7.0) is None             # +100: within the bound
    assert g.admit(102 + 101, 0.025, 7.0) == udp.SEQ_JUMP  # +101: not while the stream is live
    assert g.admit(102 + 2**30, 0.025, 7.0) == udp.SEQ_JUMP


def test_wrap_around_is_in_order() -> None:
    g = _guard()
    assert _genuine(g, 2**32 - 2, 0.0, 5)[2:] == [None, None, None]
    assert g.last_seq == 2


def test_sender_restart_is_adopted_after_silence_and_continuity() -> None:
    g = _guard()
    _genuine(g, 500, 0.0, 10, dt=0.004)                     # last accepted at t = 0.036
    # restarted at seq 0 with a new clock (offset 100 s): refused while the old position is live
    # (t < 0.036 + 0.05), candidates from then on, adopted at the first one after the silence
    r = _genuine(g, 0, 0.040, 20, offset=100.0, dt=0.004)   # t = 0.040, 0.044, ... 0.116
    assert r[:12] == [udp.REORDERED] * 12                    # t <= 0.084
    assert r[12:] == [RESYNCED] + [None] * 7                 # t = 0.088: quiet, 13 candidates in order
    assert g.clock.offset_s == pytest.approx(100.0005)
    g2 = _guard()
    _genuine(g2, 500, 0.0, 10, dt=0.004)
    assert _genuine(g2, 0, 0.1, 4, offset=100.0) == [udp.RESYNC_PENDING, udp.RESYNC_PENDING, RESYNCED, None]


def test_forger_never_takes_over_a_live_stream() -> None:
    g = _guard()
    _genuine(g, 1000, 0.0, 3)
    forged = 1000 + 2**30
    for k in range(3, 400):
        t = 0.005 * k
        assert g.admit(1000 + k, t, 7.0005) is None                     # genuine
        for j in range(5):                                               # a burst of 5 in order
            assert g.admit(forged + 5 * k + j, t + 1e-4, 7.0005) == udp.SEQ_JUMP
    assert g.last_seq == 1399
    for j in range(5000):                                                # a flood between two genuine ones
        g.admit(forged + 10_000 + j, 2.0, 7.0005)
    assert len(g._cand_raw) <= g.clock.window                            # bounded memory


def test_single_forged_stamp_costs_no_genuine_datagram() -> None:
    """#14 problem 2: a valid datagram with seq + 5 and stamp 1e9 (the sender's clock is near 0)."""
    g = _guard()
    assert _genuine(g, 0, 0.0, 20)[2:] == [None] * 18
    t = 20 * 0.005
    assert g.admit(19 + 5, t, t - 1e9) == udp.BAD_STAMP
    assert _genuine(g, 20, t + 0.001, 400) == [None] * 400


def test_a_poisoned_estimate_is_relearnt() -> None:
    """Three forged future stamps in a window (more than 'agree - 1') drag the estimate; the genuine
    stream is stale for a while, then the estimate is relearnt: no permanent fault."""
    g = _guard(relearn_after_s=1.0)
    _genuine(g, 0, 0.0, 20)
    t = 0.1
    for j in range(3):
        g.admit(20 + j, t + j * 1e-4, -1e9)
    r = _genuine(g, 23, t + 0.005, 600)
    assert r[0] == udp.STALE
    assert None in r and all(v is None for v in r[r.index(None):])
    assert g.relearns == 1 or g.last_seq == 23 + 599


@settings(max_examples=150, deadline=None)
@given(at=st.integers(3, 60), seq_off=st.integers(-2**31, 2**31), stamp=st.floats(-1e12, 1e12),
       n_genuine=st.integers(20, 80))
@example(at=10, seq_off=5, stamp=1e9, n_genuine=40)
@example(at=10, seq_off=2**30, stamp=0.0, n_genuine=40)
def test_one_injected_datagram_never_stops_the_genuine_stream(at, seq_off, stamp, n_genuine) -> None:
    """Any one datagram (any seq, any stamp) inside a genuine in-order stream: at most the genuine
    datagrams it overtook in sequence (<= max_jump) are lost, and the stream is accepted again
    right after them."""
    g = _guard()
    offset = 7.0
    verdicts = []
    injected_seq = (at + seq_off) % 2**32
    for k in range(n_genuine):
        t = 0.005 * k
        if k == at:
            g.admit(injected_seq, t - 1e-4, t - stamp)
        verdicts.append(g.admit(k, t, offset + 0.0005))
    tail = verdicts[at:]
    lost = [v for v in tail if v is not None]
    assert all(v == udp.REORDERED for v in lost)
    assert len(lost) <= g.max_jump and all(v is None for v in tail[len(lost):])

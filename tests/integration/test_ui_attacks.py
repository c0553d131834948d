"""#14 problem 4 rerun: the three attacks on the UI server while the operator sends Cancels.

The UI server over the fake controller (``python -m iiwa_comanip.ui.fake``), each attack in a process of
its own from 127.0.0.1 (``_ui_attack.py``: 130 sockets sending headers a byte a second; 32 WebSocket
clients that never read; 200 WebSocket clients connecting and leaving in a loop), a Cancel every 0.5 s
from the same address on a new connection, and a tablet-like stream reader from 127.0.0.2.

What must hold: every Cancel is answered 202 (before the fix: 503s, resets); every refusal anybody gets is
JSON; slow headers are dropped; the stream reader gets statuses. The Cancels' latencies are printed
(``-s``) and recorded as a property: they are the number to look at (the 0.5 s of the issue), not
asserted; the client's timeout, 10x that, is scaled by ``IIWA_TEST_TIME_SCALE`` for slow machines.
"""

from __future__ import annotations

import json
import os

import pytest

from _ui_attack import ATTACKS, FakeServer, operate

pytestmark = pytest.mark.slow

SCALE = float(os.environ.get("IIWA_TEST_TIME_SCALE", "1") or 1)
CANCEL_TIMEOUT_S = 5.0 * SCALE          # the client gives up here (the target is 0.5 s)
SECONDS = 6.0                           # Cancels under each attack


@pytest.fixture(scope="module")
def server():
    s = FakeServer()
    try:
        s.wait_up(60.0 * SCALE)
        yield s
    finally:
        s.close()


@pytest.mark.parametrize("attack", list(ATTACKS))
def test_cancel_is_reachable_under_attack(server: FakeServer, attack: str, record_property) -> None:
    r = operate(server.url, server.token, attack, seconds=SECONDS, interval_s=0.5,
                cancel_timeout_s=CANCEL_TIMEOUT_S, start_timeout_s=60.0 * SCALE)
    lat = r.latency_summary()
    record_property("cancel_latency", json.dumps(lat))
    print(f"\n{attack}: cancel latency {lat}; stream {r.stream_statuses} statuses, max gap "
          f"{r.stream_max_gap_s:.2f} s; attacker {r.attacker}")
    a = r.attacker
    # the attack really ran
    assert {"slow-headers": a.get("opened", 0), "non-readers": a.get("accepted", 0),
            "churn": a.get("handshakes", 0)}[attack] >= ATTACKS[attack], a
    # every Cancel went through, and nothing anybody was refused with is anything but JSON
    assert len(r.cancels) >= 4, r.cancels
    assert r.ok == len(r.cancels), r.cancel_errors
    assert r.non_json_errors == 0
    assert a.get("denied_other", 0) == 0 and a.get("json_other", 0) == 0, a
    # the tablet (another address) has its status stream, never replaced by the attackers' clients
    assert r.stream_statuses > 0 and r.stream_reconnects == 0, (r.stream_statuses, r.stream_reconnects)
    if attack == "slow-headers":
        # each slow socket is gone within the header timeout (5 s), by eviction or with a JSON 408;
        # the attacker looks once a second, on a loaded machine later
        assert a["closed_by_server"] >= ATTACKS[attack], a
        assert a["json_408"] >= 1, a
        assert max(a["lifetimes_s"]) <= 5.0 + 2.0 * SCALE + 1.0, sorted(a["lifetimes_s"])[-5:]
    if attack == "non-readers":
        # the clients that never read were dropped (replaced by newcomers, or stalled out)
        assert a["dropped"] >= 1, a

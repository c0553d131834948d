"""The UI server's connection guard (ui.guard) on fake transports: limits, eviction, request limits,
timeouts, JSON answers. Timers run on asyncio's loop: a test sleeps past a timer's deadline, and the
loop fires timers in deadline order, so the checks do not depend on the machine's speed."""

from __future__ import annotations

import asyncio
import json
import socket
from collections.abc import Awaitable, Callable
from typing import Any

import h11
import pytest

from iiwa_comanip.ui.guard import ConnectionGuard, GuardLimits, error_response

TOKEN_HEADER = (b"authorization", b"Bearer ok")


class FakeTransport:
    def __init__(self, host: str, port: int, sock: socket.socket | None = None) -> None:
        self.peer = (host, port)
        self.sock = sock                 #: a real socket: the guard's FIONREAD reads it
        self.written = b""
        self.closing = False
        self.aborted = False
        self.backlog = 0

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        return {"peername": self.peer, "socket": self.sock}.get(name, default)

    def write(self, data: bytes) -> None:
        self.written += data

    def close(self) -> None:
        self.closing = True

    def abort(self) -> None:
        self.closing = self.aborted = True

    def is_closing(self) -> bool:
        return self.closing

    def get_write_buffer_size(self) -> int:
        return self.backlog


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def authorized(scope: dict[str, Any]) -> bool:
    return TOKEN_HEADER in scope.get("headers", [])


def make(**kw: Any) -> tuple[ConnectionGuard, FakeClock]:
    clock = FakeClock()
    return ConnectionGuard(GuardLimits(**kw), authorized, clock), clock


def run(fn: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(fn())  # type: ignore[arg-type]


def scope_of(t: FakeTransport, kind: str = "http", token: bool = False) -> dict[str, Any]:
    return {"type": kind, "client": t.peer, "headers": [TOKEN_HEADER] if token else []}


def parse_response(data: bytes) -> tuple[int, dict[str, str], Any]:
    """Parse the guard's bytes with h11 (an oracle from outside the guard)."""
    c = h11.Connection(h11.CLIENT)
    c.send(h11.Request(method="GET", target="/", headers=[("Host", "x")]))
    c.send(h11.EndOfMessage())
    c.receive_data(data)
    resp = c.next_event()
    assert isinstance(resp, h11.Response)
    body = b""
    while True:
        ev = c.next_event()
        if isinstance(ev, h11.Data):
            body += ev.data
        else:
            assert isinstance(ev, h11.EndOfMessage), ev
            break
    headers = {k.decode(): v.decode() for k, v in resp.headers}
    return resp.status_code, headers, json.loads(body)


def test_error_response_is_a_complete_json_http_response() -> None:
    status, headers, body = parse_response(error_response(503, "busy", retry_after_s=1))
    assert status == 503 and body == {"error": "busy"}
    assert headers["content-type"] == "application/json" and headers["connection"] == "close"
    assert headers["retry-after"] == "1"


def test_per_client_limit_evicts_the_never_served_longest_idle_connection() -> None:
    async def body() -> None:
        g, clock = make(max_per_client=3, max_connections=100)
        ts = [FakeTransport("10.0.0.9", 1000 + i) for i in range(3)]
        conns = []
        for t in ts:
            conns.append(g.connection_made(t))  # type: ignore[arg-type]
            clock.t += 1.0
        # the first one served a request: a keep-alive connection, kept over never-served ones
        assert g.begin_request(conns[0], scope_of(ts[0]))
        clock.t += 1.0
        g.end_request(conns[0])
        other = FakeTransport("10.0.0.7", 5000)
        assert g.connection_made(other) is not None       # another address: not this client's limit
        new = FakeTransport("10.0.0.9", 2000)
        assert g.connection_made(new) is not None          # type: ignore[arg-type]
        assert [t.aborted for t in ts] == [False, True, False]   # ts[1]: never served, idle longest
        newer = FakeTransport("10.0.0.9", 2001)
        assert g.connection_made(newer) is not None        # type: ignore[arg-type]
        assert [t.aborted for t in ts] == [False, True, True]
        assert not other.aborted and g.counters["evicted"] == 2
    run(body)


def test_a_connection_whose_request_waits_unread_is_never_evicted() -> None:
    """A loaded server has not read a fresh request yet (FIONREAD > 0): that connection is not stalled."""
    async def body() -> None:
        g, clock = make(max_per_client=2, max_connections=4)
        pairs = [socket.socketpair() for _ in range(3)]
        try:
            pending = FakeTransport("10.0.0.1", 1, sock=pairs[0][0])
            pairs[0][1].sendall(b"POST /api/cancel HTTP/1.1\r\n")          # waiting in the kernel
            stalled = FakeTransport("10.0.0.1", 2, sock=pairs[1][0])
            for t in (pending, stalled):
                g.connection_made(t)                         # type: ignore[arg-type]
                clock.t += 1.0
            newcomer = FakeTransport("10.0.0.1", 3, sock=pairs[2][0])
            pairs[2][1].sendall(b"GET / HTTP/1.1\r\n")
            assert g.connection_made(newcomer) is not None   # type: ignore[arg-type]
            assert stalled.aborted and not pending.aborted   # the older one has a request waiting
            # none of the address's connections is stalled: the next one is admitted over its limit
            fourth = FakeTransport("10.0.0.1", 4)
            assert g.connection_made(fourth) is not None     # type: ignore[arg-type]
            assert not (pending.aborted or newcomer.aborted)
            c4 = g.lookup(scope_of(fourth))
            assert g.begin_request(c4, scope_of(fourth))     # type: ignore[arg-type]
            # in all: 3 open; one more reaches max_connections = 4, the next finds none stalled
            fifth = FakeTransport("10.0.0.2", 1)
            assert g.connection_made(fifth) is not None      # type: ignore[arg-type]
            g.begin_websocket(g.lookup(scope_of(fifth)))     # type: ignore[arg-type]
            late = FakeTransport("10.0.0.3", 1)
            assert g.connection_made(late) is None           # type: ignore[arg-type]
            assert late.aborted and g.counters["refused"] == 1
        finally:
            for a, b in pairs:
                a.close()
                b.close()
    run(body)


def test_requests_over_the_limits_are_refused_unless_they_carry_the_token() -> None:
    async def body() -> None:
        g, _ = make(max_requests_per_client=2, max_requests=3, request_rate_per_client=1e6)
        ts = [FakeTransport("10.0.0.1", p) for p in range(1, 6)]
        cs = [g.connection_made(t) for t in ts]              # type: ignore[arg-type]
        assert g.begin_request(cs[0], scope_of(ts[0]))       # type: ignore[arg-type]
        assert g.begin_request(cs[1], scope_of(ts[1]))       # type: ignore[arg-type]
        assert not g.begin_request(cs[2], scope_of(ts[2]))   # type: ignore[arg-type]
        assert g.begin_request(cs[3], scope_of(ts[3], token=True))   # type: ignore[arg-type]  # a Cancel
        g.end_request(cs[0])                                 # type: ignore[arg-type]
        assert g.begin_request(cs[4], scope_of(ts[4]))       # type: ignore[arg-type]
        other = FakeTransport("10.0.0.2", 1)
        co = g.connection_made(other)                        # type: ignore[arg-type]
        assert g.begin_request(co, scope_of(other))          # type: ignore[arg-type]   # total: 3 of 3
        other2 = FakeTransport("10.0.0.3", 1)
        co2 = g.connection_made(other2)                      # type: ignore[arg-type]
        assert not g.begin_request(co2, scope_of(other2))    # type: ignore[arg-type]
        assert g.begin_request(co2, scope_of(other2, token=True))     # type: ignore[arg-type]
        assert g.counters["busy_503"] == 2 and g.counters["authorized"] == 2
    run(body)


def test_request_rate_per_client_refills_with_time() -> None:
    async def body() -> None:
        g, clock = make(request_rate_per_client=2.0, max_requests_per_client=100)
        t = FakeTransport("10.0.0.1", 1)
        c = g.connection_made(t)                             # type: ignore[arg-type]
        results = []
        for _ in range(6):                                   # burst of 2 s = 4 requests
            results.append(g.begin_request(c, scope_of(t)))  # type: ignore[arg-type]
            g.end_request(c)                                 # type: ignore[arg-type]
        assert results == [True] * 4 + [False] * 2
        assert g.begin_request(c, scope_of(t, token=True))   # type: ignore[arg-type]   # the token passes
        g.end_request(c)                                     # type: ignore[arg-type]
        clock.t += 1.0                                       # 2 tokens back
        results = []
        for _ in range(3):
            results.append(g.begin_request(c, scope_of(t)))  # type: ignore[arg-type]
            g.end_request(c)                                 # type: ignore[arg-type]
        assert results == [True, True, False]
    run(body)


def test_slow_headers_get_a_json_408_and_idle_keep_alive_is_closed() -> None:
    async def body() -> None:
        g, _ = make(header_timeout_s=0.05, request_timeout_s=10.0)
        slow = FakeTransport("10.0.0.1", 1)
        g.connection_made(slow)                              # type: ignore[arg-type]
        kept = FakeTransport("10.0.0.1", 2)
        ck = g.connection_made(kept)                         # type: ignore[arg-type]
        assert g.begin_request(ck, scope_of(kept))           # type: ignore[arg-type]
        g.end_request(ck)                                    # type: ignore[arg-type]
        busy = FakeTransport("10.0.0.1", 3)
        cb = g.connection_made(busy)                         # type: ignore[arg-type]
        assert g.begin_request(cb, scope_of(busy))           # type: ignore[arg-type]
        await asyncio.sleep(0.2)
        status, _, body_ = parse_response(slow.written)
        assert status == 408 and "0.05 s" in body_["error"] and slow.closing
        assert kept.closing and kept.written == b""          # silently, as keep-alive ends
        assert not busy.closing                              # a request in progress: its own timeout
        assert g.counters["header_timeouts"] == 1
        assert g.stats()["connections"] == 1
    run(body)


def test_a_request_not_done_in_time_is_aborted() -> None:
    async def body() -> None:
        g, _ = make(header_timeout_s=10.0, request_timeout_s=0.05)
        t = FakeTransport("10.0.0.1", 1)
        c = g.connection_made(t)                             # type: ignore[arg-type]
        assert g.begin_request(c, scope_of(t))               # type: ignore[arg-type]
        await asyncio.sleep(0.2)
        assert t.aborted and g.counters["request_timeouts"] == 1 and g.stats()["requests"] == 0
    run(body)


def test_websocket_connections_are_never_evicted_nor_timed_out() -> None:
    async def body() -> None:
        g, _ = make(max_per_client=1, max_connections=1, header_timeout_s=0.05)
        t = FakeTransport("10.0.0.1", 1)
        c = g.connection_made(t)                             # type: ignore[arg-type]
        assert g.begin_request(c, scope_of(t, "websocket"))  # type: ignore[arg-type]
        g.begin_websocket(c)                                 # type: ignore[arg-type]
        assert g.stats()["requests"] == 0                    # out of the request limits
        await asyncio.sleep(0.2)
        assert not t.closing
        assert g.connection_made(FakeTransport("10.0.0.1", 2)) is None   # type: ignore[arg-type]
        t.backlog = 12345
        assert g.write_backlog(scope_of(t)) == 12345
        assert g.abort(scope_of(t), "test") and t.aborted
        assert g.write_backlog(scope_of(t)) is None
    run(body)


@pytest.mark.parametrize("token", [False, True])
def test_middleware_answers_json_503_over_the_limits_and_tracks_the_request(token: bool) -> None:
    async def body() -> None:
        g, _ = make(max_requests_per_client=1, request_rate_per_client=1e6)
        calls: list[str] = []

        async def app(scope: Any, receive: Any, send: Any) -> None:
            calls.append(scope["client"][1])
            assert g.lookup(scope) is not None and g.lookup(scope).busy   # type: ignore[union-attr]
            await send({"type": "http.response.start", "status": 202, "headers": []})
            await send({"type": "http.response.body", "body": b"{}"})

        mw = g.middleware(app)
        t1, t2 = FakeTransport("10.0.0.1", 1), FakeTransport("10.0.0.1", 2)
        c1 = g.connection_made(t1)                           # type: ignore[arg-type]
        g.connection_made(t2)                                # type: ignore[arg-type]
        assert g.begin_request(c1, scope_of(t1))             # type: ignore[arg-type]   # one in progress
        sent: list[dict[str, Any]] = []

        async def send(msg: dict[str, Any]) -> None:
            sent.append(msg)

        async def receive() -> dict[str, Any]:
            return {"type": "http.request", "body": b""}

        await mw(scope_of(t2, token=token), receive, send)
        if token:
            assert calls == [2] and sent[0]["status"] == 202
        else:
            assert calls == [] and sent[0]["status"] == 503
            assert json.loads(sent[1]["body"])["error"]
            assert (b"connection", b"close") in sent[0]["headers"]
        assert not g.lookup(scope_of(t2)).busy               # type: ignore[union-attr]
    run(body)


def test_limits_are_validated() -> None:
    with pytest.raises(ValueError, match="max_per_client"):
        GuardLimits(max_per_client=0)
    with pytest.raises(ValueError, match="header_timeout_s"):
        GuardLimits(header_timeout_s=float("inf"))


# ------------------------------------------------------------------ the status stream's table
def test_stream_table_replaces_the_oldest_unproven_client_of_the_most_numerous_address() -> None:
    from iiwa_comanip.ui.server import StreamTable

    clock = FakeClock()
    table = StreamTable(max_clients=4, proven_s=30.0, clock=clock)

    def admit(host: str, port: int) -> Any:
        client, victim = table.admit({"client": (host, port)})
        clock.t += 1.0
        return client, victim

    tablet, _ = admit("10.0.0.5", 1)                    # the tablet, first
    attackers = [admit("10.0.0.9", p)[0] for p in range(1, 4)]
    assert len(table.clients) == 4
    newcomer, victim = admit("10.0.0.9", 99)
    assert victim is attackers[0] and victim.evicted    # the attacker's oldest, not the older tablet
    assert not tablet.evicted and newcomer in table.clients
    # from another address: the most numerous one still gives way
    projector, victim = admit("10.0.0.6", 1)
    assert victim is attackers[1]


def test_stream_table_keeps_proven_clients_and_refuses_when_all_are() -> None:
    from iiwa_comanip.ui.server import StreamTable

    clock = FakeClock()
    table = StreamTable(max_clients=2, proven_s=30.0, clock=clock)
    a, _ = table.admit({"client": ("10.0.0.1", 1)})
    b, _ = table.admit({"client": ("10.0.0.1", 2)})
    clock.t += 31.0                                     # both proven
    c, victim = table.admit({"client": ("10.0.0.2", 1)})
    assert c is None and victim is None and table.refused == 1
    assert a is not None and b is not None
    b.stalled_since_s = clock.t                         # a stalled client is not proven any more
    c, victim = table.admit({"client": ("10.0.0.2", 1)})
    assert c is not None and victim is b
    table.remove(c)
    table.remove(c)                                     # twice: nothing happens
    assert table.clients == [a]

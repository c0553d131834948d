"""Connection guard of the UI server: per-client and total limits, timeouts, a reserve for commands.

uvicorn alone lets any client on the UI port keep Cancel away: it waits for a request's headers
forever, its ``limit_concurrency`` answers everyone (the operator included) with a plain-text 503
once connections pile up, and nothing bounds what it buffers for a WebSocket client that does not
read. The guard sits where the connections are: a subclass of uvicorn's h11 protocol registers each
TCP connection with :class:`ConnectionGuard` (:meth:`ConnectionGuard.protocol_class`), and an ASGI
middleware (:meth:`ConnectionGuard.middleware`) tells it when a request on a connection starts and
ends. Nobody can be told apart before their headers arrive, so the rules are (numbers in
:class:`GuardLimits`):

* **open connections**: a new connection over ``max_per_client`` connections of its client address
  *evicts* a *stalled* connection of that address, over ``max_connections`` in all a stalled one of
  anybody's: one that never completed a request before one that did, the longest idle first. Stalled =
  no request in progress and nothing unread in the kernel (``FIONREAD``): a socket sending its headers
  byte by byte, an idle keep-alive one; never a connection whose request is waiting to be read, however
  loaded the server is. So holding sockets open keeps nobody out: a newcomer always gets in. Where the
  address has no stalled connection to give up, the newcomer is still admitted (its request then meets
  the request limits, which know the token); only when ``max_connections`` are open and none is stalled
  is it closed at once.
* **requests in progress**: at most ``max_requests_per_client`` per address and ``max_requests``
  in all without the operator's token; over that a request is answered with a JSON 503 and its
  connection closed. A request with the token (``authorized(scope)``: a command) is never limited:
  the connections above the request limits are the reserve that keeps Cancel reachable.
* **timeouts**: a connection must complete a request's headers within ``header_timeout_s`` of being
  opened or of its previous response (slow headers and idle keep-alive alike; answered with a JSON
  408 if it never completed a request, closed silently otherwise); a request (body and response)
  within ``request_timeout_s``, else the connection is aborted.
* **send buffers**: every accepted socket gets ``SO_SNDBUF = send_buffer_bytes``, so a client that
  does not read shows as a growing :meth:`ConnectionGuard.write_backlog` within a few statuses
  instead of hiding megabytes in the kernel; the status stream drops such clients
  (``ui.server``, ``stream_backlog_bytes`` / ``stream_stall_timeout_s``) with :meth:`ConnectionGuard.abort`.

Every answer the guard gives itself is JSON ``{"error": "..."}`` (:func:`error_response`), as the
app's. ``counters`` counts what it did. The guard runs on the server's event loop thread only;
nothing here takes a lock.
"""

from __future__ import annotations

import asyncio
import fcntl
import http
import json
import logging
import socket
import sys
import termios
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.protocols.http.h11_impl import H11Protocol
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol
from websockets.http11 import Response
from websockets.server import ServerProtocol

log = logging.getLogger(__name__)

__all__ = ["ConnectionGuard", "GuardLimits", "JsonWebSocketProtocol", "error_response"]

Client = tuple[str, int]


@dataclass(frozen=True)
class GuardLimits:
    """The guard's numbers (``UiConfig`` carries them; see the module docstring for the rules)."""

    max_connections: int = 1024         #: open connections in all (HTTP keep-alive + WebSocket)
    max_per_client: int = 256           #: open connections per client address above which its stalled ones go
    max_requests: int = 64              #: requests in progress without the token, in all
    max_requests_per_client: int = 16   #: requests in progress without the token, per client address
    request_rate_per_client: float = 50.0   #: [1/s] requests without the token per client address (burst 2 s)
    header_timeout_s: float = 5.0       #: [s] from connect / the last response to a request's complete headers
    request_timeout_s: float = 10.0     #: [s] from the headers to the end of the response
    send_buffer_bytes: int = 65536      #: SO_SNDBUF of each accepted socket [bytes]

    def __post_init__(self) -> None:
        for key in ("max_connections", "max_per_client", "max_requests", "max_requests_per_client",
                    "send_buffer_bytes"):
            v = getattr(self, key)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{key} = {v!r}: an integer >= 1")
        for key in ("header_timeout_s", "request_timeout_s", "request_rate_per_client"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and 0.0 < v < float("inf")):
                raise ValueError(f"{key} = {v!r}: a positive number of seconds")


def error_response(status: int, message: str, *, retry_after_s: int | None = None) -> bytes:
    """A complete HTTP/1.1 response ``{"error": message}`` with ``Connection: close``, as bytes
    (what the guard writes on a socket it is about to close, outside any request the app sees)."""
    body = json.dumps({"error": message}).encode()
    head = [f"HTTP/1.1 {status} {http.HTTPStatus(status).phrase}", "content-type: application/json",
            f"content-length: {len(body)}", "connection: close", "cache-control: no-store"]
    if retry_after_s is not None:
        head.append(f"retry-after: {retry_after_s}")
    return ("\r\n".join(head) + "\r\n\r\n").encode("ascii") + body


class _JsonRejectServer(ServerProtocol):
    """websockets' server handshake whose refusals (no ``Sec-WebSocket-Key``, wrong version, ...) are JSON."""

    def reject(self, status: http.HTTPStatus | int, text: str) -> Response:
        response = super().reject(status, text)
        body = json.dumps({"error": " ".join(text.split()) or http.HTTPStatus(status).phrase}).encode()
        for name in ("Content-Type", "Content-Length"):
            del response.headers[name]
        response.headers["Content-Type"] = "application/json"
        response.headers["Content-Length"] = str(len(body))
        response.body = body
        return response


class JsonWebSocketProtocol(WebSocketsSansIOProtocol):
    """uvicorn's ``websockets-sansio`` protocol (``uvicorn.Config(ws=...)``) answering a malformed
    handshake in JSON like every other error (the same handshake object, built with the same settings)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        old = self.conn
        self.conn = _JsonRejectServer(extensions=old.available_extensions,
                                      max_size=(old.max_message_size, old.max_fragment_size), logger=old.logger)


class Connection:
    """One TCP connection as the guard sees it (all times on the guard's clock [s])."""

    __slots__ = ("client", "host", "transport", "opened_s", "idle_since_s", "served", "busy", "limited",
                 "websocket", "_timer")

    def __init__(self, client: Client, transport: asyncio.Transport, now_s: float) -> None:
        self.client = client
        self.host = client[0]
        self.transport = transport
        self.opened_s = now_s
        self.idle_since_s = now_s
        self.served = 0                  #: requests completed on it
        self.busy = False                #: a request in progress
        self.limited = False             #: ... without the token (counted against the request limits)
        self.websocket = False           #: upgraded: the stream handles its liveness
        self._timer: asyncio.TimerHandle | None = None

    @property
    def evictable(self) -> bool:
        return not (self.busy or self.websocket)

    def unread_bytes(self) -> int:
        """Bytes the client sent that the server has not read yet (the kernel's FIONREAD; 0 if unknown)."""
        sock = self.transport.get_extra_info("socket")
        if sock is None:
            return 0
        try:
            buf = fcntl.ioctl(sock.fileno(), termios.FIONREAD, b"\0\0\0\0")
        except (OSError, ValueError):
            return 0
        return int.from_bytes(buf, sys.byteorder)

    def eviction_key(self) -> tuple[bool, float]:
        """Smallest first: never served before served, then longest idle."""
        return (self.served > 0, self.idle_since_s)


class ConnectionGuard:
    """Admission, eviction, request limits and timeouts of the UI server's connections (module docstring).

    ``authorized(scope) -> bool`` says whether a request carries the operator's token (the app's
    check); ``clock`` is monotonic [s].
    """

    def __init__(self, limits: GuardLimits, authorized: Callable[[Scope], bool],
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.limits = limits
        self.authorized = authorized
        self._clock = clock
        self._conns: dict[Client, Connection] = {}
        self._by_host: dict[str, set[Connection]] = {}
        self._requests = 0                               #: limited requests in progress
        self._requests_by_host: dict[str, int] = {}
        self._rate: dict[str, tuple[float, float]] = {}  #: host -> (tokens, time) of its request bucket
        self.counters: dict[str, int] = dict.fromkeys(
            ("admitted", "evicted", "refused", "busy_503", "authorized", "header_timeouts", "request_timeouts",
             "aborted"), 0)

    # ------------------------------------------------------------------ uvicorn side
    def protocol_class(self) -> type[asyncio.Protocol]:
        """uvicorn's h11 protocol bound to this guard (``uvicorn.Config(http=...)``)."""
        guard = self

        class GuardedH11Protocol(H11Protocol):
            """uvicorn's h11 protocol, registered with the guard; malformed requests answered in JSON."""

            def connection_made(self, transport: asyncio.BaseTransport) -> None:
                super().connection_made(transport)  # type: ignore[arg-type]
                guard.connection_made(transport)  # type: ignore[arg-type]

            def connection_lost(self, exc: Exception | None) -> None:
                guard.connection_lost(self.transport)
                super().connection_lost(exc)

            def send_400_response(self, msg: str) -> None:
                self.transport.write(error_response(400, msg))
                self.transport.close()

        return GuardedH11Protocol

    def connection_made(self, transport: asyncio.Transport) -> Connection | None:
        """Admit (evicting an idle connection over a limit) or close at once; the new connection or None."""
        client = _peer(transport)
        if client is None:
            return None
        sock = transport.get_extra_info("socket")
        if sock is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.limits.send_buffer_bytes)
            except OSError:
                pass
        lim = self.limits
        host_conns = self._by_host.get(client[0], set())
        if len(host_conns) >= lim.max_per_client:
            self._evict_from(host_conns)              # none stalled: admitted, the request limits decide
        if len(self._conns) >= lim.max_connections and not self._evict_from(self._conns.values()):
            self.counters["refused"] += 1
            log.warning("UI: connection from %s refused: %d connections open, none stalled", client[0],
                        len(self._conns))
            transport.abort()
            return None
        conn = Connection(client, transport, self._clock())
        self._conns[client] = conn
        self._by_host.setdefault(client[0], set()).add(conn)
        self.counters["admitted"] += 1
        self._arm(conn, lim.header_timeout_s, self._header_timeout)
        return conn

    def connection_lost(self, transport: asyncio.BaseTransport) -> None:
        client = _peer(transport)
        conn = self._conns.get(client) if client is not None else None
        if conn is not None and conn.transport is transport:
            self._forget(conn)

    # ------------------------------------------------------------------ the app side
    def middleware(self, app: ASGIApp) -> ASGIApp:
        """ASGI middleware marking requests on their connections and applying the request limits;
        innermost of uvicorn, outermost of the app."""
        guard = self

        async def guarded(scope: Scope, receive: Receive, send: Send) -> None:
            conn = guard.lookup(scope)
            if conn is None or scope["type"] not in ("http", "websocket"):
                await app(scope, receive, send)
                return
            websocket = scope["type"] == "websocket"
            try:
                if not guard.begin_request(conn, scope):
                    await _deny(scope, send, 503, "the server is busy: only commands with the operator's token "
                                                  "are served now; try again")
                    return
                if websocket:
                    guard.begin_websocket(conn)
                await app(scope, receive, send)
            finally:
                if websocket:                    # the h11 protocol never hears of an upgraded connection again
                    guard._forget(conn)
                elif conn.busy:
                    guard.end_request(conn)

        return guarded

    def lookup(self, scope: Scope) -> Connection | None:
        """The connection of a request (by its ``client`` address; uvicorn runs without proxy headers)."""
        client = scope.get("client")
        if not client:
            return None
        return self._conns.get((client[0], int(client[1])))

    def begin_request(self, conn: Connection, scope: Scope) -> bool:
        """A request's headers are in: True to serve it, False (the caller answers 503) if it is over
        the request limits without the token."""
        lim = self.limits
        if self.authorized(scope):
            self.counters["authorized"] += 1
        else:
            n_host = self._requests_by_host.get(conn.host, 0)
            if (n_host >= lim.max_requests_per_client or self._requests >= lim.max_requests
                    or not self._take_rate(conn.host)):
                self.counters["busy_503"] += 1
                self._disarm(conn)
                conn.busy = True                     # until the 503 is out; then the connection closes
                return False
            conn.limited = True
            self._requests += 1
            self._requests_by_host[conn.host] = n_host + 1
        conn.busy = True
        self._arm(conn, lim.request_timeout_s, self._request_timeout)
        return True

    def end_request(self, conn: Connection) -> None:
        self._unlimit(conn)
        conn.busy = False
        conn.served += 1
        conn.idle_since_s = self._clock()
        if not conn.transport.is_closing() and self._conns.get(conn.client) is conn:
            self._arm(conn, self.limits.header_timeout_s, self._header_timeout)

    def begin_websocket(self, conn: Connection) -> None:
        """An upgraded connection: out of the request limits (the stream has its own), no timeouts."""
        self._unlimit(conn)
        conn.websocket = True
        self._disarm(conn)

    def write_backlog(self, scope: Scope) -> int | None:
        """Bytes the server holds for the client of ``scope`` and could not send yet (None: unknown)."""
        conn = self.lookup(scope)
        if conn is None:
            return None
        return int(conn.transport.get_write_buffer_size())

    def abort(self, scope: Scope, reason: str) -> bool:
        """Drop the connection of ``scope`` at once (unsent data discarded); False if unknown."""
        conn = self.lookup(scope)
        if conn is None:
            return False
        self.counters["aborted"] += 1
        log.info("UI: dropping %s:%d: %s", conn.client[0], conn.client[1], reason)
        self._forget(conn)
        conn.transport.abort()
        return True

    def stats(self) -> dict[str, int]:
        """Open connections, limited requests in progress and the counters (for logs and tests)."""
        return {"connections": len(self._conns), "requests": self._requests, **self.counters}

    # ------------------------------------------------------------------ internals
    def _evict_from(self, candidates: Iterable[Connection]) -> bool:
        """Abort the first stalled connection of ``candidates`` in eviction order; False if none is."""
        for victim in sorted((c for c in candidates if c.evictable), key=Connection.eviction_key):
            if victim.unread_bytes():
                continue                          # its request is waiting for the server, not the client
            self.counters["evicted"] += 1
            self._forget(victim)
            victim.transport.abort()
            return True
        return False

    def _take_rate(self, host: str) -> bool:
        """One token of ``host``'s request bucket (``request_rate_per_client``, burst of 2 s of it)."""
        rate = self.limits.request_rate_per_client
        burst = 2.0 * rate
        now = self._clock()
        tokens, t = self._rate.get(host, (burst, now))
        tokens = min(burst, tokens + (now - t) * rate)
        if len(self._rate) > 4 * self.limits.max_connections:    # forget full buckets of past clients
            self._rate = {h: v for h, v in self._rate.items() if v[0] + (now - v[1]) * rate < burst}
        ok = tokens >= 1.0
        self._rate[host] = (tokens - 1.0 if ok else tokens, now)
        return ok

    def _unlimit(self, conn: Connection) -> None:
        if conn.limited:
            conn.limited = False
            self._requests -= 1
            n = self._requests_by_host.get(conn.host, 1) - 1
            if n > 0:
                self._requests_by_host[conn.host] = n
            else:
                self._requests_by_host.pop(conn.host, None)

    def _forget(self, conn: Connection) -> None:
        self._disarm(conn)
        self._unlimit(conn)
        if self._conns.get(conn.client) is not conn:
            return
        del self._conns[conn.client]
        host = self._by_host.get(conn.host)
        if host is not None:
            host.discard(conn)
            if not host:
                del self._by_host[conn.host]

    def _arm(self, conn: Connection, delay_s: float, fire: Callable[[Connection], None]) -> None:
        self._disarm(conn)
        conn._timer = asyncio.get_running_loop().call_later(delay_s, fire, conn)

    @staticmethod
    def _disarm(conn: Connection) -> None:
        if conn._timer is not None:
            conn._timer.cancel()
            conn._timer = None

    def _header_timeout(self, conn: Connection) -> None:
        conn._timer = None
        if not conn.evictable or self._conns.get(conn.client) is not conn:
            return
        self._forget(conn)
        if conn.served == 0:
            self.counters["header_timeouts"] += 1
            conn.transport.write(error_response(408, f"request headers not complete within "
                                                     f"{self.limits.header_timeout_s:g} s"))
        conn.transport.close()

    def _request_timeout(self, conn: Connection) -> None:
        conn._timer = None
        if not conn.busy or self._conns.get(conn.client) is not conn:
            return
        self.counters["request_timeouts"] += 1
        log.info("UI: request from %s:%d not done within %g s; dropping it", conn.client[0], conn.client[1],
                 self.limits.request_timeout_s)
        self._forget(conn)
        conn.transport.abort()


def _peer(transport: asyncio.BaseTransport) -> Client | None:
    peer: Any = transport.get_extra_info("peername")
    if isinstance(peer, (tuple, list)) and len(peer) >= 2:
        return (str(peer[0]), int(peer[1]))
    return None


async def _deny(scope: Scope, send: Send, status: int, message: str) -> None:
    """Answer ``scope`` with ``{"error": message}`` and close (a WebSocket is denied before its handshake)."""
    body = json.dumps({"error": message}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
               (b"connection", b"close"), (b"retry-after", b"1")]
    prefix = "websocket.http.response" if scope["type"] == "websocket" else "http.response"
    if scope["type"] == "websocket" and "websocket.http.response" not in scope.get("extensions", {}):
        close: Message = {"type": "websocket.close", "code": 1013}
        await send(close)
        return
    start: Message = {"type": f"{prefix}.start", "status": status, "headers": headers}
    await send(start)
    end: Message = {"type": f"{prefix}.body", "body": body, "more_body": False}
    await send(end)

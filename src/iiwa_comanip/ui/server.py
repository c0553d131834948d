"""The operator interface server: a FastAPI app run by uvicorn in its own process.

Endpoints (every error is JSON ``{"error": "..."}``):

======================  ======  ===================================================================
``/api/status``         GET     latest status (:class:`~iiwa_comanip.ui.bridge.UiStatus`), 503 before the first
``/api/paths``          GET     ``{"paths": [...]}`` the names a Start may use
``/api/paths/{name}``   GET     ``{"name", "poses": [[x, y, yaw], ...], "length_m"}`` the path for the map, 404 unknown
``/api/profiles``       GET     ``{"profiles": [...]}``
``/api/ui-config``      GET     projector rotation/flip, status rate, link timeout, max lane half width, and the
                                daemon's defaults (:meth:`~iiwa_comanip.ui.bridge.UiCatalog.defaults`)
``/metrics``            GET     Prometheus text: loop lateness, overruns, faults, inputs, drives (``ui.metrics``)
``/api/stream``         WS      the status as JSON text at up to ``status_rate_hz`` (default 20 Hz)
``/api/start``          POST    ``{"path", "route", "profile"?, "lane_half_width_m"?, "heading_band_deg"?}``
``/api/cancel``         POST    empty body or ``{}``
``/api/reset``          POST    empty body or ``{}``
``/api/profile``        POST    ``{"profile"}``
``/``, ``/tablet``,     GET     the pages (``static/``, also as ``/tablet.html``, ``/projector.html``): no CDN
``/projector``
======================  ======  ===================================================================

GET endpoints and the stream are open: they only read, and the tablet must show the state
before a token is typed. Commands need ``Authorization: Bearer <token>`` (``hmac.compare_digest``).
A command request goes through, in order: token (401; failed attempts beyond
``auth_failures_per_s`` get 429), rate limit (429; cancel has its own bucket so start spam never
starves it), body size (413, from ``Content-Length`` and while reading), JSON (400), schema (400
wrong types or keys, 422 unknown path/profile/route or out-of-range value), then the command is
queued for the loop and the answer is 202 with its ``id``. The controller may still refuse it: the
outcome is ``last_command_result`` in a later status. Nothing reaches the robot on any error.

Cross-site requests cannot send commands: the Bearer header needs a CORS preflight that this
server never grants. The pages get ``Content-Security-Policy: default-src 'self'``.

Numbers: a JSON number out of range (``NaN``, ``Infinity``, ``1e999``, an integer of hundreds of
digits) where a number is expected is a 422, never a 500; an unhandled exception is a JSON 500.

Cancel stays reachable whatever other clients do. :mod:`iiwa_comanip.ui.guard` limits the
connections per client address and in all (a newcomer evicts the longest-idle connection, e.g. one
sending its headers byte by byte), times out slow headers, idle keep-alive and slow requests, and
keeps a reserve of connections where only requests with the token are served. The status stream
takes at most ``max_stream_clients``; a newcomer over the limit replaces the oldest client of the
address with the most clients among those not yet *proven* (streaming ``stream_proven_s`` without a
stall), else it is refused with a JSON 503 (the tablet retries every second). Each client gets only
the newest status, and only while the server holds less than ``stream_backlog_bytes`` unsent for it:
a client that does not read is skipped, then dropped after ``stream_stall_timeout_s``; the others
are not slowed down. Every refusal, in the app or in the guard, is JSON ``{"error": ...}``.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import itertools
import json
import logging
import math
import os
import queue
import signal
import socket
import threading
import time
from collections.abc import AsyncIterator, Callable, Iterator, Sequence
from contextlib import AbstractAsyncContextManager, asynccontextmanager
from importlib import resources
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request, WebSocket
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.websockets import WebSocketDisconnect, WebSocketState

from iiwa_comanip.ui.bridge import ROUTES, StatusSlot, UiCatalog, UiConfig
from iiwa_comanip.ui.guard import ConnectionGuard, GuardLimits, JsonWebSocketProtocol

log = logging.getLogger(__name__)

STATIC_DIR = Path(str(resources.files("iiwa_comanip.ui") / "static"))

SECURITY_HEADERS = [
    (b"content-security-policy",
     b"default-src 'self'; connect-src 'self'; img-src 'self' data:; object-src 'none'; "
     b"base-uri 'none'; frame-ancestors 'none'"),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"cache-control", b"no-store"),
]


class ApiError(Exception):
    """An HTTP error answered as ``{"error": message}``."""

    def __init__(self, status: int, message: str) -> None:
        self.status = status
        self.message = message
        super().__init__(message)


class TokenBucket:
    """``rate_per_s`` tokens a second up to ``burst``; :meth:`take` is False when empty."""

    def __init__(self, rate_per_s: float, burst: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.rate_per_s = float(rate_per_s)
        self.burst = float(burst)
        self._clock = clock
        self._tokens = float(burst)
        self._t = clock()

    def take(self) -> bool:
        now = self._clock()
        self._tokens = min(self.burst, self._tokens + (now - self._t) * self.rate_per_s)
        self._t = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False


# --------------------------------------------------------------------------- validation
_START_KEYS = {"path", "route", "profile", "lane_half_width_m", "heading_band_deg"}


#: integers longer than this are out of range wherever they appear (Python's int() refuses > 4300 digits)
MAX_INT_DIGITS = 18


class OutOfRange(float):
    """A JSON number no field can hold (``NaN``, ``Infinity``, an integer of more than
    :data:`MAX_INT_DIGITS` digits): a non-finite float that remembers its text, so the 422 quotes it."""

    text: str

    def __new__(cls, text: str) -> OutOfRange:
        value = math.nan if text == "NaN" else (-math.inf if text.startswith("-") else math.inf)
        obj = super().__new__(cls, value)
        obj.text = text if len(text) <= 24 else f"{text[:12]}...({len(text.lstrip('-'))} digits)"
        return obj

    def __repr__(self) -> str:
        return self.text


def _parse_int(text: str) -> int | float:
    return int(text) if len(text.lstrip("-")) <= MAX_INT_DIGITS else OutOfRange(text)


def _parse_json_object(body: bytes, allow_empty: bool) -> dict[str, Any]:
    if allow_empty and not body.strip():
        return {}
    try:
        obj = json.loads(body.decode("utf-8"), parse_constant=OutOfRange, parse_int=_parse_int)
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise ApiError(400, f"body is not valid JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ApiError(400, f"body must be a JSON object, got {type(obj).__name__}")
    return obj


def _check_keys(obj: dict[str, Any], allowed: set[str], required: set[str]) -> None:
    unknown = sorted(set(obj) - allowed)
    if unknown:
        raise ApiError(400, f"unknown key(s) {unknown}; allowed: {sorted(allowed)}")
    missing = sorted(required - set(obj))
    if missing:
        raise ApiError(400, f"missing key(s) {missing}")


def _name(obj: dict[str, Any], key: str, known: list[str], optional: bool) -> str | None:
    v = obj.get(key)
    if v is None and optional:
        return None
    if not isinstance(v, str):
        raise ApiError(400, f"{key} must be a string, got {type(v).__name__}")
    if v not in known:
        raise ApiError(422, f"unknown {key} {v!r}; known: {known}")
    return v


def validate_start(obj: dict[str, Any], paths: list[str], profiles: list[str],
                   max_lane_half_width_m: float) -> dict[str, Any]:
    """Start body -> command args (``path``, ``route``, and ``profile`` / ``lane_half_width_m`` /
    ``heading_band_deg`` [deg, 0: off] only when given), or :class:`ApiError` 400/422."""
    _check_keys(obj, _START_KEYS, {"path", "route"})
    path = _name(obj, "path", paths, optional=False)
    route = _name(obj, "route", list(ROUTES), optional=False)
    profile = _name(obj, "profile", profiles, optional=True)
    lane = obj.get("lane_half_width_m")
    if lane is not None:
        if isinstance(lane, bool) or not isinstance(lane, (int, float)):
            raise ApiError(400, f"lane_half_width_m must be a number, got {type(lane).__name__}")
        if isinstance(lane, OutOfRange) or not math.isfinite(lane) or not 0.0 < lane <= max_lane_half_width_m:
            raise ApiError(422, f"lane_half_width_m = {lane!r}: allowed (0, {max_lane_half_width_m:g}] m")
        lane = float(lane)
    band = obj.get("heading_band_deg")
    if band is not None:
        if isinstance(band, bool) or not isinstance(band, (int, float)):
            raise ApiError(400, f"heading_band_deg must be a number, got {type(band).__name__}")
        if isinstance(band, OutOfRange) or not math.isfinite(band) or not 0.0 <= band < 180.0:
            raise ApiError(422, f"heading_band_deg = {band!r}: allowed [0, 180) deg (0: off)")
        band = float(band)
    args: dict[str, Any] = {"path": path, "route": route}
    if profile is not None:          # absent or null: the controller keeps its current profile
        args["profile"] = profile
    if lane is not None:             # absent or null: the path's configured lane half width
        args["lane_half_width_m"] = lane
    if band is not None:             # absent or null: the path file's, else [paths] heading_band_deg
        args["heading_band_deg"] = band
    return args


def validate_profile(obj: dict[str, Any], profiles: list[str]) -> dict[str, Any]:
    _check_keys(obj, {"profile"}, {"profile"})
    return {"profile": _name(obj, "profile", profiles, optional=False)}


def validate_empty(obj: dict[str, Any]) -> dict[str, Any]:
    _check_keys(obj, set(), set())
    return {}


def sanitize_status(payload: bytes) -> str:
    """Loop JSON (may hold NaN/Infinity) -> strict JSON text (non-finite numbers -> null)."""
    obj = json.loads(payload, parse_constant=lambda _c: None)
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


# --------------------------------------------------------------------------- server state
class StatusCache:
    """The latest status text, refreshed from the slot by one poller; clients wait on it."""

    def __init__(self) -> None:
        self.seq = -1
        self.text: str | None = None
        self.received_s = 0.0
        self._changed: asyncio.Event | None = None

    def _event(self) -> asyncio.Event:
        if self._changed is None:
            self._changed = asyncio.Event()
        return self._changed

    def update(self, seq: int, payload: bytes) -> None:
        try:
            text = sanitize_status(payload)
        except (ValueError, RecursionError):
            return
        self.seq, self.text, self.received_s = seq, text, time.monotonic()
        ev, self._changed = self._event(), asyncio.Event()
        ev.set()

    async def wait_newer(self, seq: int, timeout_s: float) -> bool:
        if self.seq != seq:
            return True
        try:
            await asyncio.wait_for(self._event().wait(), timeout_s)
        except TimeoutError:
            return False
        return True


class ServerCore:
    """Everything the app needs, injectable for tests.

    ``read_status(last_seq) -> (seq, payload | None)`` (a :meth:`StatusSlot.read`);
    ``submit(item)`` puts ``(id, kind, args)`` towards the loop, raising ``queue.Full`` when full;
    ``catalog``: the path geometry and defaults the pages show (:class:`~iiwa_comanip.ui.bridge.UiCatalog`).
    """

    def __init__(self, cfg: UiConfig, paths: list[str], profiles: list[str],
                 read_status: Callable[[int], tuple[int, bytes | None]],
                 submit: Callable[[tuple[int, str, dict[str, Any]]], None],
                 clock: Callable[[], float] = time.monotonic, catalog: UiCatalog | None = None) -> None:
        self.cfg = cfg
        self.paths = list(paths)
        self.profiles = list(profiles)
        self.catalog = catalog or UiCatalog()
        self.read_status = read_status
        self.submit = submit
        self.cache = StatusCache()
        self._token = cfg.token.encode("utf-8")
        self._ids = itertools.count(1)
        self.command_bucket = TokenBucket(cfg.command_rate_per_s, cfg.command_burst, clock)
        self.cancel_bucket = TokenBucket(cfg.cancel_rate_per_s, max(2.0, cfg.cancel_rate_per_s), clock)
        self.auth_bucket = TokenBucket(cfg.auth_failures_per_s, max(3.0, cfg.auth_failures_per_s), clock)
        self.streams = StreamTable(cfg.max_stream_clients, cfg.stream_proven_s, clock)
        #: the connection guard when served by :func:`child_main` (None under a test client)
        self.guard: ConnectionGuard | None = None

    @property
    def stream_clients(self) -> int:
        return len(self.streams.clients)

    def refresh(self) -> None:
        seq, payload = self.read_status(self.cache.seq)
        if payload is not None:
            self.cache.update(seq, payload)

    def check_token(self, header: str | None) -> bool:
        scheme, _, given = (header or "").partition(" ")
        ok = hmac.compare_digest(given.strip().encode("utf-8", "replace"), self._token)
        return ok and scheme.lower() == "bearer"

    def scope_authorized(self, scope: Any) -> bool:
        """Whether an ASGI request scope carries the token (the guard's reserve admits only these)."""
        for name, value in scope.get("headers", ()):
            if name == b"authorization":
                return self.check_token(value.decode("latin-1"))
        return False


class StreamClient:
    """One status stream client: its address, since when [s], whether it was replaced (evicted)."""

    __slots__ = ("scope", "host", "opened_s", "stalled_since_s", "evicted", "gone")

    def __init__(self, scope: Any, now_s: float) -> None:
        self.scope = scope
        client = scope.get("client") or ("?", 0)
        self.host = str(client[0])
        self.opened_s = now_s
        self.stalled_since_s: float | None = None
        self.evicted = False             #: replaced by a newer client, or dropped for not reading
        self.gone = False                #: disconnected (by itself or the server's shutdown)


class StreamTable:
    """At most ``max_clients`` stream clients; see the module docstring for who gives way to a newcomer."""

    def __init__(self, max_clients: int, proven_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.max_clients = max_clients
        self.proven_s = proven_s
        self._clock = clock
        self.clients: list[StreamClient] = []
        self.evicted = 0
        self.refused = 0
        self.dropped = 0

    def admit(self, scope: Any) -> tuple[StreamClient | None, StreamClient | None]:
        """``(client, evicted)``: the newcomer (None: refused) and the client it replaced, if any."""
        now = self._clock()
        victim = None
        if len(self.clients) >= self.max_clients:
            candidates = [c for c in self.clients
                          if c.stalled_since_s is not None or now - c.opened_s < self.proven_s]
            if not candidates:
                self.refused += 1
                return None, None
            per_host: dict[str, int] = {}
            for c in self.clients:
                per_host[c.host] = per_host.get(c.host, 0) + 1
            victim = min(candidates, key=lambda c: (-per_host[c.host], c.opened_s))
            self.remove(victim)
            victim.evicted = True
            self.evicted += 1
        client = StreamClient(scope, now)
        self.clients.append(client)
        return client, victim

    def remove(self, client: StreamClient) -> None:
        if client in self.clients:
            self.clients.remove(client)


# --------------------------------------------------------------------------- the app
class _SecurityHeaders:
    """Plain ASGI middleware adding :data:`SECURITY_HEADERS` to every HTTP response."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: dict) -> None:
            if message["type"] == "http.response.start":
                message.setdefault("headers", [])
                message["headers"] = list(message["headers"]) + SECURITY_HEADERS
            await send(message)

        await self.app(scope, receive, send_with_headers)


async def _read_body(request: Request, limit: int) -> bytes:
    length = request.headers.get("content-length")
    if length is not None:
        if not (length.isascii() and length.isdigit()):
            raise ApiError(400, "bad Content-Length")
        if len(length) > MAX_INT_DIGITS or int(length) > limit:
            raise ApiError(413, f"body of {length[:24]} bytes exceeds the limit of {limit} bytes")
    chunks: list[bytes] = []
    n = 0
    async for chunk in request.stream():
        n += len(chunk)
        if n > limit:
            raise ApiError(413, f"body exceeds the limit of {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


def create_app(core: ServerCore, poll_period_s: float | None = None) -> Any:
    """The ASGI app (FastAPI wrapped in the security-header middleware) over ``core``.

    A background task refreshes the status cache every ``poll_period_s`` (default: a third of
    the status period); ``GET /api/status`` also refreshes it. The routes are added by phase:
    error handlers, read-only API, status stream, commands, pages."""
    cfg = core.cfg
    period_s = poll_period_s if poll_period_s is not None else 1.0 / (3.0 * cfg.status_rate_hz)
    app = FastAPI(title="iiwa-comanip operator interface", docs_url=None, redoc_url=None,
                  openapi_url=None, lifespan=_status_poller(core, period_s))
    app.state.core = core
    _add_error_handlers(app)
    _add_read_routes(app, core)
    _add_metrics_route(app, core)
    _add_stream_route(app, core)
    _add_command_routes(app, core)
    _add_pages(app)
    return _SecurityHeaders(app)


def _status_poller(core: ServerCore, period_s: float) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    """The app's lifespan: a task refreshing ``core``'s status cache every ``period_s`` while it serves."""
    async def poller() -> None:
        while True:
            core.refresh()
            await asyncio.sleep(period_s)

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        task = asyncio.create_task(poller())
        try:
            yield
        finally:
            task.cancel()

    return lifespan


def _add_error_handlers(app: FastAPI) -> None:
    """Every error is ``{"error": "..."}`` with its status code."""
    @app.exception_handler(ApiError)
    async def _api_error(_req: Request, exc: ApiError) -> JSONResponse:
        # 413: the rest of the body is not read; the connection cannot serve another request
        headers = {"connection": "close"} if exc.status == 413 else None
        return JSONResponse({"error": exc.message}, status_code=exc.status, headers=headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_req: Request, exc: StarletteHTTPException) -> JSONResponse:
        return JSONResponse({"error": str(exc.detail)}, status_code=exc.status_code)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_req: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse({"error": "malformed request"}, status_code=400)

    @app.exception_handler(Exception)
    async def _internal_error(req: Request, exc: Exception) -> JSONResponse:
        log.error("UI: %s %s: %s: %s", req.method, req.url.path, type(exc).__name__, exc)
        return JSONResponse({"error": "internal error (logged)"}, status_code=500)


def _add_read_routes(app: FastAPI, core: ServerCore) -> None:
    """The open, read-only GET endpoints: status, paths (names and geometry), profiles, ui-config."""
    cfg = core.cfg
    geometry = {name: json.dumps({"name": name, "poses": [list(p) for p in poses],
                                  "length_m": _polyline_length_m(poses)}, separators=(",", ":"))
                for name, poses in core.catalog.paths.items() if name in core.paths}

    @app.get("/api/status")
    async def status() -> Response:
        core.refresh()
        if core.cache.text is None:
            raise ApiError(503, "no status from the control loop yet")
        return Response(core.cache.text, media_type="application/json")

    @app.get("/api/paths")
    async def paths() -> dict[str, Any]:
        return {"paths": core.paths}

    @app.get("/api/paths/{name}")
    async def path_geometry(name: str) -> Response:
        text = geometry.get(name)
        if text is None:
            raise ApiError(404, f"no path {name!r}; known: {sorted(geometry)}")
        return Response(text, media_type="application/json")

    @app.get("/api/profiles")
    async def profiles() -> dict[str, Any]:
        return {"profiles": core.profiles}

    @app.get("/api/ui-config")
    async def ui_config() -> dict[str, Any]:
        return {"projector_rotation_deg": cfg.projector_rotation_deg,
                "projector_flip": cfg.projector_flip,
                "status_rate_hz": cfg.status_rate_hz,
                "link_timeout_s": cfg.link_timeout_s,
                "max_lane_half_width_m": cfg.max_lane_half_width_m,
                "routes": list(ROUTES),
                **core.catalog.defaults()}


def _polyline_length_m(poses: Sequence[Sequence[float]]) -> float:
    """Arc length of the poses' positions [m]."""
    return float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(poses)))


def _add_metrics_route(app: FastAPI, core: ServerCore) -> None:
    """``GET /metrics``: the latest status as Prometheus text (:mod:`iiwa_comanip.ui.metrics`); open, read-only."""
    from iiwa_comanip.ui.metrics import CONTENT_TYPE_LATEST, render_metrics

    @app.get("/metrics")
    async def metrics() -> Response:
        core.refresh()
        return Response(render_metrics(core.cache.text, core.cache.received_s), media_type=CONTENT_TYPE_LATEST)


def _add_stream_route(app: FastAPI, core: ServerCore) -> None:
    """``/api/stream``: the newest status at most ``status_rate_hz``, to at most ``max_stream_clients``
    clients; a client that does not read is dropped without slowing the others (module docstring)."""
    cfg = core.cfg

    @app.websocket("/api/stream")
    async def stream(ws: WebSocket) -> None:
        client, evicted = core.streams.admit(ws.scope)
        if evicted is not None and core.guard is not None:
            core.guard.abort(evicted.scope, "status stream full: replaced by a newer client")
        if client is None:
            await _deny_stream(ws, f"the status stream has its {cfg.max_stream_clients} clients; try again")
            return
        watcher: asyncio.Task[None] | None = None
        try:
            await ws.accept()
            watcher = asyncio.create_task(_watch_client(ws, client, asyncio.current_task()))
            await _stream_statuses(ws, core, client)
        except (WebSocketDisconnect, RuntimeError, OSError):
            pass
        except asyncio.CancelledError:
            if not client.gone:              # the server's cancel, not the watcher's
                raise
            task = asyncio.current_task()
            if task is not None:
                task.uncancel()
        finally:
            if watcher is not None:
                watcher.cancel()
            core.streams.remove(client)
            # an evicted or stalled client's connection was aborted by the guard: no close handshake
            if (ws.application_state == WebSocketState.CONNECTED and not client.gone
                    and (core.guard is None or not client.evicted)):
                try:
                    await asyncio.wait_for(ws.close(code=1013 if client.evicted else 1000), 1.0)
                except (TimeoutError, RuntimeError, OSError, WebSocketDisconnect):
                    pass


async def _watch_client(ws: WebSocket, client: StreamClient, sender: asyncio.Task[Any] | None) -> None:
    """Read what the client sends (nothing but its close) and stop the sender when it leaves or the
    server shuts down (uvicorn then queues a disconnect), instead of noticing at the next send."""
    try:
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                break
    except (WebSocketDisconnect, RuntimeError, OSError):
        pass
    client.gone = True
    if sender is not None and not sender.done():
        sender.cancel()


async def _stream_statuses(ws: WebSocket, core: ServerCore, client: StreamClient) -> None:
    """Send each new status (at most ``status_rate_hz``) until the client leaves, is replaced, or stalls."""
    cfg = core.cfg
    guard = core.guard
    min_period_s = 1.0 / cfg.status_rate_hz
    seq = -1  # the cache's seq while it is empty: wait_newer returns once there is a status
    next_s = 0.0
    while not client.evicted:
        if not await core.cache.wait_newer(seq, 1.0):
            continue
        now = time.monotonic()
        if now < next_s:
            await asyncio.sleep(next_s - now)
        if core.cache.text is None or core.cache.seq == seq:
            await asyncio.sleep(min_period_s)  # never spin
            continue
        seq = core.cache.seq
        next_s = time.monotonic() + 0.8 * min_period_s  # tolerate publish jitter
        backlog = guard.write_backlog(ws.scope) if guard is not None else None
        if backlog is not None and backlog > cfg.stream_backlog_bytes:
            # not reading (or far behind): skip this status; drop the client if it lasts
            now = time.monotonic()
            if client.stalled_since_s is None:
                client.stalled_since_s = now
            elif now - client.stalled_since_s > cfg.stream_stall_timeout_s:
                _drop_stalled(ws, core, client, f"{backlog} bytes unread for {cfg.stream_stall_timeout_s:g} s")
                return
            continue
        client.stalled_since_s = None
        try:
            await asyncio.wait_for(ws.send_text(core.cache.text), cfg.stream_stall_timeout_s)
        except TimeoutError:
            _drop_stalled(ws, core, client, f"a status not taken within {cfg.stream_stall_timeout_s:g} s")
            return


def _drop_stalled(ws: WebSocket, core: ServerCore, client: StreamClient, why: str) -> None:
    core.streams.dropped += 1
    client.evicted = True                      # no close handshake: the client does not read
    if core.guard is not None:
        core.guard.abort(ws.scope, f"status stream client not reading: {why}")


async def _deny_stream(ws: WebSocket, message: str) -> None:
    """Refuse a WebSocket before its handshake with a JSON 503 (close 1013 where the server cannot)."""
    if "websocket.http.response" in ws.scope.get("extensions", {}):
        await ws.send_denial_response(JSONResponse({"error": message}, status_code=503,
                                                   headers={"retry-after": "1"}))
    else:
        await ws.close(code=1013, reason=message[:120])


def _add_command_routes(app: FastAPI, core: ServerCore) -> None:
    """``POST /api/start|cancel|reset|profile``: token, rate limit, body size, JSON, schema, then queued
    (the module docstring has the order and the status codes)."""
    cfg = core.cfg

    async def command(request: Request, kind: str) -> JSONResponse:
        if not core.check_token(request.headers.get("authorization")):
            if not core.auth_bucket.take():
                raise ApiError(429, "too many failed authorization attempts")
            raise ApiError(401, "missing or wrong token (Authorization: Bearer <token>)")
        bucket = core.cancel_bucket if kind == "cancel" else core.command_bucket
        if not bucket.take():
            raise ApiError(429, f"too many {kind} commands; slow down")
        body = await _read_body(request, cfg.max_body_bytes)
        if kind == "start":
            args = validate_start(_parse_json_object(body, False), core.paths, core.profiles,
                                  cfg.max_lane_half_width_m)
        elif kind == "profile":
            args = validate_profile(_parse_json_object(body, False), core.profiles)
        else:
            args = validate_empty(_parse_json_object(body, True))
        cid = next(core._ids)
        try:
            core.submit((cid, kind, args))
        except queue.Full:
            raise ApiError(503, "the control loop is not taking commands") from None
        return JSONResponse({"accepted": True, "id": cid, "kind": kind, "args": args}, status_code=202)

    @app.post("/api/start")
    async def start(request: Request) -> JSONResponse:
        return await command(request, "start")

    @app.post("/api/cancel")
    async def cancel(request: Request) -> JSONResponse:
        return await command(request, "cancel")

    @app.post("/api/reset")
    async def reset(request: Request) -> JSONResponse:
        return await command(request, "reset")

    @app.post("/api/profile")
    async def profile(request: Request) -> JSONResponse:
        return await command(request, "profile")


def _add_pages(app: FastAPI) -> None:
    """The tablet and projector pages and their assets (no CDN, no build step)."""
    @app.get("/")
    async def root() -> RedirectResponse:
        return RedirectResponse("/tablet")

    @app.get("/tablet")
    @app.get("/tablet.html")
    async def tablet() -> FileResponse:
        return FileResponse(STATIC_DIR / "tablet.html", media_type="text/html")

    @app.get("/projector")
    @app.get("/projector.html")
    async def projector() -> FileResponse:
        return FileResponse(STATIC_DIR / "projector.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")


# --------------------------------------------------------------------------- the child process
def _drop_realtime() -> None:
    """The server must never compete with the loop: normal scheduling, lower priority, any CPU
    (a child inherits SCHED_FIFO and the affinity of a parent that set them before spawning)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    try:
        os.nice(10)
    except OSError:
        pass
    try:
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    except (OSError, AttributeError, ValueError):
        pass


def _bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
        sock.listen(128)
    except OSError:
        sock.close()
        raise
    sock.set_inheritable(True)
    return sock


def _raise_fd_limit(connections: int) -> None:
    """Room for ``connections`` sockets and the process's own files (the soft RLIMIT_NOFILE, up to the hard)."""
    import resource

    need = connections + 64
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or soft >= need:
        return
    target = need if hard == resource.RLIM_INFINITY else min(need, hard)
    try:
        resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
    except (OSError, ValueError):
        target = soft
    if target < need:
        log.warning("UI: only %d file descriptors for %d connections (raise LimitNOFILE)", target, connections)


def guard_limits(cfg: UiConfig) -> GuardLimits:
    """The connection guard's numbers from the UI config."""
    return GuardLimits(max_connections=cfg.max_connections, max_per_client=cfg.max_connections_per_client,
                       max_requests=cfg.max_requests, max_requests_per_client=cfg.max_requests_per_client,
                       request_rate_per_client=cfg.request_rate_per_client,
                       header_timeout_s=cfg.header_timeout_s, request_timeout_s=cfg.request_timeout_s)


def serve_config(core: ServerCore, app: Any) -> Any:
    """The ``uvicorn.Config`` of the server: h11 behind the connection guard (``core.guard`` is set),
    websockets-sansio with JSON handshake refusals and pings (no per-message deflate: a status is a
    few kilobytes on a LAN, compressing it for every client costs the server more), no proxy headers
    (the guard knows clients by their socket address), no ``limit_concurrency`` (the guard's limits
    replace its plain-text 503)."""
    import uvicorn

    guard = core.guard = ConnectionGuard(guard_limits(core.cfg), core.scope_authorized)
    return uvicorn.Config(guard.middleware(app), log_level="warning", access_log=False, lifespan="on",
                          http=guard.protocol_class(), ws=JsonWebSocketProtocol, ws_max_size=4096,
                          ws_ping_interval=5.0, ws_ping_timeout=10.0, ws_per_message_deflate=False,
                          proxy_headers=False,
                          server_header=False, h11_max_incomplete_event_size=8192,
                          timeout_keep_alive=max(1, int(core.cfg.header_timeout_s)), timeout_graceful_shutdown=1)


def _server_class() -> type:
    import uvicorn

    class UiServer(uvicorn.Server):
        """uvicorn's server without its signal handlers: the daemon stops this process (SIGTERM from
        ``UiBridge.stop``, or its death); a terminal's SIGINT or SIGHUP is the daemon's to handle."""

        @contextlib.contextmanager
        def capture_signals(self) -> Iterator[None]:
            yield

    return UiServer


def child_main(cfg: UiConfig, paths: list[str], profiles: list[str], buf: Any, lock: Any,
               commands: Any, ready_tx: Any, catalog: UiCatalog | None = None) -> None:
    """Entry point of the server process (spawned by :class:`~iiwa_comanip.ui.bridge.UiBridge`)."""
    import multiprocessing as mp

    _drop_realtime()
    _raise_fd_limit(cfg.max_connections)
    for sig in (signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    try:
        sock = _bind(cfg.bind_host, cfg.port)
    except OSError as exc:
        ready_tx.send({"error": f"cannot listen: {exc}"})
        ready_tx.close()
        return
    slot = StatusSlot(buf, lock)
    core = ServerCore(cfg, paths, profiles, slot.read, commands.put_nowait, catalog=catalog)
    server = _server_class()(serve_config(core, create_app(core)))
    signal.signal(signal.SIGTERM, lambda _sig, _frame: setattr(server, "should_exit", True))

    parent = mp.parent_process()

    def watch_parent() -> None:
        if parent is None:
            return
        parent.join()  # returns when the parent's sentinel closes: the daemon is gone
        server.should_exit = True
        time.sleep(2.0)
        os._exit(0)

    threading.Thread(target=watch_parent, name="ui-parent-watch", daemon=True).start()
    host, port = sock.getsockname()[:2]
    ready_tx.send({"host": host, "port": port})
    ready_tx.close()
    server.run(sockets=[sock])

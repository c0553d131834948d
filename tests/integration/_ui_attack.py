#!/usr/bin/env python3
"""The attacks of issue #14 problem 4 on the UI server, and the operator's Cancels while they run.

Used by ``test_ui_attacks.py``; also a script that prints the numbers (the Cancel latencies under
each attack), against any server or, without ``--url``, against the UI over the fake controller
(``python -m iiwa_comanip.ui.fake`` on a free port)::

    .venv/bin/python tests/integration/_ui_attack.py --seconds 10            # all three attacks
    .venv/bin/python tests/integration/_ui_attack.py --url http://127.0.0.1:8080 --token T --attack churn

Each attacker is a process of its own (``--role``; it prints one JSON line of counters when its time is
up), from 127.0.0.1, run at the niceness of the UI server (+10) so that on a shared machine it competes
with the server as a remote attacker's traffic would, not by taking the server's CPU:

* ``slow-headers``: ``--n`` (130) sockets each sending one byte of a request header a second,
  reconnecting when the server closes them;
* ``conn-flood``: ``--n`` (1100) connections that never send a byte (over the server's 1024 in all and
  256 per address), reopened as soon as the server closes one;
* ``non-readers``: ``--n`` (32) WebSocket clients of ``/api/stream`` that never read after the
  handshake, reconnecting when dropped;
* ``churn``: ``--n`` (200) WebSocket clients connecting, reading one status and leaving, in a loop;
* ``bad-numbers``: ``--n`` (16) keep-alive clients posting Starts with out-of-range numbers (NaN,
  1e999, 400 digits, ...) as fast as they are answered, every other one with the token.

The operator (this process, :func:`operate`) meanwhile: a tablet-like stream reader from another address
(127.0.0.2), and a Cancel every ``--interval`` s from 127.0.0.1 (the attackers' address: the worst case),
each on a new connection, with the token; each Cancel's wall-clock latency and the CPU time the server
spent meanwhile (:class:`OperatorResult`). The attacker is stopped (SIGTERM) when the Cancels are done.
Traffic stays on the loopback interface; every run is bounded.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import json
import math
import os
import signal
import socket
import statistics
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from collections.abc import Callable
from typing import Any
from urllib.parse import urlsplit

ATTACKS = {"slow-headers": 130, "conn-flood": 1100, "non-readers": 32, "churn": 200, "bad-numbers": 16}
TCP_ESTABLISHED = 1
SERVER_NICE = 10           # ui.server._drop_realtime
#: set by SIGTERM in an attacker process: the operator is done, stop and report
_STOPPED: list[bool] = [False]


def _running(end: float) -> bool:
    """The attack goes on: its time is not up and the operator has not stopped it."""
    return not _STOPPED[0] and time.monotonic() < end


# ------------------------------------------------------------------ helpers
def _addr(url: str) -> tuple[str, int]:
    u = urlsplit(url)
    return u.hostname or "127.0.0.1", int(u.port or 80)


def _tcp_state(sock: socket.socket) -> int:
    """The kernel's TCP state of ``sock`` (1 = ESTABLISHED); reading it does not read the socket."""
    return sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_INFO, 8)[0]


def _ws_request(host: str, port: int) -> bytes:
    key = base64.b64encode(os.urandom(16)).decode()
    return (f"GET /api/stream HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode()


def _split_response(data: bytes) -> tuple[int, dict[str, str], bytes]:
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1]) if lines and len(lines[0].split()) > 1 else 0
    headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:])}
    return status, headers, body


def _is_json_error(body: bytes) -> bool:
    try:
        obj = json.loads(body.decode())
    except (UnicodeDecodeError, ValueError):
        return False
    return isinstance(obj, dict) and isinstance(obj.get("error"), str) and bool(obj["error"])


# ------------------------------------------------------------------ attackers (each in its own process)
def slow_headers(host: str, port: int, n: int, seconds: float, ready: Any) -> dict[str, Any]:
    """``n`` sockets sending a request header one byte a second; reconnect when closed."""
    header = f"GET /api/status HTTP/1.1\r\nHost: {host}\r\nUser-Agent: slow\r\nX-Padding: ".encode() + b"a" * 10000
    socks: dict[socket.socket, tuple[float, int]] = {}
    stats: dict[str, Any] = {"opened": 0, "closed_by_server": 0, "json_408": 0, "json_other": 0,
                             "connect_errors": 0, "lifetimes_s": []}

    def open_one() -> None:
        try:
            s = socket.create_connection((host, port), timeout=5.0)
        except OSError:
            stats["connect_errors"] += 1
            return
        s.setblocking(False)
        socks[s] = (time.monotonic(), 0)
        stats["opened"] += 1

    for _ in range(n):
        open_one()
    ready()
    end = time.monotonic() + seconds
    while _running(end):
        t_round = time.monotonic()
        for s, (t0, sent) in list(socks.items()):
            closed = _tcp_state(s) != TCP_ESTABLISHED
            if not closed:
                try:
                    s.send(header[sent:sent + 1])
                    socks[s] = (t0, sent + 1)
                except (BlockingIOError, InterruptedError):
                    pass
                except OSError:
                    closed = True
            if closed:
                data = b""
                with contextlib.suppress(OSError):
                    data = s.recv(65536)
                status, _, body = _split_response(data) if data else (0, {}, b"")
                if status == 408 and _is_json_error(body):
                    stats["json_408"] += 1
                elif status and _is_json_error(body):
                    stats["json_other"] += 1
                stats["closed_by_server"] += 1
                stats["lifetimes_s"].append(round(time.monotonic() - t0, 2))
                s.close()
                del socks[s]
                open_one()
        time.sleep(max(0.0, 1.0 - (time.monotonic() - t_round)))
    for s in socks:
        s.close()
    return stats


def non_readers(host: str, port: int, n: int, seconds: float, ready: Any) -> dict[str, Any]:
    """``n`` WebSocket stream clients that never read after the handshake; reconnect when dropped."""
    socks: dict[socket.socket, float] = {}
    stats: dict[str, Any] = {"opened": 0, "accepted": 0, "denied_json": 0, "denied_other": 0, "dropped": 0,
                             "connect_errors": 0, "drop_after_s": []}

    def open_one() -> None:
        try:
            s = socket.create_connection((host, port), timeout=5.0)
            s.sendall(_ws_request(host, port))
            data = b""
            while b"\r\n\r\n" not in data:
                chunk = s.recv(4096)
                if not chunk:
                    break
                data += chunk
        except OSError:
            stats["connect_errors"] += 1
            return
        stats["opened"] += 1
        status, headers, body = _split_response(data)
        if status == 101:
            stats["accepted"] += 1
            socks[s] = time.monotonic()
            return
        want = int(headers.get("content-length", "0") or 0)
        with contextlib.suppress(OSError):
            while len(body) < want:
                chunk = s.recv(4096)
                if not chunk:
                    break
                body += chunk
        stats["denied_json" if _is_json_error(body) else "denied_other"] += 1
        s.close()

    for _ in range(n):
        open_one()
    ready()
    end = time.monotonic() + seconds
    while _running(end):
        for s, t0 in list(socks.items()):
            if _tcp_state(s) != TCP_ESTABLISHED:
                stats["dropped"] += 1
                stats["drop_after_s"].append(round(time.monotonic() - t0, 2))
                s.close()
                del socks[s]
        while len(socks) < n and _running(end):
            before = len(socks)
            open_one()
            if len(socks) == before:
                time.sleep(0.2)            # denied: the stream is full; try again shortly
                break
        time.sleep(0.2)
    for s in socks:
        s.close()
    return stats


def churn(host: str, port: int, n: int, seconds: float, ready: Any) -> dict[str, Any]:
    """``n`` concurrent WebSocket clients: connect, read the handshake answer (and one frame), leave."""
    stats: dict[str, Any] = {"handshakes": 0, "accepted": 0, "denied_json": 0, "denied_other": 0, "errors": 0}

    async def client(end: float) -> None:
        while _running(end):
            writer = None
            try:
                reader, writer = await asyncio.wait_for(asyncio.open_connection(host, port), 5.0)
                writer.write(_ws_request(host, port))
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 5.0)
                status, headers, _ = _split_response(head)
                stats["handshakes"] += 1
                if status == 101:
                    stats["accepted"] += 1
                    with contextlib.suppress(TimeoutError, asyncio.IncompleteReadError):
                        await asyncio.wait_for(reader.readexactly(2), 1.0)   # a status frame begins
                else:
                    body = await asyncio.wait_for(reader.readexactly(int(headers.get("content-length", "0"))), 5.0)
                    stats["denied_json" if _is_json_error(body) else "denied_other"] += 1
            except (OSError, TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, ValueError):
                stats["errors"] += 1
                await asyncio.sleep(0.05)
            finally:
                if writer is not None:
                    writer.transport.abort()

    async def main() -> None:
        end = time.monotonic() + seconds
        ready()
        await asyncio.gather(*(client(end) for _ in range(n)))

    t0 = time.monotonic()
    asyncio.run(main())
    stats["handshakes_per_s"] = round(stats["handshakes"] / max(1e-9, time.monotonic() - t0), 1)
    return stats


def conn_flood(host: str, port: int, n: int, seconds: float, ready: Any) -> dict[str, Any]:
    """``n`` TCP connections that never send a byte (more than the server's ``max_connections`` in all),
    reopened as soon as the server closes one: a connect storm against the connection limits."""
    socks: list[socket.socket] = []
    stats: dict[str, Any] = {"opened": 0, "closed_by_server": 0, "json_408": 0, "json_other": 0,
                             "connect_errors": 0}

    def open_one() -> None:
        try:
            s = socket.create_connection((host, port), timeout=5.0)
        except OSError:
            stats["connect_errors"] += 1
            return
        s.setblocking(False)
        socks.append(s)
        stats["opened"] += 1

    for _ in range(n):
        open_one()
    ready()
    end = time.monotonic() + seconds
    while _running(end):
        for s in list(socks):
            if _tcp_state(s) == TCP_ESTABLISHED:
                continue
            data = b""
            with contextlib.suppress(OSError):
                data = s.recv(65536)
            status, _, body = _split_response(data) if data else (0, {}, b"")
            if status == 408 and _is_json_error(body):
                stats["json_408"] += 1
            elif status and _is_json_error(body):
                stats["json_other"] += 1
            stats["closed_by_server"] += 1
            s.close()
            socks.remove(s)
        while len(socks) < n and _running(end):
            open_one()
        time.sleep(0.2)
    for s in socks:
        s.close()
    return stats


#: request bodies of the bad-numbers attack: numbers no JSON parser should turn into a lane width
BAD_BODIES = [b'{"path": "hall-a", "route": "forward", "lane_half_width_m": ' + text + b"}"
              for text in (b"NaN", b"Infinity", b"-Infinity", b"1e999", b"1" + b"0" * 399, b"1e-400",
                           b"9223372036854775808", b"0." + b"0" * 500 + b"1")]


def bad_numbers(host: str, port: int, n: int, seconds: float, ready: Any, token: str = "") -> dict[str, Any]:
    """``n`` keep-alive clients posting Starts with out-of-range numbers as fast as they are answered; every
    other client holds the operator's token (a broken tablet: its requests are never rate-limited, and
    reach the number check), the others do not. Every answer must be JSON (422 with the token)."""
    stats: dict[str, Any] = {"requests": 0, "json_422": 0, "json_other": 0, "non_json": 0, "accepted": 0,
                             "errors": 0, "by_status": {}}

    async def client(i: int, end: float) -> None:
        auth = f"Authorization: Bearer {token}\r\n" if token and i % 2 == 0 else ""
        k = i
        while _running(end):
            writer = None
            try:
                reader, writer = await asyncio.wait_for(asyncio.open_connection(host, port), 5.0)
                while _running(end):
                    body = BAD_BODIES[k % len(BAD_BODIES)]
                    k += 1
                    writer.write((f"POST /api/start HTTP/1.1\r\nHost: {host}:{port}\r\n{auth}"
                                  f"Content-Type: application/json\r\nContent-Length: {len(body)}\r\n\r\n"
                                  ).encode() + body)
                    head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 10.0)
                    status, headers, _ = _split_response(head)
                    data = await asyncio.wait_for(reader.readexactly(int(headers.get("content-length", "0"))), 10.0)
                    stats["requests"] += 1
                    stats["by_status"][str(status)] = stats["by_status"].get(str(status), 0) + 1
                    if 200 <= status < 300:
                        stats["accepted"] += 1
                    elif not _is_json_error(data):
                        stats["non_json"] += 1
                    elif status == 422:
                        stats["json_422"] += 1
                    else:
                        stats["json_other"] += 1
                    if headers.get("connection", "").lower() == "close":
                        break
            except (OSError, TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, ValueError):
                stats["errors"] += 1
                await asyncio.sleep(0.05)
            finally:
                if writer is not None:
                    writer.transport.abort()

    async def main() -> None:
        end = time.monotonic() + seconds
        ready()
        await asyncio.gather(*(client(i, end) for i in range(n)))

    asyncio.run(main())
    return stats


ROLES = {"slow-headers": slow_headers, "conn-flood": conn_flood, "non-readers": non_readers, "churn": churn,
         "bad-numbers": bad_numbers}


def attacker_main(role: str, url: str, n: int, seconds: float, token: str = "") -> int:
    with contextlib.suppress(OSError):
        os.nice(SERVER_NICE)
    host, port = _addr(url)
    signal.signal(signal.SIGTERM, lambda *_: _STOPPED.__setitem__(0, True))

    def ready() -> None:
        print("ready", flush=True)

    kw = {"token": token} if role == "bad-numbers" else {}
    stats = ROLES[role](host, port, n, seconds, ready, **kw)
    print(json.dumps(stats), flush=True)
    return 0


class Attacker:
    """One attack in a child process (this script with ``--role``)."""

    def __init__(self, role: str, url: str, n: int, seconds: float, token: str = "") -> None:
        self.role = role
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--role", role, "--url", url,
                                      "--n", str(n), "--seconds", f"{seconds:g}", "--token", token],
                                     stdout=subprocess.PIPE, text=True)

    def wait_ready(self, timeout_s: float) -> None:
        assert self.proc.stdout is not None
        line = _readline(self.proc, timeout_s)
        if line.strip() != "ready":
            raise RuntimeError(f"attacker {self.role} did not start: {line!r}")

    def result(self, timeout_s: float, stop: bool = True) -> dict[str, Any]:
        """The attacker's counters; ``stop``: end the attack now (SIGTERM) instead of at its time limit."""
        if stop and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        line = _readline(self.proc, timeout_s)
        self.proc.wait(timeout_s)
        return json.loads(line)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def _readline(proc: subprocess.Popen[str], timeout_s: float) -> str:
    import selectors

    assert proc.stdout is not None
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        if not sel.select(timeout_s):
            raise TimeoutError(f"no line from {proc.args} within {timeout_s:g} s")
    return proc.stdout.readline()


# ------------------------------------------------------------------ the operator (this process)
@dataclass
class OperatorResult:
    """What the operator saw during one attack.

    Each Cancel has two latencies: the wall-clock time from sending it to its answer, and the CPU time
    the server's process spent meanwhile (``server_cpu_s``, from ``/proc``, 10 ms ticks). The first is what
    the operator waits on this machine, whatever else runs on it; the second is the work the attack put
    before the Cancel, which is what the operator waits on a robot PC where the UI server has its CPU
    (on a shared, loaded test machine the server at nice +10 waits for the CPU far longer than it works)."""

    attack: str
    #: (HTTP status or 0 = no answer, wall-clock latency [s], server CPU time meanwhile [s] or NaN)
    cancels: list[tuple[int, float, float]] = field(default_factory=list)
    cancel_errors: list[str] = field(default_factory=list)
    non_json_errors: int = 0
    stream_statuses: int = 0
    stream_max_gap_s: float = 0.0
    stream_reconnects: int = 0
    attacker: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> int:
        return sum(1 for c in self.cancels if c[0] == 202)

    @staticmethod
    def _summary(values: list[float]) -> dict[str, float]:
        lat = sorted(values) or [float("nan")]
        return {"p50_s": round(statistics.median(lat), 4), "p90_s": round(lat[int(0.9 * (len(lat) - 1))], 4),
                "max_s": round(lat[-1], 4)}

    def latency_summary(self) -> dict[str, Any]:
        """Wall-clock latencies of the answered Cancels, and (``cpu``) the server's CPU time during each."""
        ok = [c for c in self.cancels if c[0] == 202]
        return {"n": len(self.cancels), "ok": self.ok, **self._summary([c[1] for c in ok]),
                "cpu": self._summary([c[2] for c in ok])}

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["latency"] = self.latency_summary()
        return d


async def _stream_reader(url: str, result: OperatorResult, stop: asyncio.Event) -> None:
    """A tablet's status stream from 127.0.0.2: count statuses, the longest gap, reconnect every second."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import WebSocketException

    host, port = _addr(url)
    last = None
    while not stop.is_set():
        try:
            async with connect(f"ws://{host}:{port}/api/stream", local_addr=("127.0.0.2", 0), open_timeout=5,
                               max_size=2**20) as ws:
                while not stop.is_set():
                    try:
                        await asyncio.wait_for(ws.recv(), 0.5)
                    except TimeoutError:
                        continue
                    now = time.monotonic()
                    if last is not None:
                        result.stream_max_gap_s = max(result.stream_max_gap_s, now - last)
                    last = now
                    result.stream_statuses += 1
        except (OSError, TimeoutError, WebSocketException):
            pass
        if not stop.is_set():
            result.stream_reconnects += 1
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), 1.0)


async def _cancels(url: str, token: str, interval_s: float, seconds: float, timeout_s: float,
                   result: OperatorResult, min_cancels: int = 0, cpu_s: Callable[[], float] | None = None) -> None:
    """A Cancel every ``interval_s`` for ``seconds``, and on until ``min_cancels`` were sent (at most
    ``timeout_s`` more)."""
    import httpx

    transport = httpx.AsyncHTTPTransport(local_address="127.0.0.1", retries=0)
    limits = httpx.Limits(max_keepalive_connections=0)          # a new connection for each Cancel
    async with httpx.AsyncClient(transport=transport, limits=limits, timeout=timeout_s) as client:
        t_start = time.monotonic()
        end = t_start + seconds
        while (time.monotonic() < end or len(result.cancels) < min_cancels) \
                and time.monotonic() < end + timeout_s:
            c0 = cpu_s() if cpu_s is not None else math.nan
            t0 = time.monotonic()
            try:
                r = await client.post(f"{url}/api/cancel", headers={"Authorization": f"Bearer {token}"})
                wall = time.monotonic() - t0
                result.cancels.append((r.status_code, wall, (cpu_s() if cpu_s is not None else math.nan) - c0))
                if r.status_code != 202:
                    result.cancel_errors.append(f"{r.status_code} {r.text[:200]}")
                    if not _is_json_error(r.content):
                        result.non_json_errors += 1
            except httpx.HTTPError as exc:
                result.cancels.append((0, time.monotonic() - t0, math.nan))
                result.cancel_errors.append(f"{type(exc).__name__}: {exc}")
            await asyncio.sleep(max(0.0, interval_s - (time.monotonic() - t0)))


def operate(url: str, token: str, attack: str, *, seconds: float = 10.0, interval_s: float = 0.5,
            cancel_timeout_s: float = 5.0, n: int | None = None, settle_s: float = 1.0,
            start_timeout_s: float = 60.0, min_cancels: int = 0,
            server_cpu_s: Callable[[], float] | None = None) -> OperatorResult:
    """Start ``attack``, let it settle, send Cancels for ``seconds`` (and on until ``min_cancels``) while a
    stream reader runs, stop the attack; the result. ``server_cpu_s``: the server's CPU clock [s]."""
    result = OperatorResult(attack)
    limit_s = settle_s + seconds + cancel_timeout_s * (1 + min_cancels) + 10.0    # the attack's own end
    attacker = Attacker(attack, url, n if n is not None else ATTACKS[attack], limit_s, token=token)
    try:
        attacker.wait_ready(start_timeout_s)
        time.sleep(settle_s)

        async def main() -> None:
            stop = asyncio.Event()
            reader = asyncio.create_task(_stream_reader(url, result, stop))
            await _cancels(url, token, interval_s, seconds, cancel_timeout_s, result, min_cancels, server_cpu_s)
            stop.set()
            await reader

        asyncio.run(main())
        result.attacker = attacker.result(start_timeout_s)
    finally:
        attacker.close()
    return result


CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def _descendants(pid: int) -> list[int]:
    """The processes below ``pid`` (from ``/proc/*/stat``'s parent pids)."""
    parents: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                with open(f"/proc/{entry}/stat", "rb") as f:
                    parents[int(entry)] = int(f.read().rsplit(b")", 1)[1].split()[1])
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parents.items() if pp == p]
        out += kids
        todo += kids
    return out


class FakeServer:
    """``python -m iiwa_comanip.ui.fake`` on a free port (the UI server over the fake controller)."""

    def __init__(self, token: str = "attack-test-token") -> None:
        self.token = token
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.proc = subprocess.Popen([sys.executable, "-m", "iiwa_comanip.ui.fake", "--port", str(port),
                                      "--token", token], stdout=subprocess.PIPE, text=True)
        self.url = f"http://127.0.0.1:{port}"

    def wait_up(self, timeout_s: float) -> None:
        line = _readline(self.proc, timeout_s)
        if not line.startswith("tablet: "):
            raise RuntimeError(f"fake UI server did not start: {line!r}")
        self.pids = [self.proc.pid, *_descendants(self.proc.pid)]      # the UI server is a child process

    def cpu_s(self) -> float:
        """CPU time (user + system) of the fake's processes, the UI server's among them, so far [s]."""
        total = 0
        for pid in self.pids:
            with contextlib.suppress(OSError):
                with open(f"/proc/{pid}/stat", "rb") as f:
                    fields = f.read().rsplit(b")", 1)[1].split()
                total += int(fields[11]) + int(fields[12])             # utime, stime [clock ticks]
        return total / CLOCK_TICKS

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--role", choices=sorted(ROLES), help=argparse.SUPPRESS)
    p.add_argument("--n", type=int, default=None, help=f"attack size (default: {ATTACKS})")
    p.add_argument("--url", default=None, help="the server (default: the fake UI server on a free port)")
    p.add_argument("--token", default=None)
    p.add_argument("--attack", choices=["all", *ATTACKS], default="all")
    p.add_argument("--seconds", type=float, default=10.0, help="Cancels for this long under each attack [s]")
    p.add_argument("--interval", type=float, default=0.5, help="between Cancels [s]")
    p.add_argument("--json", action="store_true", help="print the full results as JSON")
    args = p.parse_args()
    if args.role:
        return attacker_main(args.role, args.url, args.n if args.n is not None else ATTACKS[args.role],
                             args.seconds, args.token or "")
    server = None
    url, token = args.url, args.token
    if url is None:
        server = FakeServer()
        server.wait_up(60.0)
        url, token = server.url, server.token
    results = []
    try:
        for attack in (ATTACKS if args.attack == "all" else [args.attack]):
            r = operate(url, token or "", attack, seconds=args.seconds, interval_s=args.interval, n=args.n,
                        server_cpu_s=server.cpu_s if server is not None else None)
            results.append(r)
            lat = r.latency_summary()
            cpu = lat["cpu"]
            print(f"{attack:13s} cancels {lat['ok']}/{lat['n']} ok, latency p50 {1e3 * lat['p50_s']:.1f} ms "
                  f"p90 {1e3 * lat['p90_s']:.1f} ms max {1e3 * lat['max_s']:.1f} ms (server CPU meanwhile "
                  f"p50 {1e3 * cpu['p50_s']:.0f} ms max {1e3 * cpu['max_s']:.0f} ms); stream {r.stream_statuses} "
                  f"statuses, max gap {r.stream_max_gap_s:.2f} s, {r.stream_reconnects} reconnects; "
                  f"attacker {json.dumps({k: v for k, v in r.attacker.items() if not isinstance(v, list)})}",
                  flush=True)
    finally:
        if server is not None:
            server.close()
    if args.json:
        print(json.dumps([r.as_dict() for r in results], indent=1))
    return 0 if all(r.ok == len(r.cancels) for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())

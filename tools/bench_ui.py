#!/usr/bin/env python3
"""Benchmark (not a test): control-loop lateness with N UI clients streaming versus none.

A 200 Hz :class:`~iiwa_comanip.runtime.loop.RateLoop` in this process steps the UI's fake
controller (a status dict of the real schema) and hands every status to a real :class:`UiBridge`
(server in its own process). Phase 1 runs with no client; phase 2 with ``--clients`` WebSocket
clients in a *separate* process (so their work never takes this process's GIL, as on the robot
where the tablet and projector are other machines), each reading ``/api/stream``. Prints the
loop's lateness p50 / p99 / max, overruns, skipped ticks, the bridge's published / dropped counts,
and the status rate each client received. Traffic goes to 127.0.0.1 only; bounded in time.

    .venv/bin/python tools/bench_ui.py --seconds 10 --clients 10
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import threading
import time

from iiwa_comanip.runtime.loop import RateLoop
from iiwa_comanip.ui.bridge import UiBridge, UiConfig
from iiwa_comanip.ui.fake import DEMO_PATHS, DEMO_PROFILES, FakeController
from iiwa_comanip.ui.server import _drop_realtime


def clients_main(url: str, n: int, seconds: float, out: mp.Queue[list[int]]) -> None:
    """N WebSocket readers for ``seconds``; puts the message count of each on ``out``."""
    from websockets.sync.client import connect

    _drop_realtime()
    counts = [0] * n
    stop_at = time.monotonic() + seconds

    def reader(i: int) -> None:
        with connect(url, open_timeout=10) as ws:
            while time.monotonic() < stop_at:
                try:
                    ws.recv(timeout=0.5)
                    counts[i] += 1
                except TimeoutError:
                    pass

    threads = [threading.Thread(target=reader, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    out.put(counts)


def run_phase(bridge: UiBridge, seconds: float, rate_hz: float) -> dict:
    ctrl = FakeController(DEMO_PATHS, DEMO_PROFILES, speed_m_s=0.2, progress_pct_s=0.5)
    ctrl.state, ctrl.path, ctrl.route = "COMANIPULATING", "hall-a", "forward"
    loop = RateLoop(rate_hz)
    pub0, drop0 = bridge.published, bridge.dropped
    n_ticks = int(seconds * rate_hz)
    for _ in range(n_ticks):
        tick = loop.wait_next()
        for cmd in bridge.poll_commands():
            ctrl.apply(cmd)
        if bridge.wants_status():
            bridge.publish(ctrl.step(tick.dt_s or 1.0 / rate_hz))
    st = loop.stats()
    return {"lateness_p50_us": round(st.lateness_p50_us, 1), "lateness_p99_us": round(st.lateness_p99_us, 1),
            "lateness_max_us": round(st.lateness_max_us, 1), "work_p99_us": round(st.work_p99_us, 1),
            "overruns": st.overruns, "skipped": st.skipped,
            "published": bridge.published - pub0, "dropped": bridge.dropped - drop0}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=10.0, help="length of each phase [s] (max 60)")
    p.add_argument("--clients", type=int, default=10)
    p.add_argument("--rate-hz", type=float, default=200.0)
    args = p.parse_args()
    seconds = min(args.seconds, 60.0)
    bridge = UiBridge()
    bridge.start(UiConfig(token="bench-token-unused", port=0), list(DEMO_PATHS), DEMO_PROFILES)
    try:
        results = {"no_clients": run_phase(bridge, seconds, args.rate_hz)}
        ctx = mp.get_context("spawn")
        out = ctx.Queue()
        ws_url = bridge.url.replace("http://", "ws://") + "/api/stream"
        proc = ctx.Process(target=clients_main, args=(ws_url, args.clients, seconds + 2.0, out), daemon=True)
        proc.start()
        time.sleep(2.0)  # let the clients connect before measuring
        results[f"{args.clients}_clients"] = run_phase(bridge, seconds, args.rate_hz)
        counts = out.get(timeout=30)
        proc.join(10)
        results[f"{args.clients}_clients"]["client_rate_hz"] = [round(c / seconds, 1) for c in counts]
    finally:
        bridge.stop()
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

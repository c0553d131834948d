#!/usr/bin/env python3
"""Screenshot of the live Foxglove view of a demo run (docs/foxglove-view.png), made on this machine.

    .venv/bin/python tools/foxglove_screenshot.py [OUT.png] [--at SECONDS]

Foxglove's web app is not reachable from here, so this uses the last open-source Foxglove Studio
release on the npm registry (``@foxglove/studio-base`` 1.48.0, MPL-2.0, a built web bundle) with
React 18 from npm, in Debian's headless chromium through Playwright:

1. ``npm pack`` the three packages into ``~/.cache/iiwa-comanip/foxglove-studio`` (once);
2. serve a page that mounts Studio's ``App`` with ``docs/foxglove-layout.json`` as its only layout and
   a Foxglove WebSocket connection (deep link ``ds=foxglove-websocket``);
3. run ``iiwa-comanip demo --no-ui --foxglove 127.0.0.1:PORT`` and take the screenshot ``--at`` seconds
   into the run.

Studio 1.48 speaks the WebSocket subprotocol ``foxglove.websocket.v1``; foxglove-sdk 0.30 serves its
successor ``foxglove.sdk.v1`` with the same messages, so a relay here accepts the one and forwards every
frame unchanged to the other. Today's Foxglove connects to ``--foxglove`` directly.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import http.server
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tarfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "iiwa-comanip" / "foxglove-studio"
PACKAGES = {"studio": "@foxglove/studio-base@1.48.0", "react": "react@18.2.0", "react-dom": "react-dom@18.2.0"}

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>Foxglove Studio 1.48 (open source)</title>
<style>html,body,#root{height:100%;margin:0}</style></head>
<body><div id="root"></div>
<script src="/react/umd/react.production.min.js"></script>
<script src="/react-dom/umd/react-dom.production.min.js"></script>
<script>window.react = window.React; window["react-dom"] = window.ReactDOM;</script>
<script src="/studio/assets/index.js"></script>
<script src="/harness.js"></script>
</body></html>
"""

# Studio's App needs an app configuration, a layout storage (here: the one layout, read-only) and the
# data sources; the studio bundle exports them on window (UMD).
HARNESS = """
(async () => {
  const data = await (await fetch("/layout.json")).json();
  const now = new Date().toISOString();
  const layout = {id: "iiwa-comanip", name: "iiwa-comanip", permission: "CREATOR_WRITE",
                  baseline: {data, savedAt: now}, working: undefined, syncInfo: undefined};
  const others = {};
  const layoutStorage = {
    async list(ns) { return ns === "local" ? [layout] : Object.values(others[ns] || {}); },
    async get(ns, id) { return id === layout.id ? layout : (others[ns] || {})[id]; },
    async put(ns, l) { (others[ns] = others[ns] || {})[l.id] = l; return l; },
    async delete(ns, id) { if (others[ns]) { delete others[ns][id]; } },
    async importLayouts() {},
  };
  const values = {"telemetry.telemetryEnabled": false, "telemetry.crashReportingEnabled": false};
  const listeners = {};
  const appConfiguration = {
    get: (k) => values[k],
    set: async (k, v) => { values[k] = v; (listeners[k] || []).forEach((cb) => cb(v)); },
    addChangeListener: (k, cb) => { (listeners[k] = listeners[k] || []).push(cb); },
    removeChangeListener: (k, cb) => { listeners[k] = (listeners[k] || []).filter((x) => x !== cb); },
  };
  const dataSources = [new window.FoxgloveWebSocketDataSourceFactory()];
  window.ReactDOM.createRoot(document.getElementById("root")).render(window.React.createElement(window.App, {
    deepLinks: [window.location.href], appConfiguration, dataSources, layoutStorage, extensionLoaders: [],
    enableLaunchPreferenceScreen: false, enableGlobalCss: true}));
})();
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def fetch_packages() -> Path:
    """The three npm packages, unpacked under :data:`CACHE` (``npm pack`` from the registry, once)."""
    CACHE.mkdir(parents=True, exist_ok=True)
    for name, spec in PACKAGES.items():
        target = CACHE / name
        if target.is_dir():
            continue
        out = subprocess.run(["npm", "pack", spec, "--silent"], cwd=CACHE, check=True, capture_output=True,
                             text=True).stdout.strip().splitlines()[-1]
        tmp = CACHE / f"{name}.unpack"
        shutil.rmtree(tmp, ignore_errors=True)
        with tarfile.open(CACHE / out) as tar:
            tar.extractall(tmp, filter="data")
        (tmp / "package").rename(target)
        shutil.rmtree(tmp)
        (CACHE / out).unlink()
    return CACHE


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:   # noqa: A002 - the base class's name
        pass


def serve(site: Path) -> tuple[http.server.ThreadingHTTPServer, int]:
    port = _free_port()
    handler = functools.partial(_Quiet, directory=str(site))
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", port), handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    return httpd, port


def relay(listen_port: int, upstream: str) -> None:
    """foxglove.websocket.v1 (Studio 1.48) -> foxglove.sdk.v1 (foxglove-sdk), frames unchanged."""
    import websockets

    async def handler(client: object) -> None:
        try:
            async with websockets.connect(upstream, subprotocols=["foxglove.sdk.v1"], max_size=None) as up:
                async def down() -> None:
                    async for m in up:
                        await client.send(m)      # type: ignore[attr-defined]

                async def upward() -> None:
                    async for m in client:        # type: ignore[attr-defined]
                        await up.send(m)
                await asyncio.gather(down(), upward())
        except (OSError, websockets.exceptions.WebSocketException):
            pass

    async def main() -> None:
        async with websockets.serve(handler, "127.0.0.1", listen_port, subprotocols=["foxglove.websocket.v1"],
                                    max_size=None):
            await asyncio.Future()

    threading.Thread(target=lambda: asyncio.run(main()), daemon=True).start()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", nargs="?", type=Path, default=ROOT / "docs" / "foxglove-view.png")
    p.add_argument("--at", type=float, default=12.0, help="seconds into the demo's run (default 12)")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    args = p.parse_args()
    from playwright.sync_api import sync_playwright

    cache = fetch_packages()
    site = cache / "site"
    site.mkdir(exist_ok=True)
    for name in PACKAGES:
        link = site / name
        if not link.exists():
            link.symlink_to(cache / name)
    (site / "index.html").write_text(PAGE)
    (site / "harness.js").write_text(HARNESS)
    shutil.copy(ROOT / "docs" / "foxglove-layout.json", site / "layout.json")
    httpd, http_port = serve(site)
    fox_port, relay_port = _free_port(), _free_port()
    relay(relay_port, f"ws://127.0.0.1:{fox_port}")
    cmd = [sys.executable, "-m", "iiwa_comanip", "demo", "--no-ui", "--foxglove", f"127.0.0.1:{fox_port}",
           "--max-time", "60", "--run-dir", str(cache / "run")]
    demo: subprocess.Popen[str] | None = None
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=args.chromium, headless=True,
                                         args=["--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader"])
            page = browser.new_page(viewport={"width": 1600, "height": 900})
            page.goto(f"http://127.0.0.1:{http_port}/index.html?ds=foxglove-websocket"
                      f"&ds.url=ws%3A%2F%2F127.0.0.1%3A{relay_port}&layoutId=iiwa-comanip")
            page.get_by_text("Data source").first.wait_for(timeout=120_000)
            time.sleep(15.0)                  # the panels' code loads lazily (software WebGL here)
            demo = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
            assert demo.stdout is not None
            for line in demo.stdout:          # the demo's status line: "   12.3 s  COMANIPULATING ..."
                m = re.match(r"\s*([0-9.]+) s\s", line)
                if m and float(m.group(1)) >= args.at:
                    break
            page.mouse.click(700, 700)        # dismisses the 3D panel's first-use tooltip
            time.sleep(1.0)
            page.screenshot(path=str(args.out))
            browser.close()
    finally:
        if demo is not None:
            demo.terminate()
            demo.wait(30)
        httpd.shutdown()
    print(json.dumps({"screenshot": str(args.out), "at_s": args.at}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

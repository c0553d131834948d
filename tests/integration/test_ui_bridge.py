"""The bridge with its real server process (spawn): HTTP, commands, stream, secrets, parent death."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import httpx
import pytest
from websockets.sync.client import connect

from iiwa_comanip.errors import UiError
from iiwa_comanip.ui.bridge import TOKEN_ENV, UiBridge, UiConfig

TOKEN = "file-token-1234"
ENV_TOKEN = "env-token-5678-secret"


def wait_for(pred, timeout_s: float = 10.0, step_s: float = 0.02):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(step_s)
    return pred()


@pytest.fixture(scope="module")
def bridge():
    old = os.environ.get(TOKEN_ENV)
    os.environ[TOKEN_ENV] = ENV_TOKEN
    b = UiBridge()
    try:
        b.start(UiConfig(token=TOKEN, port=0), ["hall-a"], ["normal"])
    finally:
        if old is None:
            os.environ.pop(TOKEN_ENV)
        else:
            os.environ[TOKEN_ENV] = old
    yield b
    b.stop()
    assert not b.is_alive()


def publish_until_seen(b: UiBridge, status: dict) -> dict:
    def seen():
        b.publish(status)
        r = httpx.get(b.url + "/api/status")
        return r.status_code == 200 and r.json() == status and r.json()
    return wait_for(seen)


def test_status_round_trip_and_environment_token_wins(bridge: UiBridge) -> None:
    assert bridge.url.startswith("http://127.0.0.1:")
    assert publish_until_seen(bridge, {"state": "IDLE", "stamp": 1.0}) == {"state": "IDLE", "stamp": 1.0}
    r = httpx.post(bridge.url + "/api/cancel", headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 401  # the configured token was overridden by the environment
    r = httpx.post(bridge.url + "/api/start", json={"path": "hall-a", "route": "reverse"},
                   headers={"Authorization": f"Bearer {ENV_TOKEN}"})
    assert r.status_code == 202
    cmds = wait_for(bridge.poll_commands)
    assert ([(c.kind, c.args["path"], c.args["route"], c.id) for c in cmds]
            == [("start", "hall-a", "reverse", r.json()["id"])])


def test_token_is_not_in_the_server_process_argv_or_environment(bridge: UiBridge) -> None:
    pid = bridge.pid
    with open(f"/proc/{pid}/cmdline", "rb") as f:
        argv = f.read()
    with open(f"/proc/{pid}/environ", "rb") as f:
        env = f.read()
    assert b"multiprocessing" in argv  # really the spawned child
    assert ENV_TOKEN.encode() not in argv and TOKEN.encode() not in argv
    assert ENV_TOKEN.encode() not in env  # it was in our environment when we spawned: the bridge hid it


def test_stream_delivers_successive_statuses(bridge: UiBridge) -> None:
    publish_until_seen(bridge, {"state": "IDLE", "stamp": 0.0})
    ws_url = bridge.url.replace("http://", "ws://") + "/api/stream"
    stamps = []
    with connect(ws_url, open_timeout=5) as ws:
        for i in range(1, 40):
            bridge.publish({"state": "COMANIPULATING", "stamp": float(i)})
            time.sleep(0.051)
            try:
                while True:
                    stamps.append(json.loads(ws.recv(timeout=0))["stamp"])
            except TimeoutError:
                pass
            if len(stamps) >= 5:
                break
    assert len(stamps) >= 5
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)  # new statuses only, in order


def test_second_server_on_the_same_port_is_a_clear_error(bridge: UiBridge) -> None:
    port = int(bridge.url.rsplit(":", 1)[1])
    other = UiBridge()
    with pytest.raises(UiError, match="cannot listen"):
        other.start(UiConfig(token="x", port=port), [], [])
    assert not other.is_alive()


def test_server_exits_when_the_daemon_is_killed() -> None:
    script = textwrap.dedent("""
        import sys, time
        from iiwa_comanip.ui.bridge import UiBridge, UiConfig
        b = UiBridge()
        b.start(UiConfig(token="t", port=0), [], [])
        print(b.pid, flush=True)
        time.sleep(60)
    """)
    env = {k: v for k, v in os.environ.items() if k != TOKEN_ENV}
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True, env=env)
    try:
        child = int(parent.stdout.readline())
        assert os.path.exists(f"/proc/{child}")
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)

        def gone() -> bool:
            try:
                with open(f"/proc/{child}/stat") as f:
                    return f.read().split(") ")[1][0] == "Z"  # zombie until init reaps it
            except FileNotFoundError:
                return True
        assert wait_for(gone, timeout_s=15.0)
    finally:
        if parent.poll() is None:
            parent.kill()

"""The UI API (FastAPI TestClient, in process) and the loop side of the bridge."""

from __future__ import annotations

import json
import math
import queue
import threading
import tomllib
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from iiwa_comanip.errors import ConfigError
from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.ui.bridge import (
    SLOT_HEADER, TOKEN_ENV, StatusSlot, UiBridge, UiCatalog, UiCommand, UiConfig, apply_overrides, encode_status,
    parse_bind,
)
from iiwa_comanip.ui.fake import eq28
from iiwa_comanip.ui.server import ServerCore, create_app, sanitize_status

REPO = Path(__file__).resolve().parents[2]
TOKEN = "s3cret-token-for-tests"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
PATHS = ["hall-a", "hall-b"]
PROFILES = ["normal", "slow"]
GOOD_START = {"path": "hall-a", "route": "forward", "profile": "slow", "lane_half_width_m": 0.4}


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Harness:
    """Server core over an in-process slot and a bounded queue standing in for the loop."""

    def __init__(self, catalog: UiCatalog | None = None, paths: list[str] = PATHS, profiles: list[str] = PROFILES,
                 **cfg_kw: object) -> None:
        self.cfg = UiConfig(token=TOKEN, **cfg_kw)  # type: ignore[arg-type]
        self.slot = StatusSlot(bytearray(self.cfg.slot_bytes), threading.Lock())
        self.commands: queue.Queue = queue.Queue(maxsize=8)
        self.clock = FakeClock()
        self.core = ServerCore(self.cfg, paths, profiles, self.slot.read, self.commands.put_nowait, clock=self.clock,
                               catalog=catalog)
        self.client = TestClient(create_app(self.core))
        self.client.__enter__()  # one event loop for the whole test, lifespan (status poller) running

    def close(self) -> None:
        self.client.__exit__(None, None, None)

    def queued(self) -> list[tuple]:
        out = []
        while True:
            try:
                out.append(self.commands.get_nowait())
            except queue.Empty:
                return out

    def publish(self, status: dict) -> None:
        assert self.slot.try_write(encode_status(status))


@pytest.fixture
def h():
    harness = Harness()
    yield harness
    harness.close()


# ------------------------------------------------------------------ read-only endpoints
def test_lists_and_ui_config(h: Harness) -> None:
    assert h.client.get("/api/paths").json() == {"paths": PATHS}
    assert h.client.get("/api/profiles").json() == {"profiles": PROFILES}
    cfg = h.client.get("/api/ui-config").json()
    assert cfg["projector_rotation_deg"] == 0 and cfg["projector_flip"] is False
    assert cfg["routes"] == ["forward", "reverse"]


def test_status_before_and_after_publish_with_non_finite_numbers(h: Harness) -> None:
    r = h.client.get("/api/status")
    assert r.status_code == 503 and "error" in r.json()
    h.publish({"state": "IDLE", "deviation_m": float("nan"), "progress_pct": 12.5,
               "pose": {"x": np.float64(1.5), "y": 2.0, "yaw": float("inf")}})
    r = h.client.get("/api/status")
    assert r.status_code == 200
    body = json.loads(r.text)  # strict JSON: NaN/inf became null
    assert body == {"state": "IDLE", "deviation_m": None, "progress_pct": 12.5,
                    "pose": {"x": 1.5, "y": 2.0, "yaw": None}}
    assert "default-src 'self'" in r.headers["content-security-policy"]


def test_pages_and_assets_are_served_locally(h: Harness) -> None:
    for url in ("/tablet", "/projector", "/static/common.js", "/static/tablet.js", "/static/projector.js",
                "/static/tablet.css", "/static/projector.css"):
        r = h.client.get(url)
        assert r.status_code == 200, url
        text = r.text.replace('xmlns="http://www.w3.org/2000/svg"', "")
        assert "http://" not in text and "https://" not in text and "//cdn" not in text, f"{url}: external resource"
    assert h.client.get("/", follow_redirects=False).headers["location"] == "/tablet"


def test_ui_config_carries_the_daemons_defaults_from_its_config() -> None:
    """Lane width and profile defaults, profile thresholds, footprint and force limit: the numbers of the
    shipped config files, read here with tomllib (not through the config loader)."""
    robot = tomllib.loads((REPO / "config/robot.toml").read_text())
    prof = tomllib.loads((REPO / "config/profiles.toml").read_text())["profile"]
    config = load_config(None)
    h = Harness(catalog=UiCatalog.from_config(config), paths=sorted(config.paths.paths),
                profiles=sorted(config.profiles.profiles), link_timeout_s=2.5)
    try:
        cfg = h.client.get("/api/ui-config").json()
    finally:
        h.close()
    assert cfg["default_lane_half_width_m"] == robot["paths"]["lane_half_width_m"] == 0.25
    assert cfg["default_profile"] == robot["profiles"]["default"]
    assert cfg["link_timeout_s"] == 2.5
    assert sorted(cfg["profile_info"]) == sorted(prof)
    for name, info in cfg["profile_info"].items():
        assert info == {k: prof[name][k] for k in ("min_force_n", "max_force_n", "max_speed_m_s")}
    plat = robot["platform"]
    assert cfg["footprint"] == {"length_m": pytest.approx(2 * (plat["lx_m"] + plat["wheel_radius_m"])),
                                "width_m": pytest.approx(2 * (plat["ly_m"] + plat["wheel_radius_m"]))}
    assert cfg["max_arm_force_n"] == robot.get("safety", {}).get("max_force_n", 150.0)


def test_path_geometry_for_the_map() -> None:
    config = load_config(None)
    names = sorted(config.paths.paths)
    h = Harness(catalog=UiCatalog.from_config(config), paths=names[1:])   # the first one: not offered
    try:
        r = h.client.get("/api/paths/" + names[1])
        hidden = h.client.get("/api/paths/" + names[0])
        missing = h.client.get("/api/paths/nowhere")
    finally:
        h.close()
    assert r.status_code == 200
    body = r.json()
    docs = [tomllib.loads(f.read_text()) for f in sorted((REPO / "config/paths").glob("*.toml"))]
    poses = next(d["pose"] for d in docs if d["name"] == names[1])
    assert body["name"] == names[1] and len(body["poses"]) == len(poses)
    for got, want in zip(body["poses"], poses):
        assert got == pytest.approx([want["x"], want["y"], math.radians(want["yaw_deg"])])
    length = sum(math.hypot(b["x"] - a["x"], b["y"] - a["y"]) for a, b in zip(poses, poses[1:]))
    assert body["length_m"] == pytest.approx(length)
    assert hidden.status_code == 404 and "error" in hidden.json()
    assert missing.status_code == 404 and names[1] in missing.json()["error"]


def test_unknown_route_is_json_404(h: Harness) -> None:
    r = h.client.get("/api/nope")
    assert r.status_code == 404 and "error" in r.json()


# ------------------------------------------------------------------ commands
def test_start_is_queued_with_validated_args(h: Harness) -> None:
    r = h.client.post("/api/start", json=GOOD_START, headers=AUTH)
    assert r.status_code == 202
    assert r.json()["accepted"] is True
    cid = r.json()["id"]
    assert h.queued() == [(cid, "start", GOOD_START)]


def test_start_optional_fields_absent_or_null_are_left_out(h: Harness) -> None:
    r = h.client.post("/api/start", json={"path": "hall-b", "route": "reverse"}, headers=AUTH)
    assert r.status_code == 202
    r = h.client.post("/api/start", json={"path": "hall-b", "route": "reverse", "profile": None,
                                          "lane_half_width_m": None}, headers=AUTH)
    assert r.status_code == 202
    assert [(k, a) for _, k, a in h.queued()] == [("start", {"path": "hall-b", "route": "reverse"})] * 2


@pytest.mark.parametrize("kind", ["cancel", "reset"])
def test_cancel_and_reset_take_empty_or_empty_object(h: Harness, kind: str) -> None:
    assert h.client.post(f"/api/{kind}", headers=AUTH).status_code == 202
    assert h.client.post(f"/api/{kind}", json={}, headers=AUTH).status_code == 202
    assert [k for _, k, _ in h.queued()] == [kind, kind]
    r = h.client.post(f"/api/{kind}", json={"x": 1}, headers=AUTH)
    assert r.status_code == 400 and h.queued() == []


def test_profile_command(h: Harness) -> None:
    assert h.client.post("/api/profile", json={"profile": "slow"}, headers=AUTH).status_code == 202
    assert [(k, a) for _, k, a in h.queued()] == [("profile", {"profile": "slow"})]
    r = h.client.post("/api/profile", json={"profile": "turbo"}, headers=AUTH)
    assert r.status_code == 422 and "turbo" in r.json()["error"]
    assert h.queued() == []


BAD_REQUESTS = [
    # (name, headers, body bytes, expected status)
    ("no token", {}, json.dumps(GOOD_START).encode(), 401),
    ("wrong token", {"Authorization": "Bearer nope"}, json.dumps(GOOD_START).encode(), 401),
    ("token prefix", {"Authorization": f"Bearer {TOKEN[:-1]}"}, json.dumps(GOOD_START).encode(), 401),
    ("basic scheme", {"Authorization": f"Basic {TOKEN}"}, json.dumps(GOOD_START).encode(), 401),
    ("garbage", AUTH, b"{path: hall-a,,", 400),
    ("not utf-8", AUTH, b"\xff\xfe{}", 400),
    ("array", AUTH, b"[1, 2]", 400),
    ("empty", AUTH, b"", 400),
    ("NaN lane", AUTH, b'{"path": "hall-a", "route": "forward", "lane_half_width_m": NaN}', 400),
    ("missing path", AUTH, b'{"route": "forward"}', 400),
    ("extra key", AUTH, json.dumps({**GOOD_START, "speed": 9}).encode(), 400),
    ("path type", AUTH, json.dumps({**GOOD_START, "path": 3}).encode(), 400),
    ("lane type", AUTH, json.dumps({**GOOD_START, "lane_half_width_m": "wide"}).encode(), 400),
    ("lane bool", AUTH, json.dumps({**GOOD_START, "lane_half_width_m": True}).encode(), 400),
    ("unknown path", AUTH, json.dumps({**GOOD_START, "path": "../../etc/passwd"}).encode(), 422),
    ("unknown profile", AUTH, json.dumps({**GOOD_START, "profile": "turbo"}).encode(), 422),
    ("unknown route", AUTH, json.dumps({**GOOD_START, "route": "sideways"}).encode(), 422),
    ("lane zero", AUTH, json.dumps({**GOOD_START, "lane_half_width_m": 0}).encode(), 422),
    ("lane too wide", AUTH, json.dumps({**GOOD_START, "lane_half_width_m": 3.5}).encode(), 422),
    ("oversized", AUTH, json.dumps({**GOOD_START, "pad": "x" * 5000}).encode(), 413),
]


@pytest.mark.parametrize("name,headers,body,expected", BAD_REQUESTS, ids=[b[0] for b in BAD_REQUESTS])
def test_bad_start_requests_are_refused_with_json_and_queue_nothing(
        h: Harness, name: str, headers: dict, body: bytes, expected: int) -> None:
    r = h.client.post("/api/start", content=body, headers={**headers, "Content-Type": "application/json"})
    assert r.status_code == expected, r.text
    assert isinstance(r.json()["error"], str) and r.json()["error"]
    assert h.queued() == []


def test_oversized_chunked_body_without_content_length_is_413(h: Harness) -> None:
    def chunks():
        for _ in range(10):
            yield b" " * 1000
    r = h.client.post("/api/cancel", content=chunks(), headers=AUTH)
    assert r.status_code == 413 and h.queued() == []


def test_start_rate_limit_does_not_starve_cancel(h: Harness) -> None:
    codes = [h.client.post("/api/start", json=GOOD_START, headers=AUTH).status_code for _ in range(7)]
    assert codes == [202] * h.cfg.command_burst + [429] * (7 - h.cfg.command_burst)
    assert h.client.post("/api/cancel", headers=AUTH).status_code == 202
    h.clock.t += 1.0  # 1 s later: command_rate_per_s tokens are back
    assert h.client.post("/api/start", json=GOOD_START, headers=AUTH).status_code == 202
    kinds = [k for _, k, _ in h.queued()]
    assert kinds == ["start"] * h.cfg.command_burst + ["cancel", "start"]


def test_failed_tokens_are_rate_limited_but_the_operator_is_not(h: Harness) -> None:
    codes = [h.client.post("/api/cancel", headers={"Authorization": f"Bearer guess{i}"}).status_code
             for i in range(5)]
    assert codes == [401, 401, 401, 429, 429]
    assert h.client.post("/api/cancel", headers=AUTH).status_code == 202


def test_full_command_queue_is_503_not_a_wait(h: Harness) -> None:
    h.clock.t += 0.0
    for _ in range(8):
        h.commands.put_nowait((0, "cancel", {}))
    r = h.client.post("/api/cancel", headers=AUTH)
    assert r.status_code == 503 and "error" in r.json()


json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-10, 10) | st.floats(-5, 5, allow_nan=False)
    | st.sampled_from(["hall-a", "hall-b", "normal", "slow", "forward", "reverse", "x"]),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(
        st.sampled_from(["path", "route", "profile", "lane_half_width_m", "other"]), inner, max_size=5),
    max_leaves=8)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(body=json_values)
def test_any_start_body_is_either_a_valid_command_or_a_json_error(body: object) -> None:
    h = _SHARED.get("h") or _SHARED.setdefault("h", Harness(command_burst=10**6, command_rate_per_s=1e6))
    r = h.client.post("/api/start", content=json.dumps(body), headers=AUTH)
    q = h.queued()
    if r.status_code == 202:
        [(_, kind, args)] = q
        assert kind == "start"
        assert args["path"] in PATHS and args["route"] in ("forward", "reverse")
        assert set(args) <= {"path", "route", "profile", "lane_half_width_m"}
        assert args.get("profile") in PROFILES + [None]
        lane = args.get("lane_half_width_m")
        assert lane is None or 0 < lane <= h.cfg.max_lane_half_width_m
    else:
        assert r.status_code in (400, 422)
        assert q == [] and r.json()["error"]


_SHARED: dict[str, Harness] = {}


# ------------------------------------------------------------------ stream
def test_websocket_stream_sends_each_new_status(h: Harness) -> None:
    h.publish({"state": "IDLE", "stamp": 1.0})
    with h.client.websocket_connect("/api/stream") as ws:
        first = json.loads(ws.receive_text())
        assert first == {"state": "IDLE", "stamp": 1.0}
        h.publish({"state": "COMANIPULATING", "stamp": 2.0})
        second = json.loads(ws.receive_text())
        assert second == {"state": "COMANIPULATING", "stamp": 2.0}


# ------------------------------------------------------------------ bridge, loop side
def make_bridge(rate_hz: float = 20.0, slot_bytes: int = 4096) -> tuple[UiBridge, FakeClock, StatusSlot, queue.Queue]:
    clock = FakeClock()
    bridge = UiBridge(clock=clock)
    slot = StatusSlot(bytearray(slot_bytes), threading.Lock())
    q: queue.Queue = queue.Queue()
    bridge.attach(slot, q, rate_hz)
    return bridge, clock, slot, q


def test_publish_is_rate_limited_on_an_absolute_schedule() -> None:
    bridge, clock, slot, _ = make_bridge(rate_hz=20.0)
    sent = []
    for i in range(200):          # 1 s of a 200 Hz loop
        clock.t = 100.0 + i * 0.005
        sent.append(bridge.publish({"i": i}))
    assert sum(sent) == 20
    idx = [i for i, s in enumerate(sent) if s]
    assert idx[0] == 0 and all(b - a in (9, 10, 11) for a, b in zip(idx, idx[1:]))
    seq, payload = slot.read()
    assert seq == 20 and json.loads(payload) == {"i": 190}


def test_publish_rate_is_capped_at_30_hz() -> None:
    bridge, clock, _, _ = make_bridge(rate_hz=60.0)
    n = 0
    for i in range(200):
        clock.t = 100.0 + i * 0.005
        n += bridge.publish({"i": i})
    assert n == 29 or n == 30


def test_publish_never_raises_and_counts_drops() -> None:
    bridge, clock, slot, _ = make_bridge(slot_bytes=4096)
    bad = [{"x": object()}, {"x": "y" * 5000}]
    circular: dict = {}
    circular["self"] = circular
    bad.append(circular)
    for _i, status in enumerate(bad):
        clock.t += 1.0
        assert bridge.publish(status) is False
    assert bridge.dropped == 3 and bridge.published == 0
    clock.t += 1.0
    assert bridge.publish({"forces": {"left": np.array([1.0, 2.0, 3.0])}, "n": np.int64(4)})
    assert json.loads(slot.read()[1]) == {"forces": {"left": [1.0, 2.0, 3.0]}, "n": 4}


def test_publish_drops_instead_of_waiting_while_the_reader_holds_the_slot() -> None:
    lock = threading.Lock()
    bridge = UiBridge(clock=FakeClock())
    slot = StatusSlot(bytearray(4096), lock)
    bridge.attach(slot, queue.Queue(), 20.0)
    lock.acquire()  # the server is copying (or died holding the lock)
    try:
        assert bridge.publish({"a": 1}) is False
    finally:
        lock.release()
    assert bridge.dropped == 1


def test_slot_reader_sees_only_new_statuses() -> None:
    slot = StatusSlot(bytearray(4096), threading.Lock())
    assert slot.read() == (0, None)
    assert slot.try_write(b'{"a":1}')
    seq, payload = slot.read()
    assert (seq, payload) == (1, b'{"a":1}')
    assert slot.read(seq) == (1, None)
    assert slot.capacity == 4096 - SLOT_HEADER.size
    assert not slot.try_write(b"x" * (slot.capacity + 1))


def test_poll_commands_drains_and_skips_malformed_items() -> None:
    bridge, _, _, q = make_bridge()
    q.put((1, "start", {"path": "hall-a"}))
    q.put("garbage")
    q.put((2, "launch", {}))
    q.put((3, "cancel", {}))
    assert bridge.poll_commands() == [UiCommand("start", {"path": "hall-a"}, 1), UiCommand("cancel", {}, 3)]
    assert bridge.bad_commands == 2
    assert bridge.poll_commands() == []


def test_bridge_before_start_is_inert() -> None:
    bridge = UiBridge()
    assert bridge.publish({"state": "IDLE"}) is False
    assert bridge.poll_commands() == []
    assert bridge.url == "" and not bridge.wants_status()
    bridge.stop()


# ------------------------------------------------------------------ config
def test_config_validation_names_the_key() -> None:
    with pytest.raises(ConfigError, match="ui.token"):
        UiConfig(token="")
    with pytest.raises(ConfigError, match="projector_rotation_deg"):
        UiConfig(token="t", projector_rotation_deg=45)
    with pytest.raises(ConfigError, match="status_rate_hz"):
        UiConfig(token="t", status_rate_hz=5)
    for bad in (0.1, 11.0, math.nan):
        with pytest.raises(ConfigError, match="link_timeout_s"):
            UiConfig(token="t", link_timeout_s=bad)


def test_tablet_url_carries_the_token_in_the_fragment() -> None:
    bridge = UiBridge()
    assert bridge.tablet_url == ""
    bridge._url, bridge._token = "http://127.0.0.1:8080", "a b&c#d"     # as start() leaves them
    assert bridge.tablet_url == "http://127.0.0.1:8080/tablet#token=a%20b%26c%23d"


def test_overrides_from_command_line_and_environment() -> None:
    cfg = UiConfig(token="from-file")
    assert apply_overrides(cfg, None, {}) is cfg
    out = apply_overrides(cfg, "0.0.0.0:9090", {TOKEN_ENV: "from-env"})
    assert (out.bind_host, out.port, out.token) == ("0.0.0.0", 9090, "from-env")
    assert parse_bind("[::1]:8081") == ("::1", 8081)
    for bad in ("8080", "host:", ":80", "host:99999", "host:http"):
        with pytest.raises(ConfigError):
            parse_bind(bad)


def test_sanitize_status_rejects_nothing_finite() -> None:
    assert sanitize_status(b'{"a": NaN, "b": [Infinity, -Infinity, 1.5]}') == '{"a":null,"b":[null,null,1.5]}'


# ------------------------------------------------------------------ the fake's eq. 28
@given(x=st.floats(-10, 10), y=st.floats(-10, 10), yaw=st.floats(-math.pi, math.pi),
       nx=st.floats(-10, 10), ny=st.floats(-10, 10))
def test_fake_eq28_matches_the_homogeneous_transform(x: float, y: float, yaw: float, nx: float, ny: float) -> None:
    map_H_base = np.array([[math.cos(yaw), -math.sin(yaw), x], [math.sin(yaw), math.cos(yaw), y], [0, 0, 1]])
    d = np.linalg.inv(map_H_base) @ np.array([nx, ny, 1.0])
    angle, dist = eq28((x, y, yaw), (nx, ny))
    assert dist == pytest.approx(math.hypot(d[0], d[1]), abs=1e-9)
    if dist > 1e-6:
        assert math.cos(angle) * dist == pytest.approx(d[0], abs=1e-7)
        assert math.sin(angle) * dist == pytest.approx(d[1], abs=1e-7)

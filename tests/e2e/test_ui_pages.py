"""Tablet and projector pages in headless Chromium, through the real bridge and server process,
over the fake controller (iiwa_comanip.ui.fake)."""

from __future__ import annotations

import dataclasses
import json
import math
import time

import httpx
import pytest

from iiwa_comanip.runtime.supervisor import FAULT_TEXTS, FaultCode
from iiwa_comanip.ui.bridge import UiBridge, UiConfig
from iiwa_comanip.timescale import scaled
from iiwa_comanip.ui.fake import FakeController, FakeLoop, demo_catalog

from .conftest import shot

TOKEN = "e2e-token-0123456789"
PATHS = {"hall-a": [(0.0, 0.0), (3.0, 4.0), (6.0, 4.0)], "hall-b": [(0.0, 0.0), (-2.0, 1.0), (-4.0, 0.0)]}
PROFILES = ["normal", "slow"]
POSE = (1.0, 2.0, 0.5)     # known platform pose (x, y, yaw) in the map frame


LANE_DEFAULT_M = 0.35      # the rig's "daemon default" lane half width (catalog and fake controller agree)
LINK_TIMEOUT_S = scaled(2.0)   # the rig's ui.link_timeout_s (a loaded machine may pause the fake loop for a second)


class Rig:
    def __init__(self, **cfg) -> None:
        self.bridge = UiBridge()
        self.cfg = UiConfig(token=TOKEN, **{"port": 0, "link_timeout_s": LINK_TIMEOUT_S, **cfg})
        self.catalog = demo_catalog(PATHS, PROFILES, lane_half_width_m=LANE_DEFAULT_M)
        self.bridge.start(self.cfg, list(PATHS), PROFILES, catalog=self.catalog)
        self.loop = FakeLoop(self.bridge, FakeController(PATHS, PROFILES, pose=POSE,
                                                         lane_half_width_m=LANE_DEFAULT_M)).start()
        self.url = self.bridge.url

    def reset(self, **kw) -> FakeController:
        with self.loop.lock:
            self.loop.hold = None
            kw = {"pose": POSE, "lane_half_width_m": LANE_DEFAULT_M, **kw}
            self.loop.ctrl = FakeController(PATHS, PROFILES, **kw)
            return self.loop.ctrl

    def hold(self, how: str | None) -> None:
        """``"silent"``: the loop publishes nothing; ``"frozen"``: the same status again and again; None: run."""
        with self.loop.lock:
            self.loop.hold = how

    def stop_server(self) -> None:
        self.bridge.stop()

    def restart_server(self) -> None:
        """The server again on the same port (the pages reconnect by themselves)."""
        port = int(self.url.rsplit(":", 1)[1])
        self.bridge.start(dataclasses.replace(self.cfg, port=port), list(PATHS), PROFILES, catalog=self.catalog)
        assert self.bridge.url == self.url

    def status(self) -> dict:
        return httpx.get(self.url + "/api/status").json()

    def close(self) -> None:
        self.loop.stop()
        self.bridge.stop()


@pytest.fixture(scope="module")
def rig():
    r = Rig()
    yield r
    r.close()


def wait_state(page, state: str, timeout_ms: float = 10000) -> None:
    page.wait_for_function("s => document.body.dataset.state === s", arg=state, timeout=scaled(timeout_ms))


def open_tablet(page, url: str, token: str = TOKEN, state: str = "IDLE") -> None:
    page.goto(f"{url}/tablet#token={token}")
    page.wait_for_function("() => document.body.dataset.ready === 'true'", timeout=scaled(10000))
    wait_state(page, state)


# ------------------------------------------------------------------ tablet
def test_start_then_cancel_from_the_tablet(rig: Rig, page) -> None:
    ctrl = rig.reset()
    open_tablet(page, rig.url)
    assert page.evaluate("location.hash") == ""  # token taken out of the address bar
    assert page.evaluate("localStorage.getItem('iiwa-comanip-token')") == TOKEN
    assert page.locator("#reset").is_disabled()
    page.select_option("#path", "hall-b")
    page.select_option("#route", "reverse")
    page.select_option("#profile", "slow")
    page.fill("#lane", "0.65")
    page.click("#start")
    wait_state(page, "COMANIPULATING")
    with rig.loop.lock:
        assert (ctrl.path, ctrl.route, ctrl.profile, ctrl.lane_half_width_m) == ("hall-b", "reverse", "slow", 0.65)
    page.wait_for_function("() => document.body.dataset.cues === 'start'")
    page.wait_for_function("() => document.getElementById('message').textContent === 'start accepted'")
    assert page.locator("#v-path").inner_text() == "hall-b (reverse, slow)"
    shot(page, "tablet-comanipulating")

    # Cancel: fixed on screen, visible without scrolling, one tap
    box = page.locator("#cancel").bounding_box()
    assert box is not None and box["height"] >= 80 and box["y"] + box["height"] <= 768
    page.click("#cancel")
    wait_state(page, "CANCELLED")
    assert rig.status()["state"] == "CANCELLED"
    assert page.evaluate("document.body.dataset.cues") == "start"  # cancel is not a "start" cue


def test_arrival_plays_the_destination_cue_once(rig: Rig, page) -> None:
    rig.reset(progress_pct_s=400.0)
    open_tablet(page, rig.url)
    page.click("#start")
    wait_state(page, "ARRIVED")
    page.wait_for_function("() => document.body.dataset.cues === 'start,arrived'")
    time.sleep(0.3)  # more statuses with the same events arrive: no replay
    assert page.evaluate("document.body.dataset.cues") == "start,arrived"
    assert page.locator("#v-progress").inner_text() == "100 %"


def test_reset_after_a_fault(rig: Rig, page) -> None:
    """The operator reads what happened and what to do; the code and the message are under Details."""
    ctrl = rig.reset()
    with rig.loop.lock:
        ctrl.inject_fault("ARM_STALE", "left arm sample is 120 ms old (limit 50 ms)")
    open_tablet(page, rig.url, state="FAULT")
    text = FAULT_TEXTS[FaultCode.ARM_STALE]
    assert page.locator("#fault-card").is_visible()
    assert page.locator("#fault-title").inner_text() == text.title
    assert page.locator("#fault-what").inner_text() == text.what_happened
    assert page.locator("#fault-todo").inner_text() == text.what_to_do
    card = page.locator("#fault-card").inner_text()
    assert "ARM_STALE" not in card and "120 ms" not in card          # no developer detail up front
    assert page.locator("#details").is_hidden()
    page.click("#fault-details")
    details = page.locator("#d-faults").inner_text()
    assert "ARM_STALE" in details and "left arm sample is 120 ms old (limit 50 ms)" in details
    page.click("#details-close")
    assert page.locator("#start").is_disabled() and page.locator("#reset").is_enabled()
    shot(page, "tablet-fault")
    page.click("#reset")
    wait_state(page, "IDLE")
    assert page.locator("#fault-card").is_hidden()
    page.click("#details-open")
    assert page.locator("#d-faults").inner_text() == "none"


def test_refused_start_is_shown(rig: Rig, page) -> None:
    rig.reset(refuse_start="platform 0.42 m outside the lane (half width 0.30 m)")
    open_tablet(page, rig.url)
    page.click("#start")
    page.wait_for_function("() => document.getElementById('message').textContent.startsWith('start refused')")
    assert "0.42 m outside the lane" in page.locator("#message").inner_text()
    assert rig.status()["state"] == "IDLE"


def test_heading_band_is_sent_only_when_filled_in(rig: Rig, page) -> None:
    """The Start form's heading band: a number goes to /api/start as heading_band_deg (0 too: off); empty is
    not sent (the path file's band, else the daemon's default); a number out of range is not sent at all."""
    for typed, expected in (("12.5", 12.5), ("0", 0.0), ("", None)):
        ctrl = rig.reset()
        open_tablet(page, rig.url)
        assert page.get_attribute("#band", "placeholder") == "path's default"
        assert "Heading band ±deg (0 = off)" in page.locator("#band-label").inner_text()
        page.fill("#band", typed)
        page.click("#start")
        wait_state(page, "COMANIPULATING")
        with rig.loop.lock:
            args = dict(ctrl.start_args or {})
        assert args.get("heading_band_deg") == expected and (expected is not None or "heading_band_deg" not in args)
        assert args["path"] == "hall-a"
    ctrl = rig.reset()
    open_tablet(page, rig.url)
    page.fill("#band", "180")
    page.click("#start")
    assert page.locator("#message").inner_text().startswith("Heading band: a number of degrees from 0 (off)")
    time.sleep(0.2)
    with rig.loop.lock:
        assert ctrl.state == "IDLE" and ctrl.start_args is None                  # nothing reached the robot


def test_heading_band_refusal_is_shown_as_the_other_refusals(rig: Rig, page) -> None:
    """The controller refuses a Start whose yaw is outside the band (OutsideHeadingBandError's text)."""
    from iiwa_comanip.layers.heading import OutsideHeadingBandError

    reason = OutsideHeadingBandError(math.radians(22.0), math.radians(15.0)).reason
    rig.reset(refuse_start=reason)
    open_tablet(page, rig.url)
    page.fill("#band", "15")
    page.click("#start")
    page.wait_for_function("() => document.getElementById('message').textContent.startsWith('start refused')")
    assert page.locator("#message").inner_text() == "start refused: " + reason
    assert "outside the heading band of ±15.0 deg" in reason
    assert rig.status()["state"] == "IDLE"


def test_wrong_token_in_the_browser_changes_nothing(rig: Rig, page) -> None:
    rig.reset()
    open_tablet(page, rig.url, token="not-the-token")
    page.click("#start")
    page.wait_for_function("() => document.getElementById('message').textContent.startsWith('start not sent')")
    assert page.locator("#token-panel").is_visible()
    time.sleep(0.2)
    st = rig.status()
    assert st["state"] == "IDLE" and st["last_command_result"] is None


def test_security_cases_leave_the_state_unchanged(rig: Rig) -> None:
    rig.reset()
    good = json.dumps({"path": "hall-a", "route": "forward"})
    cases = [
        ({}, good),                                            # no token
        ({"Authorization": "Bearer wrong-token"}, good),       # wrong token
        ({"Authorization": f"Bearer {TOKEN}"}, "{not json"),   # garbage JSON
        ({"Authorization": f"Bearer {TOKEN}"}, json.dumps({"path": "hall-a", "route": "forward",
                                                           "pad": "x" * 10000})),  # oversized body
        ({"Authorization": f"Bearer {TOKEN}"}, json.dumps({"path": "nowhere", "route": "forward"})),
    ]
    codes = []
    for headers, body in cases:
        r = httpx.post(rig.url + "/api/start", content=body, headers={**headers, "Content-Type": "application/json"})
        codes.append(r.status_code)
        assert "error" in r.json()
    assert codes == [401, 401, 400, 413, 422]
    time.sleep(0.2)  # several loop cycles: a command that slipped through would show up
    st = rig.status()
    assert st["state"] == "IDLE" and st["last_command_result"] is None
    with rig.loop.lock:
        assert rig.loop.ctrl.state == "IDLE" and rig.loop.ctrl.last_command_result is None


# ------------------------------------------------------------------ projector
def eq28_deg(pose: tuple[float, float, float], target: tuple[float, float]) -> float:
    """Eq. 28 written out here on its own: D = map_H_base^-1 * map_T_path[i+1]."""
    x, y, yaw = pose
    tx, ty = target[0] - x, target[1] - y
    dX = math.cos(yaw) * tx + math.sin(yaw) * ty
    dY = -math.sin(yaw) * tx + math.cos(yaw) * ty
    return math.degrees(math.atan2(dY, dX))


def drawn_floor_angle_deg(page, rotation_deg: int, flip: bool) -> float:
    """Measure the arrow on the screen (tail -> tip) and undo the projector mounting:
    screen (right, down) -> picture (right, up) -> un-rotate -> un-flip -> robot frame (x up, y left)."""
    c = page.evaluate("""() => {
        const r = id => { const b = document.getElementById(id).getBoundingClientRect();
                          return [b.x + b.width / 2, b.y + b.height / 2]; };
        return {tail: r('arrow-tail'), tip: r('arrow-tip')};
    }""")
    sx, sy = c["tip"][0] - c["tail"][0], c["tip"][1] - c["tail"][1]
    ix, iy = sx, -sy
    a = math.radians(-rotation_deg)
    ix, iy = math.cos(a) * ix - math.sin(a) * iy, math.sin(a) * ix + math.cos(a) * iy
    if flip:
        ix = -ix
    return math.degrees(math.atan2(-ix, iy))  # x forward = up, y left = -right


def angle_diff_deg(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


@pytest.mark.parametrize("rotation_deg,flip", [(0, False), (90, True)])
def test_projector_arrow_points_along_eq28(browser, rotation_deg: int, flip: bool) -> None:
    rig = Rig(projector_rotation_deg=rotation_deg, projector_flip=flip)
    ctx = browser.new_context(viewport={"width": 800, "height": 600})
    try:
        page = ctx.new_page()
        page.goto(rig.url + "/projector")
        page.wait_for_function("() => document.body.dataset.state === 'IDLE'")
        assert page.locator("#arrow").is_hidden()
        for path, route, target in (("hall-a", "forward", PATHS["hall-a"][1]),
                                    ("hall-b", "reverse", PATHS["hall-b"][1])):
            rig.reset()
            r = httpx.post(rig.url + "/api/start", json={"path": path, "route": route},
                           headers={"Authorization": f"Bearer {TOKEN}"})
            assert r.status_code == 202
            page.wait_for_function("() => document.body.dataset.state === 'COMANIPULATING'")
            page.wait_for_function("() => !document.getElementById('arrow').classList.contains('hidden')")
            expected = eq28_deg(POSE, target)
            attr = float(page.locator("#arrow").get_attribute("data-angle-deg"))
            assert angle_diff_deg(attr, expected) < 0.01
            assert angle_diff_deg(drawn_floor_angle_deg(page, rotation_deg, flip), expected) < 1.0
            shot(page, f"projector-{path}-rot{rotation_deg}-flip{int(flip)}")
            httpx.post(rig.url + "/api/cancel", headers={"Authorization": f"Bearer {TOKEN}"})
            page.wait_for_function("() => document.body.dataset.state === 'CANCELLED'")
            assert page.locator("#arrow").is_hidden()
    finally:
        ctx.close()
        rig.close()


def floor_turn_sense(page, rotation_deg: int, flip: bool) -> int:
    """The drawn curved arrow's sense of rotation on the floor, around the ring's centre: +1 counter-clockwise
    (the part turned left), -1 clockwise; measured on the screen, the mounting undone (a rotation keeps the
    sense, a mirror reverses it)."""
    c = page.evaluate("""() => {
        const r = id => { const b = document.getElementById(id).getBoundingClientRect();
                          return [b.x + b.width / 2, b.y + b.height / 2]; };
        return {c: r('ring'), a: r('turn-from'), b: r('turn-to')};
    }""")
    # screen (right, down) -> picture (right, up)
    ax, ay = c["a"][0] - c["c"][0], -(c["a"][1] - c["c"][1])
    bx, by = c["b"][0] - c["c"][0], -(c["b"][1] - c["c"][1])
    sense = 1 if ax * by - ay * bx > 0 else -1          # from the arrow's start to its head
    return -sense if flip else sense


@pytest.mark.parametrize("rotation_deg,flip", [(0, False), (90, True)])
def test_projector_turn_the_part_overlay(browser, rotation_deg: int, flip: bool) -> None:
    """status turn_cue: a curved arrow turning the right way on the floor, and the words; hidden otherwise."""
    rig = Rig(projector_rotation_deg=rotation_deg, projector_flip=flip)
    ctx = browser.new_context(viewport={"width": 800, "height": 600})
    try:
        page = ctx.new_page()
        page.goto(rig.url + "/projector")
        ctrl = rig.reset()
        page.wait_for_function("() => document.body.dataset.state === 'IDLE'")
        with rig.loop.lock:
            ctrl.set_turn_cue("left")                    # not carrying: nothing to turn
        time.sleep(0.2)
        assert page.locator("#turn").is_hidden()
        r = httpx.post(rig.url + "/api/start", json={"path": "hall-a", "route": "forward"},
                       headers={"Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 202
        for cue, sense in (("left", 1), ("right", -1)):
            with rig.loop.lock:
                ctrl.set_turn_cue(cue)
            page.wait_for_function("d => document.getElementById('turn').dataset.direction === d", arg=cue)
            assert page.locator("#turn").is_visible() and page.locator("#turn-text").is_visible()
            assert page.locator("#turn-text").text_content() == f"Turn the part {cue}"
            assert floor_turn_sense(page, rotation_deg, flip) == sense
            assert page.locator("#arrow").is_visible()       # the arrow stays: where to go once turned
            assert page.locator("#distance").text_content() == ""   # the words take its line while it waits
            for sel in ("#turn-text", "#turn-shape"):
                b = page.locator(sel).bounding_box()
                assert b is not None and b["x"] >= 0 and b["y"] >= 0 and b["x"] + b["width"] <= 800 \
                    and b["y"] + b["height"] <= 600, f"{sel} off screen: {b}"
            shot(page, f"projector-turn-{cue}-rot{rotation_deg}-flip{int(flip)}")
        with rig.loop.lock:
            ctrl.set_turn_cue(None)
        page.wait_for_function("() => document.getElementById('turn').classList.contains('hidden')")
        assert page.locator("#turn-text").text_content() == ""
        page.wait_for_function("() => document.getElementById('distance').textContent !== ''")
    finally:
        ctx.close()
        rig.close()


def test_projector_shows_the_movement_direction(rig: Rig, page) -> None:
    rig.reset(speed_m_s=0.25)
    page.goto(rig.url + "/projector")
    page.wait_for_function("() => document.body.dataset.state === 'IDLE'")
    httpx.post(rig.url + "/api/start", json={"path": "hall-a", "route": "forward"},
               headers={"Authorization": f"Bearer {TOKEN}"})
    page.wait_for_function("() => !document.getElementById('movement').classList.contains('hidden')")
    assert float(page.locator("#movement").get_attribute("data-angle-deg")) == pytest.approx(0.0, abs=1e-6)
    shot(page, "projector-moving")

"""The operator's screens in headless Chromium over the fake controller: the lost-link screens of
both pages, the map, the daemon's defaults, and the tablet's layout on a 10" tablet in portrait and
landscape (the README's screenshots come from here: IIWA_COMANIP_DOC_SHOTS=docs/img)."""

from __future__ import annotations

import math
from collections.abc import Iterator

import httpx
import pytest

from iiwa_comanip.timescale import scaled

from .conftest import shot
from .test_ui_pages import LANE_DEFAULT_M, LINK_TIMEOUT_S, PATHS, POSE, TOKEN, Rig, open_tablet, wait_state

AUTH = {"Authorization": f"Bearer {TOKEN}"}
#: a 10" tablet (1280 x 800 physical pixels at device scale 1, e.g. 10.1" WXGA) in both orientations
SIZES = {"landscape": {"width": 1280, "height": 800}, "portrait": {"width": 800, "height": 1280}}
#: upper bound for the pages to notice a lost link: the link timeout plus the pages' 100 ms check
NOTICE_MS = 1000 * LINK_TIMEOUT_S + scaled(5000)

#: the tablet's value fields: all of them blank without a fresh status
BLANK_JS = """() => Array.from(document.querySelectorAll('.v')).map(e => [e.id, e.textContent.trim()])"""


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def start_mission(rig: Rig, path: str = "hall-a", route: str = "forward") -> None:
    r = httpx.post(rig.url + "/api/start", json={"path": path, "route": route}, headers=AUTH)
    assert r.status_code == 202, r.text


def covers_viewport(page, selector: str) -> bool:
    return page.evaluate("""sel => {
        const b = document.querySelector(sel).getBoundingClientRect();
        return b.x <= 0 && b.y <= 0 && b.right >= innerWidth && b.bottom >= innerHeight;
    }""", selector)


def hit(page, selector: str) -> str:
    """The id of the element (or its nearest ancestor with an id) a tap at ``selector``'s centre reaches."""
    return page.evaluate("""sel => {
        const b = document.querySelector(sel).getBoundingClientRect();
        let e = document.elementFromPoint(b.x + b.width / 2, b.y + b.height / 2);
        while (e && !e.id) e = e.parentElement;
        return e ? e.id : "";
    }""", selector)


def assert_no_link_screen(page, why: str) -> None:
    """Full-screen banner on top of everything, values blanked, every command disabled."""
    assert page.locator("#nolink").is_visible()
    assert covers_viewport(page, "#nolink")
    for sel in ("#start", "#cancel", "#map", "#v-push"):
        assert hit(page, sel) in ("nolink", "nolink-why", "nolink-age"), sel
    assert page.locator("#nolink-why").inner_text() == why
    assert page.locator("#state").inner_text() == "NO LINK"
    values = page.evaluate(BLANK_JS)
    assert len(values) >= 12 and all(v == "–" for _, v in values), values
    for sel in ("#start", "#reset", "#cancel", "#profile"):
        assert page.locator(sel).is_disabled(), sel
    for sel in ("#map-robot", "#map-target", "#map-trail", "#fault-card"):
        assert page.locator(sel).is_hidden(), sel
    assert page.evaluate("document.getElementById('progress-bar').style.width") in ("0", "0px", "0%")


# ------------------------------------------------------------------ lost link
@pytest.mark.parametrize("how", ["silent", "frozen", "server"])
def test_tablet_lost_link_screen(rig: Rig, page, how: str) -> None:
    """A loop that stops publishing, a status whose stamp stands still, a server that goes away: each one
    is the full-screen "no link", blank values and no commands, until fresh statuses return."""
    rig.reset(speed_m_s=0.1)
    open_tablet(page, rig.url)
    start_mission(rig)
    wait_state(page, "COMANIPULATING")
    page.wait_for_function("() => !document.getElementById('map-robot').classList.contains('hidden')")
    assert page.locator("#nolink").is_hidden() and page.locator("#cancel").is_enabled()
    start_id = rig.status()["last_command_result"]["id"]

    if how == "server":
        rig.stop_server()
    else:
        rig.hold(how)
    page.wait_for_function("() => document.body.dataset.link !== 'up'", timeout=NOTICE_MS)
    expected = "down" if how == "server" else "stale"
    assert page.evaluate("document.body.dataset.link") == expected
    assert_no_link_screen(page, "This screen is not connected to the robot." if how == "server"
                          else "The robot's status has stopped updating.")
    if how != "server":
        # a page opened meanwhile gets the server's last status: old news, so it shows "no link" too
        other = page.context.new_page()
        other.goto(rig.url + "/tablet")
        other.wait_for_function("() => document.body.dataset.ready === 'true'")
        other.wait_for_timeout(1000 * LINK_TIMEOUT_S + 500)
        assert other.evaluate("document.body.dataset.link") == "stale"
        assert_no_link_screen(other, "The robot's status has stopped updating.")
        other.close()
    # the buttons are disabled, and the page's own command path refuses too
    page.evaluate("command('cancel')")
    assert page.locator("#message").inner_text() == "No link to the robot: nothing was sent."
    shot(page, f"tablet-no-link-{how}", doc=how == "silent")

    if how == "server":
        rig.restart_server()
    else:
        rig.hold(None)
    page.wait_for_function("() => document.body.dataset.link === 'up'", timeout=scaled(30000))
    wait_state(page, "COMANIPULATING")
    assert page.locator("#nolink").is_hidden()
    assert page.locator("#v-path").inner_text() == "hall-a (forward, normal)"
    assert page.locator("#cancel").is_enabled() and page.locator("#profile").is_enabled()
    assert page.locator("#map-robot").is_visible()
    st = rig.status()
    assert st["state"] == "COMANIPULATING" and st["last_command_result"]["id"] == start_id  # nothing was sent


def test_projector_lost_link_is_a_neutral_no_guidance_screen(rig: Rig, browser) -> None:
    rig.reset(speed_m_s=0.1)
    ctx = browser.new_context(viewport={"width": 800, "height": 600})
    try:
        proj = ctx.new_page()
        proj.goto(rig.url + "/projector")
        proj.wait_for_function("() => document.body.dataset.link === 'up'")
        start_mission(rig)
        proj.wait_for_function("() => !document.getElementById('arrow').classList.contains('hidden')")
        assert proj.locator("#noguide").is_hidden()

        rig.hold("silent")
        proj.wait_for_function("() => document.body.dataset.link === 'stale'", timeout=NOTICE_MS)
        assert_no_guidance(proj, "the robot's status is not updating")
        late = ctx.new_page()               # opened while the loop is silent: gets one old status
        late.goto(rig.url + "/projector")
        late.wait_for_timeout(1000 * LINK_TIMEOUT_S + 500)
        assert late.evaluate("document.body.dataset.link") == "stale"
        assert_no_guidance(late, "the robot's status is not updating")
        shot(proj, "projector-no-guidance", doc=True)

        rig.hold(None)
        for pg in (proj, late):
            pg.wait_for_function("() => document.body.dataset.link === 'up'", timeout=scaled(30000))
            pg.wait_for_function("() => !document.getElementById('arrow').classList.contains('hidden')")
            assert pg.locator("#noguide").is_hidden() and pg.locator("#arrow").is_visible()
        shot(proj, "projector-arrow", doc=True)

        rig.stop_server()
        proj.wait_for_function("() => document.body.dataset.link === 'down'", timeout=NOTICE_MS)
        assert_no_guidance(proj, "no link to the robot")
        rig.restart_server()
        proj.wait_for_function("() => document.body.dataset.link === 'up'", timeout=scaled(30000))
        assert proj.locator("#arrow").is_visible()
    finally:
        ctx.close()


def assert_no_guidance(page, why: str) -> None:
    """Nothing of the guidance on the floor (arrow, movement, check, cross, distance): a grey screen."""
    assert page.locator("#noguide").is_visible() and page.locator("#guide").is_hidden()
    for sel in ("#arrow", "#movement", "#arrived", "#fault", "#distance"):
        assert not page.locator(sel).is_visible(), sel
    assert page.locator("#noguide-why").text_content() == why
    colours = page.evaluate("""() => Array.from(document.querySelectorAll('#noguide *'))
        .map(e => getComputedStyle(e)).map(s => [s.fill, s.stroke])""")
    for fill, stroke in colours:     # neutral: greys only (no yellow arrow, green check or red cross)
        for c in (fill, stroke):
            if c.startswith("rgb("):
                r, g, b = (int(v) for v in c[4:-1].split(","))
                assert r == g == b, c


# ------------------------------------------------------------------ map
def screen_centre(page, selector: str) -> tuple[float, float]:
    b = page.locator(selector).bounding_box()
    assert b is not None, selector
    return b["x"] + b["width"] / 2, b["y"] + b["height"] / 2


def test_map_shows_path_lane_robot_trail_and_next_target(rig: Rig, page) -> None:
    """Positions on the screen against the map frame, calibrated on the path's two end markers: the
    robot's footprint at the status pose, the next target at the next path pose (eq. 28 undone)."""
    ctrl = rig.reset()
    open_tablet(page, rig.url)
    page.select_option("#path", "hall-a")
    page.wait_for_function("() => document.getElementById('map-path').dataset.name === 'hall-a'")
    pts = [tuple(float(v) for v in p.split(",")) for p in page.get_attribute("#map-path", "points").split()]
    assert pts == [pytest.approx((x, -y)) for x, y in PATHS["hall-a"]]
    assert float(page.get_attribute("#map-lane", "stroke-width")) == pytest.approx(2 * LANE_DEFAULT_M)
    start_mission(rig)
    wait_state(page, "COMANIPULATING")
    page.wait_for_function("() => !document.getElementById('map-target').classList.contains('hidden')")

    (w0, w1) = PATHS["hall-a"][0], PATHS["hall-a"][-1]
    s0, s1 = screen_centre(page, "#map-start"), screen_centre(page, "#map-end")
    scale = math.dist(s0, s1) / math.dist(w0, w1)                      # px per metre
    # uniform scale, y up on the screen: the end marker's direction matches the map's
    assert math.atan2(-(s1[1] - s0[1]), s1[0] - s0[0]) == pytest.approx(
        math.atan2(w1[1] - w0[1], w1[0] - w0[0]), abs=0.02)

    def to_screen(x: float, y: float) -> tuple[float, float]:
        return s0[0] + scale * (x - w0[0]), s0[1] - scale * (y - w0[1])

    robot = screen_centre(page, "#map-footprint")
    assert math.dist(robot, to_screen(POSE[0], POSE[1])) < 2.0
    target = screen_centre(page, "#map-target")
    assert math.dist(target, to_screen(*PATHS["hall-a"][1])) < 2.0        # the fake's next pose, eq. 28 undone
    fp = rig.catalog
    assert float(page.get_attribute("#map-footprint", "width")) == pytest.approx(fp.footprint_length_m)
    assert float(page.get_attribute("#map-footprint", "height")) == pytest.approx(fp.footprint_width_m)
    yaw_deg = float(page.locator("#map-robot").get_attribute("data-yaw-deg"))
    assert yaw_deg == pytest.approx(math.degrees(POSE[2]), abs=1e-3)

    # the trail follows the robot on this mission
    with rig.loop.lock:
        ctrl.speed_m_s = 0.5
    page.wait_for_function("() => document.getElementById('map-trail').getAttribute('points').split(' ').length >= 5")
    trail = [tuple(float(v) for v in p.split(",")) for p in page.get_attribute("#map-trail", "points").split()]
    x, y, yaw = POSE
    for tx, ty in trail:          # the fake moves along its heading from POSE: every point on that ray
        along = (tx - x) * math.cos(yaw) + (-ty - y) * math.sin(yaw)
        across = -(tx - x) * math.sin(yaw) + (-ty - y) * math.cos(yaw)
        assert along >= -1e-3 and abs(across) < 2e-3
    shot(page, "tablet-map")


def test_route_and_lane_choice_show_on_the_map_before_start(rig: Rig, page) -> None:
    rig.reset()
    open_tablet(page, rig.url)
    page.select_option("#path", "hall-b")
    page.select_option("#route", "reverse")
    page.wait_for_function("() => document.getElementById('map-path').dataset.name === 'hall-b'")
    start = screen_centre(page, "#map-start")
    end = screen_centre(page, "#map-end")
    # reverse: the route starts at the path's last pose (left of its first: x -4 < 0)
    assert start[0] < end[0]
    page.fill("#lane", "0.8")
    assert float(page.get_attribute("#map-lane", "stroke-width")) == pytest.approx(1.6)


# ------------------------------------------------------------------ the daemon's defaults
def test_lane_and_profile_defaults_come_from_the_daemon(rig: Rig, page) -> None:
    ctrl = rig.reset()
    open_tablet(page, rig.url)
    cfg = httpx.get(rig.url + "/api/ui-config").json()
    assert page.input_value("#lane") == f"{LANE_DEFAULT_M:g}" == f"{cfg['default_lane_half_width_m']:g}"
    assert page.input_value("#profile") == cfg["default_profile"] == rig.catalog.default_profile
    assert f"default {LANE_DEFAULT_M:g}" in page.locator("#lane-label").inner_text()
    page.click("#start")
    wait_state(page, "COMANIPULATING")
    with rig.loop.lock:
        assert ctrl.lane_half_width_m == LANE_DEFAULT_M       # the daemon's default, not one the page made up
    st = rig.status()
    assert st["lane_half_width_m"] == LANE_DEFAULT_M


def test_forces_in_the_operators_words(rig: Rig, page) -> None:
    rig.reset()
    open_tablet(page, rig.url)
    start_mission(rig)
    wait_state(page, "COMANIPULATING")
    st = rig.status()
    fx = sum(f[0] for f in st["forces"].values())
    fy = sum(f[1] for f in st["forces"].values())
    assert fy == pytest.approx(1.0) and fx == pytest.approx(18.0)          # the fake's push: ahead, a little left
    page.wait_for_function("() => document.getElementById('v-push').textContent !== '–'")
    assert page.locator("#v-push").inner_text() == f"{math.hypot(fx, fy):.0f} N to the front"
    info = rig.catalog.profiles["normal"]
    assert page.locator("#v-push-hint").inner_text() == f"moving; full speed at {info.max_force_n:.0f} N"
    live = page.locator("#live").inner_text()
    assert "[" not in live and "fx" not in live                            # no triples up front
    page.click("#details-open")
    forces = page.locator("#d-forces").inner_text()
    assert "left" in forces and "9.5" in forces and "-11.0" in forces
    rows = page.eval_on_selector_all("#d-inputs tr", "rs => rs.map(r => [r.className, "
                                     "Array.from(r.cells).map(c => c.textContent)])")
    by_input = {cells[0]: (cls, cells[1:]) for cls, cells in rows[1:]}
    cls, (received, accepted, refused) = by_input["arm_link"]
    assert cls == "bad" and refused == "stale 3" and int(received) - int(accepted) == 3    # the fake's refusals
    assert by_input["pose_stream"][0] == "" and by_input["pose_stream"][1][2] == "none"
    assert "200 Hz" in page.locator("#d-loop").inner_text()


# ------------------------------------------------------------------ 10" tablet, both orientations
@pytest.mark.parametrize("orientation", list(SIZES))
def test_tablet_layout_on_a_10_inch_tablet(rig: Rig, browser, orientation: str) -> None:
    """No scrolling, no clipped or wrapped labels, the map, Start and Cancel on screen and not covered,
    touch targets of at least 44 px; carrying, then a fault, then the details."""
    size = SIZES[orientation]
    ctx = browser.new_context(viewport=size, has_touch=True)
    errors: list[str] = []
    try:
        page = ctx.new_page()
        page.on("pageerror", lambda exc: errors.append(str(exc)))
        ctrl = rig.reset(speed_m_s=0.3, follow_path=True)
        open_tablet(page, rig.url)
        start_mission(rig)
        wait_state(page, "COMANIPULATING")
        page.wait_for_function("() => document.getElementById('map-trail').getAttribute('points').split(' ').length"
                               " >= 8")
        check_layout(page, size, ("#start", "#cancel", "#map", "#state", "#v-push", "#v-next", "#profile", "#lane",
                                  "#band"))
        assert page.locator("#turn-cue").is_hidden()
        shot(page, f"tablet-{orientation}", doc=True)

        # the heading band holds the robot at a bend: "turn the part" in the header, everything still on screen
        with rig.loop.lock:
            ctrl.set_turn_cue("left")
        page.wait_for_function("() => document.getElementById('turn-cue').dataset.direction === 'left'")
        assert page.locator("#turn-cue").inner_text() == "⟲ Turn the part left"
        assert page.locator("#hint").inner_text() == "The robot waits: turn the part counter-clockwise."
        page.wait_for_function("() => (document.body.dataset.cues || '').split(',').includes('turn')")
        check_layout(page, size, ("#turn-cue", "#state", "#link", "#start", "#cancel", "#map", "#v-next", "#band",
                                  "#lane"))
        assert_apart(page, ("#state", "#turn-cue", "#hint", "#link", "#details-open", "#token-toggle"))
        assert_apart(page, ("#path", "#route", "#profile", "#lane", "#band", "#start", "#reset", "#message",
                            "#v-next"))
        with rig.loop.lock:
            ctrl.set_turn_cue("right")
        page.wait_for_function("() => document.getElementById('turn-cue').dataset.direction === 'right'")
        assert page.locator("#turn-cue").inner_text() == "⟳ Turn the part right"
        shot(page, f"tablet-turn-{orientation}")
        with rig.loop.lock:
            ctrl.set_turn_cue(None)
        page.wait_for_function("() => document.getElementById('turn-cue').classList.contains('hidden')")
        assert page.locator("#hint").inner_text() == "Push the part where you want to go."

        with rig.loop.lock:
            ctrl.inject_fault("DRIVE_FAULT", "drive node 2: EMCY 0x2310 (over-current), statusword 0x021F")
        wait_state(page, "FAULT")
        check_layout(page, size, ("#fault-card", "#fault-todo", "#reset", "#cancel", "#map"))
        shot(page, f"tablet-fault-{orientation}", doc=orientation == "portrait")
        page.click("#fault-details")
        check_layout(page, size, ("#details-close", "#d-faults", "#cancel"))
        assert "0x2310" in page.locator("#d-faults").inner_text()
        shot(page, f"tablet-details-{orientation}", doc=orientation == "landscape")
    finally:
        ctx.close()
    assert errors == []


def assert_apart(page, selectors: tuple[str, ...]) -> None:
    """The visible ones of these elements do not overlap on the screen (1 px of slack)."""
    boxes = [(sel, page.locator(sel).bounding_box()) for sel in selectors if page.locator(sel).is_visible()]
    for i, (a, ba) in enumerate(boxes):
        for b, bb in boxes[i + 1:]:
            assert ba is not None and bb is not None
            overlap_x = min(ba["x"] + ba["width"], bb["x"] + bb["width"]) - max(ba["x"], bb["x"])
            overlap_y = min(ba["y"] + ba["height"], bb["y"] + bb["height"]) - max(ba["y"], bb["y"])
            assert overlap_x <= 1 or overlap_y <= 1, f"{a} overlaps {b}: {ba} {bb}"


def check_layout(page, size: dict[str, int], visible: tuple[str, ...]) -> None:
    dims = page.evaluate("() => [document.documentElement.scrollWidth, document.documentElement.scrollHeight]")
    assert dims[0] <= size["width"] and dims[1] <= size["height"], f"the page scrolls: {dims} in {size}"
    for sel in visible:
        b = page.locator(sel).bounding_box()
        assert b is not None and b["width"] > 0, sel
        assert b["x"] >= 0 and b["y"] >= 0 and b["x"] + b["width"] <= size["width"] + 0.5 \
            and b["y"] + b["height"] <= size["height"] + 0.5, f"{sel} off screen: {b}"
        target = hit(page, sel)
        inside = page.evaluate("([sel, id]) => document.querySelector(sel).contains(document.getElementById(id)) "
                               "|| document.getElementById(id).contains(document.querySelector(sel))", [sel, target])
        assert inside, f"{sel} is covered by #{target}"
    for sel in ("#start", "#reset", "#cancel", "#path", "#route", "#profile", "#lane", "#band", "#details-open"):
        b = page.locator(sel).bounding_box()
        assert b is not None and b["height"] >= 44 and b["width"] >= 44, f"{sel} too small to tap: {b}"
    m = page.locator("#map").bounding_box()
    assert m is not None and m["width"] >= 300 and m["height"] >= 240, f"map too small: {m}"
    # every label and its value on one line, apart (no "Loop200 Hz"), nothing cut off
    rows = page.evaluate("""() => Array.from(document.querySelectorAll('.row'))
        .filter(r => r.offsetParent !== null).map(r => {
            const [a, b] = r.children; const ra = a.getBoundingClientRect(), rb = b.getBoundingClientRect();
            return {label: a.textContent, gap: rb.left - ra.right, dy: Math.abs(ra.top - rb.top),
                    cut: b.scrollWidth > b.clientWidth + 1 || a.scrollWidth > a.clientWidth + 1};
        })""")
    for r in rows:
        assert r["gap"] >= 8 and r["dy"] < 8 and not r["cut"], r
    header = page.locator("header").first.bounding_box()
    assert header is not None and header["height"] <= 80, f"the header wraps: {header}"

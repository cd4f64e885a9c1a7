"""The surgeon's page in Debian's Chromium, driven by Playwright (loopback only)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
from helpers import wait_for

from app.console.factory import build_console
from app.console.harness import CHROMIUM_ARGS, PAGE_TIMEOUT_MS, chromium_path, serving
from app.console.messages import parse_command
from robot.params import load
from servo.scenarios.schema import load_scenario

pytestmark = pytest.mark.long_file(busy_s=180)  # Chromium pages against serve

# a wait for what the page makes happen (its input reaching the loop, its drawing), or for
# the console to be ready (its tag overlay's first search): bounded like any Playwright
# action (PAGE_TIMEOUT_MS), since a starved machine is slow, not wrong
PAGE_WAIT_S = PAGE_TIMEOUT_MS / 1000


@contextmanager
def _serving(loop, **options) -> Iterator[str]:
    """``serving``, and on the way out the pages' connects and WebSocket closes (with their
    codes) from the audit trail: pytest shows them when a test fails, so a page that lost
    its lease says how its connection ended."""
    try:
        with serving(loop, **options) as url:
            yield url
    finally:
        for e in loop.audit.entries():
            if "connected" in e.text or "WebSocket closed" in e.text:
                print(f"audit {e.t:.1f} s {e.client}: {e.text}")


@pytest.fixture()
def console_url():
    console = build_console(load(), load_scenario("static"))
    with _serving(console.loop) as url:
        yield url, console.loop


@pytest.fixture(scope="module")
def browser():
    """One Chromium for the module (a launch costs seconds, many on a busy machine); each
    test gets a fresh context: its own storage, cookies and page."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


@pytest.fixture()
def page(browser):
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    pg = context.new_page()
    pg.set_default_timeout(PAGE_TIMEOUT_MS)
    yield pg
    context.close()


def _telemetry(loop) -> dict:
    return loop.snapshot().telemetry


class ServoWatch:
    """What the servo did while a test waited for it (polled with the wait): the mode and
    the error whenever either changed, so a wait that fails says whether the loop paused,
    stopped ticking or kept servoing without converging."""

    def __init__(self, loop) -> None:
        self.loop = loop
        self.trace: list[tuple[float, str, float | None, int]] = []
        self.t0 = time.monotonic()

    def error_px(self) -> float | None:
        e = _telemetry(self.loop).get("error_px")
        mode, ticks = str(self.loop.mode), self.loop.ticks
        last = self.trace[-1] if self.trace else None
        rounded = None if e is None else round(e, 1)
        if last is None or (last[1], last[2]) != (mode, rounded):
            self.trace.append((round(time.monotonic() - self.t0, 2), mode, rounded, ticks))
        return e

    def servoed(self, within_px: float) -> bool:
        return self.loop.mode == "SERVO" and (self.error_px() or 1e9) < within_px

    def servoed_or_left(self, within_px: float) -> bool:
        """Converged, or SERVO entered and left (a watchdog paused it): either ends a wait,
        so that a pause fails at once with its trace rather than at the wait's end."""
        converged = self.servoed(within_px)
        left = any(m == "SERVO" for _, m, _, _ in self.trace) and self.loop.mode != "SERVO"
        return converged or left

    def __str__(self) -> str:
        loop = self.loop
        since = time.monotonic() - loop.tick_started_at
        events = [(round(e["t"], 2), e["text"]) for e in _telemetry(loop)["events"]]
        return (
            f"mode {loop.mode}, {loop.ticks} ticks, the last begun {since:.2f} s ago, "
            f"{loop.missed} missed; (t, mode, error, ticks) {self.trace[:12]} ... "
            f"{self.trace[-6:]}; events {events}"
        )


def _has_control(page) -> None:
    """The page claimed the free lease on connect: it may command."""
    page.wait_for_function("document.getElementById('lease').textContent === 'you have control'")


def _canvas(page, sel: str = "#cam-inner") -> np.ndarray:
    # the camera canvases show their image through a bitmaprenderer: copy it to read it
    data = page.evaluate(f"""() => {{ const c = document.querySelector('{sel}');
        const copy = document.createElement('canvas'); copy.width = c.width;
        copy.height = c.height; copy.getContext('2d').drawImage(c, 0, 0);
        return Array.from(copy.getContext('2d').getImageData(0, 0, c.width, c.height).data
        .filter((_, i) => i % 97 === 0)); }}""")
    return np.array(data, float)


def test_page_loads_and_the_image_changes(console_url, page) -> None:
    url, _ = console_url
    page.goto(url)
    page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
    assert wait_for(lambda: _canvas(page).max() > 0, PAGE_WAIT_S)
    a = _canvas(page)
    shown = page.evaluate("state.frames")  # two more frames, however long a busy machine takes
    page.wait_for_function(f"state.frames >= {shown + 2}")
    assert wait_for(
        lambda: np.abs(_canvas(page) - a).mean() > 0.0, PAGE_WAIT_S
    )  # live (noise at least)
    page.wait_for_function("document.getElementById('mode').textContent === 'HOLD'")


def _click_until_servoed(loop, page, x: float, y: float, clicks: int = 5) -> None:
    """Click (x, y) until the servo holds the tag within 30 px. Three late camera frames in a
    row pause SERVO (servo.toml ``camera_stale_max``: the camera watchdog), and on a starved
    machine the simulated camera's renderer, below the loop's priority, may be late that long:
    the surgeon clicks again, and so does this. Any other pause fails, with the events."""

    def events() -> list[tuple[float, str]]:
        return [(e["t"], e["text"]) for e in _telemetry(loop)["events"]]

    watch = ServoWatch(loop)

    def servoed() -> bool:
        return watch.servoed(30.0)

    def late_frame_since(before: set[tuple[float, str]]) -> bool:
        return any("camera frame" in e[1] for e in events() if e not in before)

    for _ in range(clicks):
        before = set(events())
        page.mouse.click(x, y)
        assert wait_for(lambda b=before: servoed() or late_frame_since(b), PAGE_WAIT_S), str(watch)
        if servoed():
            return
    raise AssertionError(f"{clicks} clicks, each paused for a late camera frame: {watch}")


def test_click_on_a_tag_servos_it_then_estop_latches(console_url, page) -> None:
    url, loop = console_url
    page.goto(url)
    _has_control(page)
    assert wait_for(lambda: len(_telemetry(loop).get("detections", [])) == 6, PAGE_WAIT_S)
    tag = _telemetry(loop)["detections"][0]
    box = page.locator("#cam-inner").bounding_box()
    scale = box["width"] / 710
    _click_until_servoed(
        loop, page, box["x"] + tag["centre"][0] * scale, box["y"] + tag["centre"][1] * scale
    )
    page.keyboard.press(" ")  # the E-STOP key
    assert wait_for(lambda: loop.mode == "ESTOP", PAGE_WAIT_S)
    q = loop.driver.read_state().setpoint.copy()
    time.sleep(0.5)
    assert np.array_equal(loop.driver.read_state().setpoint, q)  # no motion
    page.mouse.click(box["x"] + tag["centre"][0] * scale, box["y"] + tag["centre"][1] * scale)
    time.sleep(0.3)
    assert loop.mode == "ESTOP"  # latched
    page.wait_for_function("document.getElementById('mode').textContent === 'ESTOP'")


def test_keyboard_teleop_moves_the_robot(console_url, page) -> None:
    url, loop = console_url
    page.goto(url)
    _has_control(page)
    page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
    q0 = loop.driver.read_state().setpoint.copy()
    page.keyboard.down("Shift")
    page.keyboard.down("ArrowUp")
    moved = wait_for(
        lambda: np.abs(loop.driver.read_state().setpoint - q0).max() > 1e-5, PAGE_WAIT_S
    )
    page.keyboard.up("ArrowUp")
    page.keyboard.up("Shift")
    assert moved
    assert any("HOLD -> TELEOP" in e.text for e in loop.audit.entries())


def test_browser_chords_move_nothing(console_url, page) -> None:
    """Ctrl (the old deadman) with a motion key is a browser shortcut, never motion."""
    url, loop = console_url
    page.goto(url)
    _has_control(page)
    assert "Shift" in page.inner_text("#keyhint")
    q0 = loop.driver.read_state().setpoint.copy()
    page.keyboard.down("Control")
    page.keyboard.down("ArrowUp")
    time.sleep(0.5)
    page.keyboard.up("ArrowUp")
    page.keyboard.up("Control")
    assert np.abs(loop.driver.read_state().setpoint - q0).max() < 1e-9


def test_gamepad_without_deadman_moves_nothing(console_url, page) -> None:
    url, loop = console_url
    page.add_init_script("""
        const pad = { id: 'emulated stick', connected: true, axes: [0.9, -0.9, 0, 0.8],
                      buttons: Array.from({length: 12}, () => ({ pressed: false, value: 0 })) };
        navigator.getGamepads = () => [pad];
        window.__pad = pad;
    """)
    page.goto(url)
    _has_control(page)
    page.wait_for_function("document.getElementById('gamepad').textContent === 'emulated stick'")
    q0 = loop.driver.read_state().setpoint.copy()
    time.sleep(1.0)
    assert loop.mode == "HOLD"
    assert np.array_equal(loop.driver.read_state().setpoint, q0)
    page.evaluate("window.__pad.buttons[0] = { pressed: true, value: 1 }")  # deadman held
    assert wait_for(lambda: loop.mode == "TELEOP", PAGE_WAIT_S)
    assert wait_for(
        lambda: np.abs(loop.driver.read_state().setpoint - q0).max() > 1e-5, PAGE_WAIT_S
    )


def test_replay_seek_changes_the_image_and_the_3d_pose(page, tmp_path) -> None:
    from app.console.harness import free_port
    from app.console.link import LocalLink
    from app.console.scene3d import Scene3D
    from app.console.sessions_api import Recording, Replays
    from sessions.library import SessionLibrary

    params, scenario = load(), load_scenario("static")
    console = build_console(params, scenario)
    loop = console.loop
    recording = Recording(loop, SessionLibrary(tmp_path), lambda note: {"scenario": "static"})
    replays = Replays(recording.library)
    scene = Scene3D(LocalLink(loop), params, console.world, loop.config.scene, port=free_port())
    scene.replay_source = replays.active_replay
    try:
        with _serving(loop, recording=recording, replays=replays) as url:
            assert wait_for(lambda: len(_telemetry(loop).get("detections", [])) == 6, PAGE_WAIT_S)
            recording.start("replay test")
            tag = _telemetry(loop)["detections"][0]
            loop.submit(
                parse_command({"type": "click", "x": tag["centre"][0], "y": tag["centre"][1]})
            )
            # the robot servos until the tag is centred: the image and the pose change (a
            # wait for that, not a sleep: a first solve in a fresh process takes seconds)
            watch = ServoWatch(loop)
            capture_px = loop.servo.scenario.capture_px
            wait_for(lambda: watch.servoed_or_left(capture_px), PAGE_WAIT_S)
            assert watch.servoed(capture_px), str(watch)
            recording.stop()
            loop.submit(parse_command({"type": "hold"}))
            assert wait_for(lambda: loop.mode == "HOLD", PAGE_WAIT_S)
            page.goto(url)
            # a command sent before the page's WebSocket is open is not sent (the page says
            # so): a busy machine may take seconds to connect
            page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
            page.click("#sessions-panel summary")  # a folded panel
            page.click("#sessions-refresh")
            page.locator("[data-open]").first.click()
            page.wait_for_selector("#replay-bar:not([hidden])")
            assert "REPLAY" in page.inner_text("#replay-banner")

            def seek(frac: float) -> tuple[np.ndarray, str, np.ndarray]:
                page.evaluate(
                    """(f) => { const s = document.getElementById('replay-seek');
                    s.value = (Number(s.max) * f).toFixed(2);
                    s.dispatchEvent(new Event('change')); }""",
                    frac,
                )
                want = frac * float(page.get_attribute("#replay-seek", "max"))
                page.wait_for_function(
                    """(w) => Math.abs(parseFloat(
                        document.getElementById('replay-time').textContent) - w) < 0.11""",
                    arg=want,
                )
                time.sleep(0.4)  # the frame at that time arrives and is drawn
                scene.update(with_images=False)
                return _canvas(page), page.inner_text("#replay-pose"), scene.shown_q.copy()

            img0, pose0, q0 = seek(0.0)
            img1, pose1, q1 = seek(1.0)
            # the frame at the end arrives and is drawn (later on a busy machine)
            changed = wait_for(
                lambda: np.abs(img0 - _canvas(page)).mean() > 1.0, PAGE_WAIT_S, poll=0.2
            )
            assert changed, np.abs(img0 - img1).mean()
            assert pose0 != pose1 and np.abs(q0 - q1).max() > 1e-5
            # a replay is read-only: a click on a tag in it does not servo the live robot
            box = page.locator("#cam-inner").bounding_box()
            scale = box["width"] / 710
            tag = _telemetry(loop)["detections"][0]["centre"]
            page.mouse.click(box["x"] + tag[0] * scale, box["y"] + tag[1] * scale)
            time.sleep(0.3)
            assert loop.mode == "HOLD"
            page.click("#replay-close")
            page.wait_for_selector("#replay-bar", state="hidden")
    finally:
        scene.server.stop()


def test_the_scene_is_embedded_under_the_other_loopback_name(page) -> None:
    """127.0.0.1 <-> localhost: another site, so the scene's WebGL runs in its own renderer
    process and never stalls the camera views; the scene comes through /viser/<token>/ and
    the page still gets its frames."""
    from app.console.viser_proxy import SceneUpstream

    console = build_console(load(), load_scenario("static"))
    port = 9  # nothing listens there: only the iframe's address is checked
    with _serving(console.loop, scene=SceneUpstream(port, "key")) as url:
        page.goto(url)
        page.wait_for_function("document.getElementById('scene').src !== ''")
        token, backend = url.split("token=")[1], url.split("/?")[0]
        expected = f"{backend.replace('127.0.0.1', 'localhost')}/viser/{token}/"
        assert page.evaluate("document.getElementById('scene').src") == expected
        page.wait_for_function("(state.frames || 0) > 5")


PAD = """
    const pad = { id: 'flight stick 0x1234', connected: true, axes: [0.3, 0, 0, 0, 0],
                  buttons: Array.from({length: 12}, () => ({ pressed: false, value: 0 })) };
    navigator.getGamepads = () => [pad];
    window.__pad = pad;
"""


def test_gamepad_mapping_is_learned_calibrated_and_kept_per_device(console_url, page) -> None:
    url, loop = console_url
    page.add_init_script(PAD)
    page.goto(url)
    _has_control(page)
    page.wait_for_function("document.getElementById('gamepad').textContent.includes('flight')")
    page.click("#pad-panel summary")
    # this worn stick rests at +0.3 on its x axis: above the deadzone, it would drift
    page.click("#pad-centre")
    # learn: the operator is asked to push "up"; this stick reports that on axis 4, positive
    page.click("[data-learn='y']")
    page.wait_for_function("padState.rest !== null")  # the rest pose is taken first
    page.evaluate("window.__pad.axes[4] = 0.9")
    page.wait_for_function("document.getElementById('map-y').value === '4'")
    assert page.is_checked("#inv-y")  # up must come out as +y: positive raw is inverted
    page.evaluate("window.__pad.axes[4] = 0")
    page.click("[data-learn='dm']")
    page.wait_for_function("padState.rest !== null")
    page.evaluate("window.__pad.buttons[7] = { pressed: true, value: 1 }")
    page.wait_for_function("document.getElementById('map-dm').value === '7'")
    time.sleep(0.3)
    q0 = loop.driver.read_state().setpoint.copy()
    time.sleep(1.0)  # deadman held, stick at rest: nothing moves
    assert np.array_equal(loop.driver.read_state().setpoint, q0)
    page.evaluate("window.__pad.axes[4] = 0.9")  # now push up: the robot moves
    assert wait_for(
        lambda: np.abs(loop.driver.read_state().setpoint - q0).max() > 1e-5, PAGE_WAIT_S
    )
    page.evaluate("window.__pad.axes[4] = 0; window.__pad.buttons[7] = {pressed: false, value: 0}")
    # the mapping belongs to this device: a reload brings it back
    page.reload()
    page.wait_for_function("document.getElementById('gamepad').textContent.includes('flight')")
    assert page.input_value("#map-y") == "4" and page.input_value("#map-dm") == "7"
    assert page.is_checked("#inv-y")
    saved = page.evaluate("JSON.parse(localStorage.getItem('microneuro.pad.flight stick 0x1234'))")
    assert saved["centre"][0] == pytest.approx(0.3)


def test_right_click_sets_the_desired_point(console_url, page) -> None:
    url, loop = console_url
    page.goto(url)
    _has_control(page)
    box = page.locator("#cam-inner").bounding_box()
    scale = 710 / box["width"]  # canvas pixels per CSS pixel
    page.mouse.click(box["x"] + 200 / scale, box["y"] + 300 / scale, button="right")
    assert wait_for(lambda: np.allclose(loop.state.desired_px, [200, 300], atol=2), PAGE_WAIT_S)
    assert loop.mode == "HOLD"  # a right-click starts nothing
    page.click("#desired-centre")
    assert wait_for(lambda: np.allclose(loop.state.desired_px, loop.model.centre), PAGE_WAIT_S)


@pytest.mark.parametrize("size", [(1600, 1000), (1920, 1080)])
def test_the_console_fits_one_screen(console_url, page, size) -> None:
    """The inner image (the largest view), the sheath camera, the 3-D scene, the mode banner
    and E-STOP lie inside the window with no scrolling."""
    url, _ = console_url
    page.set_viewport_size({"width": size[0], "height": size[1]})
    page.goto(url)
    page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
    boxes = {
        sel: page.locator(sel).bounding_box()
        for sel in ("#cam-inner", "#cam-sheath", "#scene", "#mode", "#estop", "#status")
    }
    for sel, b in boxes.items():
        assert b is not None and b["width"] > 0, sel
        assert b["x"] >= 0 and b["y"] >= 0, (sel, b)
        assert b["x"] + b["width"] <= size[0] + 1 and b["y"] + b["height"] <= size[1] + 1, (
            sel,
            b,
        )
    inner, sheath = boxes["#cam-inner"], boxes["#cam-sheath"]
    assert inner["width"] * inner["height"] > 2 * sheath["width"] * sheath["height"]
    assert boxes["#scene"]["height"] > 250
    assert page.evaluate("document.documentElement.scrollHeight") <= size[1]


def test_insertion_into_the_wall_is_stopped_and_the_page_says_so(page) -> None:
    """Holding Shift+W (insertion) in the biopsy phantom: the status table's distance to the
    wall turns red with the fixture's reason, and the robot stays out of the tissue; the
    header's "Retract to safe" backs it out until the tip is clear of the margin again."""
    console = build_console(load(), load_scenario("biopsy"))
    with _serving(console.loop) as url:
        page.goto(url)
        _has_control(page)
        page.keyboard.down("Shift")
        page.keyboard.down("w")
        try:
            page.wait_for_selector("#status tr.alarm")
            row = page.inner_text("#status tr.alarm")
            assert "distance to wall" in row and "IN TISSUE" not in row
            # the cut shows while a step is being cut: wait for it (a starved page's input,
            # and so the cutting, comes in bursts), do not sample one moment
            page.wait_for_function(
                "document.getElementById('status').textContent"
                ".includes('tip at the ventricle wall')"
            )
        finally:
            page.keyboard.up("w")
            page.keyboard.up("Shift")
        page.click("#retract")
        page.wait_for_function(
            "document.getElementById('events').textContent.includes('retract to safe done')"
        )
        assert console.loop.mode == "HOLD"
        assert "could not clear the wall" not in page.inner_text("#events")
        anatomy = console.loop.config.servo.anatomy
        setpoint = console.loop.driver.read_state().setpoint
        assert console.loop.clearance.at(setpoint).tip_m * 1e3 >= anatomy.wall_margin_mm


def test_a_command_with_no_connection_is_not_sent_and_the_page_says_so(page) -> None:
    """The console goes away under a connected page: the page says it is retrying and shows
    nothing as live (the mode banner, the lease, the dimmed images and figures), and an E-STOP
    pressed meanwhile is reported as not sent (the surgeon must know), not dropped."""
    console = build_console(load(), load_scenario("static"))
    with _serving(console.loop) as url:
        page.goto(url)
        page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
    page.wait_for_function("document.getElementById('conn').textContent.includes('retrying')")
    page.click("#estop")
    page.click("#estop")  # twice: said once
    page.wait_for_function(
        "document.getElementById('events').textContent"
        ".includes('not connected: estop was not sent')"
    )
    text = page.inner_text("#events")
    assert text.count("estop was not sent") == 1, text
    # nothing on the page claims to be live: the banner says why, the lease is not "yours"
    assert page.inner_text("#mode") == "NO CONNECTION"
    assert page.inner_text("#lease") == "not connected"
    assert page.evaluate("document.body.classList.contains('not-live')")

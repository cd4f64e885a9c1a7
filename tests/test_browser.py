"""The surgeon's page in Debian's Chromium, driven by Playwright (loopback only): the image,
a click that servos, replay, the embedded scene, the layout, the wall and a lost connection.
The input devices' tests are tests/test_browser_input.py; the rig is tests/browser_rig.py."""

from __future__ import annotations

import time

import numpy as np
import pytest
from browser_rig import PAGE_WAIT_S, ServoWatch, canvas, has_control, serving_audited, telemetry
from helpers import wait_for

from app.console.factory import build_console
from app.console.messages import parse_command
from robot.params import load
from servo.scenarios.schema import load_scenario

pytestmark = pytest.mark.long_file(busy_s=120)  # Chromium pages against serve


def test_page_loads_and_the_image_changes(console_url, page) -> None:
    url, _ = console_url
    page.goto(url)
    page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
    assert wait_for(lambda: canvas(page).max() > 0, PAGE_WAIT_S)
    a = canvas(page)
    shown = page.evaluate("state.frames")  # two more frames, however long a busy machine takes
    page.wait_for_function(f"state.frames >= {shown + 2}")
    assert wait_for(
        lambda: np.abs(canvas(page) - a).mean() > 0.0, PAGE_WAIT_S
    )  # live (noise at least)
    page.wait_for_function("document.getElementById('mode').textContent === 'HOLD'")


def _click_until_servoed(loop, page, x: float, y: float, clicks: int = 5) -> None:
    """Click (x, y) until the servo holds the tag within 30 px. Three late camera frames in a
    row pause SERVO (servo.toml ``camera_stale_max``: the camera watchdog), and on a starved
    machine the simulated camera's renderer, below the loop's priority, may be late that long:
    the surgeon clicks again, and so does this. Any other pause fails, with the events."""

    def events() -> list[tuple[float, str]]:
        return [(e["t"], e["text"]) for e in telemetry(loop)["events"]]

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
    has_control(page)
    assert wait_for(lambda: len(telemetry(loop).get("detections", [])) == 6, PAGE_WAIT_S)
    tag = telemetry(loop)["detections"][0]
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
        with serving_audited(loop, recording=recording, replays=replays) as url:
            assert wait_for(lambda: len(telemetry(loop).get("detections", [])) == 6, PAGE_WAIT_S)
            recording.start("replay test")
            tag = telemetry(loop)["detections"][0]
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
                return canvas(page), page.inner_text("#replay-pose"), scene.shown_q.copy()

            img0, pose0, q0 = seek(0.0)
            img1, pose1, q1 = seek(1.0)
            # the frame at the end arrives and is drawn (later on a busy machine)
            changed = wait_for(
                lambda: np.abs(img0 - canvas(page)).mean() > 1.0, PAGE_WAIT_S, poll=0.2
            )
            assert changed, np.abs(img0 - img1).mean()
            assert pose0 != pose1 and np.abs(q0 - q1).max() > 1e-5
            # a replay is read-only: a click on a tag in it does not servo the live robot
            box = page.locator("#cam-inner").bounding_box()
            scale = box["width"] / 710
            tag = telemetry(loop)["detections"][0]["centre"]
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
    with serving_audited(console.loop, scene=SceneUpstream(port, "key")) as url:
        page.goto(url)
        page.wait_for_function("document.getElementById('scene').src !== ''")
        token, backend = url.split("token=")[1], url.split("/?")[0]
        expected = f"{backend.replace('127.0.0.1', 'localhost')}/viser/{token}/"
        assert page.evaluate("document.getElementById('scene').src") == expected
        page.wait_for_function("(state.frames || 0) > 5")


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
    with serving_audited(console.loop) as url:
        page.goto(url)
        has_control(page)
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
    with serving_audited(console.loop) as url:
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

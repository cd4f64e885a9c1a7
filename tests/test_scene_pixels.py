"""The 3-D scene's pixels in Debian's Chromium, through the real serve and its /viser proxy.
A browser of its own, launched fresh (test_browser.py's pages share one; a software-rendered
WebGL scene after a dozen other pages drew nothing in four minutes on a busy machine)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import cv2
import numpy as np
import pytest

from app.console.harness import CHROMIUM_ARGS, PAGE_TIMEOUT_MS, chromium_path, serve_process

if TYPE_CHECKING:
    from playwright.sync_api import CDPSession

pytestmark = pytest.mark.long_file(busy_s=480)  # its own Chromium, a software-rendered scene


def _largest_blob(png: bytes, hue: int, saturation_min: int = 120) -> int:
    """Pixels of the largest connected patch of one hue (OpenCV's 0-180 scale) in a PNG."""

    hsv = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), 40)
    mask = (np.abs(hsv[..., 0].astype(int) - hue) <= 6) & (hsv[..., 1] > saturation_min)
    mask &= hsv[..., 2] > 90
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8))
    return int(stats[1:, cv2.CC_STAT_AREA].max()) if n > 1 else 0


def _within_screenshots(seen: Callable[[], bool], screenshots: int = 240) -> bool:
    """Whether ``seen`` (which takes a screenshot) holds within so many screenshots, 1 s
    apart: a bound counted in the page's frames, whatever the machine's load."""
    for _ in range(screenshots):
        if seen():
            return True
        time.sleep(1.0)
    return False


def _button_centre(scene_session: CDPSession, label: str) -> tuple[float, float] | None:
    """The centre of the scene's button ``label`` in the scene frame's own pixels, asked of
    the frame's renderer through its DevTools session. A locator's ``evaluate`` first adopts
    the button into the frame's main world, and beside two CPU-bound processes and the Ray
    sweep that adoption once waited out its 240 s on a button found visible; this is one
    ``Runtime.evaluate`` in the frame's process."""
    script = f"""(() => {{
        const b = [...document.querySelectorAll("button")]
            .find(e => e.textContent.trim() === {json.dumps(label)});
        if (!b) return null;
        const r = b.getBoundingClientRect();
        return [r.x + r.width / 2, r.y + r.height / 2];
    }})()"""
    reply = scene_session.send("Runtime.evaluate", {"expression": script, "returnByValue": True})
    value = reply["result"].get("value")
    return None if value is None else (float(value[0]), float(value[1]))


SHEATH_HUE = 101  # scene3d.ROBOT_COLOURS["sheath"] (0, 170, 255), lit: 200 degrees


def test_the_scene_shows_the_robot_in_view_at_both_screen_sizes(tmp_path) -> None:
    """The 3-D scene, through the real serve and its /viser proxy, at 1600x1000 and
    1920x1080: the robot's bending sheath is a visible patch of its own colour (read on the
    pixels, not the DOM), and the "Follow tip" preset brings it closer."""
    from playwright.sync_api import sync_playwright

    scene_args = ("--scenario", "biopsy", "--sessions-dir", str(tmp_path))
    with serve_process(*scene_args) as (_, url), sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
        context = browser.new_context(viewport={"width": 1600, "height": 1000})
        page = context.new_page()
        page.set_default_timeout(PAGE_TIMEOUT_MS)
        page.goto(url)
        scene = page.locator("#scene")

        def sheath_px(saturation_min: int = 120) -> int:
            # a software-rendered frame can take a minute on a machine busy with other work
            png = page.screenshot(clip=scene.bounding_box(), timeout=240_000)
            return _largest_blob(png, SHEATH_HUE, saturation_min)

        for width, height in ((1600, 1000), (1920, 1080)):  # one page: the scene loads once
            page.set_viewport_size({"width": width, "height": height})
            box = scene.bounding_box()
            assert box is not None and box["x"] + box["width"] <= width
            assert box["y"] + box["height"] <= height
            floor = 0.0025 * box["width"] * box["height"]  # a patch, not a few stray pixels
            # the scene fades in once viser's client has its backlog (slow on software GL):
            # counted in screenshots (each waits for a drawn frame), not in seconds
            shown = _within_screenshots(lambda f=floor: sheath_px() > f)
            assert shown, (width, sheath_px(), floor)
        # seen close, through a translucent ventricle, the sheath is paler: a looser mask
        overview = sheath_px(60)
        # a real mouse click where the button shows (the page zooms the scene to fit, which
        # Playwright's own click misplaces)
        session = context.new_cdp_session(scene.element_handle().content_frame())
        centre = _button_centre(session, "Follow tip")
        assert centre is not None, "no Follow tip button in the scene's panel"
        zoom = float(scene.evaluate("f => f.style.zoom || '1'", timeout=240_000))
        page.mouse.click(box["x"] + centre[0] * zoom, box["y"] + centre[1] * zoom)
        assert _within_screenshots(lambda: sheath_px(60) > 3 * overview), overview
        browser.close()

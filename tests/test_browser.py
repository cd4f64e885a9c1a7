"""The surgeon's page in Debian's Chromium, driven by Playwright (loopback only)."""

from __future__ import annotations

import shutil
import socket
import threading
import time

import numpy as np
import pytest

from app.console.factory import build_console
from app.console.server import create_app
from robot.params import load
from servo.scenarios.schema import load_scenario

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def console_url():
    import uvicorn

    console = build_console(load(), load_scenario("static"))
    port = _free_port()
    server = uvicorn.Server(
        uvicorn.Config(create_app(console.loop), host="127.0.0.1", port=port, log_level="warning")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    console.loop.start()
    thread.start()
    for _ in range(100):
        if server.started:
            break
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}/", console.loop
    server.should_exit = True
    thread.join(timeout=5)
    console.loop.stop()


@pytest.fixture()
def page():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        pg = browser.new_page(viewport={"width": 1400, "height": 1000})
        yield pg
        browser.close()


def _telemetry(loop) -> dict:
    return loop.snapshot().telemetry


def _wait(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return False


def _canvas(page, sel: str = "#cam-inner") -> np.ndarray:
    data = page.evaluate(f"""() => {{ const c = document.querySelector('{sel}');
        return Array.from(c.getContext('2d').getImageData(0, 0, c.width, c.height).data
        .filter((_, i) => i % 97 === 0)); }}""")
    return np.array(data, float)


def test_page_loads_and_the_image_changes(console_url, page) -> None:
    url, _ = console_url
    page.goto(url)
    page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
    assert _wait(lambda: _canvas(page).max() > 0, 10)
    a = _canvas(page)
    time.sleep(0.5)
    b = _canvas(page)
    assert np.abs(a - b).mean() > 0.0  # live frames (sensor noise at least)
    assert page.inner_text("#mode") == "HOLD"


def test_click_on_a_tag_servos_it_then_estop_latches(console_url, page) -> None:
    url, loop = console_url
    page.goto(url)
    assert _wait(lambda: len(_telemetry(loop).get("detections", [])) == 6, 10)
    tag = _telemetry(loop)["detections"][0]
    box = page.locator("#cam-inner").bounding_box()
    scale = box["width"] / 710
    page.mouse.click(box["x"] + tag["centre"][0] * scale, box["y"] + tag["centre"][1] * scale)
    assert _wait(lambda: loop.mode == "SERVO", 5)
    assert _wait(lambda: (_telemetry(loop).get("error_px") or 1e9) < 30.0, 15)
    page.keyboard.press(" ")  # the E-STOP key
    assert _wait(lambda: loop.mode == "ESTOP", 3)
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
    page.wait_for_function("document.getElementById('conn').textContent === 'connected'")
    q0 = loop.driver.read_state().setpoint.copy()
    page.keyboard.down("Control")
    page.keyboard.down("ArrowUp")
    time.sleep(1.0)
    page.keyboard.up("ArrowUp")
    page.keyboard.up("Control")
    assert loop.mode == "TELEOP"
    assert np.abs(loop.driver.read_state().setpoint - q0).max() > 1e-5


def test_gamepad_without_deadman_moves_nothing(console_url, page) -> None:
    url, loop = console_url
    page.add_init_script("""
        const pad = { id: 'emulated stick', connected: true, axes: [0.9, -0.9, 0, 0.8],
                      buttons: Array.from({length: 12}, () => ({ pressed: false, value: 0 })) };
        navigator.getGamepads = () => [pad];
        window.__pad = pad;
    """)
    page.goto(url)
    page.wait_for_function("document.getElementById('gamepad').textContent === 'emulated stick'")
    q0 = loop.driver.read_state().setpoint.copy()
    time.sleep(1.0)
    assert loop.mode == "HOLD"
    assert np.array_equal(loop.driver.read_state().setpoint, q0)
    page.evaluate("window.__pad.buttons[0] = { pressed: true, value: 1 }")  # deadman held
    assert _wait(lambda: loop.mode == "TELEOP", 3)
    assert _wait(lambda: np.abs(loop.driver.read_state().setpoint - q0).max() > 1e-5, 3)

"""The surgeon's input on the page in Debian's Chromium (loopback only): the keyboard, the
browser's own chords, the gamepad and its mapping, the right click."""

from __future__ import annotations

import time

import numpy as np
import pytest
from browser_rig import PAGE_WAIT_S, has_control
from helpers import wait_for

pytestmark = pytest.mark.long_file(busy_s=70)  # Chromium pages against serve


def test_keyboard_teleop_moves_the_robot(console_url, page) -> None:
    url, loop = console_url
    page.goto(url)
    has_control(page)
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
    has_control(page)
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
    has_control(page)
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
    has_control(page)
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
    has_control(page)
    box = page.locator("#cam-inner").bounding_box()
    scale = 710 / box["width"]  # canvas pixels per CSS pixel
    page.mouse.click(box["x"] + 200 / scale, box["y"] + 300 / scale, button="right")
    assert wait_for(lambda: np.allclose(loop.state.desired_px, [200, 300], atol=2), PAGE_WAIT_S)
    assert loop.mode == "HOLD"  # a right-click starts nothing
    page.click("#desired-centre")
    assert wait_for(lambda: np.allclose(loop.state.desired_px, loop.model.centre), PAGE_WAIT_S)

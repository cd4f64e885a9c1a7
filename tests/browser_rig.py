"""The browser tests' rig: a console served on a free loopback port, one Chromium per test
module (Playwright), a fresh page per test, and what the tests read off the loop and the
page. Its fixtures (console_url, browser, page) reach every test module as a pytest plugin
(tests/conftest.py); tests/test_browser.py and tests/test_browser_input.py import its
helpers."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest

from app.console.factory import build_console
from app.console.harness import CHROMIUM_ARGS, PAGE_TIMEOUT_MS, chromium_path, serving
from robot.params import load
from servo.scenarios.schema import load_scenario

# a wait for what the page makes happen (its input reaching the loop, its drawing), or for
# the console to be ready (its tag overlay's first search): bounded like any Playwright
# action (PAGE_TIMEOUT_MS), since a starved machine is slow, not wrong
PAGE_WAIT_S = PAGE_TIMEOUT_MS / 1000


@contextmanager
def serving_audited(loop, **options) -> Iterator[str]:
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
    with serving_audited(console.loop) as url:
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


def telemetry(loop) -> dict:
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
        e = telemetry(self.loop).get("error_px")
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
        events = [(round(e["t"], 2), e["text"]) for e in telemetry(loop)["events"]]
        return (
            f"mode {loop.mode}, {loop.ticks} ticks, the last begun {since:.2f} s ago, "
            f"{loop.missed} missed; (t, mode, error, ticks) {self.trace[:12]} ... "
            f"{self.trace[-6:]}; events {events}"
        )


def has_control(page) -> None:
    """The page claimed the free lease on connect: it may command."""
    page.wait_for_function("document.getElementById('lease').textContent === 'you have control'")


def canvas(page, sel: str = "#cam-inner") -> np.ndarray:
    # the camera canvases show their image through a bitmaprenderer: copy it to read it
    data = page.evaluate(f"""() => {{ const c = document.querySelector('{sel}');
        const copy = document.createElement('canvas'); copy.width = c.width;
        copy.height = c.height; copy.getContext('2d').drawImage(c, 0, 0);
        return Array.from(copy.getContext('2d').getImageData(0, 0, c.width, c.height).data
        .filter((_, i) => i % 97 === 0)); }}""")
    return np.array(data, float)

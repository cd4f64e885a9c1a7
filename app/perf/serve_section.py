"""``microneuro perf --serve``: the console running with three browser clients connected
(Debian's chromium through Playwright): loop rate, missed deadlines, image-to-browser latency."""

from __future__ import annotations

import time

import numpy as np

from robot.params import RobotParams
from servo.scenarios.schema import load_scenario


def serve_benchmark(params: RobotParams, seconds: float = 20.0, clients: int = 3) -> dict:
    from playwright.sync_api import sync_playwright

    from app.console.factory import build_console
    from app.console.harness import CHROMIUM_ARGS, chromium_path, serving

    loop = build_console(params, load_scenario("biopsy")).loop
    with serving(loop) as url, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
        pages = [browser.new_page() for _ in range(clients)]
        for pg in pages:
            pg.goto(url)
        time.sleep(3.0)  # warm-up
        ticks0, missed0 = loop.ticks, loop.missed
        t0 = time.monotonic()
        time.sleep(seconds)
        elapsed = time.monotonic() - t0
        ticks, missed = loop.ticks - ticks0, loop.missed - missed0
        lat = (
            np.concatenate([np.array(pg.evaluate("state.latency || []"), float) for pg in pages])
            * 1e3
        )
        browser.close()
    return {
        "clients": clients,
        "seconds": elapsed,
        "loop_hz": ticks / elapsed,
        "missed_pct": 100.0 * missed / max(ticks, 1),
        "latency_median_ms": float(np.median(lat)) if len(lat) else float("nan"),
        "latency_p99_ms": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        "frames_received": len(lat),
    }

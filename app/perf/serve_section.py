"""``microneuro perf --serve``: the console running as ``serve`` runs it (control loop, backend,
3-D scene) with three browser clients connected (Debian's chromium through Playwright, each
page embedding the scene): loop rate, missed deadlines, image-to-browser latency and the frame
rate each page really got."""

from __future__ import annotations

import time
from contextlib import ExitStack

import numpy as np

from robot.params import RobotParams
from servo.scenarios.schema import load_scenario


def serve_benchmark(
    params: RobotParams, seconds: float = 20.0, clients: int = 3, scene: bool = True
) -> dict:
    from playwright.sync_api import sync_playwright

    from app.console.factory import build_console
    from app.console.harness import CHROMIUM_ARGS, chromium_path, free_port, serving
    from app.console.scene3d import Scene3D

    console = build_console(params, load_scenario("biopsy"))
    loop = console.loop
    with ExitStack() as stack:
        viser_url = None
        if scene:
            plant = console.robot.plant if console.robot is not None else None
            view = Scene3D(loop, params, plant, console.world, port=free_port())
            view.start()
            stack.callback(view.stop)
            viser_url = f"http://127.0.0.1:{view.port}"
        url = stack.enter_context(serving(loop, viser_url=viser_url))
        p = stack.enter_context(sync_playwright())
        browser = p.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
        pages = [browser.new_page() for _ in range(clients)]
        for pg in pages:
            pg.goto(url)
        time.sleep(3.0)  # warm-up
        frames0 = [pg.evaluate("state.frames || 0") for pg in pages]
        ticks0, missed0, t0 = loop.ticks, loop.missed, time.monotonic()
        time.sleep(seconds)
        ticks, missed = loop.ticks - ticks0, loop.missed - missed0
        elapsed = time.monotonic() - t0
        frames = [
            pg.evaluate("state.frames || 0") - f0 for pg, f0 in zip(pages, frames0, strict=True)
        ]
        lat = (
            np.concatenate([np.array(pg.evaluate("state.latency || []"), float) for pg in pages])
            * 1e3
        )
        browser.close()
    return {
        "clients": clients,
        "scene": scene,
        "loop_scheduling": loop.scheduling,
        "seconds": elapsed,
        "loop_hz": ticks / elapsed,
        "missed_pct": 100.0 * missed / max(ticks, 1),
        "latency_median_ms": float(np.median(lat)) if len(lat) else float("nan"),
        "latency_p99_ms": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        # inner camera at the loop rate + sheath at a third of it, per page
        "frames_per_s_per_client": float(np.median(frames)) / elapsed,
        "frames_sent_per_s": (4 / 3) * ticks / elapsed,
    }

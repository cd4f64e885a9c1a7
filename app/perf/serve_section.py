"""``microneuro perf --serve``: the console running with three browser clients connected
(Debian's chromium through Playwright): loop rate, missed deadlines, image-to-browser latency."""

from __future__ import annotations

import shutil
import socket
import threading
import time

import numpy as np

from robot.params import RobotParams
from servo.scenarios.schema import load_scenario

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


def serve_benchmark(params: RobotParams, seconds: float = 20.0, clients: int = 3) -> dict:
    import uvicorn
    from playwright.sync_api import sync_playwright

    from app.console.factory import build_console
    from app.console.server import create_app

    console = build_console(params, load_scenario("biopsy"))
    loop = console.loop
    port = _free_port()
    server = uvicorn.Server(
        uvicorn.Config(create_app(loop), host="127.0.0.1", port=port, log_level="warning")
    )
    web = threading.Thread(target=server.run, daemon=True)
    loop.start()
    web.start()
    while not server.started:
        time.sleep(0.05)
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=shutil.which("chromium") or "/usr/bin/chromium", args=ARGS
            )
            pages = [browser.new_page() for _ in range(clients)]
            for pg in pages:
                pg.goto(f"http://127.0.0.1:{port}/")
            time.sleep(3.0)  # warm-up
            ticks0, missed0 = loop.ticks, loop.missed
            t0 = time.monotonic()
            time.sleep(seconds)
            elapsed = time.monotonic() - t0
            ticks, missed = loop.ticks - ticks0, loop.missed - missed0
            lat = (
                np.concatenate(
                    [np.array(pg.evaluate("state.latency || []"), float) for pg in pages]
                )
                * 1e3
            )
            browser.close()
    finally:
        server.should_exit = True
        web.join(timeout=5)
        loop.stop()
    return {
        "clients": clients,
        "seconds": elapsed,
        "loop_hz": ticks / elapsed,
        "missed_pct": 100.0 * missed / max(ticks, 1),
        "latency_median_ms": float(np.median(lat)) if len(lat) else float("nan"),
        "latency_p99_ms": float(np.percentile(lat, 99)) if len(lat) else float("nan"),
        "frames_received": len(lat),
    }

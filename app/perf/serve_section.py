"""``microneuro perf --serve``: the console as ``microneuro serve`` runs it (its own process:
control loop, backend, 3-D scene) with three browser clients (Debian's chromium through
Playwright, from this process, each page embedding the scene) and the first one steering the
robot with the keyboard (deadman held, a new direction every 1.5 s): loop rate, missed
deadlines, image-to-browser latency, the frame rate each page really got, the scene's rate."""

from __future__ import annotations

import tempfile
import time

import numpy as np

CONNECTED = "document.getElementById('conn').textContent === 'connected'"
IN_CONTROL = "document.getElementById('lease').textContent === 'you have control'"


def _get(page_url: str, route: str) -> dict:
    from app.console.harness import api_url, get_json

    return get_json(api_url(page_url, route), timeout_s=5)


def loop_figures(h0: dict, h1: dict, elapsed: float) -> dict:
    """The controller's figures between two ``/api/health`` readings ``elapsed`` [s] apart."""
    ticks, missed = h1["ticks"] - h0["ticks"], h1["missed"] - h0["missed"]
    cpu0, cpu1 = h0.get("host_cpu"), h1.get("host_cpu")
    steal = float("nan")  # not known off Linux
    if cpu0 and cpu1 and cpu1["total_s"] > cpu0["total_s"]:
        steal = (cpu1["steal_s"] - cpu0["steal_s"]) / (cpu1["total_s"] - cpu0["total_s"])
    return {
        "seconds": elapsed,
        # the machine's CPU time its hypervisor took meanwhile (a VM's; 0 on bare metal): the
        # figures below were made on what was left
        "host_steal_pct": 100.0 * steal,
        "loop_hz": ticks / elapsed,
        "missed_pct": 100.0 * missed / max(ticks, 1),
        "tick_median_ms": h1["tick_median_ms"],
        "tick_p99_ms": h1["tick_p99_ms"],
        "controller_tick_median_ms": h1["controller_tick_median_ms"],
        "controller_tick_p99_ms": h1["controller_tick_p99_ms"],
        "tick_cpu_median_ms": h1["tick_cpu_median_ms"],
        "tick_cpu_p99_ms": h1["tick_cpu_p99_ms"],
        "internal_errors": h1["internal_errors"],
        # the controller's garbage collector meanwhile (it holds the GIL while it runs)
        "collector_ms": h1["collector_ms"] - h0["collector_ms"],
        "full_collections": h1["full_collections"] - h0["full_collections"],
        # the newest late ticks, each with how late the thread woke, how long its work ran,
        # its own CPU time and the simulator's part: where a miss came from
        "late_recent": h1.get("late_recent", []) if missed else [],
    }


def serve_benchmark(
    seconds: float = 20.0, clients: int = 3, scene: bool = True, serve_args: tuple = ()
) -> dict:
    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    from playwright.sync_api import sync_playwright

    from app.console.harness import CHROMIUM_ARGS, PAGE_TIMEOUT_MS, chromium_path, serve_process

    with (
        tempfile.TemporaryDirectory() as sessions_dir,
        serve_process("--scenario", "biopsy", "--sessions-dir", sessions_dir, *serve_args) as (
            _,
            url,
        ),
        sync_playwright() as p,
    ):
        browser = p.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
        pages = [browser.new_page() for _ in range(clients)]
        for pg in pages:
            pg.set_default_timeout(PAGE_TIMEOUT_MS)
        for pg in pages:  # the page itself; the scene's iframe goes on loading meanwhile
            pg.goto(url if scene else url + "&noscene=1", wait_until="domcontentloaded")
        for pg in pages:
            pg.wait_for_function(CONNECTED, timeout=PAGE_TIMEOUT_MS)
        try:  # it steers; a page starved of CPU for minutes is reported, not waited for
            pages[0].wait_for_function(IN_CONTROL, timeout=PAGE_TIMEOUT_MS)
            in_control = True
        except PlaywrightTimeout:
            in_control = False
        time.sleep(4.0)  # warm-up: pages loaded, the scene's meshes sent
        frames0 = [pg.evaluate("state.frames || 0") for pg in pages]
        h0, t0 = _get(url, "health"), time.monotonic()
        if in_control:
            travel, scene_hz = _steer(pages[0], url, t0 + seconds)
        else:
            time.sleep(seconds)
            travel, scene_hz = 0.0, []
        h1, elapsed = _get(url, "health"), time.monotonic() - t0
        audit = _get(url, "audit")  # the latest 100 entries
        totals = [pg.evaluate("state.frames || 0") for pg in pages]
        frames = [t - f0 for t, f0 in zip(totals, frames0, strict=True)]
        per_page = [np.array(pg.evaluate("state.latency || []"), float) * 1e3 for pg in pages]
        lat = np.concatenate(per_page) / 1e3
        browser.close()
    ticks = h1["ticks"] - h0["ticks"]
    lat_ms = lat * 1e3
    return {
        "clients": clients,
        "scene": scene,
        "operator_in_control": in_control,  # the first page claimed the lease in time
        "loop_scheduling": h1["scheduling"],
        **loop_figures(h0, h1, elapsed),
        "latency_median_ms": float(np.median(lat_ms)) if len(lat_ms) else float("nan"),
        "latency_p99_ms": float(np.percentile(lat_ms, 99)) if len(lat_ms) else float("nan"),
        # the first page holds the lease and steers: the operator's own view
        "operator_latency_median_ms": _pct(per_page[0], 50),
        "operator_latency_p99_ms": _pct(per_page[0], 99),
        "operator_frames_per_s": frames[0] / elapsed,
        "operator_frames_since_load": totals[0],
        # inner camera at the loop rate + sheath at a third of it, per page
        "frames_per_s_per_client": float(np.median(frames)) / elapsed,
        "frames_published_per_s": (4 / 3) * ticks / elapsed,
        "scene_hz_median": float(np.median(scene_hz)) if scene_hz else float("nan"),
        "actuator_travel_mm": travel * 1e3,
        # the page's teleop commands the controller accepted (a starved page's input may be
        # stale by the time it arrives: then it moves nothing, by design)
        "teleop_commands_accepted": sum(
            1 for e in audit if e["kind"] == "accepted" and e["text"] == "teleop"
        ),
    }


def _pct(values_ms: np.ndarray, q: float) -> float:
    return float(np.percentile(values_ms, q)) if len(values_ms) else float("nan")


def _steer(page, url: str, until: float) -> tuple[float, list[float]]:
    """Keyboard teleoperation from ``page`` until ``until``: the actuators' travel [m] and the
    scene's update rate sampled on the way."""
    keys = ("ArrowRight", "ArrowUp", "ArrowLeft", "ArrowDown")
    q = np.array(_get(url, "state")["q"])
    travel, k, scene_hz = 0.0, 0, []
    page.keyboard.down("Shift")  # the deadman
    while (left := until - time.monotonic()) > 0:
        page.keyboard.down(keys[k % 4])
        time.sleep(min(1.5, left))
        page.keyboard.up(keys[k % 4])
        q_now = np.array(_get(url, "state")["q"])
        hz = _get(url, "health")["scene_hz"]
        scene_hz += [] if hz is None else [hz]
        travel, q, k = travel + float(np.abs(q_now - q).sum()), q_now, k + 1
    page.keyboard.up("Shift")
    return travel, scene_hz

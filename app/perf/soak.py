"""``microneuro perf --soak``: the console for minutes with three WebSocket clients (one
operator, two observers), mixed teleop and servo, and injected faults; memory, missed
deadlines and unhandled exceptions.

The operator's script repeats: claim, click the nearest tag (SERVO), teleop with the deadman,
E-STOP, reset; the faults rotate through a frozen camera, failing solves, a held-at-limit
actuator, and the operator's connection dropping while it holds the lease. The observers
just watch (telemetry and frames).
"""

from __future__ import annotations

import dataclasses
import gc
import json
import os
import threading
import time

import numpy as np

from robot.params import RobotParams
from servo.controllers.base import ServoOutput
from servo.scenarios.schema import load_scenario

FAULTS = ("camera", "solver", "limit", "disconnect")


def _inject(loop, fault: str, on: bool, originals: dict) -> None:
    cam, servo = loop.cameras["inner"], loop.servo
    if fault == "camera":
        if on:
            old = cam.grab()
            cam.grab = lambda **_: dataclasses.replace(old, t_capture=time.monotonic() - 0.5)
        else:
            cam.grab = originals["grab"]
    elif fault == "solver":
        servo.controller.step = (
            (lambda inp: ServoOutput(np.zeros(8), "failed", 1e-3)) if on else originals["solve"]
        )
    elif fault == "limit":
        step = originals["step"]
        servo.step = (
            (
                lambda *a, **k: dataclasses.replace(
                    step(*a, **k), reasons=("actuator limit",), limit_clip_m=1e-3
                )
            )
            if on
            else step
        )


def _observer(url: str, origin: str, stop: threading.Event, counts: dict, key: str) -> None:
    from websockets.sync.client import connect

    with connect(url, origin=origin, max_size=2**23) as ws:
        while not stop.is_set():
            try:
                ws.recv(timeout=0.5)
                counts[key] = counts.get(key, 0) + 1
            except TimeoutError:
                pass


def _operator(url: str, origin: str, loop, stop: threading.Event, counts: dict) -> None:
    from websockets.sync.client import connect

    originals = {
        "grab": loop.cameras["inner"].grab,
        "solve": loop.servo.controller.step,
        "step": loop.servo.step,
    }
    cycle = 0
    while not stop.is_set():
        fault = FAULTS[cycle % len(FAULTS)]
        with connect(url, origin=origin, max_size=2**23) as ws:

            def send(msg: dict) -> None:
                ws.send(json.dumps(msg))

            send({"type": "lease_claim", "takeover": True})
            send({"type": "reset"})
            tags = loop.snapshot().telemetry.get("detections", [])
            if tags:
                c = tags[cycle % len(tags)]["centre"]
                send({"type": "click", "x": c[0], "y": c[1]})
            _drain(ws, 3.0, stop)
            if fault != "disconnect":
                _inject(loop, fault, True, originals)
                _drain(ws, 1.5, stop)
                _inject(loop, fault, False, originals)
            for k in range(50):  # 2 s of teleop at 25 Hz, deadman held
                if stop.is_set():
                    break
                send({"type": "teleop", "x": np.sin(k / 8), "y": 0.5, "deadman": True})
                _drain(ws, 0.04, stop)
            if fault == "disconnect":  # the holder vanishes mid-teleop: lease stale, robot holds
                counts["disconnects"] = counts.get("disconnects", 0) + 1
                cycle += 1
                counts["cycles"] = cycle
                continue
            send({"type": "estop"})
            _drain(ws, 0.5, stop)
            send({"type": "reset"})
            _drain(ws, 0.5, stop)
        cycle += 1
        counts["cycles"] = cycle


def _drain(ws, seconds: float, stop: threading.Event) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end and not stop.is_set():
        try:
            ws.recv(timeout=max(0.001, end - time.monotonic()))
        except TimeoutError:
            return


def _rss() -> int:
    """Resident set size of this process [bytes] (Linux)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def soak_benchmark(params: RobotParams, minutes: float = 10.0) -> dict:
    from app.console.factory import build_console
    from app.console.harness import serving

    loop = build_console(params, load_scenario("static")).loop
    errors: list[str] = []
    hook = threading.excepthook
    threading.excepthook = lambda a: errors.append(f"{a.thread.name}: {a.exc_value!r}")
    counts: dict[str, int] = {}
    stop = threading.Event()
    try:
        with serving(loop) as page:
            base, _, query = page.partition("?")
            url, origin = base.replace("http://", "ws://") + "ws?" + query, base.rstrip("/")
            threads = [
                threading.Thread(target=_observer, args=(url, origin, stop, counts, f"obs{i}"))
                for i in range(2)
            ]
            threads.append(
                threading.Thread(target=_operator, args=(url, origin, loop, stop, counts))
            )
            for th in threads:
                th.start()
            time.sleep(3.0)  # warm-up
            gc.collect()
            mem0 = _rss()
            ticks0, missed0, t0 = loop.ticks, loop.missed, time.monotonic()
            samples = []
            while time.monotonic() - t0 < minutes * 60:
                time.sleep(min(5.0, minutes * 60))
                samples.append(_rss())
            elapsed = time.monotonic() - t0
            ticks, missed = loop.ticks - ticks0, loop.missed - missed0
            stop.set()
            for th in threads:
                th.join(timeout=10)
            gc.collect()
            mem1 = _rss()
    finally:
        threading.excepthook = hook
    half = len(samples) // 2
    tail = np.asarray(samples[half:], float) / 2**20
    # memory trend over the second half (after warm-up and the allocator's first growth)
    slope = float(np.polyfit(np.arange(len(tail)) * 5.0 / 60, tail, 1)[0]) if len(tail) > 2 else 0.0
    return {
        "minutes": elapsed / 60,
        "clients": 3,
        "operator_cycles": counts.get("cycles", 0),
        "lease_holder_disconnects": counts.get("disconnects", 0),
        "frames_to_observers": counts.get("obs0", 0) + counts.get("obs1", 0),
        "loop_hz": ticks / elapsed,
        "missed_pct": 100.0 * missed / max(ticks, 1),
        "rss_start_mb": mem0 / 2**20,
        "rss_end_mb": mem1 / 2**20,
        "rss_trend_second_half_mb_per_min": slope,
        "unhandled_exceptions": len(errors) + loop.internal_errors,
        "exceptions": errors[:5],
    }

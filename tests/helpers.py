"""Small helpers shared by tests (get_json, serve_process and wait_for live in app.console.harness,
which the benchmarks use too)."""

import time
from collections.abc import Callable

from app.console.harness import get_json, serve_process, wait_for

__all__ = [
    "get_json",
    "late_ticks_text",
    "serve_process",
    "tag_shown",
    "tick",
    "wait_for",
    "wait_while_progressing",
]


def tick(loop, n: int = 1) -> None:
    """``n`` ticks of a console loop on its simulated clock (app.console.clock.SimClock)."""
    for _ in range(n):
        loop.clock.advance(loop.dt)
        loop.tick()


def tag_shown(loop, target: int, max_ticks: int = 200) -> tuple[float, float]:
    """Tick a console loop until tag ``target`` is among its detections (not started, the
    loop searches tags inline, at 5 Hz): where the page shows its centre [px]."""
    for _ in range(max_ticks):
        tick(loop)
        tags = {d["id"]: d for d in loop.snapshot().telemetry.get("detections", [])}
        if target in tags:
            x, y = tags[target]["centre"]
            return float(x), float(y)
    raise AssertionError(f"tag {target} never seen")


def wait_while_progressing(count: Callable[[], int], target: int, stall_s: float = 15.0) -> bool:
    """Poll ``count()`` until it reaches ``target``; give up only when it has not grown for
    ``stall_s``. A slow machine gets there later, a broken server does not get there at all:
    what this tells apart is progress and none, not fast and slow."""
    best, last_growth = count(), time.monotonic()
    while best < target:
        if time.monotonic() - last_growth > stall_s:
            return False
        time.sleep(0.05)
        now = count()
        if now > best:
            best, last_growth = now, time.monotonic()
    return True


def _ms(value: float | None) -> str:
    return "?" if value is None else f"{value:.1f} ms"


def _or_unknown(value: int | None) -> str:
    return "?" if value is None else str(value)


def late_ticks_text(late_recent: list[dict], after_tick: int = 0) -> str:
    """The controller's late ticks (``/api/health``'s ``late_recent``) after ``after_tick``,
    one line each with every part of it: what a failed deadline test shows. Raise it with
    ``pytest.fail``: an assertion's message is cut to 640 characters under ``-q``."""
    lines = [
        "  tick {tick}: {late_ms:.1f} ms late, woke {woke_ms:.1f} ms late, ran {ran_ms:.1f} ms"
        " (cpu {cpu} of which kernel {system}, {faults} page faults; simulator {sim};"
        " garbage collector {gc}, {full} full), host stole {stolen_ms:.1f} ms".format(
            **t,
            cpu=_ms(t.get("cpu_ms")),
            system=_ms(t.get("system_ms")),
            faults=_or_unknown(t.get("faults")),
            sim=_ms(t.get("simulator_ms")),
            gc=_ms(t.get("collector_ms")),
            full=_or_unknown(t.get("full_collections")),
        )
        for t in late_recent
        if t["tick"] > after_tick
    ]
    return "\n".join(lines) or "  (none of them kept)"

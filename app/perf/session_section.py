"""What recording a session costs the control loop: the time the loop spends handing each tick
to the recorder (measured around that call), tick time with and without the recorder attached,
interleaved in one run at the real 30 Hz pace (so the writer thread works as it does live),
and the messages the writer dropped."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from app.perf.timing import Timing
from robot.params import RobotParams
from servo.scenarios.schema import load_scenario
from sessions.library import session_metadata
from sessions.writer import SessionWriter

# ticks per block; blocks alternate recorder on / off. Prime, so that the blocks do not lock
# onto the loop's own schedules (the sheath camera every 3rd tick, tags every 6th)
BLOCK = 17


def _summary(name: str, samples: list[float]) -> Timing:
    ms = np.asarray(samples) * 1e3
    return Timing(name, len(ms), float(np.median(ms)), float(np.percentile(ms, 99)), ms.mean())


def session_section(params: RobotParams, cycles: int) -> tuple[list[Timing], dict[str, float]]:
    from app.console.factory import build_console

    scenario = load_scenario("static")
    loop = build_console(params, scenario).loop
    cams = {n: c.model for n, c in loop.cameras.items()}
    n = max(2 * BLOCK, min(cycles, 600))
    on: list[float] = []
    off: list[float] = []
    handover: list[float] = []
    record = loop.publisher.record

    def timed_record(*args) -> None:  # the loop's own cost of recording: this call
        t0 = time.perf_counter()
        record(*args)
        if loop.recorder is not None:
            handover.append(time.perf_counter() - t0)

    loop.publisher.record = timed_record
    # as the running console has them (ControlLoop.start_workers): the simulated cameras exposed on
    # their worker while the loop sleeps, the overlay's tag search on its thread (inline, in
    # a loop ticked by hand, they put a render and a 10 ms search into the tick's own time)
    loop.start_workers()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            meta = session_metadata(params, scenario, cams, "perf")
            writer = SessionWriter(Path(tmp) / "perf.mcap", params, meta)
            for _ in range(10):
                loop.tick()  # warm-up
            next_t = time.monotonic()
            for k in range(2 * n):
                recording = (k // BLOCK) % 2 == 0
                loop.recorder = writer if recording else None
                t0 = time.perf_counter()
                loop.tick()
                (on if recording else off).append(time.perf_counter() - t0)
                next_t += loop.dt
                time.sleep(max(0.0, next_t - time.monotonic()))
            loop.recorder = None
            writer.close()
            size = (Path(tmp) / "perf.mcap").stat().st_size
    finally:
        loop.stop_workers()
    t_on = _summary("loop tick, recording", on)
    t_off = _summary("loop tick, not recording", off)
    extra = {
        "recording cost per tick, median [ms]": float(np.median(handover)) * 1e3,
        "recording cost per tick, p99 [ms]": float(np.percentile(handover, 99)) * 1e3,
        # means, not medians: a tick's time is a mixture (a sheath frame every 3rd tick, tags
        # every 6th) whose median sits on a jump; means add up
        "tick mean, recording minus not [ms]": t_on.mean_ms - t_off.mean_ms,
        "recorder: messages written": float(writer.stats.written),
        "recorder: messages dropped": float(writer.stats.dropped),
        "recorder: MB per minute": size / 2**20 / (len(on) * loop.dt / 60),
    }
    return [t_off, t_on], extra

"""A bench run gives the same figures, number for number, on an idle machine and with two
CPU-bound processes beside it: whether a solve is late is judged in simulated time."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager

from robot.params import RobotParams
from servo.scenarios.bench import run_scenario
from servo.scenarios.schema import load_scenario

WALL_TIMES = ("solve_median_ms", "realtime_factor")  # measured, reported, never decisive
HOG = "import time\nend = time.monotonic() + 120\nwhile time.monotonic() < end: pass\n"


@contextmanager
def two_busy_cores() -> Iterator[None]:
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(2)]
    try:
        yield
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait(timeout=10)


def _figures(params: RobotParams, controller: str) -> dict:
    res = run_scenario(load_scenario("static"), params, controller, 0, None, 1.5, max_trials=2)
    traces = [(tr.error_px, tr.status, [q.tolist() for q in tr.q]) for tr in res.traces.values()]
    metrics = {k: v for k, v in res.metrics.items() if k not in WALL_TIMES}
    return {"metrics": metrics, "traces": traces}


def test_a_bench_run_is_the_same_idle_and_busy(params: RobotParams) -> None:
    """Every figure but the wall times, and every frame of every trace."""
    for controller in ("mpc", "ibvs"):
        idle = _figures(params, controller)
        with two_busy_cores():
            busy = _figures(params, controller)
        assert busy == idle, controller

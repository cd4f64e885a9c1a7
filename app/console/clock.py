"""The control loop's clock: ``time.monotonic`` on the robot, ``SimClock`` when a test or a
tool ticks the loop by hand (each tick one period later, however long it took), so that
every watchdog bound is counted in loop cycles, never in the test machine's seconds."""

from __future__ import annotations

import time
from collections.abc import Callable

Clock = Callable[[], float]  # () -> seconds, monotonic


class SimClock:
    def __init__(self, start_s: float | None = None) -> None:
        # from the machine's monotonic time: stamps stay comparable with real ones
        self.t = time.monotonic() if start_s is None else start_s

    def __call__(self) -> float:
        return self.t

    def advance(self, dt_s: float) -> None:
        self.t += dt_s

"""The loop's watchdogs, one small class each; all on by default, bounds in console.toml
(SERVO's own are the servo tick's, in servo/watchdogs.py: the bench runs them too).

Each ``update`` is called once per tick with what the loop just saw and returns the reason to
act (a string) or None. The loop decides the safe state: HOLD for servoing faults, ESTOP for
the robot's own (no state, tracking error), zero velocity for teleop (in the loop itself).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from app.console.config import WatchdogConfig
from servo.watchdogs import Persistence


@dataclass
class TrackingWatchdog:
    """Setpoint-to-measured actuator error over ``max_m`` for longer than the bound: ESTOP."""

    max_m: float
    persistence: Persistence

    def update(self, setpoint: np.ndarray, measured: np.ndarray, t: float) -> str | None:
        err = float(np.max(np.abs(np.asarray(setpoint) - np.asarray(measured))))
        if self.persistence.update(err > self.max_m, t):
            return (
                f"tracking error {err * 1e3:.2f} mm > {self.max_m * 1e3:.2f} mm for more "
                f"than {self.persistence.bound_s * 1e3:.0f} ms"
            )
        return None


@dataclass
class WebLinkWatchdog:
    """The web process's heartbeat late: TELEOP and SERVO go to HOLD, recording goes on. Late
    by ``max_silence_s`` and the process is not running (killed or frozen: ``running()``, read
    only once the heartbeat is late), or late by ``max_busy_silence_s`` though it runs (hung,
    or starved for the interpreter on a busy machine: busy is not dead, but not for long).
    The controller never waits for it."""

    max_silence_s: float
    max_busy_silence_s: float

    def update(self, silence_s: float, running: Callable[[], bool]) -> str | None:
        if silence_s <= self.max_silence_s:
            return None
        if silence_s > self.max_busy_silence_s:
            how, bound = "though running", self.max_busy_silence_s
        elif not running():
            how, bound = "and not running", self.max_silence_s
        else:
            return None
        return f"web process silent for {silence_s * 1e3:.0f} ms {how} (bound {bound * 1e3:.0f} ms)"


@dataclass
class Watchdogs:
    """The loop's own; SERVO's are the servo tick's (servo/watchdogs.py)."""

    tracking: TrackingWatchdog
    teleop_timeout_s: float
    teleop_release_hold_s: float
    web_link: WebLinkWatchdog

    @classmethod
    def from_config(cls, c: WatchdogConfig) -> Watchdogs:
        return cls(
            TrackingWatchdog(c.tracking_error_max_m, Persistence(c.tracking_error_time_s)),
            c.teleop_timeout_s,
            c.teleop_release_hold_s,
            WebLinkWatchdog(c.web_silence_s, c.web_busy_silence_s),
        )

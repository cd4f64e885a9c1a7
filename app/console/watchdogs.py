"""The loop's watchdogs, one small class each; all on by default, bounds in console.toml.

Each ``update`` is called once per tick with what the loop just saw and returns the reason to
act (a string) or None. The loop decides the safe state: HOLD for servoing faults, ESTOP for
the robot's own (no state, tracking error), zero velocity for teleop (in the loop itself).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.console.config import WatchdogConfig

FAILED = ("failed", "infeasible", "late")
LIMIT_REASONS = ("bend or range limit", "actuator limit")


@dataclass
class Persistence:
    """True once a condition has held continuously for longer than ``bound_s``."""

    bound_s: float
    since: float | None = None

    def update(self, condition: bool, t: float) -> bool:
        if not condition:
            self.since = None
            return False
        if self.since is None:
            self.since = t
        return t - self.since > self.bound_s

    def reset(self) -> None:
        self.since = None


@dataclass
class CameraWatchdog:
    """SERVO on a frame older than ``max_age_s``: HOLD (resume on fresh frames and a click)."""

    max_age_s: float

    def update(self, frame_age_s: float | None) -> str | None:
        if frame_age_s is None:
            return "no camera frame"
        if frame_age_s > self.max_age_s:
            return f"camera frame {frame_age_s * 1e3:.0f} ms old (bound {self.max_age_s * 1e3:.0f})"
        return None


@dataclass
class SolverWatchdog:
    """A failed, infeasible, NaN or late solve sends nothing; ``max_in_a_row`` of them: HOLD."""

    max_in_a_row: int
    in_a_row: int = 0

    def bad(self, status: str, command: np.ndarray) -> bool:
        return status in FAILED or not bool(np.all(np.isfinite(command)))

    def update(self, status: str, command: np.ndarray) -> str | None:
        if not self.bad(status, command):
            self.in_a_row = 0
            return None
        self.in_a_row += 1
        if self.in_a_row >= self.max_in_a_row:
            return f"solver: {self.in_a_row} bad solves in a row (last: {status})"
        return None

    def reset(self) -> None:
        self.in_a_row = 0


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
class LimitWatchdog:
    """An actuator held at its limit by the safety layer for longer than the bound in SERVO:
    alarm and pause (no wind-up against the limit)."""

    persistence: Persistence

    def update(self, reasons: tuple[str, ...], t: float) -> str | None:
        at_limit = any(r in LIMIT_REASONS for r in reasons)
        if self.persistence.update(at_limit, t):
            return f"actuator held at its limit for more than {self.persistence.bound_s:.1f} s"
        return None


@dataclass
class Watchdogs:
    camera: CameraWatchdog
    solver: SolverWatchdog
    tracking: TrackingWatchdog
    limit: LimitWatchdog
    teleop_timeout_s: float
    target_lost_frames: int

    @classmethod
    def from_config(cls, c: WatchdogConfig, dt: float) -> Watchdogs:
        return cls(
            CameraWatchdog(c.camera_max_age_periods * dt),
            SolverWatchdog(c.solver_failures_max),
            TrackingWatchdog(c.tracking_error_max_m, Persistence(c.tracking_error_time_s)),
            LimitWatchdog(Persistence(c.limit_hold_s)),
            c.teleop_timeout_s,
            c.target_lost_frames,
        )

    def reset_servo(self) -> None:
        """A new SERVO starts with clean counters."""
        self.solver.reset()
        self.limit.persistence.reset()

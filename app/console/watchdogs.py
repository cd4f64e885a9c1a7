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
    """The controller pushing an actuator against its limit for longer than the bound in
    SERVO: alarm and pause (no wind-up against the limit).

    "Pushing" is the safety layer pulling the request back by more than ``push_min_m``: a
    servo that has converged with an actuator resting at its limit (the static experiment
    starts with the endoscope retracted, where it cannot bend at all) asks for next to
    nothing beyond it, and that is no reason to stop tracking."""

    persistence: Persistence
    push_min_m: float

    def update(self, limit_clip_m: float, t: float) -> str | None:
        if self.persistence.update(limit_clip_m > self.push_min_m, t):
            return (
                f"actuator pushed against its limit (by {limit_clip_m * 1e6:.0f} um) for more "
                f"than {self.persistence.bound_s:.1f} s"
            )
        return None


@dataclass
class WebLinkWatchdog:
    """The web process's heartbeat older than ``max_silence_s`` (it was killed or frozen):
    TELEOP and SERVO go to HOLD, recording goes on. The controller never waits for it."""

    max_silence_s: float

    def update(self, silence_s: float) -> str | None:
        if silence_s > self.max_silence_s:
            return (
                f"web process silent for {silence_s * 1e3:.0f} ms "
                f"(bound {self.max_silence_s * 1e3:.0f} ms)"
            )
        return None


@dataclass
class Watchdogs:
    camera: CameraWatchdog
    solver: SolverWatchdog
    tracking: TrackingWatchdog
    limit: LimitWatchdog
    teleop_timeout_s: float
    target_lost_frames: int
    web_link: WebLinkWatchdog

    @classmethod
    def from_config(cls, c: WatchdogConfig, dt: float) -> Watchdogs:
        return cls(
            CameraWatchdog(c.camera_max_age_periods * dt),
            SolverWatchdog(c.solver_failures_max),
            TrackingWatchdog(c.tracking_error_max_m, Persistence(c.tracking_error_time_s)),
            LimitWatchdog(Persistence(c.limit_hold_s), c.limit_push_min_m),
            c.teleop_timeout_s,
            c.target_lost_frames,
            WebLinkWatchdog(c.web_silence_s),
        )

    def reset_servo(self) -> None:
        """A new SERVO starts with clean counters."""
        self.solver.reset()
        self.limit.persistence.reset()

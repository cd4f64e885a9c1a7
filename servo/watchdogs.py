"""The servo tick's watchdogs, one small class each; bounds in servo/servo.toml.

Each ``update`` is called once per tick with what the tick just saw and returns the reason to
leave SERVO (a string) or None. The console's loop and the bench's trials run the same ones
(servo/tick.py): a bench run shows every alarm the console would have raised.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from servo.config import ServoWatchdogConfig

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
    """A frame older than ``max_age_s`` (or none) is not servoed on: nothing is sent that
    tick (the drives finish the step planned on the last fresh frame, as after a bad solve);
    ``max_in_a_row`` of them in a row: HOLD (resume on fresh frames and a click). One late
    frame is no reason to end SERVO (a renderer or a capture thread is late now and then on
    a busy machine), as one bad solve is not."""

    max_age_s: float
    max_in_a_row: int
    in_a_row: int = 0

    def stale(self, frame_age_s: float | None) -> str | None:
        """What is wrong with a frame of this age (None: it is fresh enough to servo on)."""
        if frame_age_s is None:
            return "no camera frame"
        if not np.isfinite(frame_age_s):  # a camera's stamp that is no time at all
            return "camera frame of unknown age"
        if frame_age_s > self.max_age_s * (1.0 + 1e-9):  # exactly the bound (rounding): within
            return f"camera frame {frame_age_s * 1e3:.0f} ms old (bound {self.max_age_s * 1e3:.0f})"
        return None

    def update(self, problem: str | None) -> str | None:
        """``problem``: this tick's ``stale``; the reason to leave SERVO, or None."""
        self.in_a_row = 0 if problem is None else self.in_a_row + 1
        if self.in_a_row >= self.max_in_a_row:
            return f"{problem}: {self.in_a_row} stale frames in a row"
        return None

    def reset(self) -> None:
        self.in_a_row = 0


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
class TargetLostWatchdog:
    """The target unseen for more than ``max_frames`` frames in a row: HOLD."""

    max_frames: int
    in_a_row: int = 0

    def update(self, seen: bool) -> str | None:
        self.in_a_row = 0 if seen else self.in_a_row + 1
        if self.in_a_row > self.max_frames:
            return f"target lost for more than {self.max_frames} frames"
        return None

    def reset(self) -> None:
        self.in_a_row = 0


@dataclass
class LimitWatchdog:
    """The controller pushing an actuator against its limit, short of its goal, for longer
    than the bound in SERVO: alarm and pause (the target cannot be reached from here; no
    wind-up against the limit).

    "Pushing" is the safety layer's limits cutting the request by more than ``push_min_m``
    (measured from the request made zero-sum: servo.safety). "Short of its goal" is the
    target further from it than the experiment's capture tolerance: a servo that has
    converged with an actuator resting at its limit (the static experiment starts with the
    endoscope retracted, where it can hardly bend; its cables' square box holds more than
    the round bend limit) is no reason to stop tracking."""

    persistence: Persistence
    push_min_m: float

    def update(self, limit_clip_m: float, short_of_goal: bool, t: float) -> str | None:
        if self.persistence.update(limit_clip_m > self.push_min_m and short_of_goal, t):
            return (
                f"actuator pushed against its limit (by {limit_clip_m * 1e6:.0f} um) short of "
                f"the target for more than {self.persistence.bound_s:.1f} s"
            )
        return None


@dataclass
class WallWatchdog:
    """The servo held at the ventricle wall by the safety layer's fixture (its steps refused
    there), short of its goal, for longer than the bound: alarm and pause. The target cannot
    be reached from here without touching the wall; the operator must choose another way."""

    persistence: Persistence

    def update(self, held_by: str | None, short_of_goal: bool, t: float) -> str | None:
        """``held_by``: the part held at the wall this tick, the tip or the sheath (None:
        nothing)."""
        if self.persistence.update(held_by is not None and short_of_goal, t):
            return (
                f"{held_by} held at the ventricle wall short of the target for more "
                f"than {self.persistence.bound_s:.1f} s: it cannot be reached without "
                "touching it"
            )
        return None


@dataclass
class ServoWatchdogs:
    camera: CameraWatchdog
    target_lost: TargetLostWatchdog
    solver: SolverWatchdog
    limit: LimitWatchdog
    wall: WallWatchdog

    @classmethod
    def from_config(cls, c: ServoWatchdogConfig, period_s: float) -> ServoWatchdogs:
        return cls(
            CameraWatchdog(c.camera_max_age_periods * period_s, c.camera_stale_max),
            TargetLostWatchdog(c.target_lost_frames),
            SolverWatchdog(c.solver_failures_max),
            LimitWatchdog(Persistence(c.limit_hold_s), c.limit_push_min_m),
            WallWatchdog(Persistence(c.limit_hold_s)),
        )

    def reset(self) -> None:
        """A new SERVO starts with clean counters."""
        self.camera.reset()
        self.target_lost.reset()
        self.solver.reset()
        self.limit.persistence.reset()
        self.wall.persistence.reset()

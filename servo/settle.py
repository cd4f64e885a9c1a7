"""A servo that has arrived stops: the in-position band of a motion controller, for the image.

Converged on a still target, the controller keeps answering the detector's noise: its setpoint
wanders by micrometres a period (0.2-1 um a step, 1-5 um over a third of a second, measured on
the static scenario). That wander is not harmless. It creeps a drive into the cables' play
while the cable stands still, and the next step that counts as a reversal crosses the play at
once: a marker converged to 0.4 px jumped to 9.8 px in one frame (docs/servoing.md, "the
play's per-step rule leaks").

So the step holds its setpoint once the servo has settled, and resumes on the first frame that
says it must:

    settled   <=>  for ``frames`` frames in a row: error <= enter_px, the goal still, and
                   every actuator's setpoint within ``still_m`` (max - min over those frames)
    resume    <=>  error > leave_px, or the goal moved (a new click, a path)

The setpoint's stillness is what tells a servo at rest from one tracking a moving target with a
small error (the dynamic scenario's board): there the setpoint moves by millimetres a second.
The band is judged on the frame that is being servoed on, so a disturbance (the forceps) is
answered on the very frame that shows it, as without the band.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from robot.params import MM  # metres per millimetre
from servo.config import SettleConfig
from servo.goal_watch import GoalWatch


@dataclass
class SettleLatch:
    enter_px: float
    leave_px: float
    frames: int
    still_m: float
    settled: bool = False
    _window: np.ndarray = field(default_factory=lambda: np.empty((0, 0)))  # (frames, n) setpoints
    _count: int = 0  # frames in a row that met the entry test (error, goal), up to ``frames``
    _goal: GoalWatch = field(default_factory=GoalWatch)

    @classmethod
    def from_config(cls, config: SettleConfig) -> SettleLatch:
        return cls(config.enter_px, config.leave_px, config.frames, config.still_mm * MM)

    def reset(self) -> None:
        """A new target or a new servo run: not settled, nothing remembered."""
        self.settled, self._count = False, 0
        self._goal.reset()

    def hold(
        self, error_px: float, setpoint: np.ndarray, goal_px: np.ndarray, moving: bool
    ) -> bool:
        """This frame's decision: True, hold ``setpoint`` (settled); False, servo.
        ``moving``: the goal's path ahead is not a held point (a trajectory)."""
        goal_moved = self._goal.moved(goal_px, moving)
        band_px = self.leave_px if self.settled else self.enter_px
        if goal_moved or not error_px <= band_px:  # (NaN: not seen, not settled)
            self.settled, self._count = False, 0
            return False
        if self.settled:
            return True
        q = np.asarray(setpoint, float)
        if self._count == 0 or self._window.shape[1] != len(q):
            self._window = np.repeat(q[None], self.frames, axis=0)
        self._window = np.roll(self._window, -1, axis=0)
        self._window[-1] = q
        self._count = min(self._count + 1, self.frames)
        still = bool(np.all(np.ptp(self._window, axis=0) <= self.still_m))
        self.settled = self._count >= self.frames and still
        return self.settled

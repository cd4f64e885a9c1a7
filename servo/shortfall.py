"""A servo held short of its target: the error stays while a limit shapes every step.

A goal at the edge of the tip's reach (the biopsy's rim, a point the bend limits or the
ventricle wall keep the camera from) is not refused: the servo closes on it as far as the
robot goes and then creeps, the safety layer trimming each step by micrometres (under the
limit-hold watchdog's push, so SERVO never pauses), the error stuck at 5-17 px. Each limit
shows among the active constraints, but none of them says the servo will not arrive. This
latch does, once, while it lasts:

    held short  <=>  the goal held still, and over the last ``hold_s``, on every frame
                     servoed on: error > ``min_error_px``, a reach constraint active (a
                     position, bend, wall, image or workspace limit: a speed limit only
                     slows the servo, it does not stop it short), and the error closed by
                     less than ``closing_px_s`` x ``hold_s``
    cleared     <=>  any of these fails on a frame (a new goal, the target lost, the error
                     closing or under the bound, nothing in the way)

What holds the servo back is named: the union of the constraints seen over the window.
Bounds in servo/servo.toml [shortfall].
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from servo.config import ShortfallConfig
from servo.goal_watch import GoalWatch

# what only slows the servo (the controller's rate rows, the safety layer's rate limit)
SPEED_ONLY = frozenset({"rate", "rate limit", "image speed"})


@dataclass
class ShortfallLatch:
    hold_s: float
    min_error_px: float
    closing_px_s: float
    held: str | None = None  # what holds it short (None: it is not)
    _window: deque[tuple[float, float, frozenset[str]]] = field(default_factory=deque)
    _goal: GoalWatch = field(default_factory=GoalWatch)
    _noticed: bool = False  # reported held short for this goal already

    @classmethod
    def from_config(cls, config: ShortfallConfig) -> ShortfallLatch:
        return cls(config.hold_s, config.min_error_px, config.closing_px_s)

    def reset(self) -> None:
        """A new servo run: nothing remembered."""
        self.held, self._noticed = None, False
        self._goal.reset()
        self._window.clear()

    def take_notice(self) -> bool:
        """True the first time this goal is held short (the audit trail's one line): a servo
        that creeps in and out of the bound is not reported on every crossing."""
        first = self.held is not None and not self._noticed
        self._noticed = self._noticed or first
        return first

    def update(
        self,
        t: float,
        error_px: float,
        constraints: tuple[str, ...],
        goal_px: np.ndarray,
        moving: bool,
    ) -> str | None:
        """One frame servoed on (``constraints``: the controller's active groups and the
        safety layer's reasons; ``moving``: the goal follows a path). Returns what holds the
        servo short of the target, or None."""
        goal_moved = self._goal.moved(goal_px, moving)
        self._noticed = self._noticed and not goal_moved
        reach = frozenset(constraints) - SPEED_ONLY
        if goal_moved or not reach or not error_px > self.min_error_px:  # (NaN: not seen)
            self._window.clear()
            self.held = None
            return None
        self._window.append((t, error_px, reach))
        while len(self._window) > 1 and t - self._window[1][0] >= self.hold_s:
            self._window.popleft()  # the oldest kept is the newest at least hold_s old
        t0, e0, _ = self._window[0]
        if t - t0 >= self.hold_s and e0 - error_px < self.closing_px_s * (t - t0):
            self.held = ", ".join(sorted(frozenset().union(*(w[2] for w in self._window))))
        else:
            self.held = None
        return self.held

"""Has the servo's goal moved since the last frame? One answer for the latches that need it.

The settle band (servo/settle.py) and the shortfall latch (servo/shortfall.py) both start over
when the goal moves: a new click, or a path that carries the goal on (the letters, a dynamic
reference). A path is told by the goal ahead over the horizon differing from the goal now.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def follows_path(goal_px: np.ndarray, goal_ahead_px: np.ndarray | None) -> bool:
    """True when the goal's path ahead is not the held point ``goal_px`` (a trajectory)."""
    return goal_ahead_px is not None and bool(np.any(goal_ahead_px != goal_px))


@dataclass
class GoalWatch:
    """Remembers the last frame's goal to tell whether this frame's moved."""

    _goal_px: np.ndarray | None = None

    def reset(self) -> None:
        self._goal_px = None

    def moved(self, goal_px: np.ndarray, moving: bool) -> bool:
        """This frame's goal differs from the last one's, or it follows a path (``moving``).
        The first frame after a reset has nothing to differ from: not moved."""
        goal = np.asarray(goal_px, float)
        previous, self._goal_px = self._goal_px, goal
        return moving or (previous is not None and not np.array_equal(goal, previous))

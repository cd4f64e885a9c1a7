"""Retract to safe: the robot backs out the way it came until its tip is clear of the walls.

Why the way it came, and not straight back along the insertion axis (what the issue first
asked for): the sheath and the endoscope are bent inside the ventricles. Pulling the insertion
stage back with the bends held translates the bent tip parallel to the axis, off the track the
body came in by: in the biopsy phantom, from where 10 s of insertion stopped the tip, 11.5 mm
of pure withdrawal drives the model's tip 0.1 mm into tissue and 18.5 mm of it 3.5 mm in
(docs/console.md, "Anatomy"). Every pose the robot has held is one the anatomy let it reach,
so the trail of its own setpoints is a path known to fit: retracing it, newest first, undoes
the last motions in reverse (an insertion is withdrawn, a bend that swung the tip to the wall
swings it back).

``RetractTrail`` keeps the setpoints, thinned to one per ``spacing_m`` of actuator travel and
bounded in length (the oldest are dropped: the trail then starts later, never elsewhere).
``Retract`` is one retraction: each tick it moves one tick's travel (a fraction of the actuator
speed limits) back along the trail, taken as a polyline, and it ends when the tip's clearance
reaches ``clear_m`` or when the trail is used up (back where it began).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from itertools import islice

import numpy as np

from robot.meshes.clearance import RobotClearance


class RetractTrail:
    """The setpoints the robot came by, oldest first, one per ``spacing_m`` of travel (the
    largest actuator change) and at most ``capacity`` of them."""

    def __init__(self, spacing_m: float, capacity: int) -> None:
        self.spacing_m = spacing_m
        self._points: deque[np.ndarray] = deque(maxlen=capacity)

    def __len__(self) -> int:
        return len(self._points)

    def offer(self, setpoint: np.ndarray) -> None:
        """Called every tick with the commanded setpoint; kept when it moved far enough."""
        q = np.asarray(setpoint, float)
        if not self._points or np.abs(q - self._points[-1]).max() >= self.spacing_m:
            self._points.append(q.copy())

    def newest(self, k: int) -> np.ndarray:
        """The newest ``k`` points, newest first, (<=k, 8)."""
        return np.array(list(islice(reversed(self._points), k))).reshape(-1, 8)

    def drop_newest(self, n: int = 1) -> None:
        """The newest ``n`` points were passed on the way back; the first point always stays
        (where the trail began)."""
        for _ in range(min(n, len(self._points) - 1)):
            self._points.pop()


@dataclass(frozen=True)
class RetractStep:
    q_target: np.ndarray | None  # (8,) the setpoint for this tick (None: done)
    done: str | None  # why the retraction ended (None: it goes on)
    clear: bool  # the tip is at least clear_m from the walls
    tip_m: float  # the tip's clearance at the setpoint [m]


LOOKAHEAD_POINTS = 64  # trail points one tick may pass (at 0.1 mm spacing: 6 mm a tick)


class Retract:
    """One retraction along ``trail``, ending at ``clear_m`` of tip clearance."""

    def __init__(self, trail: RetractTrail, clearance: RobotClearance, clear_m: float) -> None:
        self.trail, self.clearance, self.clear_m = trail, clearance, clear_m

    def step(self, setpoint: np.ndarray, step_max: np.ndarray) -> RetractStep:
        """The point one tick's travel back along the trail from ``setpoint``: the trail as a
        polyline, its length measured in ticks (each segment's largest actuator change over
        that actuator's allowed step ``step_max`` (8,) [m]), cut at one tick."""
        q = np.asarray(setpoint, float)
        tip_m = self.clearance.tip(q).tip_m
        if tip_m >= self.clear_m:
            return RetractStep(None, f"tip {tip_m * 1e3:.1f} mm from the wall", True, tip_m)
        path = np.vstack([q, self.trail.newest(LOOKAHEAD_POINTS)])
        ticks = (np.abs(np.diff(path, axis=0)) / step_max).max(axis=1)  # per segment
        if ticks.sum() <= 1e-9:  # on the trail's first point: nowhere further back
            return RetractStep(
                None,
                f"back where the trail began, tip {tip_m * 1e3:.1f} mm from the wall",
                False,
                tip_m,
            )
        reach = np.cumsum(ticks)
        i = int(np.searchsorted(reach, 1.0))  # the segment this tick's travel ends in
        if i >= len(ticks):  # the whole lookahead is within one tick: go to its end
            self.trail.drop_newest(len(ticks) - 1)
            return RetractStep(path[-1], None, False, tip_m)
        into = (1.0 - (reach[i] - ticks[i])) / ticks[i]  # the fraction of segment i covered
        self.trail.drop_newest(i)  # the points passed before segment i
        return RetractStep(path[i] + into * (path[i + 1] - path[i]), None, False, tip_m)

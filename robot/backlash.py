"""The inverse of the cables' play (a dead band on reversal), between the controller's
actuator space and the drives: the commanded drive position leads the setpoint by half the
play in the direction the cable last moved, so the cable itself follows the setpoint.

The plant's model of the play (robot/plant/simulator.py ``_advance_actuators``): the cable's
effective position stays within half the play of its drive and moves only when the drive
pushes it. With a drive commanded to ``setpoint + d * play / 2`` (``d`` = +-1, the direction
of the last motion), the cable sits at the setpoint once the play is taken up; the drive's
encoder reads the drive, so the cable's position is estimated as ``measured - d * play / 2``.
Insertion axes (0 and 4) have no cable and no play. This is the classic dead-band inverse
(a lead of the play's half width on each reversal); it compensates the play identified on the
device (``backlash_compensation_mm``, servo.toml), not the true one, which the bench varies.
"""

from __future__ import annotations

import numpy as np

CABLES = np.array([1, 2, 3, 5, 6, 7])  # the cable actuators; 0 and 4 are insertion stages
REVERSAL_M = 1e-6  # a setpoint change smaller than this does not reverse a cable


class BacklashInverse:
    def __init__(self, play_m: float) -> None:
        self.half_m = 0.5 * play_m
        self.direction = np.zeros(8)  # -1, 0 (not yet moved) or +1 per actuator

    def reset(self) -> None:
        """A new run: no direction known, the drives are taken where they are."""
        self.direction[:] = 0.0

    def lead_m(self) -> np.ndarray:
        """The drives' lead over the cables [m] (8,), from the last directions."""
        return self.direction * self.half_m

    def cables(self, drives: np.ndarray) -> np.ndarray:
        """Where the cables are, from drive positions (measured or commanded) (8,)."""
        return np.asarray(drives, float) - self.lead_m()

    def drives(self, setpoint: np.ndarray, command: np.ndarray) -> np.ndarray:
        """The drive command for a new cable ``command`` from the current cable ``setpoint``:
        the directions follow the step where it is larger than REVERSAL_M."""
        step = np.asarray(command, float) - np.asarray(setpoint, float)
        moved = np.zeros(8, bool)
        moved[CABLES] = np.abs(step[CABLES]) > REVERSAL_M
        self.direction = np.where(moved, np.sign(step), self.direction)
        return np.asarray(command, float) + self.lead_m()

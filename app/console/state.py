"""What the controller owns between ticks: one typed record, changed only by the loop's own
thread (operator commands at the start of a tick, watchdogs during it)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from app.console.messages import Teleop
from app.console.modes import Mode
from robot.driver import AuxState
from servo.retract import Retract
from servo.safety import CommandRecord


@dataclass(frozen=True)
class DrawnPath:
    """A path drawn on the inner image for the target to follow."""

    points_px: np.ndarray  # (N, 2)
    speed_px_s: float
    t_start_s: float  # loop time the path was set


@dataclass(frozen=True)
class OperatorInput:
    """The newest teleoperation input and the loop time it arrived."""

    command: Teleop
    t_s: float


@dataclass
class LoopState:
    mode: Mode
    desired_px: np.ndarray  # (2,) where the target is servoed to (the scenario's goal at start)
    path: DrawnPath | None = None
    aux: AuxState = field(default_factory=AuxState)
    operator: OperatorInput | None = None
    teleop_idle_since_s: float | None = None  # TELEOP without a held deadman since (loop time)
    last_command: CommandRecord | None = None  # the last command sent to the driver
    retraction: Retract | None = None  # the retraction under way (RETRACT only)

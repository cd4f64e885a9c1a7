"""The loop's modes and the one table of the transitions between them (as dVRK's teleoperation
components declare theirs): from, to, who may cause it, and why it exists. ``ControlLoop.enter``
refuses (and audits) any transition that is not in the table.

HOLD: the robot holds its setpoint (start-up, after a reset, after any pause).
TELEOP: the operator jogs the view (deadman held, input fresh).
SERVO: visual servoing to a clicked target.
RETRACT: "retract to safe": the robot retraces its own trail until the tip is clear of the
walls (servo/retract.py), then HOLD.
ESTOP: latched; nothing moves until a reset, which goes to HOLD, never back to motion.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum


class Mode(StrEnum):
    HOLD = "HOLD"
    TELEOP = "TELEOP"
    SERVO = "SERVO"
    RETRACT = "RETRACT"
    ESTOP = "ESTOP"


class Actor(StrEnum):
    OPERATOR = "operator"  # a command from the lease holder (E-STOP: from any client)
    WATCHDOG = "watchdog"  # a servo or link watchdog pausing the robot
    FAULT = "fault"  # the robot's own faults, and the loop's internal errors


@dataclass(frozen=True)
class Transition:
    source: Mode
    target: Mode
    by: frozenset[Actor]
    why: str


H, T, S, R, E = Mode.HOLD, Mode.TELEOP, Mode.SERVO, Mode.RETRACT, Mode.ESTOP
OP, WD, FAULT = Actor.OPERATOR, Actor.WATCHDOG, Actor.FAULT

TRANSITIONS: tuple[Transition, ...] = (
    Transition(H, T, frozenset({OP}), "operator input with the deadman held"),
    Transition(H, S, frozenset({OP}), "a click on a target (tag or textured patch)"),
    Transition(T, S, frozenset({OP}), "a click while jogging"),
    Transition(S, T, frozenset({OP}), "stick motion aborts servoing"),
    Transition(
        T, H, frozenset({OP, WD}), "operator HOLD, deadman released, lease change, web silent"
    ),
    Transition(S, H, frozenset({OP, WD}), "operator HOLD, lease change, a servo watchdog"),
    *(Transition(m, R, frozenset({OP}), "retract to safe") for m in (H, T, S)),
    Transition(R, T, frozenset({OP}), "stick motion aborts the retraction"),
    Transition(R, H, frozenset({OP, WD}), "clear of the wall, trail used up, operator HOLD"),
    *(
        Transition(m, E, frozenset({OP, FAULT}), "E-STOP, a robot fault, an internal error")
        for m in (H, T, S, R)
    ),
    Transition(E, H, frozenset({OP}), "reset by the lease holder (never back to motion)"),
)
_TABLE = {(t.source, t.target): t for t in TRANSITIONS}


def transition(source: Mode, target: Mode, by: Actor) -> Transition | None:
    """The table's entry if ``by`` may move the loop from ``source`` to ``target``."""
    t = _TABLE.get((Mode(source), Mode(target)))
    return t if t is not None and by in t.by else None

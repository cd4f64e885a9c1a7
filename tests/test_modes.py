"""The mode machine: one table of transitions (from, to, by whom); anything else is refused
and audited, whoever asks."""

from __future__ import annotations

import pytest

from app.console.clock import SimClock
from app.console.factory import build_console
from app.console.modes import TRANSITIONS, Actor, Mode, transition
from robot.params import RobotParams
from servo.scenarios.schema import load_scenario


def test_estop_latches_and_reset_only_holds() -> None:
    for target in (Mode.TELEOP, Mode.SERVO):
        for by in Actor:
            assert transition(Mode.ESTOP, target, by) is None
    assert transition(Mode.ESTOP, Mode.HOLD, Actor.OPERATOR) is not None
    assert transition(Mode.ESTOP, Mode.HOLD, Actor.WATCHDOG) is None  # only a reset


def test_only_the_operator_starts_motion_and_anyone_may_stop_it() -> None:
    for t in TRANSITIONS:
        if t.target in (Mode.TELEOP, Mode.SERVO):
            assert t.by == {Actor.OPERATOR}, t
    for source in (Mode.HOLD, Mode.TELEOP, Mode.SERVO):
        assert transition(source, Mode.ESTOP, Actor.FAULT) is not None
        assert transition(source, Mode.ESTOP, Actor.OPERATOR) is not None


@pytest.mark.parametrize("by", list(Actor))
def test_the_loop_refuses_what_the_table_does_not_allow(params: RobotParams, by: Actor) -> None:
    loop = build_console(params, load_scenario("static"), clock=SimClock()).loop
    assert loop.enter(Mode.ESTOP, "test", Actor.FAULT) and loop.mode == Mode.ESTOP
    assert not loop.enter(Mode.SERVO, "test", by) and loop.mode == Mode.ESTOP
    refused = [e.text for e in loop.audit.entries() if e.kind == "refused"]
    assert refused and "not an allowed transition" in refused[-1]

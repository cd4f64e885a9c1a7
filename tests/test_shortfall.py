"""A servo held short of its target (servo/shortfall.py): told when a reach limit shapes every
step and the error stays, never for a servo that is closing, only slowed, or has arrived."""

from __future__ import annotations

import numpy as np
import pytest

from app.console.clock import SimClock
from app.console.factory import build_console
from app.console.messages import parse_command
from robot.params import RobotParams
from servo.scenarios.runner import Trial
from servo.scenarios.schema import load_scenario, scenario_from_dict
from servo.shortfall import ShortfallLatch

GOAL = np.array([300.0, 200.0])
DT = 1.0 / 30.0
BEND = ("bend or range limit",)


def latch() -> ShortfallLatch:
    return ShortfallLatch(hold_s=1.0, min_error_px=3.0, closing_px_s=1.0)


def run(s: ShortfallLatch, errors: np.ndarray, constraints=BEND, goal=GOAL) -> list[str | None]:
    return [s.update(k * DT, float(e), constraints, goal, False) for k, e in enumerate(errors)]


def test_a_stuck_error_under_a_limit_is_held_short_after_hold_s_and_not_before() -> None:
    held = run(latch(), np.full(45, 16.8))
    first = next(k for k, h in enumerate(held) if h)
    assert first == 30  # the first frame a whole second after the stretch began
    assert held[-1] == "bend or range limit"


def test_what_holds_it_is_every_limit_seen_over_the_window() -> None:
    s = latch()
    for k in range(40):
        reasons = ("actuator", "wall") if k % 2 else ("slowed near the ventricle wall",)
        held = s.update(k * DT, 10.0, reasons, GOAL, False)
    assert held == "actuator, slowed near the ventricle wall, wall"


@pytest.mark.parametrize(
    "case",
    ["closing", "speed limit only", "nothing in the way", "arrived", "not seen"],
)
def test_a_servo_on_its_way_or_arrived_is_not_held_short(case: str) -> None:
    errors = np.full(90, 12.0)
    constraints: tuple[str, ...] = BEND
    if case == "closing":  # 1.5 px/s: slow, but it gets there
        errors = 12.0 - 1.5 * DT * np.arange(90)
    elif case == "speed limit only":
        constraints = ("rate", "rate limit")
    elif case == "nothing in the way":
        constraints = ()
    elif case == "arrived":
        errors = np.full(90, 2.5)  # under min_error_px
    else:
        errors = np.full(90, np.nan)
    assert not any(run(latch(), errors, constraints))


def test_a_new_goal_a_path_or_a_lost_target_clears_it_and_a_new_goal_is_told_again() -> None:
    s = latch()
    run(s, np.full(40, 16.8))
    assert s.held is not None and s.take_notice() and not s.take_notice()  # once a goal
    assert s.update(40 * DT, float("nan"), BEND, GOAL, False) is None  # lost: cleared
    run(s, np.full(40, 16.8))
    assert s.held is not None and not s.take_notice()  # the same goal: not told twice
    assert s.update(81 * DT, 16.8, BEND, GOAL, True) is None  # a path
    assert s.update(82 * DT, 16.8, BEND, GOAL + 5.0, False) is None  # a new goal
    run(s, np.full(40, 16.8), goal=GOAL + 5.0)
    assert s.take_notice()


def _rim(goal_px: tuple[float, float] | None):
    """The biopsy without its forceps, the MPC unpaced (``blur_px = 0``: the case was found
    on its route; paced, 2026-12-25, the tip meets the wall elsewhere toward (550, 180) px
    and creeps along it, 10 px short after 5 s, the latch on and off)."""
    base = load_scenario("biopsy").model_dump()
    base["controller"]["blur_px"] = 0.0
    data = {**base, "disturbances": []}
    if goal_px is not None:
        data["desired_px"] = list(goal_px)
    return scenario_from_dict(data)


@pytest.mark.parametrize("goal_px", [(550.0, 180.0), None])
def test_the_bench_tells_a_rim_goal_held_short_and_the_shipped_goal_not(
    params: RobotParams, goal_px: tuple[float, float] | None
) -> None:
    """(550, 180) px: the pineal marker at the edge of the tip's reach (the bend limits and
    the ventricle wall stop it ~17 px short, SERVO never pauses); the shipped goal arrives."""
    outcomes = []
    trial = Trial(_rim(goal_px), params, 30)
    trial.observer = lambda t, state, image, out, goal, target: outcomes.append(out)
    trace = trial.run(4.0)
    notices = [o.notice for o in outcomes if o.notice]
    if goal_px is None:
        assert not notices and trace.held_short_frames == 0
        return
    assert not trace.alarms  # nothing paused: the servo creeps at the limit
    assert len(notices) == 1 and "px short of the target by" in notices[0]
    assert "bend or range limit" in outcomes[-1].step.held_short
    assert trace.error_px[-1] > 10.0  # it is short indeed
    assert trace.held_short_frames > 30


def test_the_console_shows_it_on_the_page_and_warns_in_the_audit_trail_once(
    params: RobotParams,
) -> None:
    loop = build_console(params, _rim(None), clock=SimClock()).loop
    loop.submit(parse_command({"type": "desired", "x": 550.0, "y": 180.0}))
    for _ in range(200):  # until the overlay shows the pineal marker (5 Hz)
        loop.clock.advance(loop.dt)
        loop.tick()
        tags = {d["id"]: d for d in loop.snapshot().telemetry.get("detections", [])}
        if 30 in tags:
            break
    loop.submit(
        parse_command({"type": "click", "x": tags[30]["centre"][0], "y": tags[30]["centre"][1]})
    )
    for _ in range(round(4.0 / loop.dt)):
        loop.clock.advance(loop.dt)
        loop.tick()
    telemetry = loop.snapshot().telemetry
    assert telemetry["mode"] == "SERVO"
    assert "bend or range limit" in telemetry["held_short"]
    warnings = [e.text for e in loop.audit.entries() if e.kind == "warning"]
    assert len(warnings) == 1 and "short of the target" in warnings[0], warnings
    assert not [e.text for e in loop.audit.entries() if e.kind == "alarm"]  # SERVO goes on

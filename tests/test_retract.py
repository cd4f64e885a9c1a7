"""Retract to safe (servo/retract.py): the robot backs out along its own trail in the biopsy
scenario's phantom until the tip is clear of the walls; stick motion and E-STOP take over."""

from __future__ import annotations

import numpy as np
import pytest
from phantom_console import biopsy_loop, run_ticks, tip_in_cavities

from app.console.clock import SimClock
from app.console.factory import build_console
from app.console.messages import parse_command
from robot.params import MM
from servo.safety import WALL_STOP
from servo.scenarios.schema import load_scenario


def _retract(loop, bound_ticks: int = 600) -> tuple[dict, list[float]]:
    """Press "retract to safe" and tick until it ends; the true tip's clearances on the way."""
    loop.submit(parse_command({"type": "retract"}))
    tel, true_tip = run_ticks(loop, 1), []
    assert loop.mode == "RETRACT", [e.text for e in loop.audit.entries()][-3:]
    for _ in range(bound_ticks):
        tel = run_ticks(loop, 1)
        true_tip.append(tip_in_cavities(loop))
        if loop.mode != "RETRACT":
            break
    return tel, true_tip


def test_retract_to_safe_retraces_the_way_in_until_the_tip_is_clear(params, tmp_path) -> None:
    """The view swung toward one wall, then insertion held into another: "retract to safe"
    backs out along the robot's own trail until the tip is retract_clear_mm from the walls
    (above the margin), staying in the fluid, and holds. The shipped margins."""
    loop = biopsy_loop(params)
    anatomy = loop.config.servo.anatomy
    run_ticks(loop, 90, y=1.0)
    tel = run_ticks(loop, 150, insertion=1.0)
    assert tel["wall_mm"][0] < anatomy.wall_margin_mm and WALL_STOP in tel["active"]
    tel, true_tip = _retract(loop)
    assert loop.mode == "HOLD" and min(true_tip) > 0
    setpoint = loop.driver.read_state().setpoint
    assert loop.clearance.at(setpoint).tip_m >= anatomy.retract_clear_mm * MM - 1e-9
    tel = run_ticks(loop, round(0.5 / loop.dt))  # the plant settles: the measured tip is clear too
    assert tel["wall_mm"][0] > anatomy.wall_margin_mm
    texts = [e.text for e in loop.audit.entries()]
    assert any("RETRACT -> HOLD: retract to safe done: tip" in t for t in texts)
    assert not any("could not clear" in t for t in texts)


def test_retract_that_cannot_clear_the_margin_ends_where_the_trail_began(params, tmp_path) -> None:
    """A clearance asked for that nowhere on the way in had (4.5 mm; the start has 3.6): the
    retraction retraces the whole trail to the start pose and raises an alarm that says so."""
    overrides = "[servo.anatomy]\nwall_slow_mm = 5.0\nretract_clear_mm = 4.5\n"
    loop = biopsy_loop(params, overrides, tmp_path)
    q_start = loop.driver.read_state().setpoint.copy()
    run_ticks(loop, 150, insertion=1.0)
    _, true_tip = _retract(loop)
    assert loop.mode == "HOLD" and min(true_tip) > 0
    setpoint = loop.driver.read_state().setpoint
    spacing = loop.config.servo.anatomy.trail_spacing_mm * MM
    assert np.abs(setpoint - q_start).max() <= spacing
    alarms = [e.text for e in loop.audit.entries() if e.kind == "alarm"]
    assert alarms and "could not clear the wall: back where the trail began" in alarms[-1]


def test_stick_motion_takes_over_from_a_retraction_and_estop_stops_it(params) -> None:
    loop = biopsy_loop(params)
    run_ticks(loop, 60, insertion=1.0)
    loop.submit(parse_command({"type": "retract"}))
    run_ticks(loop, 2)
    assert loop.mode == "RETRACT"
    run_ticks(loop, 1, x=0.5)
    assert loop.mode == "TELEOP" and loop.state.retraction is None
    loop.submit(parse_command({"type": "retract"}))
    run_ticks(loop, 2)
    loop.submit(parse_command({"type": "estop"}))
    run_ticks(loop, 1)  # E-STOP holds where the robot is
    q = loop.driver.read_state().setpoint.copy()
    run_ticks(loop, 10)
    assert loop.mode == "ESTOP" and np.array_equal(loop.driver.read_state().setpoint, q)


def test_retract_needs_an_anatomy(params) -> None:
    loop = build_console(params, load_scenario("static"), clock=SimClock()).loop
    loop.submit(parse_command({"type": "retract"}))
    run_ticks(loop, 2)
    assert loop.mode == "HOLD"
    assert "no anatomy" in [e.text for e in loop.audit.entries() if e.kind == "refused"][-1]


def test_the_trail_is_thinned_and_bounded() -> None:
    from servo.retract import RetractTrail

    trail = RetractTrail(spacing_m=0.99e-4, capacity=5)
    for k in range(100):  # 10 um steps: one point per 0.1 mm
        trail.offer(np.full(8, k * 1e-5))
    assert len(trail) == 5 and trail.newest(1)[0] == pytest.approx(np.full(8, 9e-4))
    trail.drop_newest(10)  # where the trail begins is kept
    assert len(trail) == 1 and trail.newest(3)[0] == pytest.approx(np.full(8, 5e-4))

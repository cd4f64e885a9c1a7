"""Calibrating the cables' play in the console (app/console/play_calibration.py): the servoed
tag taken around the bench's diamond, the play identified from the record and compensated.
Ticked by hand on a simulated clock; the identification's own thread is waited for."""

from __future__ import annotations

from dataclasses import replace

import pytest
from helpers import tag_shown, tick

from app.console.clock import SimClock
from app.console.factory import build_console
from app.console.loop import ControlLoop
from app.console.messages import parse_command
from robot.params import RobotParams
from servo.scenarios.schema import Scenario, load_scenario, scenario_from_dict
from sessions.schemas import TelemetryMsg


def _servoing(params: RobotParams, scenario: Scenario, target: int, seed: int) -> ControlLoop:
    """``scenario``'s console, ``target`` clicked and servoed for a second."""
    loop = build_console(params, scenario, clock=SimClock(), seed=seed).loop
    x, y = tag_shown(loop, target)
    loop.submit(parse_command({"type": "click", "x": x, "y": y}))
    tick(loop, round(1.0 / loop.dt))
    assert loop.mode == "SERVO"
    return loop


def _servoing_tag_20(params: RobotParams, play_mm: float | None, seed: int) -> ControlLoop:
    """The letters' board (tag 20, the calibration's own), its plant with ``play_mm`` of
    play (None: the default plant's)."""
    data = load_scenario("cair").model_dump()
    if play_mm is not None:
        data["plant"] = {"backlash": {"play_mm": play_mm}}
    return _servoing(params, scenario_from_dict(data), 20, seed)


def _shown(loop: ControlLoop) -> TelemetryMsg:
    """The tick's telemetry, strict (the page's message less its event and error lists)."""
    page = loop.snapshot().telemetry
    return TelemetryMsg.model_validate(
        {k: v for k, v in page.items() if k not in ("errors", "events")}
    )


def _texts(loop: ControlLoop, kind: str) -> list[str]:
    return [e.text for e in loop.audit.entries() if e.kind == kind]


@pytest.mark.parametrize(("plant_play_mm", "expected_mm"), [(0.3, 0.3), (None, 0.1), (0.0, 0.0)])
def test_calibrating_in_the_console_finds_a_worn_plants_play_and_keeps_the_device_s(
    params: RobotParams, plant_play_mm: float | None, expected_mm: float
) -> None:
    """0.3 mm of play on the plant: found and compensated from then on; the default plant
    (0.1 mm, the device file's): kept; cables without play, which the device file's 0.1 mm
    throws into a limit cycle (the transmission suspends their lead, with an alarm that says
    so): none found. SERVO holds throughout, and the tag is held on the desired point, seen
    every frame, at the end."""
    loop = _servoing_tag_20(params, plant_play_mm, seed=1)
    loop.submit(parse_command({"type": "calibrate_play"}))
    tick(loop)
    shown = _shown(loop)
    assert shown.play is not None and shown.play.startswith("calibrating")
    assert loop.state.path is not None
    end = loop.calibration.record.t_end_s
    tick(loop, round(12.0 / loop.dt))
    assert loop.calibration.record is not None  # still on the diamond
    while loop.calibration.record is not None:
        tick(loop)
    loop.calibration.wait(timeout_s=60.0)
    tick(loop, round(3.0 / loop.dt))  # the path back to the desired point (1.7 s), held
    assert loop.state.path is None
    shown = _shown(loop)
    assert shown.play_mm == pytest.approx([expected_mm, 0.1])  # the endoscope's untouched
    assert shown.play is not None and shown.play.startswith("calibrated")
    assert loop.calibration.compensation is not None
    assert loop.calibration.compensation.play_m()[1:4] == pytest.approx(expected_mm * 1e-3)
    infos = [t for t in _texts(loop, "info") if t.startswith("play calibration:")]
    verb = "stays" if plant_play_mm is None else "is"
    assert f"the sheath's play {verb} {expected_mm:.3f} mm" in infos[-1]
    alarms = _texts(loop, "alarm")
    if plant_play_mm == 0.0:  # the cycle: the lead suspended on the sheath, told once
        assert len(alarms) == 1 and alarms[0].startswith("the sheath's cables reverse"), alarms
    else:
        assert not alarms, alarms
    assert loop.mode == "SERVO"
    assert end > 12.0  # the record ran the whole diamond: 3 s at its corner, then 9.5 s
    held = []
    for _ in range(round(2.0 / loop.dt)):
        tick(loop)
        held.append(loop.snapshot().telemetry["error_px"])
    assert None not in held and max(held) < 5.0, held  # seen each frame, on the desired point


def test_calibrating_is_refused_outside_servo_and_abandoned_when_servo_ends(
    params: RobotParams,
) -> None:
    data = load_scenario("cair").model_dump()
    loop = build_console(params, scenario_from_dict(data), clock=SimClock()).loop
    tick(loop, 3)
    loop.submit(parse_command({"type": "calibrate_play"}))
    tick(loop)
    assert _texts(loop, "refused")[-1].startswith("play calibration: servo a tag")
    assert loop.calibration.record is None and loop.state.path is None

    loop = _servoing_tag_20(params, None, seed=0)
    loop.submit(parse_command({"type": "calibrate_play"}))
    tick(loop, 30)
    loop.submit(parse_command({"type": "calibrate_play"}))  # a second while one runs
    tick(loop)
    assert "already under way" in _texts(loop, "refused")[-1]
    loop.submit(parse_command({"type": "hold"}))
    tick(loop)
    assert _texts(loop, "alarm")[-1].startswith("play calibration abandoned: SERVO ended")
    assert loop.calibration.record is None and loop.state.path is None
    assert loop.calibration.play_mm() == pytest.approx([0.1, 0.1])  # as it was
    assert loop.calibration.status(0.0) == "device file"


def test_calibrating_on_a_moving_board_is_refused(params: RobotParams) -> None:
    """The dynamic scenario's board rides its guide: its motion would be taken for the
    cables' (a bank run during such trials picked 0.3-0.4 mm on a 0.1 mm plant)."""
    scenario = load_scenario("dynamic")
    loop = _servoing(params, scenario, scenario.targets[0], seed=0)
    loop.submit(parse_command({"type": "calibrate_play"}))
    tick(loop)
    assert "the simulated board moves" in _texts(loop, "refused")[-1]
    assert loop.calibration.record is None


def test_changing_the_desired_point_abandons_the_calibration(params: RobotParams) -> None:
    loop = _servoing_tag_20(params, None, seed=0)
    loop.submit(parse_command({"type": "calibrate_play"}))
    tick(loop, 10)
    loop.submit(parse_command({"type": "desired", "x": 300.0, "y": 300.0}))
    tick(loop)
    assert "the desired point or the path was changed" in _texts(loop, "alarm")[-1]
    assert loop.calibration.record is None and loop.mode == "SERVO"


def test_a_device_without_play_compensation_refuses_it(params: RobotParams) -> None:
    none = replace(
        params,
        sheath=replace(params.sheath, play_compensation=0.0),
        endoscope=replace(params.endoscope, play_compensation=0.0),
    )
    loop = _servoing_tag_20(none, None, seed=0)
    loop.submit(parse_command({"type": "calibrate_play"}))
    tick(loop)
    assert "compensates no play" in _texts(loop, "refused")[-1]
    assert _shown(loop).play_mm is None

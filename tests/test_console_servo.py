"""The console's own loop on each shipped scenario: a click on the target holds SERVO for the
scenario's whole duration, with no alarm, and keeps the target within the paper's MPE. Ticked
by hand on a simulated clock: the figures are the same on an idle and a busy machine."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import tag_shown, tick

from app.console.clock import SimClock
from app.console.factory import build_console
from app.console.messages import parse_command
from robot.params import RobotParams
from servo.camera.model import MPE_PX
from servo.scenarios.schema import load_scenario, scenario_from_dict, shipped


@pytest.mark.parametrize("name", shipped())
def test_a_click_on_the_target_holds_servo_for_the_whole_scenario(
    params: RobotParams, name: str
) -> None:
    scenario = load_scenario(name)
    loop = build_console(params, scenario, clock=SimClock()).loop
    if scenario.targets:
        x, y = tag_shown(loop, scenario.targets[0])
    else:  # markerless: a click on the tissue point
        tick(loop, 3)
        x, y = scenario.patches_px[0]
    loop.submit(parse_command({"type": "click", "x": x, "y": y}))
    errors, modes = [], set()
    for _ in range(round(scenario.duration_s / loop.dt)):
        tick(loop)
        t = loop.snapshot().telemetry
        modes.add(t["mode"])
        if t["error_px"] is not None:
            errors.append(t["error_px"])
    alarms = [e.text for e in loop.audit.entries() if e.kind == "alarm"]
    assert modes == {"SERVO"} and not alarms, (modes, alarms)
    settled = np.asarray(errors[round(1.0 / loop.dt) :])  # after a second of capture
    assert len(settled) > 0.9 * (len(errors) - 1.0 / loop.dt)
    assert settled.max() < MPE_PX, f"{name}: worst error {settled.max():.1f} px"


def test_the_console_servos_through_a_camera_two_frames_late(params: RobotParams) -> None:
    """The console's simulated camera two frames late (as a USB endoscope camera can be): the
    loop reads the frame's age from its clock, and the MPC pairs the frame with its model as
    it was then, so the marker is held within a pixel; paired with the model now it rang
    (docs/servoing.md, "A late camera")."""
    late = {"camera_effects": {"latency_frames": 2}}
    scenario = scenario_from_dict({**load_scenario("static").model_dump(), **late})
    loop = build_console(params, scenario, clock=SimClock()).loop
    x, y = tag_shown(loop, scenario.targets[0])
    loop.submit(parse_command({"type": "click", "x": x, "y": y}))
    errors = []
    for _ in range(round(4.0 / loop.dt)):
        tick(loop)
        t = loop.snapshot().telemetry
        errors.append(np.nan if t["error_px"] is None else t["error_px"])
    alarms = [e.text for e in loop.audit.entries() if e.kind == "alarm"]
    assert loop.mode == "SERVO" and not alarms, alarms
    assert np.nanmax(errors[-round(1.0 / loop.dt) :]) < 1.0

"""The console and the bench run one servo tick (servo/tick.py): the console's own loop,
ticked by hand on a simulated clock, and a bench trial of the same scenario and seed give the
same error, frame for frame, from the click on. The bench renders colour here, as the console
does; its default grey rendering is checked against the same figures more loosely."""

from __future__ import annotations

import numpy as np
import pytest

from app.console.clock import SimClock
from app.console.factory import build_console
from app.console.messages import parse_command
from robot.params import RobotParams
from servo.config import default_servo_config
from servo.scenarios.runner import Trial
from servo.scenarios.schema import load_scenario, shipped

SEED = 3
RUN_S = 3.0


def console_run(params: RobotParams, name: str) -> tuple[int, np.ndarray]:
    """Ticks until the target is shown, a click on it, then RUN_S of SERVO: (the tick the
    click was applied in, the error of each tick from then on)."""
    scenario = load_scenario(name)
    loop = build_console(params, scenario, seed=SEED, clock=SimClock(0.0)).loop
    target = scenario.targets[0] if scenario.targets else None  # None: a markerless click

    def tick() -> dict:
        loop.tick()
        loop.clock.advance(loop.dt)
        return loop.snapshot().telemetry

    if target is None:
        for _ in range(3):
            tick()
        x, y = scenario.patches_px[0]
    else:
        for _ in range(200):
            tags = {d["id"]: d for d in tick()["detections"]}
            if target in tags:
                break
        assert target in tags, f"tag {target} never seen"
        x, y = tags[target]["centre"]
    loop.submit(parse_command({"type": "click", "x": x, "y": y}))
    click_tick = loop.ticks
    errors = []
    for _ in range(round(RUN_S / loop.dt)):
        tel = tick()
        assert tel["mode"] == "SERVO" and tel["target"] == target
        errors.append(np.nan if tel["error_px"] is None else tel["error_px"])
    return click_tick, np.asarray(errors)


@pytest.mark.parametrize("name", shipped())
def test_the_console_and_the_bench_give_the_same_errors(params: RobotParams, name: str) -> None:
    click_tick, console = console_run(params, name)
    scenario = load_scenario(name)
    target = scenario.targets[0] if scenario.targets else None
    patch = None if target is not None else tuple(scenario.patches_px[0])
    period = default_servo_config().period_s  # the console loop's too: one setting

    def bench(colour: bool) -> np.ndarray:
        trial = Trial(scenario, params, target, seed=SEED, colour=colour, patch_px=patch)
        trial.click_s = click_tick * period
        trace = trial.run(RUN_S)
        assert not trace.alarms, trace.alarms
        return np.asarray(trace.error_px)

    same = bench(colour=True)
    assert same.shape == console.shape
    np.testing.assert_allclose(same, console, rtol=0, atol=1e-6, equal_nan=True)
    grey = bench(colour=False)  # the bench's default: other pixels, the same servo
    settled = slice(round(1.0 / period), None)
    assert abs(np.nanmedian(grey[settled]) - np.nanmedian(console[settled])) < 1.0

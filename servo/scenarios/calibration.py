"""Calibrations run on an experiment's plant before it: the cables' play
(servo/play_identification.py), told from the servo taking a marker around a diamond on a
still board (play_calibration.toml)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from robot.params import MM, RobotParams
from robot.transmission import SHEATH_CABLES
from servo.config import ServoConfig, default_servo_config
from servo.play_identification import PlayEstimate, identify_play
from servo.scenarios.runner import Trial
from servo.scenarios.schema import Scenario, load_scenario

PLAY_CALIBRATION = Path(__file__).with_name("play_calibration.toml")


def identify_sheath_play(
    scenario: Scenario, params: RobotParams, seed: int, config: ServoConfig | None = None
) -> tuple[RobotParams, PlayEstimate | None]:
    """``params`` with the sheath's play compensation identified on ``scenario``'s plant
    (its overrides, plant seed ``seed``, its camera effects), the calibration run on the tick
    ``config`` (default servo.toml's), which also holds the identification's settings; the
    device file's value is the prior, kept unless the calibration clearly says otherwise, and
    kept (with None for the estimate) when the calibration saw the marker too little to tell.
    The endoscope's stays the device's: the calibration moves the sheath only (the endoscope
    retracted, as in the CAIR experiment), so its cables never reverse."""
    cal = load_scenario(PLAY_CALIBRATION).model_copy(
        update={"plant": scenario.plant, "camera_effects": scenario.camera_effects}
    )
    assert cal.trajectory is not None and cal.targets
    config = config or default_servo_config()
    trial = Trial(cal, params, cal.targets[0], cal.trajectory.paths[0], seed=seed, config=config)
    trace = trial.run()
    device_mm = params.sheath.play_compensation / MM
    # one instant per row: the trace's q[k] is the plant after tick k's motion, its
    # feature[k] from the frame shot before it (as q[k - 1]); paired as recorded, the fit's
    # lag 0 would let the image lead the encoders by a frame, which no camera does (the
    # console's record reads both at one instant, app/console/play_calibration.py)
    motor, centres = np.asarray(trace.q)[:-1], np.asarray(trace.feature)[1:]
    try:
        found = identify_play(
            motor,
            centres,
            SHEATH_CABLES,
            config.play_identification,
            config.period_s,
            prior_mm=device_mm,
        )
    except ValueError:  # the marker seen too little to tell: the device's value stands
        return params, None
    if found.play_mm == device_mm:  # kept: the device file's own value, to the bit
        return params, found
    sheath = replace(params.sheath, play_compensation=found.play_mm * MM)
    return replace(params, sheath=sheath), found

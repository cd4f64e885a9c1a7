"""The drives' lag identified from their encoders (robot/lag.py; read through the play's inverse,
robot/transmission.py), and who takes it: the MPC's internal model (servo/controllers/mpc.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from robot.lag import LagIdentifier, LagObservingDriver
from robot.params import MM, RobotParams
from robot.plant import load_plant_config
from robot.simulated_driver import SimulatedRobot
from robot.transmission import PlayCompensatedDriver, compensated
from servo.controllers.mpc import MPCSettings, VisualMPC

PERIOD_S = 1 / 30


def _robot(params: RobotParams, lag_ms: float) -> SimulatedRobot:
    cfg = load_plant_config().with_overrides(
        {"actuators": {"lag_time_constant_ms": lag_ms}, "backlash": {"play_mm": 0.1}}
    )
    return SimulatedRobot(params, cfg, np.zeros(8))


def _identifier(params: RobotParams, prior_s: float = 0.03) -> LagIdentifier:
    return LagIdentifier(params.lag_identification, PERIOD_S, prior_s, params.qdot_max)


def _observed(
    params: RobotParams, robot: SimulatedRobot
) -> tuple[PlayCompensatedDriver, LagIdentifier]:
    """The loop's driver stack by hand: the lag observed on the drives, the play's inverse
    over it (what the loop reads is in cable positions)."""
    lag = _identifier(params)
    return PlayCompensatedDriver(LagObservingDriver(robot, lag), params, PERIOD_S), lag


def _strokes(driver, robot: SimulatedRobot, n: int = 90) -> np.ndarray:
    """The sheath's cables stepped 60 um every 5 periods, back and forth (each step slower
    than the drives' speed limit asks for, so that the loop, not the limit, sets the motion).
    Returns the last setpoint (reached moving forward, for n = 90)."""
    q = np.zeros(8)
    for k in range(n):
        if k % 5 == 0:
            q[1:4] += 0.06 * MM * (1 if (k // 30) % 2 == 0 else -1)
        _period(driver, robot, q)
    return q


def _period(driver, robot: SimulatedRobot, q: np.ndarray) -> None:
    """One loop period as the console runs it: read, command, the plant advances."""
    driver.read_state()
    driver.command(q)
    robot.advance(PERIOD_S)


@pytest.mark.parametrize("lag_ms", [20.0, 30.0, 50.0])
def test_the_encoders_tell_the_drives_lag(params: RobotParams, lag_ms: float) -> None:
    """Whatever lag the plant's drives have, the driver finds it within 2 % from three
    seconds of strokes, starting from a prior of 30 ms."""
    robot = _robot(params, lag_ms)
    driver, lag = _observed(params, robot)
    assert driver.read_state().drive_lag_s == pytest.approx(0.03)  # the prior, before
    _strokes(driver, robot)
    assert lag.identified
    assert driver.read_state().drive_lag_s == pytest.approx(lag_ms * 1e-3, rel=0.02)


def test_no_motion_no_estimate_and_a_pause_is_not_a_sample(params: RobotParams) -> None:
    """Readings of drives at rest, readings closer than a period, and one after a pause,
    identify nothing: the prior stands."""
    lag = _identifier(params)
    at_rest = np.zeros(8)
    for k in range(100):
        lag.observe(k * PERIOD_S, at_rest, at_rest)
    far = np.full(8, 1e-3)
    lag.observe(99 * PERIOD_S + 0.001, at_rest, far)  # the same period read twice
    lag.observe(110 * PERIOD_S, at_rest, far)  # ten periods later
    assert lag.samples == 0 and not lag.identified
    assert lag.time_constant_s == 0.03


def test_the_estimate_outlasts_a_rest(params: RobotParams) -> None:
    """Identified, then two minutes with the drives at rest: the estimate stands (forgetting
    only what new samples replace; forgotten every period, it was lost within a minute)."""
    robot = _robot(params, 50.0)
    driver, lag = _observed(params, robot)
    q = _strokes(driver, robot)
    tau = driver.read_state().drive_lag_s
    for _ in range(round(120 / PERIOD_S)):
        _period(driver, robot, q)
    assert lag.identified
    assert driver.read_state().drive_lag_s == pytest.approx(tau)


def test_the_lag_is_identified_with_no_play_identified(params: RobotParams) -> None:
    """The lag is the drives' own: the loop's driver reports it whether or not the play's
    inverse is on (with ``play_compensation_mm = 0`` the MPC still learns the plant's lag)."""
    no_play = dataclasses.replace(
        params,
        sheath=dataclasses.replace(params.sheath, play_compensation=0.0),
        endoscope=dataclasses.replace(params.endoscope, play_compensation=0.0),
    )
    robot = _robot(no_play, 50.0)
    driver = compensated(robot, no_play, PERIOD_S, 0.03)
    assert not isinstance(driver, PlayCompensatedDriver)
    assert driver.read_state().drive_lag_s == pytest.approx(0.03)
    _strokes(driver, robot)
    assert driver.read_state().drive_lag_s == pytest.approx(0.05, rel=0.02)


def test_the_mpc_takes_the_identified_lag_unless_it_models_none() -> None:
    """A lag 5 % or more off the model's is taken (the QP's response rebuilt from it); the
    paper's model (no lag) stays as chosen."""
    mpc = VisualMPC(2, MPCSettings(lag_time_constant_s=0.03))
    before = mpc.condensed.resp.copy()
    mpc.drives_lag(0.0305)  # within 5 %: kept
    assert mpc.weights.lag == pytest.approx(np.exp(-mpc.s.frame_s / 0.03))
    mpc.drives_lag(0.05)
    assert mpc.weights.lag == pytest.approx(np.exp(-mpc.s.frame_s / 0.05))
    assert not np.allclose(mpc.condensed.resp, before)
    assert np.allclose(
        mpc.condensed.resp, VisualMPC(2, MPCSettings(lag_time_constant_s=0.05)).condensed.resp
    )
    paper = VisualMPC(2, MPCSettings(lag_time_constant_s=0.0))
    paper.drives_lag(0.05)
    assert paper.weights.lag == 0.0


def test_the_console_s_mpc_models_the_plant_s_lag(params: RobotParams) -> None:
    """End to end: in the console, servoing a tag on a plant whose drives lag 50 ms (the MPC
    assumes 30), the MPC's model has the plant's lag within 5 % after three seconds."""
    from app.console.clock import SimClock
    from app.console.factory import build_console
    from app.console.messages import parse_command
    from servo.scenarios.sweep import Run, scenario_of

    scenario = scenario_of(
        Run("static", {"plant.actuators.lag_time_constant_ms": 50.0}, "mpc", 0, None)
    )
    loop = build_console(params, scenario, clock=SimClock()).loop
    mpc = loop.servo.controller
    assert mpc.weights.lag == pytest.approx(np.exp(-loop.dt / 0.03))

    def ticks(n: int) -> None:
        for _ in range(n):
            loop.clock.advance(loop.dt)
            loop.tick()

    ticks(3)
    tag = loop.snapshot().telemetry["detections"][0]
    loop.submit(parse_command({"type": "click", "x": tag["centre"][0], "y": tag["centre"][1]}))
    ticks(round(3.0 / loop.dt))
    assert loop.mode == "SERVO"
    tau = -loop.dt / np.log(mpc.weights.lag)
    assert tau == pytest.approx(0.05, rel=0.05)

"""The drives' lag identified from their encoders (robot/lag.py), and who takes it: the play's
lead (robot/transmission.py) and the MPC's internal model (servo/controllers/mpc.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from robot.lag import LagIdentifier, LagSettings
from robot.params import MM, RobotParams
from robot.plant import load_plant_config
from robot.simulated_driver import SimulatedRobot
from robot.transmission import PlayCompensatedDriver
from servo.controllers.mpc import MPCSettings, VisualMPC

PERIOD_S = 1 / 30
CABLE = 2


def _robot(params: RobotParams, lag_ms: float) -> SimulatedRobot:
    cfg = load_plant_config().with_overrides(
        {"actuators": {"lag_time_constant_ms": lag_ms}, "backlash": {"play_mm": 0.1}}
    )
    return SimulatedRobot(params, cfg, np.zeros(8))


def _strokes(driver, robot: SimulatedRobot, n: int = 90) -> None:
    """The sheath's cables stepped 60 um every 5 periods, back and forth (each step slower
    than the drives' speed limit asks for, so that the loop, not the limit, sets the motion)."""
    q = np.zeros(8)
    for k in range(n):
        if k % 5 == 0:
            q[1:4] += 0.06 * MM * (1 if (k // 30) % 2 == 0 else -1)
        driver.read_state()
        driver.command(q)
        robot.advance(PERIOD_S)


@pytest.mark.parametrize("lag_ms", [20.0, 30.0, 50.0])
def test_the_encoders_tell_the_drives_lag(params: RobotParams, lag_ms: float) -> None:
    """Whatever lag the plant's drives have, the driver finds it within 2 % from three
    seconds of strokes, starting from a prior of 30 ms."""
    robot = _robot(params, lag_ms)
    driver = PlayCompensatedDriver(robot, params, PERIOD_S, lag_prior_s=0.03)
    assert driver.read_state().drive_lag_s == pytest.approx(0.03)  # the prior, before
    _strokes(driver, robot)
    assert driver.lag.identified
    assert driver.read_state().drive_lag_s == pytest.approx(lag_ms * 1e-3, rel=0.02)


def test_no_motion_no_estimate_and_a_pause_is_not_a_sample(params: RobotParams) -> None:
    """Readings of drives at rest, readings closer than a period, and one after a pause,
    identify nothing: the prior stands."""
    lag = LagIdentifier(LagSettings(PERIOD_S, 0.03), params.qdot_max)
    at_rest = np.zeros(8)
    for k in range(100):
        lag.observe(k * PERIOD_S, at_rest, at_rest)
    far = np.full(8, 1e-3)
    lag.observe(99 * PERIOD_S + 0.001, at_rest, far)  # the same period read twice
    lag.observe(110 * PERIOD_S, at_rest, far)  # ten periods later
    assert lag.samples == 0 and not lag.identified
    assert lag.time_constant_s == 0.03


def test_the_lead_crosses_the_play_within_a_period(params: RobotParams) -> None:
    """A reversal: with the lag known, the drive is across the play one period after it was
    sent back, so the cable follows the step at once (followed by the lag alone it stood
    still for periods while the drive crept across)."""
    p = dataclasses.replace(
        params,
        sheath=dataclasses.replace(params.sheath, play_compensation=0.1 * MM),
        endoscope=dataclasses.replace(params.endoscope, play_compensation=0.1 * MM),
    )
    robot = _robot(p, 50.0)
    driver = PlayCompensatedDriver(robot, p, PERIOD_S, lag_prior_s=0.05)
    q = np.zeros(8)
    q[CABLE] = 0.3 * MM
    for _ in range(60):
        driver.command(q)
        robot.advance(PERIOD_S)
    q[CABLE] -= 0.02 * MM  # back 20 um
    eff0 = robot.plant._eff[CABLE]
    driver.command(q)
    robot.advance(PERIOD_S)
    driver.command(q)
    robot.advance(PERIOD_S)
    moved = eff0 - robot.plant._eff[CABLE]
    assert moved > 0.5 * 0.02 * MM  # after two periods the cable is most of the way
    for _ in range(30):
        driver.command(q)
        robot.advance(PERIOD_S)
    assert robot.plant._eff[CABLE] == pytest.approx(q[CABLE], abs=1.5e-6)  # and no further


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

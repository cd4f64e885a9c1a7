"""The cables' play inverted at the driver boundary (robot/transmission.py), against the
plant's own dead band."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from robot.lag import LagObservingDriver
from robot.params import MM, RobotParams
from robot.plant import load_plant_config
from robot.simulated_driver import SimulatedRobot
from robot.transmission import PlayCompensatedDriver, compensated

PERIOD_S = 1 / 30
CABLE = 2  # a sheath cable


def _with_play(params: RobotParams, play_mm: float) -> RobotParams:
    return dataclasses.replace(
        params,
        sheath=dataclasses.replace(params.sheath, play_compensation=play_mm * MM),
        endoscope=dataclasses.replace(params.endoscope, play_compensation=play_mm * MM),
    )


def _robot(params: RobotParams, true_play_mm: float) -> SimulatedRobot:
    cfg = load_plant_config().with_overrides({"backlash": {"play_mm": true_play_mm}})
    return SimulatedRobot(params, cfg, np.zeros(8))


def _compensating(
    params: RobotParams, play_mm: float, true_play_mm: float
) -> tuple[RobotParams, SimulatedRobot, PlayCompensatedDriver]:
    """A plant with ``true_play_mm`` of play, driven through an inverse of ``play_mm``."""
    p = _with_play(params, play_mm)
    robot = _robot(p, true_play_mm)
    return p, robot, PlayCompensatedDriver(robot, p, PERIOD_S)


def _cable_after(driver, robot: SimulatedRobot, strokes_mm: list[float]) -> float:
    """Drive the cable through ``strokes_mm`` (each reached and settled) [mm]: where the
    plant's cable (after its dead band) ends, less the last setpoint."""
    for target in strokes_mm:
        q = np.zeros(8)
        q[CABLE] = target * MM
        for _ in range(60):  # 2 s: the motor reaches the setpoint at its speed limit
            driver.command(q)
            robot.advance(PERIOD_S)
    return (robot.plant._eff[CABLE] - strokes_mm[-1] * MM) / MM


@pytest.mark.parametrize("strokes_mm", [[1.0, 0.5], [1.0, 0.5, 0.8], [-0.7, 0.2, -0.3]])
def test_the_cable_lands_on_its_setpoint_after_reversals(
    params: RobotParams, strokes_mm: list[float]
) -> None:
    """With the plant's true play identified (0.3 mm), the cable ends where it was sent after
    any reversals; uncompensated it ends half the play short, on the side it came from."""
    p = _with_play(params, 0.3)
    robot = _robot(p, 0.3)
    assert abs(_cable_after(PlayCompensatedDriver(robot, p, PERIOD_S), robot, strokes_mm)) < 1e-3
    bare = _robot(p, 0.3)
    lag = _cable_after(bare, bare, strokes_mm)
    came_from = np.sign(strokes_mm[-2] - strokes_mm[-1])
    assert lag == pytest.approx(came_from * 0.15, abs=2e-3)


def test_the_loop_reads_cables_and_the_drives_carry_the_lead(params: RobotParams) -> None:
    """read_state gives the cable estimate (the encoder less the lead) and the cable setpoint,
    as commanded; the drives' setpoint carries the lead; a reversal flips it, no faster than
    the drives' speed limit; stop holds the drives and keeps the estimate."""
    p, robot, driver = _compensating(params, 0.3, 0.3)
    q = np.zeros(8)
    q[CABLE] = 0.1 * MM
    driver.command(q)
    driver.command(q)  # the lead taken up at the drives' speed: 0.15 mm in two periods
    assert driver.read_state().setpoint[CABLE] == pytest.approx(0.1 * MM)
    assert robot.read_state().setpoint[CABLE] == pytest.approx(0.25 * MM)  # + 0.15 mm lead
    for _ in range(30):
        robot.advance(PERIOD_S)
    state = driver.read_state()
    assert state.q[CABLE] == pytest.approx(0.1 * MM, abs=0.01 * MM)  # encoder 0.25 mm, less lead
    q[CABLE] = 0.09 * MM  # a reversal: the lead flips by the whole play (0.3 mm) ...
    driver.command(q)
    bound = p.qdot_max[CABLE] * PERIOD_S  # ... by at most this a period, the step passing whole
    assert driver.lead_m()[CABLE] == pytest.approx(0.15 * MM - bound)
    assert robot.read_state().setpoint[CABLE] == pytest.approx(0.09 * MM + 0.15 * MM - bound)
    driver.command(q)
    driver.command(q)
    assert driver.lead_m()[CABLE] == pytest.approx(-0.15 * MM)  # flipped in three periods
    driver.stop()
    robot.advance(PERIOD_S)
    held = driver.read_state()
    assert held.setpoint[CABLE] == pytest.approx(robot.read_state().setpoint[CABLE] + 0.15 * MM)


def test_a_setpoint_commanded_once_is_reached(params: RobotParams) -> None:
    """A step larger than one period's travel, commanded once and waited for (the tracker's
    Jacobian steps do that): the drives get all of it, the cable lands on it."""
    p = _with_play(params, 0.1)
    robot = _robot(p, 0.1)
    driver = PlayCompensatedDriver(robot, p, PERIOD_S)
    q = np.zeros(8)
    q[0], q[CABLE] = 2.0 * MM, 1.0 * MM  # insertion 4x, the cable 7.5x one period's travel
    driver.command(q)
    for _ in range(60):
        robot.advance(PERIOD_S)
    assert robot.plant._eff[0] == pytest.approx(2.0 * MM, abs=1e-6)
    assert robot.plant._eff[CABLE] == pytest.approx(1.0 * MM, abs=2e-6)
    assert driver.read_state().q[CABLE] == pytest.approx(1.0 * MM, abs=2e-6)


def test_no_identified_play_no_inverse(params: RobotParams) -> None:
    """With no play identified the loop reads the drives as they are (only their lag is
    observed, robot/lag.py); a bad setpoint is refused by the inverse."""
    p = _with_play(params, 0.0)
    robot = _robot(p, 0.1)
    driver = compensated(robot, p, PERIOD_S, 0.0)
    assert isinstance(driver, LagObservingDriver) and driver.inner is robot
    with pytest.raises(ValueError, match="8 finite"):
        PlayCompensatedDriver(robot, params, PERIOD_S).command(np.full(8, np.nan))


def test_the_console_drives_through_it_when_a_play_is_set(params: RobotParams) -> None:
    """With a play to invert, the console's loop reads and commands through the inverse and
    still advances the simulated robot behind it: teleoperation moves the plant."""
    from app.console.clock import SimClock
    from app.console.factory import build_console
    from app.console.messages import parse_command
    from servo.scenarios.schema import load_scenario

    console = build_console(_with_play(params, 0.1), load_scenario("static"), clock=SimClock())
    loop = console.loop
    assert isinstance(loop.driver, PlayCompensatedDriver) and loop.simulator is console.robot
    before = console.robot.plant.state.motor_q.copy()
    for _ in range(10):
        loop.submit(parse_command({"type": "teleop", "deadman": True, "speed": 1.0, "x": 1.0}))
        loop.clock.advance(loop.dt)
        loop.tick()
    assert loop.mode == "TELEOP"
    assert np.abs(console.robot.plant.state.motor_q - before).max() > 0.1 * MM


def test_a_hold_mid_swing_is_not_a_reversal(params: RobotParams) -> None:
    """A frame lost mid-swing holds the drives where they are, short of the setpoint. The
    swing's next step, beyond where they were held but short of the old setpoint, goes on the
    same way: the step is judged from where the hold left the drives. (A variant that judged
    it from the setpoint before the hold read a turn there, flipped the lead and sent the
    drive back 100 um; the dynamic scenario's MPC lost a second frame.)"""
    p = _with_play(params, 0.1)
    robot = _robot(p, 0.1)
    driver = PlayCompensatedDriver(robot, p, PERIOD_S)
    q = np.zeros(8)
    for _ in range(30):  # a forward stroke: the lead is on the forward side
        q[CABLE] += 0.01 * MM
        driver.command(q)
        robot.advance(PERIOD_S)
    lead = driver.lead_m()[CABLE]
    assert lead > 0
    q[CABLE] += 0.1 * MM  # a long step, then a hold before the drive is there
    driver.command(q)
    robot.advance(PERIOD_S)
    driver.stop()
    held = driver.read_state().setpoint[CABLE]
    assert held < q[CABLE] - 0.02 * MM
    q[CABLE] = held + 0.01 * MM  # on from where it was held
    driver.command(q)
    robot.advance(PERIOD_S)
    assert driver.lead_m()[CABLE] == pytest.approx(lead)
    assert driver.read_state().setpoint[CABLE] == pytest.approx(q[CABLE])


def test_a_cable_reversing_on_every_command_has_its_lead_suspended(params: RobotParams) -> None:
    """A drive compensating play its cable lacks (0.1 mm on a play-free plant) in a servo's
    limit cycle, the setpoint reversing every tick: after ``play_cycle_flips`` flips in a row
    the cable's lead goes to nothing, and comes back once the cable travels a whole play one
    way. Reversals with steps in between (a servo turning round) never suspend it."""
    p, _, driver = _compensating(params, 0.1, 0.0)
    q = np.zeros(8)
    q[CABLE] = 0.5 * MM
    driver.command(q)
    n = p.play_cycle_flips
    for k in range(n):  # a dither of 5 um: a flip on every command
        q[CABLE] = (0.5 - (0.005 if k % 2 == 0 else 0.0)) * MM
        driver.command(q)
        assert driver.cycling()[CABLE] == (k + 1 >= n)
    assert not driver.cycling()[[1, 3, 5, 6, 7]].any()  # only the cable that cycles
    driver.command(q)
    assert driver.lead_m()[CABLE] == 0.0  # 0.05 mm gone within a period's travel
    for step in range(1, 4):  # 0.12 mm one way: past the whole play, the lead is back
        q[CABLE] = (0.5 + 0.04 * step) * MM
        driver.command(q)
    assert not driver.cycling()[CABLE]
    driver.command(q)
    assert driver.lead_m()[CABLE] == pytest.approx(0.05 * MM)
    _, _, turning = _compensating(params, 0.1, 0.0)
    for k in range(40):  # a reversal every third command: turning round, not a cycle
        q[CABLE] = (0.5 + 0.01 * [0, 1, 2, 1, 0, 1][k % 6]) * MM
        turning.command(q)
        assert not turning.cycling().any()

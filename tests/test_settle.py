"""A servo that has arrived holds still (servo/settle.py): it settles only at rest on a held
goal, and resumes on the first frame that needs it."""

from __future__ import annotations

import numpy as np
import pytest

from robot.params import RobotParams
from servo.config import default_servo_config
from servo.scenarios.runner import Trial
from servo.scenarios.schema import load_scenario
from servo.settle import SettleLatch

GOAL = np.array([200.0, 200.0])


def latch() -> SettleLatch:
    return SettleLatch(enter_px=0.5, leave_px=1.0, frames=4, still_m=10e-6)


def test_it_settles_after_its_frames_at_rest_and_not_before() -> None:
    s, q = latch(), np.zeros(8)
    held = [s.hold(0.2, q + 1e-6 * k, GOAL, moving=False) for k in range(6)]
    assert held == [False, False, False, True, True, True]


def test_a_small_error_while_the_setpoint_moves_is_tracking_not_arrival() -> None:
    s, q = latch(), np.zeros(8)
    # a board followed with 0.2 px of error: the setpoint moves 20 um a frame
    assert not any(s.hold(0.2, q + 20e-6 * k, GOAL, moving=False) for k in range(30))


def test_settled_it_holds_inside_the_band_and_resumes_on_the_frame_past_it() -> None:
    s, q = latch(), np.zeros(8)
    for _ in range(4):
        s.hold(0.2, q, GOAL, moving=False)
    assert s.settled
    assert s.hold(0.9, q, GOAL, moving=False)  # between enter and leave: still settled
    assert not s.hold(1.1, q, GOAL, moving=False)  # the forceps: answered on this frame
    assert not s.hold(0.2, q, GOAL, moving=False)  # and it must settle again from scratch


@pytest.mark.parametrize("change", ["goal", "path", "error"])
def test_a_new_goal_a_path_or_a_lost_error_ends_it(change: str) -> None:
    s, q = latch(), np.zeros(8)
    for _ in range(4):
        s.hold(0.2, q, GOAL, moving=False)
    goal = GOAL + (1.0 if change == "goal" else 0.0)
    error = float("nan") if change == "error" else 0.2
    assert not s.hold(error, q, goal, moving=change == "path")
    assert not s.settled


def test_a_converged_static_servo_s_drives_stand_still(params: RobotParams) -> None:
    """Without the band, a converged servo's setpoint wanders 0.2-1 um a frame (the drives
    0.01-0.04 mm/s over the last second): with it, the drives stop."""
    steps = []
    trial = Trial(load_scenario("static"), params, 0, controller_kind="mpc")
    trial.observer = lambda t, state, image, out, goal, target: steps.append(out.step)
    trace = trial.run(3.0)
    assert trace.error_px[-1] < default_servo_config().settle.enter_px
    assert steps[-1].settled
    q = np.asarray(trace.q)[-15:]
    assert np.abs(np.diff(q, axis=0)).max() < 1e-9  # [m]: the drives hold still

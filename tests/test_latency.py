"""A camera that is late: the MPC pairs a frame with its internal model as it was when the
frame was shot (servo/controllers/mpc.py), so that with an exact model a late camera changes
nothing, and a period with no step advances the model as the drives finish the last one."""

from __future__ import annotations

import numpy as np

from app.perf.servo_sections import _example_input
from robot.params import RobotParams
from servo.controllers.base import ServoInput
from servo.controllers.mpc import MPCSettings, VisualMPC
from servo.watchdogs import CameraWatchdog


def _late_camera_loop(
    params: RobotParams, delay: int, told: bool, steps: int = 45
) -> tuple[np.ndarray, np.ndarray]:
    """A linear plant the model knows exactly but for a constant offset in the image (12, -9)
    px, seen through a camera ``delay`` periods late; ``told``: the MPC is given the delay.
    The true error per step [px], and the steps sent."""
    inp0 = _example_input(params)
    b = inp0.jacobian
    mpc = VisualMPC(2)
    mpc.budget = mpc.budget.simulated()  # the numbers, not this machine's load, are tested
    offset = np.array([12.0, -9.0])
    shown = [inp0.features + offset]  # what the camera shot at each period, oldest first
    q = inp0.q.copy()
    mpc.reset(inp0.features)
    errors, sent = [], []
    for _ in range(steps):
        inp = ServoInput(
            q=q,
            features=shown[max(len(shown) - 1 - delay, 0)],
            goal=inp0.goal,
            jacobian=b,
            dt=inp0.dt,
            q_lo=params.q_min,
            q_hi=params.q_max,
            qdot_max=params.qdot_max,
            frame_delay=delay if told else 0,
        )
        out = mpc.step(inp)
        assert out.status == "ok"
        q = q + out.dq
        shown.append(shown[-1] + b @ out.dq)
        errors.append(np.linalg.norm(shown[-1] - inp0.goal))
        sent.append(out.dq)
    return np.array(errors), np.array(sent)


def test_with_an_exact_model_a_late_camera_changes_nothing(params: RobotParams) -> None:
    """The Smith predictor's property: the frame d periods old, plus the model's motion since,
    is the plant now, so the MPC steps as it would with a camera on time (the offset, which the
    model does not know, rejected the same way)."""
    on_time, steps_on_time = _late_camera_loop(params, 0, told=True)
    assert on_time[-1] < 0.05  # converged, the offset rejected (the IMC property)
    for delay in (1, 2, 3):
        late, steps_late = _late_camera_loop(params, delay, told=True)
        np.testing.assert_allclose(steps_late, steps_on_time, atol=1e-12)
        np.testing.assert_allclose(late, on_time, atol=1e-9)


def test_a_late_camera_not_told_is_stepped_for_twice(params: RobotParams) -> None:
    """Paired with the model now, a frame two periods late reads the last two steps, not yet
    in the image, as an offset, and the MPC steps for them again: it overshoots and rings."""
    on_time, _ = _late_camera_loop(params, 0, told=True)
    untold, _ = _late_camera_loop(params, 2, told=False)
    start = on_time[0] + 1.0  # the error the first step leaves, and a pixel
    overshoot = np.abs(np.diff(np.sign(np.diff(untold)))).sum() / 2  # turns of the error
    assert overshoot >= 2 and np.max(untold[5:]) > 0.2 * start
    assert np.all(np.diff(on_time) <= 1e-9)  # on time: the error only falls


def test_a_period_without_a_step_moves_the_model_only_while_the_drives_move(
    params: RobotParams,
) -> None:
    """With the drives' lag modelled, a step is still partly owed a period later: a period
    with no new frame (nothing sent) lets it arrive in the model; a period with the drives
    held (the target lost) leaves the model where it was."""
    inp = _example_input(params)
    mpc = VisualMPC(2, MPCSettings(lag_time_constant_s=0.03))
    mpc.budget = mpc.budget.simulated()
    mpc.reset(inp.features)
    assert mpc.step(inp).status == "ok"
    owed = mpc._gap.copy()
    assert np.abs(owed).max() > 0
    held = mpc.model.copy()
    mpc.coast(drives_moving=False)
    np.testing.assert_array_equal(mpc.model, held)
    np.testing.assert_array_equal(mpc._gap, np.zeros(8))  # held: nothing more arrives
    np.testing.assert_array_equal(mpc._qp_args(inp).pending, np.zeros(8))  # none planned
    np.testing.assert_array_equal(mpc._qp_args(inp).u_prev, np.zeros(8))
    mpc.coast(drives_moving=True)  # and nothing arrives while no frame comes either
    np.testing.assert_array_equal(mpc.model, held)
    assert len(mpc._past) == 3  # the step's period and the two without a step

    mpc.reset(inp.features)  # not held: the owed share arrives
    mpc.step(inp)
    owed, held = mpc._gap.copy(), mpc.model.copy()
    mpc.coast(drives_moving=True)
    a = mpc.weights.lag
    np.testing.assert_allclose(mpc.model, held + inp.jacobian @ ((1 - a) * owed), atol=1e-12)
    np.testing.assert_allclose(mpc._gap, a * owed, atol=1e-18)


def test_a_frame_of_no_age_at_all_is_not_servoed_on() -> None:
    """A stamp that is no time (NaN, infinite) is a stale frame, not a fresh one."""
    watchdog = CameraWatchdog(max_age_s=2 / 30, max_in_a_row=3)
    assert watchdog.stale(0.0) is None
    for age in (float("nan"), float("inf")):
        assert watchdog.stale(age) == "camera frame of unknown age"

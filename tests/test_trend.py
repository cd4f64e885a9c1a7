"""The predictive error's trend (servo/controllers/trend.py) and what it does in the MPC."""

from __future__ import annotations

import numpy as np
import pytest
from test_servo import _free_input, _offset_loop

from app.perf.servo_sections import _example_input
from robot.params import RobotParams
from servo.controllers.mpc import MPCSettings, VisualMPC
from servo.controllers.trend import DisturbanceTrend, TrendSettings

PAPER = TrendSettings(decay=0.0)


def test_a_steady_drift_is_carried_forward_damped_and_shrunk_by_the_noise() -> None:
    s = TrendSettings(decay=0.3, smoothing=0.5, noise_px=0.5)
    trend = DisturbanceTrend(s, horizon=10, n_features=2)
    step = np.array([3.0, 4.0])  # 5 px a period
    for k in range(60):  # the smoothed change converges to the step
        ahead = trend.observe(k * step)
    reach = np.cumsum(0.3 ** np.arange(1, 11))  # rho + ... + rho^i
    expected = reach[:, None] * step[None, :] * (5.0 - 0.5) / 5.0
    np.testing.assert_allclose(ahead, expected, rtol=1e-9)
    assert ahead[-1, 0] < 0.3 / 0.7 * 3.0  # never more than rho / (1 - rho) periods ahead
    np.testing.assert_array_equal(trend.predicted(), ahead)  # no new observation: the same
    trend.reset()
    np.testing.assert_array_equal(trend.observe(np.array([100.0, 0.0])), np.zeros((10, 2)))


def test_changes_within_the_detectors_noise_and_the_papers_model_predict_nothing() -> None:
    rng = np.random.default_rng(0)
    noisy = DisturbanceTrend(TrendSettings(noise_px=0.5), 10, 2)
    paper = DisturbanceTrend(PAPER, 10, 2)
    for _ in range(200):  # 0.1 px of detection noise: steps of ~0.14 px, smoothed
        e = rng.normal(0.0, 0.1, 2)
        assert not noisy.observe(e).any()
    for k in range(20):
        assert not paper.observe(np.array([10.0 * k, 0.0])).any()


def _drift_loop(settings: MPCSettings, params: RobotParams, steps: int = 150) -> float:
    """A linear plant held on a goal while a disturbance drags its feature at 90 px/s (the
    forceps' push): the RMS error [px] over the last 2 s."""
    inp0 = _example_input(params)
    b = inp0.jacobian
    mpc = VisualMPC(2, settings, camera_box=False)
    mpc.reset(inp0.goal)
    mpc.budget = mpc.budget.simulated()
    q, plant, errors = inp0.q.copy(), inp0.goal.copy(), []
    drift = np.array([90.0, -45.0]) * inp0.dt  # px per period
    for k in range(steps):
        seen = plant + k * drift
        out = mpc.step(_free_input(params, inp0, q, seen, inp0.goal, b))
        assert out.status == "ok"
        q, plant = q + out.dq, plant + b @ out.dq
        if k >= steps - 60:
            errors.append(np.linalg.norm(seen - inp0.goal))
    return float(np.sqrt(np.mean(np.square(errors))))


def test_the_trend_holds_a_drifting_target_closer_than_a_constant_error(params) -> None:
    """The paper's model (the error held constant over the horizon) chases a drift a period
    late; the trend anticipates part of it. Both stay bounded (no instability)."""
    constant = _drift_loop(MPCSettings(trend=PAPER), params)
    trend = _drift_loop(MPCSettings(), params)
    assert np.isfinite(constant) and constant > 1.0  # a steady lag behind the drift
    assert trend < 0.8 * constant, (trend, constant)


@pytest.mark.parametrize("decay", [0.0, 0.3])
def test_a_constant_offset_is_still_rejected_with_the_trend(params, decay) -> None:
    """Offset-free, the IMC property, with the trend on: a constant error has no change
    (test_servo's linear plant, 30 % weaker than the model, with a constant offset)."""
    mpc = VisualMPC(2, MPCSettings(trend=TrendSettings(decay=decay)), camera_box=False)
    assert _offset_loop(mpc, params) < 0.5

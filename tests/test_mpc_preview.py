"""The MPC's reference along the goal's path ahead (``ServoInput.goal_ahead``)."""

from __future__ import annotations

import dataclasses

import numpy as np

from app.perf.servo_sections import _example_input
from robot.params import RobotParams
from servo.controllers.base import ServoInput
from servo.controllers.mpc import MPCSettings, VisualMPC

MM = 1e3  # the QP's inputs are in millimetres


def _direct_cost(mpc: VisualMPC, inp: ServoInput, u_mm: np.ndarray) -> float:
    """The objective written out from the docstring, for a plan U [mm] (Np, 8)."""
    s = mpc.s
    b = inp.jacobian / MM
    e = inp.features - mpc.model
    a_i = np.exp(-np.arange(1, s.horizon + 1) * s.frame_s / s.reference_time_s)
    s_r = inp.goal - e
    s_r_i = np.asarray(inp.goal_ahead) - e
    y_ref = s_r_i - np.outer(a_i, s_r - mpc.model)
    y = mpc.model + np.cumsum(u_mm, axis=0) @ b.T
    r = np.full(8, s.r_weight)
    r[[0, 4]] += s.insertion_weight
    rate = np.diff(np.vstack([np.zeros(8), u_mm]), axis=0)  # u_prev = 0 after reset
    q_w = np.asarray(s.q_weight)
    return float(
        np.sum(q_w * (y - y_ref) ** 2)  # the model's output against y_ref (which carries -e)
        + np.sum(r * u_mm**2)
        + s.rate_weight * np.sum(rate**2)
    )


def test_the_qp_is_the_objective_along_the_path_ahead(params: RobotParams) -> None:
    inp0 = _example_input(params)
    mpc = VisualMPC(2)
    mpc.reset(inp0.features + np.array([6.0, -4.0]))  # a model-plant offset: e != 0
    n = mpc.s.horizon
    ahead = inp0.goal + np.outer(np.arange(1, n + 1), [2.0, -1.5])  # the goal moves on
    inp = dataclasses.replace(inp0, goal_ahead=ahead)
    qp = mpc.qp(inp)
    rng = np.random.default_rng(4)
    u1, u2 = rng.normal(size=(2, n, 8)) * 0.01
    quad = [0.5 * u.ravel() @ qp["h"] @ u.ravel() + qp["g"] @ u.ravel() for u in (u1, u2)]
    direct = [_direct_cost(mpc, inp, u) for u in (u1, u2)]
    np.testing.assert_allclose(quad[0] - quad[1], direct[0] - direct[1], rtol=1e-9)
    # a goal that holds is the paper's reference, whichever way it is given
    held = dataclasses.replace(inp0, goal_ahead=np.tile(inp0.goal, (n, 1)))
    np.testing.assert_allclose(mpc.qp(held)["g"], mpc.qp(inp0)["g"], rtol=0, atol=1e-12)
    # and without preview the path is ignored
    off = VisualMPC(2, MPCSettings(preview=False))
    off.reset(mpc.model)
    np.testing.assert_allclose(off.qp(inp)["g"], mpc.qp(inp0)["g"], rtol=0, atol=1e-12)


def _follow(params: RobotParams, preview: bool, steps: int = 120) -> np.ndarray:
    """A goal moving at 45 px/s on a linear plant that matches the model: the error of each
    step (after the plant moved)."""
    inp0 = _example_input(params)
    mpc = VisualMPC(2, MPCSettings(preview=preview), camera_box=False)
    mpc.budget = mpc.budget.simulated()
    feature, q = inp0.goal.copy(), inp0.q.copy()
    mpc.reset(feature)
    velocity = np.array([45.0, 0.0]) * inp0.dt  # px per frame
    n = mpc.s.horizon
    errors = []
    for k in range(steps):
        goal = inp0.goal + velocity * k
        ahead = goal + np.outer(np.arange(1, n + 1), velocity)
        inp = dataclasses.replace(inp0, q=q, features=feature, goal=goal, goal_ahead=ahead)
        out = mpc.step(inp)
        assert out.status == "ok"
        q = q + out.dq
        feature = feature + inp0.jacobian @ out.dq
        errors.append(np.linalg.norm(feature - (goal + velocity)))
    return np.asarray(errors)


def test_planning_along_the_path_removes_the_lag(params: RobotParams) -> None:
    lagging = _follow(params, preview=False)[30:]
    ahead = _follow(params, preview=True)[30:]
    assert lagging.mean() > 1.0  # the current goal alone: a steady lag behind the path
    assert ahead.mean() < 0.1 * lagging.mean()

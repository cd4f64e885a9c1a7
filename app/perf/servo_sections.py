"""Perf sections for servoing: Jacobian update, MPC solve (and the naive rebuilt-every-step
form, as a ratio), the safety layer, and the whole closed-loop cycle."""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np

from app.perf.timing import Timing, time_call
from robot import kinematics as K
from robot.params import RobotParams
from servo.camera.model import default_camera
from servo.controllers.base import ServoInput
from servo.controllers.mpc import VisualMPC
from servo.controllers.mpc_qp import casadi_qp_function
from servo.estimator import JacobianEstimator
from servo.safety import SafetyLayer
from servo.scenarios.runner import FRAME_S, Trial
from servo.scenarios.schema import load_scenario


def _example_input(params: RobotParams) -> ServoInput:
    cam = default_camera()
    q = K.actuators(np.array([0.005, 0.2, 1.0, 0.0, 0.0, 0.0]), params)
    est = JacobianEstimator(params, cam, "analytic")
    s = np.array([430.0, 380.0])
    jac = est.estimate(q, s, np.array([355.0, 355.0]), 0.02)
    safety = SafetyLayer(params)
    lo, hi = safety.limits_at(q)
    pos = K.camera_pose(K.configuration(q, params), params)[:3, 3]
    return ServoInput(
        q=q,
        features=s,
        goal=np.array([355.0, 355.0]),
        jacobian=jac,
        dt=FRAME_S,
        q_lo=lo,
        q_hi=hi,
        qdot_max=params.qdot_max,
        image_lo=np.array([120.0, 120.0]),
        image_hi=np.array([590.0, 590.0]),
        camera_position=pos,
        camera_jacobian=K.jacobian_q(q, params),
        camera_lo=pos - 0.01,
        camera_hi=pos + 0.01,
        image_step_px=10.0,  # a tag's, at the default exposure (controller.blur_px)
    )


def naive_opti_step(mpc: VisualMPC, inp: ServoInput) -> np.ndarray:
    """The same QP written with casadi.Opti and rebuilt from scratch (what not to do)."""
    qp = mpc.qp(inp)
    opti = ca.Opti("conic")
    u = opti.variable(mpc.nv)
    opti.minimize(0.5 * ca.mtimes([u.T, qp["h"], u]) + ca.dot(qp["g"], u))
    au = ca.mtimes(ca.DM(qp["a"]), u)
    opti.subject_to(opti.bounded(qp["lba"], au, qp["uba"]))
    opti.subject_to(opti.bounded(qp["lbx"], u, qp["ubx"]))
    opti.solver("daqp", {"error_on_fail": False})
    return np.asarray(opti.solve().value(u)).ravel()


def casadi_conic_step(mpc: VisualMPC) -> Callable[[ServoInput], np.ndarray]:
    """The MPC's solve as it was before (the QP from the CasADi function, DAQP through
    casadi.conic): U [mm] for a step, to time and to check the new path against."""
    fn = casadi_qp_function(mpc.weights, mpc.nu)
    dense = ca.Sparsity.dense
    conic = ca.conic(
        "before",
        "daqp",
        {"h": dense(mpc.nv, mpc.nv), "a": dense(mpc.na, mpc.nv)},
        {"error_on_fail": False},
    )

    def solve(inp: ServoInput) -> np.ndarray:
        h, g, a, lba, uba, lbx, ubx = fn(*mpc._qp_args(inp).as_list())
        sol = conic(h=h, g=g, a=a, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        return np.asarray(sol["x"]).ravel()

    return solve


def mpc_same_qp(params: RobotParams) -> dict[str, float]:
    """The new MPC against the one it replaced, on the perf example: the QP's numbers (max
    relative difference) and the solution (max difference of the planned steps, mm)."""
    inp = _example_input(params)
    mpc = VisualMPC(2)
    mpc.budget = mpc.budget.simulated()
    mpc.reset(inp.features)
    new, ref = mpc.qp(inp), mpc.reference_qp(inp)
    qp_diff = max(
        float(np.abs(new[k] - ref[k]).max() / max(1.0, float(np.abs(ref[k]).max()))) for k in new
    )
    u_before = casadi_conic_step(mpc)(inp).reshape(mpc.s.horizon, mpc.nu)
    out = mpc.step(inp)
    assert out.status == "ok" and out.predicted_dq is not None
    planned = np.diff(out.predicted_dq * 1e3, axis=0, prepend=0.0)  # the steps U [mm]
    return {
        "mpc same QP (max rel diff)": qp_diff,
        "mpc same solution (max |dU| mm)": float(np.abs(planned - u_before).max()),
    }


def servo_sections(params: RobotParams, n: int) -> list[Timing]:
    inp = _example_input(params)
    mpc = VisualMPC(2)
    mpc.reset(inp.features)
    before = casadi_conic_step(mpc)

    def fresh(solve: Callable[[ServoInput], object]) -> object:
        mpc.reset(inp.features)
        return solve(inp)

    est = JacobianEstimator(params, default_camera(), "broyden")
    safety = SafetyLayer(params)
    target = inp.q + 1e-4
    out = [
        time_call(
            "jacobian: estimate (analytic + Broyden)",
            lambda: est.estimate(inp.q, inp.features, inp.goal, 0.02),
            n,
        ),
        # each from the measured feature (the internal model reset: repeating one input
        # would otherwise walk the model away by a step's prediction each call)
        time_call("mpc: solve (numpy QP + DAQP)", lambda: fresh(mpc.step), n),
        time_call("mpc: before (CasADi + conic)", lambda: fresh(before), n),
        time_call(
            "mpc: naive (Opti rebuilt each step)",
            lambda: naive_opti_step(mpc, inp),
            max(20, n // 20),
        ),
        time_call("safety layer", lambda: safety.filter(inp.q, target, FRAME_S), n),
    ]
    # the whole cycle: plant, render, detect, Jacobian, MPC, safety, per simulated frame
    trial = Trial(load_scenario("static"), params, 0)
    frames = max(60, min(n, 600))
    trace = trial.run(frames * FRAME_S)
    ms = np.asarray(trace.frame_s[5:]) * 1e3  # after the first frames' warm-up
    out.append(
        Timing(
            "cycle: plant+render+detect+servo+safety",
            len(ms),
            float(np.median(ms)),
            float(np.percentile(ms, 99)),
            float(ms.mean()),
        )
    )
    return out

"""Controllers, the safety layer, scenarios and the bench (short forms)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from app.cli import main
from app.perf.servo_sections import _example_input, naive_opti_step
from robot import kinematics as K
from robot.params import RobotParams
from servo.config import default_servo_config
from servo.controllers.base import ComputeBudget, ServoInput, WallRow
from servo.controllers.ibvs import AdaptiveGain, IBVSController
from servo.controllers.mpc import MPCSettings, VisualMPC
from servo.safety import SafetyLayer
from servo.scenarios.bench import run_scenario
from servo.scenarios.schema import ScenarioError, load_scenario, scenario_from_dict, shipped


def test_qp_solution_matches_an_independent_solver(params: RobotParams) -> None:
    inp = _example_input(params)
    mpc = VisualMPC(2)
    mpc.budget = mpc.budget.simulated()  # the numbers, not this machine's load, are tested
    mpc.reset(inp.features)
    qp = mpc.qp(inp)
    out = mpc.step(inp)
    assert out.status == "ok"
    u_daqp = np.concatenate([out.dq * 1e3, np.zeros(0)])
    # the same QP with qpOASES, built independently
    nv, na = qp["h"].shape[0], qp["a"].shape[0]
    other = ca.conic(
        "check",
        "qpoases",
        {"h": ca.Sparsity.dense(nv, nv), "a": ca.Sparsity.dense(na, nv)},
        {"printLevel": "none"},
    )
    ref = np.asarray(
        other(
            h=qp["h"],
            g=qp["g"],
            a=qp["a"],
            lba=qp["lba"],
            uba=qp["uba"],
            lbx=qp["lbx"],
            ubx=qp["ubx"],
        )["x"]
    ).ravel()
    np.testing.assert_allclose(u_daqp, ref[:8], atol=1e-6 * max(1.0, np.abs(ref).max()))
    # and the naive rebuilt Opti form gives the same first step
    np.testing.assert_allclose(naive_opti_step(VisualMPC(2), inp)[:8], ref[:8], atol=1e-5)
    # constraints hold at the solution
    au = qp["a"] @ ref
    assert np.all(au >= qp["lba"] - 1e-6) and np.all(au <= qp["uba"] + 1e-6)
    assert np.all(np.abs(ref) <= qp["ubx"] + 1e-9)


CASES = ["as perf", "no camera box", "a wall and a path ahead", "the lag and motion pending"]
CASES += ["the predictive error drifting", "the endoscope out, no actuator pinned"]
CASES += ["the endoscope out, a sheath cable with no speed (pinned by its rate)"]
PACED = "the image's step bounded, the lag's motion pending and the error drifting"
CASES += [PACED]


@pytest.mark.parametrize("case", CASES)
def test_the_numpy_qp_is_the_casadi_one_and_its_solution_the_conic_one(params, case) -> None:
    """The MPC's QP built in numpy by its structure equals the CasADi function it replaced
    (to 1e-12), and DAQP called directly solves it as DAQP through casadi.conic did (1e-9)."""
    from app.perf.servo_sections import casadi_conic_step

    inp = _example_input(params)
    # the example's endoscope is retracted: its cables' box is [0, 0] (pinned, left out of
    # the QP the MPC solves); 10 mm out, they may bend
    if case.startswith("the endoscope out"):
        q = inp.q + np.eye(8)[4] * 0.01
        lo, hi = SafetyLayer(params).limits_at(q)
        assert np.all(hi[5:] - q[5:] > 0) and np.all(lo[5:] - q[5:] < 0)
        rate = inp.qdot_max * (np.arange(8) != 2) if "no speed" in case else inp.qdot_max
        inp = ServoInput(**{**inp.__dict__, "q": q, "q_lo": lo, "q_hi": hi, "qdot_max": rate})
        ahead = inp.goal + np.outer(np.arange(1, 11), [3.0, -2.0])
        tip = WallRow(0.8e-3, np.array([0.0, 0.6, 0.8]) @ inp.camera_jacobian, 0.5e-3)
        sheath = [(0.03e-3, [-0.08, -0.015, 0.033, -0.018]), (0.2e-3, [0.1, 0.01, 0.0, -0.01])]
        rings = tuple(WallRow(d, np.r_[g, np.zeros(4)], 0.0) for d, g in sheath)
        walls = {"tip_wall": tip, "sheath_walls": rings}
        inp = ServoInput(**{**inp.__dict__, **walls, "goal_ahead": ahead})
    settings = None
    if case in ("the lag and motion pending", PACED):
        settings = MPCSettings(lag_time_constant_s=0.03)
    if case == PACED:  # the tag's image step within 6 px a period (its motion blur)
        inp = ServoInput(**{**inp.__dict__, "image_step_px": 6.0})
    mpc = VisualMPC(2, settings, camera_box=case != "no camera box")
    mpc.budget = mpc.budget.simulated()
    mpc.reset(inp.features - np.array([4.0, -3.0]))  # a model-plant offset: e != 0
    if settings is not None:  # motion the model's lag still owes
        mpc._gap = np.array([0.0, 2e-5, -1e-5, 0.0, 1e-4, 3e-5, 0.0, -2e-5])
    mpc._u_prev = np.full(8, 1e-5)  # and a previous step: the rate term's D^T u0
    if case in ("the predictive error drifting", PACED):  # e's trend in the cost and rows
        mpc.trend._change = np.array([3.0, -2.0])
        # what the step observes keeps that change: e(k) - e(k-1) = v
        mpc.trend._previous = inp.features - mpc.model - mpc.trend._change
        assert mpc.trend.predicted().any()
    new, ref = mpc.qp(inp), mpc.reference_qp(inp)
    for k in new:
        np.testing.assert_allclose(new[k], ref[k], rtol=1e-12, atol=1e-12 * np.abs(ref[k]).max())
    before = casadi_conic_step(mpc)(inp).reshape(mpc.s.horizon, 8)
    out = mpc.step(inp)
    assert out.status == "ok"
    planned = np.diff(out.predicted_dq * 1e3, axis=0, prepend=0.0)
    np.testing.assert_allclose(planned, before, atol=1e-9 * max(1.0, np.abs(before).max()))
    pinned = (inp.q_lo >= inp.q) & (inp.q_hi <= inp.q) | (inp.qdot_max <= 0)
    assert pinned.any() == (case != "the endoscope out, no actuator pinned")
    assert np.all(planned[:, pinned] == 0.0)
    # the image's step over every period of the plan within the bound (the example's 10 px)
    steps = np.diff(out.predicted, axis=0, prepend=inp.features[None])  # [px] a period
    assert np.linalg.norm(steps, axis=1).max() <= inp.image_step_px + 1e-6
    if case == PACED:  # where it binds; unbounded, the plan's first step is larger
        assert "image speed" in out.active
        free = VisualMPC(2, settings, camera_box=True)
        free.reset(inp.features - np.array([4.0, -3.0]))
        unpaced = free.step(ServoInput(**{**inp.__dict__, "image_step_px": None}))
        assert np.linalg.norm(unpaced.predicted[0] - inp.features) > 6.0


def _free_input(params, inp0, q, s, goal, jacobian, **extra) -> ServoInput:
    """One step of a linear test plant: the actuator box and rates, no image or camera box."""
    return ServoInput(
        q=q,
        features=s,
        goal=goal,
        jacobian=jacobian,
        dt=inp0.dt,
        q_lo=params.q_min,
        q_hi=params.q_max,
        qdot_max=params.qdot_max,
        **extra,
    )


def _offset_loop(controller, params: RobotParams, steps: int = 150) -> float:
    """A linear plant with a 30 % wrong model (B_true = 0.7 B_model) whose measured feature
    carries a constant offset from the model's from the start (a plant-model offset)."""
    inp0 = _example_input(params)
    b_model = inp0.jacobian
    b_true = 0.7 * b_model
    offset = np.array([12.0, -9.0])
    plant = inp0.features.copy()
    q = inp0.q.copy()
    controller.reset(plant)  # the model starts where the plant is, then meets the offset
    controller.budget = controller.budget.simulated()  # a busy machine changes nothing
    for _ in range(steps):
        out = controller.step(_free_input(params, inp0, q, plant + offset, inp0.goal, b_model))
        assert out.status == "ok"
        q = q + out.dq
        plant = plant + b_true @ out.dq
    return float(np.linalg.norm(plant + offset - inp0.goal))


def _ramp_loop(mpc: VisualMPC, params: RobotParams, tau_s: float, steps: int = 120) -> float:
    """A linear plant whose actuators follow their setpoints with a first-order lag of
    ``tau_s``, tracking a goal that goes back and forth at 60 px/s (it turns every 0.5 s, as
    a letter's strokes do) with its path ahead known: the RMS tracking error [px] after the
    first half second."""
    inp0 = _example_input(params)
    b = inp0.jacobian
    dt, a = inp0.dt, np.exp(-inp0.dt / tau_s)
    velocity = np.array([60.0, -30.0])  # px/s

    def path(t: np.ndarray) -> np.ndarray:  # a triangle wave: out 0.5 s, back 0.5 s
        phase = np.abs((np.asarray(t) % 1.0) - 0.5)
        return inp0.goal + np.outer(0.5 - phase, velocity)

    mpc.reset(inp0.features)
    mpc.budget = mpc.budget.simulated()
    setpoint, actual, errors = inp0.q.copy(), inp0.q.copy(), []
    feat0 = inp0.features.copy()
    for k in range(steps):
        s = feat0 + b @ (actual - inp0.q)
        goal = path(np.array([k * dt]))[0]
        ahead = path((k + np.arange(1, mpc.s.horizon + 1)) * dt)
        out = mpc.step(_free_input(params, inp0, setpoint, s, goal, b, goal_ahead=ahead))
        assert out.status == "ok"
        setpoint = setpoint + out.dq
        actual = setpoint + a * (actual - setpoint)  # the position loops' lag over a period
        if k * dt >= 0.5:
            errors.append(np.linalg.norm(feat0 + b @ (actual - inp0.q) - ahead[0]))
    return float(np.sqrt(np.mean(np.square(errors))))


def test_the_mpc_that_models_the_actuators_lag_tracks_a_moving_goal_closer(params) -> None:
    """The plant's 30 ms position loops (robot/plant.toml): modelled, the MPC sends each step
    early by what the lag will hold back; unmodelled, it learns the lag only as an error."""
    unmodelled = _ramp_loop(VisualMPC(2, camera_box=False), params, tau_s=0.03)
    modelled = _ramp_loop(
        VisualMPC(2, MPCSettings(lag_time_constant_s=0.03), camera_box=False), params, 0.03
    )
    assert modelled < 0.7 * unmodelled, (modelled, unmodelled)
    # and a lag the model gets wrong (50 ms against 30) still tracks no worse than none
    wrong = _ramp_loop(
        VisualMPC(2, MPCSettings(lag_time_constant_s=0.03), camera_box=False), params, 0.05
    )
    assert wrong < _ramp_loop(VisualMPC(2, camera_box=False), params, tau_s=0.05)


def test_imc_rejects_a_constant_offset(params: RobotParams) -> None:
    mpc = VisualMPC(2, camera_box=False)
    assert _offset_loop(mpc, params) < 0.5


def test_ibvs_and_adaptive_gain(params: RobotParams) -> None:
    g = AdaptiveGain(4.0, 1.0, 0.05)
    assert g(0.0) == pytest.approx(4.0) and g(1e6) == pytest.approx(1.0)
    gains = np.array([g(e) for e in (0.0, 10.0, 50.0, 200.0, 1000.0)])
    assert np.all(np.diff(gains) < 0)  # the farther from the goal, the gentler
    assert (g(1e-3) - g(0.0)) / 1e-3 == pytest.approx(-0.05, rel=1e-3)  # slope at zero
    # IBVS acts on the *measured* feature, so the constant offset is rejected too; with the
    # plant 30 % weaker than the model the error decays by (1 - 0.7 lambda dt) each frame
    inp0 = _example_input(params)
    e0 = float(np.linalg.norm(inp0.features + np.array([12.0, -9.0]) - inp0.goal))
    constant = _offset_loop(IBVSController(gain=1.0), params)
    assert constant == pytest.approx(e0 * (1 - 0.7 * 1.0 * inp0.dt) ** 150, rel=0.05)
    adaptive = _offset_loop(IBVSController(gain=g), params)
    assert adaptive < 1e-2 * constant  # never below lambda(inf), 4 / s near the goal


def test_ibvs_moves_the_image_as_asked_with_an_actuator_at_its_bound(params) -> None:
    """A sheath cable at its bound while the least-squares step asks it further: the other
    actuators take up its share, so the image moves as asked (clipped per actuator, the
    image moved 0.90 of the way and 7.2 deg off)."""
    inp0 = _example_input(params)
    q = inp0.q.copy()
    q[1] = params.q_max[1]  # its column moves the tag along +x, where the goal lies
    goal = inp0.features + np.array([3.0, 1.0])
    inp = _free_input(params, inp0, q, inp0.features, goal, inp0.jacobian)
    ibvs = IBVSController(gain=1.0)
    ibvs.budget = ibvs.budget.simulated()
    out = ibvs.step(inp)
    wanted = -1.0 * inp.dt * (inp.features - goal)  # [px], no rate limit at this size
    moved = inp.jacobian @ out.dq
    assert out.status == "ok" and out.active == ()  # the box held nothing back
    assert out.dq[1] == 0.0  # held at its bound
    assert np.all(q + out.dq >= params.q_min) and np.all(q + out.dq <= params.q_max)
    cos = moved @ wanted / (np.linalg.norm(moved) * np.linalg.norm(wanted))
    assert cos > 0.9999 and np.linalg.norm(moved) == pytest.approx(np.linalg.norm(wanted), 1e-3)
    # with no room left to the others, the box does hold the step back, and says so
    tight = replace(inp, q_lo=q - 1e-8, q_hi=np.where(np.arange(8) == 1, q, q + 1e-8))
    out = ibvs.step(tight)
    assert out.active == ("actuator",) and out.dq[1] == 0.0
    assert np.linalg.norm(tight.jacobian @ out.dq) < 0.5 * np.linalg.norm(wanted)


def test_mpc_holds_on_a_failed_solve(params: RobotParams) -> None:
    inp = _example_input(params)
    bad = ServoInput(**{**inp.__dict__, "jacobian": np.full((2, 8), np.nan)})
    out = VisualMPC(2).step(bad)
    assert out.status == "failed" and np.all(out.dq == 0)


def test_a_retracted_endoscope_s_box_is_pinned_to_rounding(params: RobotParams) -> None:
    """The retracted endoscope's cables have a cumulative box of zero width, which rounding
    in q can leave at 1e-18 m rather than 0: those cables are still pinned (left out of the
    QP), not 30 rows of width 1e-18 that DAQP, on a biopsy start, called infeasible (a QP that
    U = 0 satisfies), three solves in a row, which paused SERVO."""
    inp = _example_input(params)
    assert np.all(inp.q_hi[5:] == inp.q_lo[5:])  # retracted: the endoscope's cables pinned
    q_hi = inp.q_hi.copy()
    q_hi[5:] += 6e-21  # [m] the width measured on that start
    at_rounding = ServoInput(**{**inp.__dict__, "q_hi": q_hi})
    exact, rounded = VisualMPC(2).step(inp), VisualMPC(2).step(at_rounding)
    assert rounded.status == "ok"
    np.testing.assert_allclose(rounded.dq, exact.dq, atol=1e-15)
    assert np.all(rounded.dq[5:] == 0.0)


def test_the_biopsy_start_where_daqp_failed_servos_through_the_forceps(
    params: RobotParams,
) -> None:
    """The unseen biopsy start (a random sweep's point) on which those rows made DAQP fail
    at 6.57 s, under the forceps: every solve now succeeds and the marker stays held. That
    start has the sheath 0.29 mm in the wall, past the fixture's 0.1 mm stop, which since
    2026-12-25 holds it there (servo/safety.py) and pauses SERVO within 1.2 s: the stop is
    set beyond it (0.5 mm), as it was in effect until then, to reach the forceps."""
    biopsy = load_scenario("biopsy").model_dump()
    start = {**biopsy["start"], "insertion_mm": 48.2697, "sheath_bend_deg": 64.5842}
    sc = scenario_from_dict({**biopsy, "start": {**start, "endoscope_bend_deg": 10.716}})
    shipped = default_servo_config()
    anatomy = shipped.anatomy.model_copy(update={"sheath_press_mm": 0.5})
    config = shipped.model_copy(update={"anatomy": anatomy})
    res = run_scenario(sc, params, "mpc", seed=100, duration_s=7.0, config=config)
    (trace,) = res.traces.values()
    assert "failed" not in trace.status and res.alarms() == []
    assert res.metrics["disturbance_1_peak_px"] < 35.0


def test_safety_layer(params: RobotParams) -> None:
    safety = SafetyLayer(params)
    q = np.zeros(8)
    held = safety.filter(q, np.full(8, np.nan), 1 / 30)
    assert held.held and np.all(held.q == q)
    big = K.actuators(np.array([1.0, 3.0, 0.5, 0.1, 2.0, 0.0]), params)  # far beyond limits
    out = safety.filter(q, big, 1 / 30)
    assert np.all(np.abs(out.q - q) <= params.qdot_max / 30 + 1e-12)  # rate limited
    far = safety.filter(q, big, 100.0)  # time enough: only the limits bind
    lo, hi = safety.limits_at(far.q)
    assert np.all(far.q >= lo - 1e-12) and np.all(far.q <= hi + 1e-12)
    np.testing.assert_allclose(far.q[1:4].sum(), 0.0, atol=1e-15)  # cables stay zero-sum
    # retracted endoscope: its cables have no room
    assert np.all(safety.limits_at(np.zeros(8))[1][5:8] == 0.0)


def test_bad_scenario_files(tmp_path: Path) -> None:
    text = (Path(load_scenario.__code__.co_filename).parent / "data" / "static.toml").read_text()
    for old, new, named in [
        ("duration_s = 12.0", "duration_s = -1.0", "duration_s"),
        ("duration_s = 12.0", "duration_s = 12.0\nspeed = 3", "speed: unknown"),
        ('kind = "mpc"', 'kind = "pid"', "controller.kind"),
        ('board = "static_circle"', 'board = "chessboard"', "board"),
    ]:
        path = tmp_path / "s.toml"
        path.write_text(text.replace(old, new, 1))
        with pytest.raises(ScenarioError, match=named):
            load_scenario(path)


@pytest.mark.parametrize("name", shipped())
def test_each_scenario_runs_in_short_form(params: RobotParams, name: str) -> None:
    sc = load_scenario(name)
    for ctrl in ("mpc", "ibvs"):
        res = run_scenario(sc, params, ctrl, seed=0, duration_s=4.0, max_trials=1)
        numeric = {
            k: v
            for k, v in res.metrics.items()
            if k not in ("time_s", "capture_s", "recovery_steps", "rms_disturbed_px")
        }
        assert all(np.isfinite(v) for v in numeric.values()), numeric
        assert res.metrics["limit_violation_mm"] == 0.0


def test_static_marker_reaches_the_centre(params: RobotParams) -> None:
    sc = load_scenario("static")
    res = run_scenario(sc, params, "mpc", seed=0, duration_s=6.0, max_trials=1)
    assert res.metrics["terminal_error_px"] < 5.0
    assert res.metrics["out_of_bounds_frames"] == 0


def test_bench_command_json(capsys) -> None:
    assert main(["bench", "biopsy", "--controller", "mpc", "--short", "1.0", "--json"]) == 0
    out = capsys.readouterr().out
    assert '"scenario": "biopsy"' in out and '"paper"' in out and '"wall_s"' in out
    assert main(["bench", "static", "--controller", "pid"]) == 2


def test_four_corner_features(params: RobotParams) -> None:
    from servo.features import goal_vector
    from servo.vision.apriltag import Detection

    corners = np.array([[110.0, 90.0], [90.0, 90.0], [90.0, 110.0], [110.0, 110.0]])
    det = Detection(1, corners.mean(0), corners, 50.0, 0, None, None)
    goal = goal_vector(np.array([355.0, 355.0]), det, "corners", 3e-3, 230.0, 0.02)
    pts = goal.reshape(4, 2)
    np.testing.assert_allclose(pts.mean(0), [355.0, 355.0])
    np.testing.assert_allclose(np.linalg.norm(pts[0] - pts[1]), 230.0 * 3e-3 / 0.02)
    sc = load_scenario("static").model_copy(update={"features": "corners"})
    res = run_scenario(sc, params, "mpc", seed=0, duration_s=5.0, max_trials=1)
    assert res.metrics["terminal_error_px"] < 10.0


def test_a_solve_is_late_by_the_clock_on_the_robot_and_by_simulated_time_in_the_bench() -> None:
    robot = ComputeBudget(0.02)
    assert robot.late(0.021) and not robot.late(0.019)
    bench = robot.simulated(0.0015)
    assert not bench.late(5.0)  # a busy machine changes nothing
    assert ComputeBudget(0.001).simulated(0.0015).late(0.0)  # a budget below the model: late


def test_the_mpc_plans_short_of_the_wall(params: RobotParams) -> None:
    """The wall rows (beyond the paper): with a wall across the camera's unconstrained path,
    every predicted step keeps the tip's linearised clearance d + n^T J_p sum u >= keep where
    the free plan went through it (it may slide along the wall instead), and "wall" is
    reported active once the step about to be taken meets it (the image's step unbounded:
    the free plan's first step then heads where its last does)."""
    inp = ServoInput(**{**_example_input(params).__dict__, "image_step_px": None})
    free = VisualMPC(2, camera_box=False)
    free.budget = free.budget.simulated()
    free.reset(inp.features)
    out = free.step(inp)
    jp = inp.camera_jacobian
    travel = jp @ out.predicted_dq[-1]  # where the free plan takes the camera [m]
    normal = -travel / np.linalg.norm(travel)  # a wall facing it
    reach = float(np.linalg.norm(travel))
    for clearance in (0.5 * reach, 0.5e-3 + 1e-6):  # in its way; already at the wall
        walled = VisualMPC(2, camera_box=False)
        walled.budget = walled.budget.simulated()
        walled.reset(inp.features)
        keep = 0.5e-3
        w = WallRow(keep + clearance, normal @ jp, keep)
        got = walled.step(ServoInput(**{**inp.__dict__, "tip_wall": w}))
        assert got.status == "ok"
        ahead = keep + clearance + (jp @ got.predicted_dq.T).T @ normal  # each step's clearance
        assert ahead.min() >= keep - 1e-7
        assert keep + clearance + travel @ normal < keep  # the free plan crossed it
    assert "wall" in got.active  # at the wall: the first step is held by it
    assert "wall" not in out.active


def test_paths_are_data_the_letters_and_a_scenario_s_own(tmp_path: Path, params) -> None:
    """The CAIR letters come from data/letters.toml (the image path of C is the paper's
    letter, 6 mm tall at 14 px/mm, at its place in the word); a scenario may bring its own
    polylines, with an origin; an unknown name is an error naming it and the shipped ones."""
    from servo.scenarios.world import letter_path, make_board

    cair = load_scenario("cair")
    c = letter_path(cair, "C")
    assert c[0] == pytest.approx([355 + (2.0 - 7.5) * 14, 355 - 3.0 * 14])
    assert np.ptp(c[:, 1]) == pytest.approx(6.0 * 14)
    text = (Path(load_scenario.__code__.co_filename).parent / "data" / "cair.toml").read_text()
    own = text.replace('paths = ["C", "A", "I", "R"]', 'paths = ["Z", "C"]\norigin_px = [300, 300]')
    own += "\n[trajectory.polylines.Z]\npoints_mm = [[-2, -2], [2, -2], [-2, 2], [2, 2]]\n"
    path = tmp_path / "z.toml"
    path.write_text(own)
    sc = load_scenario(path)
    assert letter_path(sc, "Z")[0] == pytest.approx([300 - 28, 300 - 28])
    assert len(make_board(sc, params).strokes) == 2  # the board prints what is followed
    res = run_scenario(sc, params, "mpc", seed=0, duration_s=4.0, max_trials=2)
    assert {"rmse_Z_px", "rmse_C_px"} <= set(res.metrics)
    path.write_text(text.replace('paths = ["C", "A", "I", "R"]', 'paths = ["C", "Q"]'))
    with pytest.raises(
        ScenarioError, match=r"\['Q'\] are neither.*shipped: \['A', 'C', 'I', 'R'\]"
    ):
        load_scenario(path)

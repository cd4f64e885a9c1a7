"""Image Jacobian, its initialisation on a mismatched plant, and its online updates."""

from __future__ import annotations

import numpy as np
import pytest

from robot import kinematics as K
from robot.params import RobotParams
from robot.plant import EMTracker, PlantConfig
from robot.simulated_driver import SimulatedRobot
from servo.camera.model import default_camera
from servo.estimator import JacobianEstimator
from servo.jacobian import (
    BlendedJacobian,
    BroydenJacobian,
    camera_motion,
    image_jacobian,
    initialise_jacobian,
    measured_image_jacobian,
)
from servo.scenarios.bench import run_scenario
from servo.scenarios.runner import start_q, tracker_jacobian
from servo.scenarios.schema import ScenarioError, load_scenario, scenario_from_dict


def _feature(q: np.ndarray, params: RobotParams, point: np.ndarray, cam) -> np.ndarray:
    pose = K.camera_pose(K.configuration(q, params), params)
    inv = np.linalg.inv(pose)
    return cam.project((inv[:3, :3] @ point + inv[:3, 3])[None])[0]


def _tip_jacobian(q: np.ndarray, params: RobotParams, h: float = 1e-7) -> np.ndarray:
    """The model's *tip* position Jacobian (3, 8) by central differences (``jacobian_q`` is
    the camera's, 0.6 mm further on)."""

    def tip(q: np.ndarray) -> np.ndarray:
        return K.frames(K.configuration(q, params), params)["inner_tip"][:3, 3]

    return np.stack([(tip(q + h * e) - tip(q - h * e)) / (2 * h) for e in np.eye(8)], 1)


def test_image_jacobian_matches_finite_differences(params: RobotParams) -> None:
    cam = default_camera()
    q = K.actuators(np.array([0.02, 0.4, 0.7, 0.015, 0.3, -1.0]), params)
    pose = K.camera_pose(K.configuration(q, params), params)
    point = pose[:3, :3] @ np.array([1.5e-3, -1e-3, 0.02]) + pose[:3, 3]
    s = _feature(q, params, point, cam)
    depth = (np.linalg.inv(pose) @ np.append(point, 1))[2]
    jac = image_jacobian(q, params, cam, s, depth)
    h = 1e-7
    fd = np.column_stack(
        [
            (_feature(q + h * e, params, point, cam) - _feature(q - h * e, params, point, cam))
            / (2 * h)
            for e in np.eye(8)
        ]
    )
    np.testing.assert_allclose(jac, fd, rtol=1e-4, atol=1e-2 * np.abs(fd).max() * 1e-3)
    # the paper's translational-only form misses most of a bend's effect on the image
    trans = image_jacobian(q, params, cam, s, depth, rotation=False)
    assert np.linalg.norm(trans[:, 1:4] - fd[:, 1:4]) > 0.3 * np.linalg.norm(fd[:, 1:4])


STEP = np.array([1e-3, 0.2e-3, 0.2e-3, 0.2e-3, 1e-3, 0.2e-3, 0.2e-3, 0.2e-3])  # [m]


class _Rig:
    """A backlash-free simulated robot at Phi with the EM tracker on its tip."""

    def __init__(self, params, plant_config, phi, noise_rms=None, seed: int = 0) -> None:
        self.cfg = plant_config.with_overrides({"backlash": {"enabled": False}})
        self.q0 = K.actuators(np.array(phi, float), params)
        self.driver = SimulatedRobot(params, self.cfg, self.q0)
        self.tracker = EMTracker(self.driver.plant, noise_rms=noise_rms, seed=seed)

    def wait(self, seconds: float) -> None:
        for _ in range(round(seconds * 30)):
            self.driver.advance(1 / 30)


def test_initialisation_recovers_the_plants_jacobian(
    params: RobotParams, plant_config: PlantConfig
) -> None:
    rig = _Rig(params, plant_config, [0.02, 0.5, 1.0, 0.02, 0.4, 0.0], seed=3)
    cfg, q0, driver, tracker, wait, step = rig.cfg, rig.q0, rig.driver, rig.tracker, rig.wait, STEP
    jhat = initialise_jacobian(driver, lambda: tracker.read(samples=64), wait, step)
    # the plant's true Jacobian, by the same +-steps on a noiseless copy
    truth = np.zeros((3, 8))
    for i in range(8):
        tips = []
        for sign in (1, -1):
            d = SimulatedRobot(params, cfg, q0)
            q = q0.copy()
            q[i] += sign * step[i]
            d.command(q)
            for _ in range(60):
                d.advance(1 / 30)
            tips.append(d.plant.state.frames["inner_tip"][:3, 3])
        truth[:, i] = (tips[0] - tips[1]) / (2 * step[i])
    err = np.linalg.norm(jhat - truth) / np.linalg.norm(truth)
    assert err < 0.15  # tracker noise 0.48 mm RMS, averaged over 64 readings
    nominal = _tip_jacobian(q0, params)
    assert np.linalg.norm(nominal - truth) / np.linalg.norm(truth) > err  # it beats the model
    np.testing.assert_allclose(driver.read_state().setpoint, q0)  # returned home
    with pytest.raises(ValueError, match="not safe"):
        initialise_jacobian(driver, tracker.read, wait, step, is_safe=lambda q: False)


def test_broyden_learns_a_linear_map_and_ignores_tiny_steps(rng: np.random.Generator) -> None:
    true = rng.normal(size=(2, 8)) * 1e4
    est = BroydenJacobian(np.zeros((2, 8)), alpha=1.0)
    for _ in range(400):
        dq = rng.normal(size=8) * 1e-4
        est.update(dq, true @ dq)
    assert np.linalg.norm(est.estimate - true) / np.linalg.norm(true) < 1e-2
    before, rejected = est.estimate.copy(), est.rejected
    est.update(np.full(8, 1e-9), np.array([5.0, 5.0]))  # a step below the guard
    est.update(np.full(8, 1e-4), np.array([0.1, 0.1]))  # a change within detection noise
    np.testing.assert_array_equal(est.estimate, before)
    assert est.rejected == rejected + 2


def test_paper_blend_weight() -> None:
    blend = BlendedJacobian(focal_px=230.0)
    a, b = np.ones((2, 8)), 3 * np.ones((2, 8))
    assert np.array_equal(blend.update(a, np.array([355, 355]), np.array([355, 355])), a)
    out = blend.update(b, np.array([355.0, 355.0]), np.array([355.0, 355.0]))
    assert blend.weight == 1.0 and np.array_equal(out, a)  # on target: keep the estimate
    out = blend.update(b, np.array([585.0, 355.0]), np.array([355.0, 355.0]))
    assert blend.weight == pytest.approx(0.5) and np.allclose(out, 2.0)  # eps = 1 focal length


def test_the_measured_image_jacobian_is_the_model_s_when_the_tracker_reads_the_model(
    params: RobotParams,
) -> None:
    """Eq. (jhat0) into eq. (jacobian): with the model's own tip Jacobian as the 'measurement',
    the camera offset (v_cam = v_tip - [r]x w) and the frames must give back the analytic J."""
    cam = default_camera()
    q = K.actuators(np.array([0.02, 0.4, 0.7, 0.015, 0.3, -1.0]), params)
    features = np.array([[300.0, 420.0], [355.0, 355.0]])
    motion = camera_motion(q, params)
    fr = K.frames(K.configuration(q, params), params)
    r = fr["inner_camera"][:3, 3] - fr["inner_tip"][:3, 3]
    assert np.linalg.norm(r) == pytest.approx(params.inner_camera_offset)
    tip = _tip_jacobian(q, params)
    measured = measured_image_jacobian(tip, motion, r, cam, features, 0.02)
    analytic = image_jacobian(q, params, cam, features, 0.02, motion=motion)
    np.testing.assert_allclose(measured, analytic, rtol=1e-5, atol=1e-6 * np.abs(analytic).max())
    # ignoring the offset would be wrong by the rotation's lever arm
    off = measured_image_jacobian(tip, motion, np.zeros(3), cam, features, 0.02)
    assert np.abs(off - analytic).max() > 1e-3 * np.abs(analytic).max()


def test_an_actuator_at_its_limit_is_measured_on_its_one_side(
    params: RobotParams, plant_config: PlantConfig
) -> None:
    """The paper's experiments start with the insertion stage and the extension fully back:
    their -steps leave the range, so their columns are J_+ alone; both sides unsafe: refused."""
    rig = _Rig(params, plant_config, [0.0] * 6, noise_rms=0.0)
    cfg, q0, driver, tracker, wait, step = rig.cfg, rig.q0, rig.driver, rig.tracker, rig.wait, STEP
    jhat = initialise_jacobian(driver, tracker.read, wait, step)
    plus = SimulatedRobot(params, cfg, q0)
    q = q0.copy()
    q[0] += step[0]
    plus.command(q)
    for _ in range(60):
        plus.advance(1 / 30)
    moved = (
        plus.plant.state.frames["inner_tip"][:3, 3] - driver.plant.state.frames["inner_tip"][:3, 3]
    )
    np.testing.assert_allclose(jhat[:, 0], moved / step[0], atol=1e-3)  # J_+ alone, not halved
    assert jhat[2, 0] == pytest.approx(1.0, abs=0.05)  # insertion moves the tip along z
    np.testing.assert_allclose(driver.read_state().setpoint, q0)  # returned home
    with pytest.raises(ValueError, match=r"both steps of dq\[0\]"):
        initialise_jacobian(driver, tracker.read, wait, step, is_safe=lambda q: bool(q[0] == q0[0]))


def test_the_bench_measures_j_hat_0_with_the_tracker_and_starts_from_it(
    params: RobotParams,
) -> None:
    """``[jacobian] initial = "tracker"``: eq. (j+)/(jhat0) on the trial's plant, with the
    plant's tracker noise, before the trial; the run's first estimate starts from it."""
    static = load_scenario("static").model_dump()
    static["jacobian"]["initial"] = "tracker"
    sc = scenario_from_dict(static)
    noisy = tracker_jacobian(sc, params, seed=0)
    np.testing.assert_array_equal(noisy, tracker_jacobian(sc, params, seed=0))  # seeded
    quiet = scenario_from_dict({**static, "plant": {"tracker": {"noise_rms_mm": 0.0}}})
    exact = tracker_jacobian(quiet, params, seed=0)
    spread = np.linalg.norm(noisy - exact) / np.linalg.norm(exact)
    # per reading 0.48 mm / sqrt(3 * 64) = 0.035 mm per axis; a difference of two over a
    # 0.2 mm cable step: ~0.25 per entry, ~15 % of |J| over the 18 cable entries
    assert 0.03 < spread < 0.3
    # the estimator's first Jacobian: J_hat(0) itself (blend), or J + D0 (broyden)
    q0 = start_q(sc, params)
    cam, feature, depth = default_camera(), np.array([355.0, 300.0]), 0.02
    for mode in ("blend", "broyden"):
        est = JacobianEstimator(params, cam, mode, initial_tip_jacobian=exact)
        first = est.estimate(q0, feature, feature, depth)
        fr = K.frames(K.configuration(q0, params), params)
        r = fr["inner_camera"][:3, 3] - fr["inner_tip"][:3, 3]
        j0 = measured_image_jacobian(exact, est.motion, r, cam, feature, depth)
        j = est.analytic(q0, feature, depth)
        d = (j0 - j) * est.forgetting
        if mode == "broyden" and np.linalg.norm(d) > est.max_correction * np.linalg.norm(j):
            d *= est.max_correction * np.linalg.norm(j) / np.linalg.norm(d)
        np.testing.assert_allclose(first, j0 if mode == "blend" else j + d, rtol=1e-9)
        if mode == "blend":  # from k = 1, eq. (analyticalJ), with the error 100 px
            second = est.estimate(q0, feature, feature + np.array([100.0, 0.0]), depth)
            w = 1.0 / (1.0 + 100.0 / cam.fx)
            np.testing.assert_allclose(second, (1 - w) * j + w * j0, rtol=1e-9)
    # and a trial servoes from it
    res = run_scenario(sc, params, "mpc", seed=0, duration_s=4.0, max_trials=1)
    assert res.metrics["terminal_error_px"] < 5.0


def test_the_tracker_cannot_measure_the_sheath_camera() -> None:
    static = load_scenario("static").model_dump()
    static["jacobian"]["initial"] = "tracker"
    with pytest.raises(ScenarioError, match="camera = 'inner'"):
        scenario_from_dict({**static, "camera": "sheath"})
    static["jacobian"]["tracker_steps_mm"] = [1.0, 0.2]
    with pytest.raises(ScenarioError, match=r"jacobian\.tracker_steps_mm"):
        scenario_from_dict(static)

"""Image Jacobian, its initialisation on a mismatched plant, and its online updates."""

from __future__ import annotations

import numpy as np
import pytest

from robot import kinematics as K
from robot.params import RobotParams
from robot.plant import EMTracker, PlantConfig
from robot.simulated_driver import SimulatedRobot
from servo.camera.model import default_camera
from servo.jacobian import (
    BlendedJacobian,
    BroydenJacobian,
    image_jacobian,
    initialise_jacobian,
)


def _feature(q: np.ndarray, params: RobotParams, point: np.ndarray, cam) -> np.ndarray:
    pose = K.camera_pose(K.configuration(q, params), params)
    inv = np.linalg.inv(pose)
    return cam.project((inv[:3, :3] @ point + inv[:3, 3])[None])[0]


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


def test_initialisation_recovers_the_plants_jacobian(
    params: RobotParams, plant_config: PlantConfig
) -> None:
    cfg = plant_config.with_overrides({"backlash": {"enabled": False}})
    q0 = K.actuators(np.array([0.02, 0.5, 1.0, 0.02, 0.4, 0.0]), params)
    driver = SimulatedRobot(params, cfg, q0)
    tracker = EMTracker(driver.plant, seed=3)

    def wait(seconds: float) -> None:
        for _ in range(round(seconds * 30)):
            driver.advance(1 / 30)

    step = np.array([1e-3, 0.2e-3, 0.2e-3, 0.2e-3, 1e-3, 0.2e-3, 0.2e-3, 0.2e-3])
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
    nominal = K.jacobian_q(q0, params)[..., :, :]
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

"""Image Jacobians and their estimation, paper Section III.C (eq. jacobian, j+, jhat0,
analyticalJ), plus a measured (Broyden) update.

Eq. (jacobian) writes d s = L_m J_r J_a d q with the translational block L_m only and J_r in
the base frame. Bending a continuum segment mostly *rotates* the camera, and L_m expects the
camera's velocity in the camera frame, so we use the full interaction matrix with the camera's
twist in its own frame: J = L_o [R^T dp/dq ; dw/dq] (physically right; with rotation=False it
reduces to the paper's L_m R^T J_r J_a).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from robot import kinematics as K
from robot.driver import RobotDriver
from robot.params import RobotParams
from servo.camera.model import CameraModel, pixel_interaction_matrix


@dataclass(frozen=True)
class CameraMotion:
    """The camera at q and how it moves with q, from one vectorised pose evaluation."""

    pose: np.ndarray  # (4, 4) base <- camera
    position_jacobian: np.ndarray  # (3, 8) d p / d q in the base frame (= jacobian_q)
    twist_jacobian: np.ndarray  # (6, 8) (v, w) in the camera's own frame per d q


def camera_motion(
    q: np.ndarray, params: RobotParams, camera: K.Camera = "inner", h: float = 1e-7
) -> CameraMotion:
    """Central differences of the camera pose, all 17 evaluations in one call."""
    q = np.asarray(q, float)
    steps = np.concatenate([np.eye(8), -np.eye(8), np.zeros((1, 8))]) * h
    poses = K.camera_pose(K.configuration(q + steps, params), params, camera)
    rot = poses[16, :3, :3]
    dp = (poses[:8, :3, 3] - poses[8:16, :3, 3]) / (2 * h)  # (8, 3) base frame
    dr = (poses[:8, :3, :3] - poses[8:16, :3, :3]) / (2 * h)  # (8, 3, 3)
    w_hat = rot.T @ dr  # skew-symmetric: the angular velocity in the camera frame
    w = np.stack([w_hat[:, 2, 1], w_hat[:, 0, 2], w_hat[:, 1, 0]], -1)
    return CameraMotion(poses[16], dp.T, np.concatenate([(dp @ rot).T, w.T]))


def camera_twist_jacobian(
    q: np.ndarray, params: RobotParams, camera: K.Camera = "inner", h: float = 1e-7
) -> np.ndarray:
    """(6, 8): the camera's twist in its own frame per unit actuator motion."""
    return camera_motion(q, params, camera, h).twist_jacobian


def image_jacobian(
    q: np.ndarray,
    params: RobotParams,
    camera_model: CameraModel,
    feature_px: np.ndarray,
    depth: float | np.ndarray,
    camera: K.Camera = "inner",
    rotation: bool = True,
    motion: CameraMotion | None = None,
) -> np.ndarray:
    """Eq. (jacobian): (2N, 8) pixels per metre of actuator motion for N feature points at
    ``depth`` (the desired depth z*, as in the paper, or the current one)."""
    twist = (motion or camera_motion(q, params, camera)).twist_jacobian
    lo = pixel_interaction_matrix(camera_model, np.atleast_2d(feature_px), depth)  # (N, 2, 6)
    if not rotation:
        lo = lo.copy()
        lo[..., 3:] = 0.0
    return (lo @ twist).reshape(-1, 8)


def initialise_jacobian(
    driver: RobotDriver,
    read_tip: Callable[[], np.ndarray],
    wait: Callable[[float], None],
    step: np.ndarray,
    settle_s: float = 1.0,
    is_safe: Callable[[np.ndarray], bool] | None = None,
) -> np.ndarray:
    """Eq. (j+) and (jhat0): the tip's position Jacobian (3, 8) from +dq and -dq steps of each
    actuator, read by the tracker, J_hat(0) = (J_+ + J_-) / 2.

    ``step`` (8,) are the step sizes [m]; ``wait(seconds)`` lets the device move (real time on
    hardware, ``driver.advance`` in simulation); ``is_safe(q)`` bounds where the procedure may
    go. An actuator at a limit (the insertion stage fully back, as in the paper's experiments)
    has one side only: its column is that side's difference (eq. jhat0 averages the two to
    cancel asymmetric errors; with one there is nothing to average). It refuses to start from
    an unsafe configuration or when neither side of an actuator is safe, and always returns
    the robot to where it started.
    """
    step = np.asarray(step, float)
    lim = driver.limits
    q0 = driver.read_state().setpoint.copy()
    safe = is_safe or (lambda q: bool(np.all(q >= lim.q_min) and np.all(q <= lim.q_max)))
    if not safe(q0):
        raise ValueError("Jacobian initialisation refused: the start configuration is not safe")
    sides = np.zeros((2, 8), bool)  # [+, -] x actuator: the steps the procedure may take
    for i in np.flatnonzero(step):
        for k, sign in enumerate((1.0, -1.0)):
            q = q0.copy()
            q[i] += sign * step[i]
            sides[k, i] = safe(q)
        if not sides[:, i].any():
            raise ValueError(
                f"Jacobian initialisation refused: both steps of dq[{i}] leave the safe region"
            )
    cols = np.zeros((2, 3, 8))
    try:
        driver.command(q0)
        wait(settle_s)
        for i, k in zip(*np.nonzero(sides.T), strict=True):  # each actuator's + then -
            sign = 1.0 - 2.0 * k
            driver.command(q0)
            wait(settle_s)
            p0 = read_tip()
            q = q0.copy()
            q[i] += sign * step[i]
            driver.command(q)
            wait(settle_s)
            cols[k, :, i] = (read_tip() - p0) / (sign * step[i])  # eq. (j+), and J_-
    finally:
        driver.command(q0)
        wait(settle_s)
    return cols.sum(axis=0) / np.maximum(sides.sum(axis=0), 1)  # eq. (jhat0)


def measured_image_jacobian(
    j_hat0: np.ndarray,
    motion: CameraMotion,
    tip_to_camera: np.ndarray,
    camera_model: CameraModel,
    feature_px: np.ndarray,
    depth: float | np.ndarray,
) -> np.ndarray:
    """Eq. (jacobian) with the translation measured: J = L_o [R^T v_cam ; dw/dq], where
    ``j_hat0`` (3, 8) is the tracker's J_hat(0) of the *tip* (eq. jhat0, base frame) and the
    rotation (which the position sensor cannot see) is the model's. The camera sits at
    ``tip_to_camera`` r (3,) [m, base frame] from the tracked point, so
    v_cam = v_tip + w x r = v_tip - [r]x w."""
    rot = motion.pose[:3, :3]
    w_base = rot @ motion.twist_jacobian[3:]  # (3, 8)
    r = np.asarray(tip_to_camera, float)
    skew = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    v_cam = rot.T @ (np.asarray(j_hat0, float) - skew @ w_base)
    twist = np.concatenate([v_cam, motion.twist_jacobian[3:]])
    lo = pixel_interaction_matrix(camera_model, np.atleast_2d(feature_px), depth)  # (N, 2, 6)
    return (lo @ twist).reshape(-1, 8)


@dataclass
class BlendedJacobian:
    """Eq. (analyticalJ): J_hat(k) = (1 - w) J(k) + w J_hat(k-1), w = 1 / (1 + eps(k)), with
    eps the distance between the measured and the goal features *normalised* by the focal
    length (the paper allows normalised features; in pixels w would be ~0 always)."""

    focal_px: float
    estimate: np.ndarray | None = None
    weight: float = 0.0

    def update(self, analytic: np.ndarray, feature_px: np.ndarray, goal_px: np.ndarray):
        eps = float(np.linalg.norm(np.asarray(feature_px) - np.asarray(goal_px))) / self.focal_px
        self.weight = 1.0 / (1.0 + eps)
        if self.estimate is None:
            self.estimate = analytic.copy()
        else:
            self.estimate = (1.0 - self.weight) * analytic + self.weight * self.estimate
        return self.estimate


@dataclass
class BroydenJacobian:
    """Measured rank-one update from the observed feature change and the applied step
    (Broyden; as in model-less continuum control, Yip & Camarillo 2014):

        J += alpha (ds - J dq) dq^T / (dq^T dq)

    skipped when the step is tiny (``min_step`` [m]) or the feature change is within the
    detection noise (``min_feature_px``), so noise cannot drag the estimate around."""

    estimate: np.ndarray
    alpha: float = 0.5
    min_step: float = 2e-6
    min_feature_px: float = 0.5
    accepted: int = 0
    rejected: int = 0
    history: list[float] = field(default_factory=list)

    def update(self, dq: np.ndarray, ds: np.ndarray) -> np.ndarray:
        dq, ds = np.asarray(dq, float), np.asarray(ds, float)
        n2 = float(dq @ dq)
        if np.sqrt(n2) < self.min_step or np.linalg.norm(ds) < self.min_feature_px:
            self.rejected += 1
            return self.estimate
        residual = ds - self.estimate @ dq
        self.estimate = self.estimate + self.alpha * np.outer(residual, dq) / n2
        self.accepted += 1
        self.history.append(float(np.linalg.norm(residual)))
        return self.estimate

"""Teleoperation in the camera frame: operator input -> actuator increment.

Stick up moves the view up, so scene content moves down in the image (+v); the image Jacobian
of the image centre (at the scenario's desired depth) maps that view motion to the bending
actuators by damped least squares (eq. dls). Insertion and inner extension have their own axes.
"""

from __future__ import annotations

import numpy as np

from app.console.messages import Teleop
from robot.params import RobotParams
from servo.camera.model import CameraModel
from servo.jacobian import image_jacobian

TELEOP_VIEW_PX_S = 120.0  # view motion at full stick and speed 1
DLS_DAMPING = 1e2  # [px^2]: keeps the bend increments small near straight


def teleop_increment(
    cmd: Teleop,
    setpoint: np.ndarray,
    params: RobotParams,
    model: CameraModel,
    depth_m: float,
    dt: float,
) -> np.ndarray:
    """The actuator increment (8,) [m] for one tick of operator input."""
    view = np.array([-cmd.x, cmd.y]) * TELEOP_VIEW_PX_S * cmd.speed * dt
    jac = image_jacobian(setpoint, params, model, model.centre, depth_m)
    jac[:, [0, 4]] = 0.0  # insertion and extension have their own axes
    if cmd.steering_mode == 1:
        jac[:, 5:8] = 0.0  # mode 1: the sheath steers alone
    dq = jac.T @ np.linalg.solve(jac @ jac.T + DLS_DAMPING * np.eye(2), view)  # eq. (dls)
    dq[0] += cmd.insertion * cmd.speed * params.insertion_speed * dt
    dq[4] += cmd.extension * cmd.speed * params.extension_speed * dt
    return dq

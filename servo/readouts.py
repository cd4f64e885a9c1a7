"""What the console shows and records of a servo step, in the units at the edge (pixels,
millimetres): the detections as plain lists, the MPC's planned camera path, the image scale."""

from __future__ import annotations

import numpy as np

from robot import kinematics as K
from robot.params import MM, RobotParams
from servo.camera.model import MPE_M, MPE_PX
from servo.vision.apriltag import Detection

MM_PER_PX = MPE_M / MM / MPE_PX  # the paper's scale at the working distance (30 px ~ 2.6 mm)


def detection_dicts(detections: list[Detection]) -> list[dict]:
    return [
        {"id": d.tag_id, "centre": d.centre_px.tolist(), "corners": d.corners_px.tolist()}
        for d in detections
    ]


def predicted_camera_path(predicted_q: np.ndarray | None, params: RobotParams) -> list | None:
    """The MPC's planned path of the inner camera, base frame [m] (for the 3-D scene)."""
    if predicted_q is None:
        return None
    phi = K.configuration(predicted_q, params)
    return K.camera_pose(phi, params, "inner")[:, :3, 3].tolist()

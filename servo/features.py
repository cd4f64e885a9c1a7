"""Visual features from a tag detection: its centre (one point, the paper's), or its four
corners (four points: the centre, the distance through the tag's apparent size, and the
in-plane angle; one point leaves most of the 8 inputs free)."""

from __future__ import annotations

from typing import Literal

import numpy as np

from servo.vision.apriltag import Detection

FeatureMode = Literal["centre", "corners"]

# corner order of ``Detection.corners_px``: top-right, top-left, bottom-left, bottom-right
_SQUARE = np.array([[1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0], [1.0, 1.0]])


def feature_vector(det: Detection, mode: FeatureMode) -> np.ndarray:
    """s(k): (2,) or (8,) pixels."""
    return det.centre_px.copy() if mode == "centre" else det.corners_px.ravel().copy()


def goal_vector(
    goal_px: np.ndarray,
    det: Detection,
    mode: FeatureMode,
    tag_size: float,
    focal_px: float,
    depth: float,
) -> np.ndarray:
    """s_G(k): the desired centre, or the corners of the tag seen square-on at ``depth`` around
    it, keeping the tag's current in-plane angle (the roll about the view is left free)."""
    goal_px = np.asarray(goal_px, float)
    if mode == "centre":
        return goal_px
    top = det.corners_px[0] - det.corners_px[1]  # top-left -> top-right
    a = np.arctan2(top[1], top[0])
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    half = 0.5 * focal_px * tag_size / depth
    return (goal_px + half * _SQUARE @ rot.T).ravel()

"""Markerless tracking of a clicked point: pyramidal Lucas-Kanade on the patch around it.

``start(image, point)`` picks good features in a disc around the point; every ``update``
tracks them forward and backward (features whose round trip misses by more than
``max_fb_error_px`` are dropped), fits a similarity transform with RANSAC, and moves the point
with it. Too few surviving features, or the point leaving the circular field, is an explicit
"lost" that stays until the next ``start``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from servo.camera.model import CameraModel

TrackState = Literal["tracking", "lost", "idle"]

# a 4-level pyramid and a 31 px window follow a servoed patch through ~100 px of motion in a
# frame, with motion blur (a 3-level, 21 px tracker lost it in the console)
_LK = dict(
    winSize=(31, 31),
    maxLevel=4,
    criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
)


@dataclass(frozen=True)
class TrackResult:
    state: TrackState
    point_px: np.ndarray | None
    confidence: float  # 0..1: surviving feature fraction times RANSAC inlier fraction
    n_features: int


def _grey(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


class PatchTracker:
    def __init__(
        self,
        camera: CameraModel,
        patch_radius_px: float = 30.0,
        min_features: int = 8,
        max_fb_error_px: float = 2.0,
        field_margin_px: float = 10.0,
        min_contrast: float = 6.0,  # grey-level SD a patch needs to be trackable
    ) -> None:
        self.camera = camera
        self.radius = patch_radius_px
        self.min_features = min_features
        self.max_fb = max_fb_error_px
        self.margin = field_margin_px
        self.min_contrast = min_contrast
        self._state: TrackState = "idle"
        self._prev: np.ndarray | None = None
        self._pts: np.ndarray | None = None
        self._point: np.ndarray | None = None
        self._n0 = 0

    @property
    def state(self) -> TrackState:
        return self._state

    def _features(self, grey: np.ndarray, point: np.ndarray) -> np.ndarray:
        mask = np.zeros_like(grey)
        cv2.circle(mask, (round(point[0]), round(point[1])), round(self.radius), 255, -1)
        pts = cv2.goodFeaturesToTrack(grey, 60, 0.005, 3, mask=mask, blockSize=5)
        return np.empty((0, 2), np.float32) if pts is None else pts.reshape(-1, 2)

    def start(self, image: np.ndarray, point_px: np.ndarray) -> TrackResult:
        grey = _grey(image)
        point = np.asarray(point_px, float).reshape(2)
        r = round(self.radius)
        x, y = round(point[0]), round(point[1])
        window = grey[max(0, y - r) : y + r, max(0, x - r) : x + r]
        if window.size == 0 or float(window.std()) < self.min_contrast:
            # blank paper or a dark rim: the features would be sensor noise
            self._state = "lost"
            return TrackResult("lost", None, 0.0, 0)
        pts = self._features(grey, point)
        if len(pts) < self.min_features:
            self._state = "lost"
            return TrackResult("lost", None, 0.0, len(pts))
        self._prev, self._pts, self._point, self._n0 = grey, pts, point, len(pts)
        self._state = "tracking"
        return TrackResult("tracking", point.copy(), 1.0, len(pts))

    def update(self, image: np.ndarray) -> TrackResult:
        if self._state != "tracking":
            return TrackResult(self._state, None, 0.0, 0)
        grey = _grey(image)
        p0 = self._pts.reshape(-1, 1, 2).astype(np.float32)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(self._prev, grey, p0, None, **_LK)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(grey, self._prev, p1, None, **_LK)
        fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
        good = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < self.max_fb)
        if good.sum() < self.min_features:
            return self._lose(good.sum())
        src, dst = p0.reshape(-1, 2)[good], p1.reshape(-1, 2)[good]
        m, inliers = cv2.estimateAffinePartial2D(
            src, dst, method=cv2.RANSAC, ransacReprojThreshold=1.5
        )
        if m is None:
            return self._lose(good.sum())
        point = m[:, :2] @ self._point + m[:, 2]
        if not self.camera.in_field(point[None], self.margin)[0]:
            return self._lose(good.sum())
        inl = inliers.ravel().astype(bool)
        confidence = float(inl.mean() * min(1.0, inl.sum() / self._n0))
        pts = dst[inl]
        if len(pts) < max(self.min_features, self._n0 // 2):  # replenish around the point
            fresh = self._features(grey, point)
            pts = np.concatenate([pts, fresh]) if len(fresh) else pts
            self._n0 = max(len(pts), 1)
        self._prev, self._pts, self._point = grey, pts, point
        return TrackResult("tracking", point.copy(), confidence, len(pts))

    def _lose(self, n: int) -> TrackResult:
        self._state = "lost"
        return TrackResult("lost", None, 0.0, int(n))

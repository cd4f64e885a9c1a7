"""Markerless tracking of a clicked point: pyramidal Lucas-Kanade on the patch around it.

``start(image, point)`` picks good features in a disc around the point, in a key frame; every
``update`` tracks them from the key frame (not from the previous frame) to the new one, the
last positions as the initial guess, forward and backward (features whose round trip misses
by more than ``max_fb_error_px`` are dropped), fits a similarity transform key frame -> now
with RANSAC, and moves the clicked point with it. Tracking from the key frame keeps the
errors of successive frames from adding up: chained frame to frame, a patch servoed 110 px
across a wall seen at a grazing angle ended 18 px from the true point. When too few features
survive the key frame's appearance (the view has changed too much), the survivors are
tracked from the previous frame instead and the new frame becomes the key frame. Too few
features either way, or the point leaving the circular field, is an explicit "lost" that
stays until the next ``start``.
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
        self._key(grey, pts, point)
        self._state = "tracking"
        return TrackResult("tracking", point.copy(), 1.0, len(pts))

    def _key(self, grey: np.ndarray, pts: np.ndarray, point: np.ndarray) -> None:
        """``grey`` becomes the key frame, with its features and the point in it."""
        self._key_grey, self._key_pts, self._key_point = grey, pts.astype(np.float32), point
        self._prev, self._pts, self._point, self._n0 = grey, self._key_pts.copy(), point, len(pts)

    def _track(
        self, src_grey: np.ndarray, grey: np.ndarray, src: np.ndarray, guess: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """src's features in ``grey`` (from ``guess``), and which survived the round trip."""
        p0 = src.reshape(-1, 1, 2).astype(np.float32)
        g = guess.reshape(-1, 1, 2).astype(np.float32).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(src_grey, grey, p0, g, flags=flags, **_LK)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(grey, src_grey, p1, p0.copy(), flags=flags, **_LK)
        fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
        good = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < self.max_fb)
        return p1.reshape(-1, 2), good

    def update(self, image: np.ndarray) -> TrackResult:
        if self._state != "tracking":
            return TrackResult(self._state, None, 0.0, 0)
        grey = _grey(image)
        now, good = self._track(self._key_grey, grey, self._key_pts, self._pts)
        src, origin = self._key_pts, self._key_point
        if good.sum() < max(self.min_features, self._n0 // 2):
            # the key frame no longer looks like the view: from the previous frame, re-key
            now, good = self._track(self._prev, grey, self._pts, self._pts)
            src, origin = self._pts, self._point
            rekey = True
        else:
            rekey = False
        if good.sum() < self.min_features:
            return self._lose(good.sum())
        m, inliers = cv2.estimateAffinePartial2D(
            src[good], now[good], method=cv2.RANSAC, ransacReprojThreshold=1.5
        )
        if m is None:
            return self._lose(good.sum())
        point = m[:, :2] @ origin + m[:, 2]
        if not self.camera.in_field(point[None], self.margin)[0]:
            return self._lose(good.sum())
        inl = inliers.ravel().astype(bool)
        confidence = float(inl.mean() * min(1.0, inl.sum() / self._n0))
        if rekey:  # the inliers, replenished around the point, in the new key frame
            pts = now[good][inl]
            fresh = self._features(grey, point)
            self._key(grey, np.concatenate([pts, fresh]) if len(fresh) else pts, point)
            return TrackResult("tracking", point.copy(), confidence, len(self._key_pts))
        # the key frame's features where the fit puts the lost ones: the next initial guess
        predicted = src @ m[:, :2].T + m[:, 2]
        self._pts = np.where(good[:, None], now, predicted).astype(np.float32)
        self._prev, self._point = grey, point
        return TrackResult("tracking", point.copy(), confidence, int(good.sum()))

    def _lose(self, n: int) -> TrackResult:
        self._state = "lost"
        return TrackResult("lost", None, 0.0, int(n))

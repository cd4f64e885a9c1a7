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
stays until the next ``start``. So is a fit that rests on inliers strung along a line (their
positions' spread across it under ``min_aspect`` of the spread along it, as for texture seen
more than ~80 deg off the view axis): those are an edge's features (the rim of a board
against the dark, say), which Lucas-Kanade cannot follow along the edge, and a point tracked
by them slides along it while the servo holds it "on target". On the markerless bench's
patches (5 seeds, MPC and IBVS) the aspect never fell below 0.24. A click on blank paper
(features that are sensor noise) is refused at the start, on the disc's texture over its
finest detail (``_texture_to_noise``): such features follow the light, which moves with the
camera, and the point slid 160 px with no alarm. (Until 2026-12-24 the static board's
(480, 300) px was this docstring's edge example, lost by the aspect check; it is blank paper
30 px inside the rim, lost by luck on the old lens, followed on the barrel one.) Losing a
fit on fewer than ``min_features`` inliers too was tried: it also lost tissue patches on the
biopsy's third-ventricle wall that the servo holds, 7 of 15 clicked around (80, 420) px, so
it was not kept.

The features' answer carries a small error that stays (Lucas-Kanade's bias as the patch's
scale and shape change, a re-keyed frame's error kept): on 36 clicks across the markerless
view, three points were held "on target" 10-16 px from the true one. So the point reported is
the features' answer corrected against the click's own template (``patch_anchor.py``: the
features give the motion, the template's ECC alignment the position); those three end
0.7-1.6 px away. A patch on which the two disagree for ten frames in a row is lost.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from servo.camera.model import CameraModel
from servo.vision.patch_anchor import AnchorSettings, PatchAnchor

TrackState = Literal["tracking", "lost", "idle"]

# a 4-level pyramid and a 31 px window follow a servoed patch through ~100 px of motion in a
# frame, with motion blur (a 3-level, 21 px tracker lost it in the console). Its four upper
# levels run on the frame at half resolution (the same reach: the half frame and three levels
# above it, a 15 px window), forward and back; only the full-resolution level runs on the
# full frame (a 31 px window), from the half-resolution
# answer, to where the full-resolution tracker ends (0.2 px median on the markerless bench's
# frames). A third of the time: 14 -> 4.8 ms a frame on those frames, 7.6 -> 2.6-3.3 ms in
# `microneuro perf`'s track section.
_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
_COARSE_LK = dict(winSize=(15, 15), maxLevel=3, criteria=_CRITERIA)  # on the half frame
_FINE_LK = dict(winSize=(31, 31), maxLevel=0, criteria=_CRITERIA)  # on the full frame
_FLAGS = cv2.OPTFLOW_USE_INITIAL_FLOW


@dataclass(frozen=True)
class _Frame:
    """A grey frame and its half-resolution copy (pixel (i, j) of which covers full-resolution
    pixels 2i..2i+1, 2j..2j+1: a full-resolution point p is at (p - 0.5) / 2 there)."""

    full: np.ndarray
    half: np.ndarray

    @staticmethod
    def of(image: np.ndarray) -> _Frame:
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        h, w = grey.shape
        return _Frame(grey, cv2.resize(grey, (w // 2, h // 2), interpolation=cv2.INTER_AREA))


def _to_half(p: np.ndarray) -> np.ndarray:
    return ((p - 0.5) / 2).astype(np.float32)


def _lk(
    src: np.ndarray, dst: np.ndarray, p0: np.ndarray, guess: np.ndarray, params: dict
) -> tuple[np.ndarray, np.ndarray]:
    """Points p0 (N, 2) of ``src`` in ``dst``, from ``guess``: (N, 2) and found (N,)."""
    p1, status, _ = cv2.calcOpticalFlowPyrLK(
        src,
        dst,
        p0.reshape(-1, 1, 2).astype(np.float32),
        guess.reshape(-1, 1, 2).astype(np.float32).copy(),
        flags=_FLAGS,
        **params,
    )
    return p1.reshape(-1, 2), status.ravel() == 1


def _aspect(points: np.ndarray) -> float:
    """The spread of ``points`` (N, 2) across their main axis over the spread along it: 1 for
    a round cloud, ~0 for points on an edge."""
    spread = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return float(spread[1] / max(spread[0], 1e-9))


# the two bands' edges: the finest detail, where a sensor's noise is, and the texture's scale
_FINE_SIGMA_PX, _TEXTURE_SIGMA_PX = 1.5, 6.0


def _texture_to_noise(grey: np.ndarray, point: np.ndarray, radius: float) -> float:
    """Over the patch's disc: the SD of its detail at 1.5-6 px (difference of Gaussian blurs)
    over the SD of its detail finer than 1.5 px. Noise alone gives a ratio that its level
    does not change, only its spectrum: 0.55 for the simulated sensor's (white at 400 px,
    resized to the output: correlated over ~2 px), 0.18 for white noise; textured tissue gives
    more (80 random clicks of the markerless view: lowest 1.02, 5th percentile 1.40; at twice
    the default noise lowest 0.71, 5th percentile 0.90). Why not the square window's SD
    (``min_contrast``): on the static board a click 30 px inside its rim (480, 300) px
    measured 17 there, from the rim in the window's corners and the light's gradient, yet its
    disc is blank paper (0.51), and its features, sensor noise, followed the light that moves
    with the camera: the point slid 160 px with no alarm. The fine band cannot vanish:
    quantisation alone keeps it above 0.3 grey levels on a lit surface; a dark one is
    refused by ``min_contrast`` first."""
    reach = round(radius + 4 * _TEXTURE_SIGMA_PX)  # the disc and its blurs' support
    x, y = round(point[0]), round(point[1])
    x0, y0 = max(0, x - reach), max(0, y - reach)
    g = grey[y0 : y + reach + 1, x0 : x + reach + 1].astype(np.float32)
    fine = cv2.GaussianBlur(g, (0, 0), _FINE_SIGMA_PX)
    texture = fine - cv2.GaussianBlur(g, (0, 0), _TEXTURE_SIGMA_PX)
    mask = np.zeros(g.shape, np.uint8)
    cv2.circle(mask, (x - x0, y - y0), round(radius), 255, -1)
    inside = mask > 0
    return float(texture[inside].std() / max(float((g - fine)[inside].std()), 1e-6))


@dataclass(frozen=True)
class TrackResult:
    state: TrackState
    point_px: np.ndarray | None
    confidence: float  # 0..1: surviving feature fraction times RANSAC inlier fraction
    n_features: int
    refused: str | None = None  # why a click's patch cannot be tracked (``start``), in words


# a patch without the contrast to track whose grey level is this near either end of the range
# is said to be too bright or too dark (the words only: the refusal is ``min_contrast``'s).
# Over-exposed tissue near the light clips to 255 and measured 5.4-5.9 grey levels of SD with a
# mean of 251-252 on unseen plant seeds (100, 101) of the markerless view: its texture is there
# (texture to noise 2.0-2.6), and with the light at 0.7 every such click was held within 0.7 px
_BRIGHT_GREY, _DARK_GREY = 224.0, 32.0


class PatchTracker:
    def __init__(
        self,
        camera: CameraModel,
        patch_radius_px: float = 30.0,
        min_features: int = 8,
        max_fb_error_px: float = 2.0,
        field_margin_px: float = 10.0,
        min_contrast: float = 6.0,  # grey-level SD a patch needs to be trackable
        # the patch's texture (1.5-6 px scale) over its finest detail (< 1.5 px): sensor noise
        # alone measures 0.51-0.57, tissue 0.71 and up (see _texture_to_noise)
        min_texture_to_noise: float = 0.75,
        min_aspect: float = 0.15,  # the inliers' spread across their main axis / along it
        # the drift's correction against the click's template (patch_anchor.py); None: off
        anchor: AnchorSettings | None = AnchorSettings(),  # noqa: B008 (frozen)
    ) -> None:
        self.camera = camera
        self.radius = patch_radius_px
        self.min_features = min_features
        self.max_fb = max_fb_error_px
        self.margin = field_margin_px
        self.min_contrast = min_contrast
        self.min_texture_to_noise = min_texture_to_noise
        self.min_aspect = min_aspect
        self.anchor_settings = anchor
        self._anchor: PatchAnchor | None = None
        self._state: TrackState = "idle"
        self._prev: _Frame | None = None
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
        frame = _Frame.of(image)
        grey = frame.full
        point = np.asarray(point_px, float).reshape(2)
        r = round(self.radius)
        x, y = round(point[0]), round(point[1])
        window = grey[max(0, y - r) : y + r, max(0, x - r) : x + r]
        refused = self._refusal(grey, window, point)
        if refused is not None:  # blank paper or a dark rim: the features would be sensor noise
            self._state = "lost"
            return TrackResult("lost", None, 0.0, 0, refused)
        pts = self._features(grey, point)
        if len(pts) < self.min_features:
            self._state = "lost"
            why = f"too little detail ({len(pts)} features, {self.min_features} needed)"
            return TrackResult("lost", None, 0.0, len(pts), why)
        self._key(frame, pts, point)
        self._anchor = (
            PatchAnchor(self.camera, grey, point, self.radius, self.anchor_settings)
            if self.anchor_settings is not None
            and PatchAnchor.fits(self.camera, point, self.radius)
            else None
        )
        self._state = "tracking"
        return TrackResult("tracking", point.copy(), 1.0, len(pts))

    def _refusal(self, grey: np.ndarray, window: np.ndarray, point: np.ndarray) -> str | None:
        """Why the patch around ``point`` cannot be tracked, or None. Too bright only where
        there is texture to clip: blank paper under the light is bright too, and dimming it
        would not give it any."""
        if window.size == 0:
            return "off the image"
        level, contrast = float(window.mean()), float(window.std())
        if contrast < self.min_contrast and level <= _DARK_GREY:
            return f"too dark (grey {level:.0f} of 255): raise the light"
        if _texture_to_noise(grey, point, self.radius) < self.min_texture_to_noise:
            return "no texture, only the sensor's noise"
        if contrast >= self.min_contrast:
            return None
        if level >= _BRIGHT_GREY:
            return f"too bright (grey {level:.0f} of 255): dim the light"
        return f"too little contrast (grey SD {contrast:.1f}, {self.min_contrast:g} needed)"

    def _key(self, frame: _Frame, pts: np.ndarray, point: np.ndarray) -> None:
        """``frame`` becomes the key frame, with its features and the point in it."""
        self._key_frame, self._key_pts, self._key_point = frame, pts.astype(np.float32), point
        self._prev, self._pts, self._point, self._n0 = frame, self._key_pts.copy(), point, len(pts)
        self._feature_point = point  # where the features put the point, in this key's terms

    def _track(
        self, src_frame: _Frame, frame: _Frame, src: np.ndarray, guess: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """src's features in ``frame`` (from ``guess``), and which survived: the round trip
        at half resolution within ``max_fb_error_px``, and the full-resolution refinement
        within as much of the half-resolution answer."""
        src_h = _to_half(src)
        now_h, fwd = _lk(src_frame.half, frame.half, src_h, _to_half(guess), _COARSE_LK)
        back_h, bwd = _lk(frame.half, src_frame.half, now_h, src_h, _COARSE_LK)
        coarse = 2 * now_h + 0.5
        now, fine = _lk(src_frame.full, frame.full, src, coarse, _FINE_LK)
        fb = 2 * np.linalg.norm(back_h - src_h, axis=1)
        moved = np.linalg.norm(now - coarse, axis=1)
        good = fwd & bwd & fine & (fb < self.max_fb) & (moved < self.max_fb)
        return now, good

    def update(self, image: np.ndarray) -> TrackResult:
        if self._state != "tracking":
            return TrackResult(self._state, None, 0.0, 0)
        frame = _Frame.of(image)
        now, good = self._track(self._key_frame, frame, self._key_pts, self._pts)
        src, origin, last = self._key_pts, self._key_point, self._feature_point
        if good.sum() < max(self.min_features, self._n0 // 2):
            # the key frame no longer looks like the view: from the previous frame, re-key
            now, good = self._track(self._prev, frame, self._pts, self._pts)
            src, origin, last = self._pts, self._point, self._point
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
        feature_point = m[:, :2] @ origin + m[:, 2]
        point = (
            feature_point
            if self._anchor is None
            else self._anchor.follow(frame.full, feature_point - last)
        )
        if not self.camera.in_field(point[None], self.margin)[0]:
            return self._lose(good.sum())
        if self._anchor is not None and self._anchor.disagrees:
            return self._lose(good.sum())  # the features follow what the template is not
        inl = inliers.ravel().astype(bool)
        if _aspect(now[good][inl]) < self.min_aspect:
            return self._lose(int(inl.sum()))  # an edge's features
        confidence = float(inl.mean() * min(1.0, inl.sum() / self._n0))
        if rekey:  # the inliers, replenished around the point, in the new key frame
            pts = now[good][inl]
            fresh = self._features(frame.full, point)
            self._key(frame, np.concatenate([pts, fresh]) if len(fresh) else pts, point)
            return TrackResult("tracking", point.copy(), confidence, len(self._key_pts))
        # the key frame's features where the fit puts the lost ones: the next initial guess
        predicted = src @ m[:, :2].T + m[:, 2]
        self._pts = np.where(good[:, None], now, predicted).astype(np.float32)
        self._prev, self._point, self._feature_point = frame, point, feature_point
        return TrackResult("tracking", point.copy(), confidence, int(good.sum()))

    def _lose(self, n: int) -> TrackResult:
        self._state = "lost"
        return TrackResult("lost", None, 0.0, int(n))

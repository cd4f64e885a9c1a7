"""Drift correction for the patch tracker: the clicked patch as it looked at the click.

The feature tracker (``patch_tracker.py``) follows a patch through fast motion, blur and
re-keyed frames, but each of its answers carries a small error that stays: Lucas-Kanade on
31 px windows is biased when the patch's scale and shape change (the view swings from the
field's rim to its centre, on a curved wall), and a re-keyed frame keeps whatever error the
point had when it was keyed. On 36 clicks across the markerless view (seed 700) three patches
ended 10-16 px from the true point while the tracker reported them on target.

This is the template-update problem of Matthews, Ishikawa and Baker (2004, "The template
update problem"), and their answer: after tracking, align the *first* template to the frame,
starting from the tracked answer, and keep the alignment when it moves that answer by little.
Here the first template is the square of side ``2 radius`` around the click, in the click's
frame; the alignment is OpenCV's ECC (enhanced correlation coefficient, Evangelidis and
Psarakis 2008: ``cv2.findTransformECC``) with an affine warp, which absorbs the patch's scale,
shear and rotation and, being a correlation, the LED's and vignetting's change of brightness
and contrast. The warp is carried from frame to frame (the last accepted warp, moved by the
feature tracker's motion of the point since: ``W0``), so ECC starts within a few pixels.

A frame's alignment is kept when ECC converges, its correlation is at least
``min_correlation`` and it moves the point from ``W0`` by at most ``max_step_px`` plus
``max_step_fraction`` of the point's motion since the last frame (what the feature tracker
can get wrong in a frame grows with the motion: 3-4 px in a 40 px swing without blur, 5-9 px
with the default exposure's). Otherwise ``W0`` is the answer for that frame (the last kept
alignment, carried by the features' motion) and the next frame tries again. The bound is what
stops an alignment from walking along a patch that has no texture in one direction: a click
at (300, 225) px on seed 700, brought to the centre, where the LED saturates the wall, left a
single vertical vessel in the template's square, and one alignment moved the point 7 px along
it in a frame in which the point moved 3 px (the true point then ended 13 px away, until an
alignment brought it back ten frames later).

When the alignments are not kept for ``max_rejected_frames`` (10) frames in a row, the
template and the features disagree about where the point is, and the patch is lost (SERVO
pauses with "target lost"), as when too few features survive. One of the two is then
following something else, and neither can say which. Held clicks whose point ended within
3 px had at most 6 such frames in a row (the markerless grid on seeds 700-702, the shipped
scenario's two patches on plant seeds 0-4); the held clicks that ended 5-71 px off had 24-122
(washed-out walls, 5.4-8.4 px; a click on the static board at (280, 200) px, 71 px).

A click whose square is not wholly inside the circular field gets no anchor: its template
would hold the field's black rim, which is fixed in the image, not on the tissue.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from servo.camera.model import CameraModel

_ECC_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 1e-4)
_ECC_BLUR = 3  # ECC's Gaussian pre-filter [px]: the sensor noise, not the texture


@dataclass(frozen=True)
class AnchorSettings:
    """When a frame's alignment to the click's template is kept (the module's docstring). On
    the three clicks that drifted, the kept alignments correlated 0.78-0.96."""

    min_correlation: float = 0.75
    max_step_px: float = 3.0  # the move from W0 a settled frame's alignment may make ...
    max_step_fraction: float = 0.25  # ... plus this share of the point's motion in the frame
    # the template and the features disagreeing this many frames in a row loses the patch
    max_rejected_frames: int = 10


class PatchAnchor:
    """The click's template and its warp ``W`` (2 x 3): a point x of the click's frame is at
    ``W [x, 1]`` in the newest frame."""

    def __init__(
        self,
        camera: CameraModel,
        grey: np.ndarray,
        point_px: np.ndarray,
        radius_px: float,
        settings: AnchorSettings,
    ) -> None:
        self.camera = camera
        self.settings = settings
        self.click = np.asarray(point_px, float).reshape(2)
        self._click_h = np.append(self.click, 1.0)  # homogeneous: W @ it is the point now
        r = round(radius_px)
        self._origin = np.round(self.click).astype(int) - r  # the template's corner
        x0, y0 = self._origin
        self._template = grey[y0 : y0 + 2 * r, x0 : x0 + 2 * r].astype(np.float32)
        self._W = np.hstack([np.eye(2), np.zeros((2, 1))])
        self.aligned = True  # this frame's alignment was kept (the click's frame: itself)
        self.last_correlation, self.last_step_px = 1.0, 0.0
        self.rejected_in_a_row = 0  # frames whose alignment ran and was not kept, in a row

    @staticmethod
    def fits(camera: CameraModel, point_px: np.ndarray, radius_px: float) -> bool:
        """Whether a click's square lies wholly inside the field (else it gets no anchor)."""
        r = round(radius_px)
        c = np.round(np.asarray(point_px, float)).astype(int)
        corners = np.array([[-r, -r], [r - 1, -r], [-r, r - 1], [r - 1, r - 1]]) + c
        return bool(camera.in_field(corners).all())

    @property
    def point_px(self) -> np.ndarray:
        return self._W @ self._click_h

    def follow(self, grey: np.ndarray, motion_px: np.ndarray) -> np.ndarray:
        """The clicked point in ``grey``: the last warp moved by the feature tracker's motion
        of the point since the last frame (``motion_px``: W0), then aligned to the template
        when the alignment is kept (``aligned`` says whether it was)."""
        w0 = self._W.copy()
        w0[:, 2] += motion_px
        self._W, self.aligned = w0, False
        found = self._align(grey, w0)
        if found is not None:
            cc, w = found
            self.last_correlation = cc
            self.last_step_px = float(np.linalg.norm((w - w0) @ self._click_h))
            s = self.settings
            bound = s.max_step_px + s.max_step_fraction * float(np.linalg.norm(motion_px))
            if cc >= s.min_correlation and self.last_step_px <= bound:
                self._W, self.aligned = w, True
            self.rejected_in_a_row = 0 if self.aligned else self.rejected_in_a_row + 1
        return self.point_px

    @property
    def disagrees(self) -> bool:
        """The template has not confirmed the features' point for ``max_rejected_frames``
        frames in a row: one of them follows something else."""
        return self.rejected_in_a_row >= self.settings.max_rejected_frames

    def _align(self, grey: np.ndarray, w0: np.ndarray) -> tuple[float, np.ndarray] | None:
        """ECC of the template in a crop of ``grey`` around where ``w0`` puts it: the
        correlation and the full-frame warp, or None (the crop leaves the image, or ECC did
        not converge). The crop reaches a template's side beyond the predicted point, and
        the field's black rim in it is masked out."""
        side = 2 * self._template.shape[0]
        i0 = np.round(w0 @ self._click_h).astype(int) - side // 2  # its corner
        h, w = grey.shape
        if i0.min() < 0 or i0[0] + side > w or i0[1] + side > h:
            return None
        crop = grey[i0[1] : i0[1] + side, i0[0] : i0[0] + side].astype(np.float32)
        mask = self.camera.in_field(_grid(i0, side)).reshape(side, side).astype(np.uint8)
        # between the crops: template pixel u is the click frame's u + origin, which W puts
        # at W (u + origin) in the frame, u' = W (u + origin) - i0 in the crop
        a = w0[:, :2]
        w_crop = np.hstack([a, (a @ self._origin + w0[:, 2] - i0)[:, None]]).astype(np.float32)
        try:
            cc, w_crop = cv2.findTransformECC(
                self._template, crop, w_crop, cv2.MOTION_AFFINE, _ECC_CRITERIA, mask, _ECC_BLUR
            )
        except cv2.error:  # OpenCV raises when the iteration does not converge
            return None
        a = w_crop[:, :2].astype(float)
        return float(cc), np.hstack([a, (w_crop[:, 2] - a @ self._origin + i0)[:, None]])


def _grid(corner: np.ndarray, side: int) -> np.ndarray:
    """The (x, y) of every pixel of the square ``side`` wide from ``corner``, row by row."""
    gx, gy = np.meshgrid(np.arange(side) + corner[0], np.arange(side) + corner[1])
    return np.column_stack([gx.ravel(), gy.ravel()]).astype(float)

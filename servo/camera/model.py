"""Pinhole camera with OpenCV's distortion model, eq. (pinhole), and the interaction matrix.

Default intrinsics (the paper, Section V): the OV6946 delivers 400 x 400 images, resized to
710 x 710. The maximum permissible error is 2.6 mm = 30 px at a working distance of 20 mm, so at
the image centre (where distortion vanishes)

    f_710 = 30 px * 20 mm / 2.6 mm = 230.77 px,   f_400 = f_710 * 400 / 710 = 130.01 px,

113 deg across the 400 px width for a pinhole (2 atan(200 / 130)). The lens is a barrel
(``LENS_DISTORTION``, OpenCV's rational model): its radial magnification falls monotonically
from the centre to the rim of the circular field, 70 deg off the axis. Projection uses
``cv2.projectPoints``; the inverse ``cv2.undistortPoints``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

PAPER_IMAGE_SIZE = 710
SENSOR_SIZE = 400
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
MPE_PX = 30.0
# The simulated lens, OpenCV's rational model (k1, k2, p1, p2, k3, k4, k5, k6):
#   r_d = r (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6).
# Within 45 deg of the axis it is the polynomial barrel k1 = -0.25, k2 = 0.05 that this project
# simulated before, to 0.02 px (0.14 px at 50 deg). That polynomial is not a lens: its radial
# magnification d r_d / d r fell to 0.44 at 50 deg and rose again, to 1.7 at the field's rim,
# so the outer ring was stretched 4x. A tag servoed there (the pineal marker to (520, 160) px)
# reached past the rim and was lost, inside the servo's reach. A barrel's magnification
# falls all the way out: here from 1 at the centre to 0.37 at the rim, which the field's
# radius (97 % of the half-width) puts at 70 deg (a 140 deg field). Fitted to the old
# polynomial's centre under that constraint (tests/test_camera.py checks it).
LENS_DISTORTION = np.array([-0.0836, 0.1968, 0.0, 0.0, 0.0354, 0.167, 0.1837, 0.0849])
MPE_M = 2.6e-3
WORKING_DISTANCE_M = 20e-3


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics of one camera for images of ``width`` x ``height`` pixels."""

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))  # k1 k2 p1 p2 k3 (plumb_bob)
    field_radius_px: float | None = None  # radius of the endoscope's circular field

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def centre(self) -> np.ndarray:
        return np.array([self.cx, self.cy])

    def scaled(self, width: int, height: int) -> CameraModel:
        """The same camera for images resized to ``width`` x ``height`` (e.g. 400 -> 710)."""
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            # pixel centres: x_new + 0.5 = (x_old + 0.5) * s
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            field_radius_px=None if self.field_radius_px is None else self.field_radius_px * sx,
        )

    # ---- projection, eq. (pinhole) with distortion --------------------------------------
    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of points (N, 3) in the camera frame (z forward, z > 0)."""
        pts = np.asarray(points_cam, float).reshape(-1, 3)
        px, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
        return px.reshape(-1, 2)

    def normalise(self, pixels: np.ndarray) -> np.ndarray:
        """Undistorted normalised coordinates (N, 2) = (X/Z, Y/Z) of pixels (N, 2)."""
        px = np.asarray(pixels, float).reshape(-1, 1, 2)
        # the default 5 iterations leave ~1e-4 of error at the rim of a wide-angle lens
        return cv2.undistortPoints(
            px, self.K, self.dist, None, None, None, _UNDISTORT_CRITERIA
        ).reshape(-1, 2)

    def unproject(self, pixels: np.ndarray, depth: np.ndarray | float) -> np.ndarray:
        """Points (N, 3) in the camera frame at depth Z for pixels (N, 2)."""
        xy = self.normalise(pixels)
        z = np.broadcast_to(np.asarray(depth, float), (xy.shape[0],))
        return np.column_stack([xy * z[:, None], z])

    def output_box(self, margin_px: float) -> tuple[np.ndarray, np.ndarray]:
        """The servo's bounds on a feature, eq. (outputconstrain): the square inscribed in
        the field's circle (the image's, without one) drawn ``margin_px`` in from its rim,
        as (lo, hi) [px]."""
        reach = (self.field_radius_px or self.width / 2) - margin_px
        return self.centre - reach / np.sqrt(2), self.centre + reach / np.sqrt(2)

    def unreachable(self, points_px: np.ndarray, margin_px: float) -> str | None:
        """What is wrong with goals (N, 2) [px] the servo may not take a feature to (outside
        ``output_box``), naming the first; None: all within reach."""
        lo, hi = self.output_box(margin_px)
        pts = np.asarray(points_px, float).reshape(-1, 2)
        outside = pts[np.any((pts < lo) | (pts > hi), axis=1)]
        if not len(outside):
            return None
        x, y = outside[0]
        return (
            f"({x:.0f}, {y:.0f}) px is outside the servo's reach: x and y within "
            f"{np.ceil(lo[0]):.0f}-{np.floor(hi[0]):.0f} px ({margin_px:g} px in from the "
            "field's rim)"
        )

    def in_field(self, pixels: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """True where pixels are inside the image (and its circular field, if any)."""
        p = np.asarray(pixels, float).reshape(-1, 2)
        inside = (
            (p[:, 0] >= margin_px)
            & (p[:, 1] >= margin_px)
            & (p[:, 0] <= self.width - 1 - margin_px)
            & (p[:, 1] <= self.height - 1 - margin_px)
        )
        if self.field_radius_px is not None:
            r = np.hypot(p[:, 0] - self.cx, p[:, 1] - self.cy)
            inside &= r <= self.field_radius_px - margin_px
        return inside


def default_camera(name: str = "inner", size: int = PAPER_IMAGE_SIZE) -> CameraModel:
    """The paper's endoscope camera: 400 x 400 sensor resized to ``size`` (710 by default)."""
    f400 = MPE_PX * WORKING_DISTANCE_M / MPE_M * SENSOR_SIZE / PAPER_IMAGE_SIZE
    native = CameraModel(
        name=name,
        width=SENSOR_SIZE,
        height=SENSOR_SIZE,
        fx=f400,
        fy=f400,
        cx=(SENSOR_SIZE - 1) / 2,
        cy=(SENSOR_SIZE - 1) / 2,
        dist=LENS_DISTORTION,
        field_radius_px=0.97 * SENSOR_SIZE / 2,
    )
    return native.scaled(size, size)


# ---- interaction matrix, eq. (lo) and (motionfeature) ----------------------------------
def interaction_matrix(xy: np.ndarray, depth: np.ndarray | float) -> np.ndarray:
    """L_o (N, 2, 6) for normalised points (N, 2) at depth Z: d(x, y)/dt = L_o (v, w).

    Eq. (lo) written for metric image coordinates with focal length lambda; here with x, y
    normalised (lambda = 1). (v, w) is the camera's twist in its own frame.
    """
    xy = np.asarray(xy, float).reshape(-1, 2)
    x, y = xy[:, 0], xy[:, 1]
    z = np.broadcast_to(np.asarray(depth, float), x.shape)
    inv = 1.0 / z
    zero = np.zeros_like(x)
    row_x = np.stack([-inv, zero, x * inv, x * y, -(1 + x * x), y], -1)
    row_y = np.stack([zero, -inv, y * inv, 1 + y * y, -x * y, -x], -1)
    return np.stack([row_x, row_y], -2)


def distortion_jacobian(camera: CameraModel, xy: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """d pixel / d (x, y) normalised (N, 2, 2): the focal lengths times the lens's local
    stretch, by central differences of ``project``."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    cols = []
    for k in range(2):
        e = np.zeros(2)
        e[k] = h
        plus = camera.project(np.column_stack([xy + e, np.ones(len(xy))]))
        minus = camera.project(np.column_stack([xy - e, np.ones(len(xy))]))
        cols.append((plus - minus) / (2 * h))
    return np.stack(cols, -1)


def pixel_interaction_matrix(
    camera: CameraModel, pixels: np.ndarray, depth: np.ndarray | float
) -> np.ndarray:
    """L_o in pixels per (m/s, rad/s), (N, 2, 6), including the distortion's local Jacobian
    (at the image centre this is diag(fx, fy) times eq. (lo))."""
    xy = camera.normalise(pixels)
    return distortion_jacobian(camera, xy) @ interaction_matrix(xy, depth)


def translational_block(l_o: np.ndarray) -> np.ndarray:
    """L_m, the 2x3 block of L_o for the camera's linear velocity, eq. (motionfeature)."""
    return l_o[..., :3]

"""AprilTag 36h11 detection with pupil-apriltags, corrected for the endoscope's distortion.

pupil-apriltags fits each tag's quad in the (distorted) image. We undistort its four corners,
take the centre as the intersection of the diagonals in the ideal pinhole image (exact under
perspective), and distort it back; the pose comes from ``cv2.solvePnP`` (IPPE_SQUARE) on the
corners with the full distortion model and the known tag size.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
import pupil_apriltags

from servo.camera.model import CameraModel


@dataclass(frozen=True)
class Detection:
    tag_id: int
    centre_px: np.ndarray  # (2,) projected tag centre [px]
    corners_px: np.ndarray  # (4, 2) [px]: top-right, top-left, bottom-left, bottom-right
    decision_margin: float
    hamming: int
    pose: np.ndarray | None  # (4, 4) camera <- tag, if a tag size was given
    depth: float | None  # z of the tag centre in the camera frame [m]


class _Detector(pupil_apriltags.Detector):
    """pupil-apriltags' detector with its teardown in the right order.

    The binding's ``__del__`` destroys the tag families first and the detector after, whose
    ``apriltag_detector_destroy`` then clears those already-freed families: a use-after-free
    that segfaults now and then (pupil-labs/apriltags issues #34 and #46; seen here). We
    destroy the detector first, then the families."""

    def __del__(self) -> None:
        ptr = getattr(self, "tag_detector_ptr", None)
        if ptr is None:
            return
        self.libc.apriltag_detector_destroy.restype = None
        self.libc.apriltag_detector_destroy(ptr)
        self.tag_detector_ptr = None
        for tf in self.tag_families.values():
            self.libc.tag36h11_destroy.restype = None
            self.libc.tag36h11_destroy(tf)  # only tag36h11 is ever added here
        self.tag_families = {}


@functools.lru_cache(maxsize=8)
def _shared_detector(quad_decimate: float, threads: int) -> pupil_apriltags.Detector:
    """One detector per setting, kept for the process's lifetime (building one costs the
    36h11 decode tables). Use it from one thread at a time."""
    return _Detector(
        families="tag36h11",
        nthreads=threads,
        quad_decimate=quad_decimate,
        refine_edges=1,
        decode_sharpening=0.25,
    )


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (np.cross's generality costs 30 us a call here)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _diagonal_centre(c: np.ndarray) -> np.ndarray:
    """Intersection of the quad's diagonals (c0-c2, c1-c3) in homogeneous coordinates."""
    h = np.column_stack([c, np.ones(4)])
    p = _cross(_cross(h[0], h[2]), _cross(h[1], h[3]))
    return p[:2] / p[2]


def _beyond_rim(camera: CameraModel) -> np.ndarray | None:
    """255 beyond the camera's circular field, 0 inside it (None: no circular field)."""
    if camera.field_radius_px is None:
        return None
    y, x = np.mgrid[: camera.height, : camera.width]
    inside = camera.in_field(np.column_stack([x.ravel(), y.ravel()])).reshape(x.shape)
    return np.where(inside, 0, 255).astype(np.uint8)


def _grey(image: np.ndarray) -> np.ndarray:
    """The 8-bit grey image the detector reads, from a BGR or grey frame."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if grey.dtype != np.uint8:
        raise ValueError(f"expected an 8-bit image, got {grey.dtype}")
    return grey


class TagDetector:
    """Detects tags in BGR or grey frames of one camera."""

    def __init__(
        self,
        camera: CameraModel,
        tag_size: float | None = 3e-3,
        quad_decimate: float = 2.0,  # quads found at half resolution, edges refined at full
        threads: int = 1,
        private: bool = False,  # its own detector, for use from another thread
    ) -> None:
        self.camera = camera
        self.tag_size = tag_size
        make = _shared_detector.__wrapped__ if private else _shared_detector
        self._det = make(float(quad_decimate), int(threads))
        h = (tag_size or 1.0) / 2
        # IPPE_SQUARE's required object points, in the tag frame x right, y down (as printed),
        # z into the print: bottom-left, bottom-right, top-right, top-left
        self._object = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], np.float64)
        self._beyond_rim = _beyond_rim(camera)

    def _window(self, grey: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """The window [y0:y1, x0:x1] of the frame, with the dark beyond the field's rim made
        white, as a tag's quiet zone is. That dark is no surface, and a marker whose paper
        reaches past the rim had its black border joined to it at a corner: the detector
        then found no quad for a tag in plain view (the biopsy's pineal marker servoed to
        (520, 160) px, lost for good on a clear frame; with the rim lit, found at a decision
        margin of 108). A frame of another size than the camera's is left as it is."""
        rim = self._beyond_rim
        if rim is None or rim.shape != grey.shape:
            return np.ascontiguousarray(grey[y0:y1, x0:x1])
        return cv2.bitwise_or(grey[y0:y1, x0:x1], rim[y0:y1, x0:x1])

    def detect(
        self, image: np.ndarray, roi: tuple[int, int, int, int] | None = None
    ) -> list[Detection]:
        """Tags in ``image``; ``roi = (x0, y0, x1, y1)`` searches only that window (a tracked
        tag's neighbourhood: a fraction of the full frame's cost)."""
        grey = _grey(image)
        h, w = grey.shape
        x0, y0, x1, y1 = 0, 0, w, h
        if roi is not None:
            x0, y0 = max(0, int(roi[0])), max(0, int(roi[1]))
            x1, y1 = min(w, int(roi[2])), min(h, int(roi[3]))
            if x1 - x0 < 16 or y1 - y0 < 16:
                return []
        # pupil-apriltags puts pixel centres at +0.5 (the image's corner is 0, 0); ours are
        # at integers, as in OpenCV
        found = self._det.detect(self._window(grey, x0, y0, x1, y1))
        return [self._detection(d, np.asarray(d.corners, float) - 0.5 + [x0, y0]) for d in found]

    def detect_undistorted(
        self, image: np.ndarray, centre_px: np.ndarray, half_px: int
    ) -> list[Detection]:
        """Tags in a window of the undistorted (pinhole) image around ``centre_px``: for a
        tag near the field's edge, whose sides the lens bends so that the detector's quad fit
        fails (seen here: the pineal marker servoed to (480, 200) px was lost from one frame
        to the next, in plain view). Only the window is resampled (``cv2.remap`` through
        ``cv2.initUndistortRectifyMap`` with the window's own principal point), and the
        corners found in it are distorted back, so what it returns is in the image's pixels,
        as ``detect``'s is."""
        grey = _grey(image)
        grey = self._window(grey, 0, 0, grey.shape[1], grey.shape[0])  # the rim lit
        cam, size = self.camera, 2 * int(half_px)
        # the window sees what the image's (2 half_px)^2 box around the centre sees: the
        # box's outline in ideal (normalised) coordinates, at one scale in x and y. With the
        # image's own focal length, the barrel's squeeze at the edge (the rim imaged at 0.37
        # of the centre's scale, radially) would leave the tag's quiet zone outside the window
        u = np.linspace(-1.0, 1.0, 9) * half_px
        outline = np.concatenate(
            [np.column_stack([u, np.full(9, v)]) for v in (-half_px, half_px)]
            + [np.column_stack([np.full(9, v), u]) for v in (-half_px, half_px)]
        )
        xy = cam.normalise(np.asarray(centre_px, float) + outline)
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        f = size / float(np.max(hi - lo))
        K_window = np.array([[f, 0.0, -lo[0] * f], [0.0, f, -lo[1] * f], [0.0, 0.0, 1.0]])
        maps = cv2.initUndistortRectifyMap(
            cam.K, cam.dist, None, K_window, (size, size), cv2.CV_32FC1
        )
        window = cv2.remap(grey, *maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        out = []
        for d in self._det.detect(window):
            window_px = np.asarray(d.corners, float) - 0.5
            rays = np.linalg.solve(K_window, np.column_stack([window_px, np.ones(4)]).T).T
            out.append(self._detection(d, cam.project(rays)))  # distorted back
        return out

    def _detection(self, d: pupil_apriltags.Detection, corners: np.ndarray) -> Detection:
        """``d`` with its corners in the image's pixels (4, 2): the centre through the ideal
        image's diagonals, and the pose."""
        cam = self.camera
        xy = cam.normalise(corners)
        centre = cam.project(np.append(_diagonal_centre(xy), 1.0)[None])[0]
        pose, depth = None, None
        if self.tag_size:
            # pupil-apriltags gives, for an upright print, top-right, top-left,
            # bottom-left, bottom-right (tests/test_vision.py checks the resulting pose)
            img_pts = corners[[2, 3, 0, 1]]
            ok, rvec, tvec = cv2.solvePnP(
                self._object, img_pts, cam.K, cam.dist, flags=cv2.SOLVEPNP_IPPE_SQUARE
            )
            if ok:
                pose = np.eye(4)
                pose[:3, :3] = cv2.Rodrigues(rvec)[0]
                pose[:3, 3] = tvec.ravel()
                depth = float(tvec[2, 0])
        return Detection(
            tag_id=int(d.tag_id),
            centre_px=centre,
            corners_px=corners,
            decision_margin=float(d.decision_margin),
            hamming=int(d.hamming),
            pose=pose,
            depth=depth,
        )

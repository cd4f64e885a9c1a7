"""Intrinsic calibration from board images with ``cv2.calibrateCamera`` (Zhang's method)."""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from servo.camera.model import CameraModel

MIN_GOOD_IMAGES = 4
_SUBPIX = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)


class CalibrationError(ValueError):
    pass


@dataclass(frozen=True)
class BoardSpec:
    cols: int  # inner corners per row
    rows: int  # inner corners per column
    square: float  # [m]

    @classmethod
    def parse(cls, spec: str) -> BoardSpec:
        """``checkerboard:COLSxROWS:SIZEmm`` (inner corners, square size)."""
        m = re.fullmatch(r"checkerboard:(\d+)x(\d+):([0-9.]+)mm", spec.strip())
        if not m:
            raise CalibrationError(
                f"--board {spec!r}: expected checkerboard:COLSxROWS:SIZEmm, "
                "e.g. checkerboard:9x6:2.0mm"
            )
        cols, rows, size = int(m[1]), int(m[2]), float(m[3])
        if cols < 2 or rows < 2 or not 0 < size < 1000:
            raise CalibrationError(f"--board {spec!r}: need >= 2x2 corners and a positive size")
        return cls(cols, rows, size * 1e-3)

    def object_points(self) -> np.ndarray:
        grid = np.zeros((self.rows * self.cols, 3), np.float32)
        grid[:, :2] = np.mgrid[0 : self.cols, 0 : self.rows].T.reshape(-1, 2) * self.square
        return grid


@dataclass(frozen=True)
class CalibrationResult:
    camera: CameraModel
    rms_px: float
    per_image_px: dict[str, float]  # RMS reprojection error of each used image
    skipped: list[str]  # images where the board was not found (or unreadable)

    @property
    def mean_error_px(self) -> float:
        return float(np.mean(list(self.per_image_px.values())))


def calibrate(images: Iterable[Path], board: BoardSpec, name: str = "camera") -> CalibrationResult:
    """``images``: any iterable of paths, read once in order (e.g. wrapped in a progress bar)."""
    obj, img_pts, used, skipped = [], [], [], []
    size: tuple[int, int] | None = None
    for path in images:
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            skipped.append(f"{path} (not an image)")
            continue
        if size is None:
            size = (image.shape[1], image.shape[0])
        elif (image.shape[1], image.shape[0]) != size:
            skipped.append(f"{path} (size {image.shape[1]}x{image.shape[0]} differs)")
            continue
        found, corners = cv2.findChessboardCorners(
            image,
            (board.cols, board.rows),
            flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE,
        )
        if found:
            corners = cv2.cornerSubPix(image, corners, (7, 7), (-1, -1), _SUBPIX)
        if not found:
            skipped.append(f"{path} (board not found)")
            continue
        obj.append(board.object_points())
        img_pts.append(corners.reshape(-1, 1, 2).astype(np.float32))
        used.append(str(path))
    if len(used) < MIN_GOOD_IMAGES:
        raise CalibrationError(
            f"the board was found in {len(used)} image(s); at least {MIN_GOOD_IMAGES} are needed"
            + (f" (skipped: {', '.join(skipped)})" if skipped else "")
        )
    flags = cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST
    rms, k, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img_pts, size, None, None, flags=flags)
    per_image = {}
    for path, o, ip, rv, tv in zip(used, obj, img_pts, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, rv, tv, k, dist)
        per_image[path] = float(np.sqrt(((proj - ip) ** 2).sum(-1).mean()))
    d = dist.ravel()[:5]
    cam = CameraModel(name, size[0], size[1], k[0, 0], k[1, 1], k[0, 2], k[1, 2], d)
    return CalibrationResult(cam, float(rms), per_image, skipped)

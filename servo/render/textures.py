"""Textures for the simulated endoscope images: printed boards with AprilTags, checkerboards,
and a tileable tissue texture for the ventricle walls.

Tags are drawn from OpenCV's AprilTag 36h11 dictionary (``cv2.aruco``), the family that
pupil-apriltags detects; the 8 x 8-cell black-bordered square is the tag's printed size.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from robot.meshes.boards import Board

TAG_CELLS = 8  # the 36h11 square: 6 data cells plus a one-cell black border on each side


@dataclass(frozen=True)
class TexturedPlane:
    """A printed plane: ``pose`` (4, 4) base <- plane (x right, y down, z into the print),
    ``texture`` (H, W, 3) uint8 BGR covering ``size`` (w, h) [m] centred on the plane origin."""

    name: str
    pose: np.ndarray
    size: tuple[float, float]
    texture: np.ndarray

    @property
    def px_per_m(self) -> float:
        return self.texture.shape[1] / self.size[0]

    def texture_from_plane(self) -> np.ndarray:
        """3x3 affine matrix: plane metric (x, y, 1) -> texture pixel (col, row, 1)."""
        s = self.px_per_m
        h, w = self.texture.shape[:2]
        return np.array([[s, 0, w / 2 - 0.5], [0, s, h / 2 - 0.5], [0, 0, 1.0]])

    def with_pose(self, pose: np.ndarray) -> TexturedPlane:
        return TexturedPlane(self.name, pose, self.size, self.texture)


def tag_image(tag_id: int, cells_px: int) -> np.ndarray:
    """The 8 x 8-cell tag, each cell ``cells_px`` pixels, uint8 (0 black, 255 white)."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    cells = cv2.aruco.generateImageMarker(d, int(tag_id), TAG_CELLS)
    return cv2.resize(cells, None, fx=cells_px, fy=cells_px, interpolation=cv2.INTER_NEAREST)


def _blank(size: tuple[float, float], px_per_m: float) -> np.ndarray:
    w, h = round(size[0] * px_per_m), round(size[1] * px_per_m)
    return np.full((h, w, 3), 235, np.uint8)  # matte white paper


def board_texture(board: Board, px_per_mm: float = 16.0) -> TexturedPlane:
    """Render a board's print: its strokes (circle, letters) and its tags at their places."""
    s = px_per_mm * 1e3
    img = _blank(board.size, s)
    h, w = img.shape[:2]

    def to_px(xy: np.ndarray) -> np.ndarray:
        return np.column_stack([xy[:, 0] * s + w / 2 - 0.5, xy[:, 1] * s + h / 2 - 0.5])

    shift = 4  # cv2 fixed-point sub-pixel drawing
    for stroke in board.strokes:
        pts = np.round(to_px(stroke) * (1 << shift)).astype(np.int32)
        cv2.polylines(
            img, [pts], False, (90, 60, 50), max(1, round(0.25 * px_per_mm)), cv2.LINE_AA, shift
        )
    for m in board.markers:
        tag = tag_image(m.tag_id, max(1, round(m.size * s / TAG_CELLS)))
        side = m.size * s  # exact metric size, resampled onto the board's pixel grid
        x0, y0 = to_px(np.atleast_2d(m.centre))[0] - side / 2 + 0.5  # the tag's left/top edge
        pad = side / TAG_CELLS  # one white cell of quiet zone around the tag
        c0, r0 = max(0, int(x0 - pad)), max(0, int(y0 - pad))
        c1, r1 = min(w, int(np.ceil(x0 + side + pad))), min(h, int(np.ceil(y0 + side + pad)))
        sx, sy = side / tag.shape[1], side / tag.shape[0]
        # tag pixel centre j lands at edge coordinate x0 + (j + 0.5) sx, i.e. pixel x0 + ... - 0.5
        a = np.array([[sx, 0, x0 - 0.5 + 0.5 * sx - c0], [0, sy, y0 - 0.5 + 0.5 * sy - r0]])
        warped = cv2.warpAffine(
            tag,
            a,
            (c1 - c0, r1 - r0),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=250,
        )
        img[r0:r1, c0:c1] = np.minimum(warped, 250)[..., None]
    img = cv2.GaussianBlur(img, (0, 0), 0.6)  # print and paper, and a little anti-aliasing
    return TexturedPlane(board.name, board.pose, board.size, img)


def checkerboard_texture(
    cols: int, rows: int, square: float, pose: np.ndarray, px_per_mm: float = 16.0
) -> TexturedPlane:
    """A checkerboard of (cols x rows) *inner corners* with ``square`` [m] squares, with a
    one-square white margin, centred on the plane origin."""
    s = px_per_mm * 1e3
    n_c, n_r = cols + 1, rows + 1
    size = ((n_c + 2) * square, (n_r + 2) * square)
    img = _blank(size, s)
    sq = square * s
    for r in range(n_r):
        for c in range(n_c):
            if (r + c) % 2 == 0:
                x0, y0 = (c + 1) * sq, (r + 1) * sq
                img[round(y0) : round(y0 + sq), round(x0) : round(x0 + sq)] = 20
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    return TexturedPlane("checkerboard", pose, size, img)


def checkerboard_corners(cols: int, rows: int, square: float) -> np.ndarray:
    """Inner-corner positions (rows*cols, 2) on the plane [m], OpenCV's row-major order."""
    xs = (np.arange(cols) - (cols - 1) / 2) * square
    ys = (np.arange(rows) - (rows - 1) / 2) * square
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel()])


def tissue_texture(size_px: int = 512, seed: int = 0) -> np.ndarray:
    """A tileable ependyma-like texture (BGR uint8): pink-beige mottling with thin vessels.

    Periodic by construction (noise filtered in the Fourier domain; vessels drawn with wrap).
    """
    rng = np.random.default_rng(seed)
    f = np.fft.fftfreq(size_px)
    k = np.hypot(*np.meshgrid(f, f))
    layers = []
    for scale in (0.01, 0.03, 0.09):
        spectrum = np.fft.fft2(rng.normal(size=(size_px, size_px))) * np.exp(-((k / scale) ** 2))
        layer = np.real(np.fft.ifft2(spectrum))
        layers.append(layer / layer.std())
    mottle = 0.5 * layers[0] + 0.35 * layers[1] + 0.25 * layers[2]
    base = np.array([120.0, 140.0, 205.0])  # BGR: pink-beige tissue
    img = base[None, None, :] * (1.0 + 0.12 * mottle[..., None])
    vessels = np.zeros((3 * size_px, 3 * size_px), np.uint8)
    for _ in range(14):
        pts = [rng.uniform(size_px, 2 * size_px, 2)]
        heading = rng.uniform(0, 2 * np.pi)
        for _ in range(40):
            heading += rng.normal(0, 0.25)
            pts.append(pts[-1] + 6.0 * np.array([np.cos(heading), np.sin(heading)]))
        cv2.polylines(
            vessels, [np.array(pts, np.int32)], False, 255, int(rng.integers(1, 4)), cv2.LINE_AA
        )
    # fold the 3x3 canvas onto one tile so that vessels wrap around the edges
    tiles = vessels.reshape(3, size_px, 3, size_px).max(axis=(0, 2)).astype(float) / 255.0
    tiles = cv2.GaussianBlur(tiles, (0, 0), 1.0)
    img = (
        img * (1.0 - 0.45 * tiles[..., None])
        + np.array([40.0, 30.0, 150.0]) * 0.45 * tiles[..., None]
    )
    return np.clip(img, 0, 255).astype(np.uint8)

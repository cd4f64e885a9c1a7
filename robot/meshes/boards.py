"""The planar target boards of the paper's four experiments: layout and meshes.

A board is a plane with its own frame: x right and y down as printed, so z points into the
board, away from a viewer reading it (like the frame of a camera facing it). Poses are given
in the robot's base frame. Its markers are
AprilTag 36h11 tags; their images are drawn by the camera issue's renderer from this layout,
which is the single source of truth for where every tag is.

At the start of every experiment the robot is straight in steering mode 1, so the camera sits
at z = z_b + z_s on the base axis looking along +z; boards stand ``distance`` in front of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from robot.meshes.phantom import Phantom
from robot.params import MM, RobotParams

TAG_SIZE = 3.0 * MM  # black square edge of a printed tag (the 36h11 8x8-cell border square)
BOARD_DISTANCE = 20.0 * MM  # the paper: marker 20 mm from the camera
BOARD_SIZE = 40.0 * MM  # the static and the letters boards' printed square, at least
BOARD_MARGIN = 2.0 * MM  # paper kept around the outermost tag


@dataclass(frozen=True)
class BoardLayout:
    """Where a planar board stands and what is printed on it (SI units); the defaults are the
    paper's experiments. The circle keys are the static board's."""

    distance: float = BOARD_DISTANCE  # from the straight robot's camera to the board [m]
    tag_size: float = TAG_SIZE  # [m]
    markers: int = 6  # tags on the circle, ids 0..markers-1
    circle_radius: float = 8.0 * MM  # [m]
    spacing_deg: float = 60.0  # between neighbouring tags on the circle
    start_deg: float = 0.0  # the first tag's angle (0: to the right, 90: down as printed)

    def circle_centres(self) -> np.ndarray:
        """(markers, 2) tag centres on the board [m]."""
        ang = np.deg2rad(self.start_deg + self.spacing_deg * np.arange(self.markers))
        return self.circle_radius * np.column_stack([np.cos(ang), np.sin(ang)])

    def closest_tags(self) -> float:
        """The smallest centre-to-centre distance between two tags on the circle [m]."""
        c = self.circle_centres()
        d = np.linalg.norm(c[:, None] - c[None], axis=-1)
        return float(np.min(d[np.triu_indices(len(c), 1)], initial=np.inf))


@dataclass(frozen=True)
class Marker:
    tag_id: int
    centre: np.ndarray  # (2,) on the board [m]
    size: float = TAG_SIZE


@dataclass(frozen=True)
class Board:
    name: str
    pose: np.ndarray  # (4, 4) base <- board
    size: tuple[float, float]  # width, height [m]
    markers: tuple[Marker, ...]
    strokes: tuple[np.ndarray, ...] = field(default=())  # printed polylines (k, 2) [m]

    def marker_corners(self, marker: Marker) -> np.ndarray:
        """(4, 3) corners in the base frame, AprilTag order (counter-clockwise in the image
        of a camera facing the board: top-left, top-right, bottom-right, bottom-left)."""
        h = marker.size / 2
        local = marker.centre + np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
        return self.to_base(local)

    def to_base(self, xy: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(xy)
        pts = np.column_stack([xy, np.zeros(len(xy))])
        return pts @ self.pose[:3, :3].T + self.pose[:3, 3]

    def mesh(self, thickness: float = 0.3 * MM) -> trimesh.Trimesh:
        box = trimesh.creation.box(extents=[self.size[0], self.size[1], thickness])
        box.apply_translation([0.0, 0.0, thickness / 2])  # printed face at board z = 0
        box.apply_transform(self.pose)
        return box


def _facing_camera(centre: np.ndarray) -> np.ndarray:
    """Board pose at ``centre`` facing a camera that looks along base +z: the board frame is
    then the base frame translated (x right and y down as printed and as imaged)."""
    pose = np.eye(4)
    pose[:3, 3] = centre
    return pose


def _plane_ahead(params: RobotParams, distance: float = BOARD_DISTANCE) -> np.ndarray:
    return np.array([0.0, 0.0, params.sheath_length + distance])


def static_circle_board(params: RobotParams, layout: BoardLayout | None = None) -> Board:
    """Experiment 1: markers on a printed circle (the paper: six at 60 deg intervals, 8 mm)."""
    lay = layout or BoardLayout()
    centres = lay.circle_centres()
    markers = tuple(Marker(i, c, lay.tag_size) for i, c in enumerate(centres))
    ang = np.linspace(0, 2 * np.pi, 97)
    circle = lay.circle_radius * np.column_stack([np.cos(ang), np.sin(ang)])
    side = max(BOARD_SIZE, 2 * (lay.circle_radius + lay.tag_size + BOARD_MARGIN))
    return Board(
        "static_circle",
        _facing_camera(_plane_ahead(params, lay.distance)),
        (side, side),
        markers,
        (circle,),
    )


def linear_guide_board(params: RobotParams, layout: BoardLayout | None = None) -> Board:
    """Experiment 2: one marker on a linear guide (the scenario moves the board's pose)."""
    lay = layout or BoardLayout()
    side = max(12 * MM, lay.tag_size + 2 * BOARD_MARGIN)
    return Board(
        "linear_guide",
        _facing_camera(_plane_ahead(params, lay.distance)),
        (side, side),
        (Marker(10, np.zeros(2), lay.tag_size),),
    )


def cair_board(
    params: RobotParams, strokes: tuple[np.ndarray, ...], layout: BoardLayout | None = None
) -> Board:
    """Experiment 3: a board printed with ``strokes`` (polylines on the board [m], (N, 2):
    the letters CAIR in the paper, servo/scenarios/paths/letters.toml) and one marker whose
    image follows them."""
    lay = layout or BoardLayout()
    return Board(
        "cair",
        _facing_camera(_plane_ahead(params, lay.distance)),
        (BOARD_SIZE, BOARD_SIZE),
        (Marker(20, np.zeros(2), lay.tag_size),),
        strokes,
    )


def pineal_marker_board(phantom: Phantom) -> Board:
    """Experiment 4: a marker in the pineal region, facing the foramen of Monro."""
    fm = 0.5 * (phantom.foramen_of_monro.p0 + phantom.foramen_of_monro.p1)
    centre_b = phantom.to_base(phantom.pineal)
    z = centre_b - phantom.to_base(fm)  # into the board, away from the foramen
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    pose[:3, 3] = centre_b
    return Board("pineal_marker", pose, (6 * MM, 6 * MM), (Marker(30, np.zeros(2)),))

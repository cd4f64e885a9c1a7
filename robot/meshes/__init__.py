"""Meshes built by code: the robot (skinnable tubes), the brain phantom, the target boards."""

from robot.meshes.boards import (
    Board,
    Marker,
    cair_board,
    linear_guide_board,
    pineal_marker_board,
    static_circle_board,
)
from robot.meshes.phantom import Phantom, default_phantom
from robot.meshes.robot_mesh import BODIES, RobotMesh
from robot.meshes.tube import TubeTopology

__all__ = [
    "BODIES",
    "Board",
    "Marker",
    "Phantom",
    "RobotMesh",
    "TubeTopology",
    "cair_board",
    "default_phantom",
    "linear_guide_board",
    "pineal_marker_board",
    "static_circle_board",
]

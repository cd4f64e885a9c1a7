"""View presets of the 3-D scene, per viewer: a small floating panel in the scene ("View")
with Overview, Follow tip and Sheath camera. Each browser showing the scene is its own viser
client, so each viewer keeps its own preset; the two following presets move that viewer's
camera with the robot at the scene's update rate.

Poses are in the scene's frame, the robot's base frame [m], whose -y is up on screen.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import viser

UP_BASE = np.array([0.0, -1.0, 0.0])
OVERVIEW = "Overview"
FOLLOW_TIP = "Follow tip"
SHEATH_CAMERA = "Sheath camera"
PRESETS = (OVERVIEW, FOLLOW_TIP, SHEATH_CAMERA)

OVERVIEW_BACK_M = 0.02  # the overview looks at the centreline this far back from the tip...
OVERVIEW_DISTANCE_M = 0.08  # ... from this far: the ventricles, the target and the segments
FOLLOW_BEHIND_M = 0.025  # the follow camera sits this far back along the tip's axis...
FOLLOW_ABOVE_M = 0.008  # ... and this far above it, looking this far ahead of the tip:
FOLLOW_AHEAD_M = 0.010
FRUSTUM_SCALE_M = 0.003  # the camera frustums' depth in the scene
SHEATH_EYE_AHEAD_M = 1.2 * FRUSTUM_SCALE_M  # the eye just past the frustum's image plane...
SHEATH_LOOK_M = 0.02  # ... looking along the sheath camera's optical axis


@dataclass(frozen=True)
class CameraPose:
    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-12)


def overview(points_base: np.ndarray) -> CameraPose:
    """From the side of the robot, square to its base-to-tip line, at a distance that shows
    the anatomy around its bending segments."""
    base, tip = points_base[0], points_base[-1]
    axis = _unit(tip - base)
    middle = tip - OVERVIEW_BACK_M * axis
    side = _unit(np.cross(axis, UP_BASE))  # square to the robot and to up
    lift = _unit(np.cross(side, axis))
    position = middle + OVERVIEW_DISTANCE_M * _unit(side + 0.35 * lift)
    return CameraPose(position, middle, UP_BASE)


def follow_tip(points_base: np.ndarray) -> CameraPose:
    """Behind and above the tip, looking a little past it along its axis."""
    tip, axis = points_base[-1], _unit(points_base[-1] - points_base[-2])
    above = _unit(UP_BASE - axis * (UP_BASE @ axis))
    position = tip - FOLLOW_BEHIND_M * axis + FOLLOW_ABOVE_M * above
    return CameraPose(position, tip + FOLLOW_AHEAD_M * axis, UP_BASE)


def along_camera(T_base_camera: np.ndarray) -> CameraPose:
    """Along the camera's optical axis (+z; the image's down is +y), from just past the image
    its frustum shows."""
    rot = T_base_camera[:3, :3]
    position = T_base_camera[:3, 3] + SHEATH_EYE_AHEAD_M * rot[:, 2]
    return CameraPose(position, position + SHEATH_LOOK_M * rot[:, 2], -rot[:, 1])


class ViewPresets:
    """``centreline()``: the robot's centreline, base to tip [m], (N, 3);
    ``T_base_sheath_camera()``: the sheath camera's pose."""

    def __init__(
        self,
        server: viser.ViserServer,
        centreline: Callable[[], np.ndarray],
        T_base_sheath_camera: Callable[[], np.ndarray],
    ) -> None:
        self.server, self.centreline = server, centreline
        self.T_base_sheath_camera = T_base_sheath_camera
        self.chosen: dict[int, str] = {}  # per viser client: its preset while it follows
        panel = server.gui.add_panel()
        with panel.add_tab("View"):
            buttons = server.gui.add_button_group("View", PRESETS)
        panel.float(x=8, y=-8)  # bottom left: clear of viser's folded panel
        buttons.on_click(lambda event: self.choose(event.client, event.target.value))
        server.on_client_disconnect(lambda client: self.chosen.pop(client.client_id, None))

    def pose(self, preset: str) -> CameraPose:
        if preset == SHEATH_CAMERA:
            return along_camera(self.T_base_sheath_camera())
        return (follow_tip if preset == FOLLOW_TIP else overview)(self.centreline())

    def choose(self, client: viser.ClientHandle | None, preset: str) -> None:
        if client is None:
            return
        if preset == OVERVIEW:
            self.chosen.pop(client.client_id, None)
        else:
            self.chosen[client.client_id] = preset
        self.place(client, self.pose(preset))

    def follow(self) -> None:
        """Move the camera of every viewer that follows the robot (the scene's update)."""
        clients = self.server.get_clients()
        for client_id, preset in tuple(self.chosen.items()):
            if (client := clients.get(client_id)) is not None:
                self.place(client, self.pose(preset))

    @staticmethod
    def place(client: viser.ClientHandle, pose: CameraPose) -> None:
        with client.atomic():
            client.camera.up_direction = tuple(pose.up)
            client.camera.position = tuple(pose.position)
            client.camera.look_at = tuple(pose.look_at)

"""The robot's mesh: rigid tube, sheath, endoscope, tip and camera housings, all skinnable.

Ring frames come either from the nominal PCC kinematics (``ring_frames_phi``, analytic frames
along each arc) or from the plant's true shape (``ring_frames_plant``, frames along each notch
unit's arc). Both give the same number of rings per body, so one skinned mesh serves both.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import trimesh

from robot.kinematics.arc import arc_transform, shape_functions
from robot.kinematics.chain import frames_xi
from robot.kinematics.maps import xi_from_phi
from robot.meshes.tube import TubeTopology
from robot.params import MM, RobotParams
from robot.plant.simulator import PlantState

BODIES = ("rigid_tube", "sheath", "endoscope", "tip_housing", "inner_camera", "sheath_camera")
HOUSING_LENGTH = 1.5 * MM
CAMERA_RADIUS = 0.55 * MM  # OV6946 package 0.95 mm square, in a round housing
CAMERA_LENGTH = 1.0 * MM


def _translate_z(z: np.ndarray) -> np.ndarray:
    t = np.broadcast_to(np.eye(4), (*np.shape(z), 4, 4)).copy()
    t[..., 2, 3] = z
    return t


def _along_arc(start: np.ndarray, u: float, v: float, length: float, n: int) -> np.ndarray:
    """n+1 frames along one PCC arc from ``start`` (4, 4)."""
    s = np.linspace(0.0, 1.0, n + 1)
    return start @ arc_transform(u * s, v * s, length * s)


@dataclass(frozen=True)
class RobotMesh:
    """Topology of every body; ``vertices(frames)`` poses it."""

    params: RobotParams
    sides: int = 24
    subdivisions: int = 3  # rings per notch unit

    @property
    def rings(self) -> dict[str, int]:
        p = self.params
        return {
            "rigid_tube": 2,
            "sheath": p.sheath.notch_units * self.subdivisions + 1,
            "endoscope": p.endoscope.notch_units * self.subdivisions + 1,
            "tip_housing": 2,
            "inner_camera": 2,
            "sheath_camera": 2,
        }

    @property
    def radii(self) -> dict[str, float]:
        p = self.params
        return {
            "rigid_tube": p.rigid_tube_radius,
            "sheath": p.sheath.outer_radius,
            "endoscope": p.endoscope.outer_radius,
            "tip_housing": p.endoscope.outer_radius + 0.05 * MM,
            "inner_camera": CAMERA_RADIUS,
            "sheath_camera": CAMERA_RADIUS,
        }

    @cached_property
    def topologies(self) -> dict[str, TubeTopology]:
        """Faces and ring polygons of every body, built once."""
        return {b: TubeTopology.build(self.rings[b], self.radii[b], self.sides) for b in BODIES}

    # ---- ring frames --------------------------------------------------------------------
    def _rigid_bodies(self, named: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Rigid tube, housings: two rings each, from the key frames."""
        p = self.params
        base = named["sheath_base"]
        out = {"rigid_tube": base @ _translate_z(np.array([-p.rigid_tube_length, 0.0]))}
        out["tip_housing"] = named["inner_tip"] @ _translate_z(np.array([-HOUSING_LENGTH, 0.0]))
        for cam in ("inner_camera", "sheath_camera"):
            out[cam] = named[cam] @ _translate_z(np.array([-CAMERA_LENGTH, 0.05 * MM]))
        return out

    def ring_frames_phi(self, phi: np.ndarray) -> dict[str, np.ndarray]:
        """Ring frames of every body for a nominal configuration Phi (6,)."""
        p = self.params
        xi = xi_from_phi(np.asarray(phi, float))
        named = frames_xi(xi, p)
        ns = self.rings["sheath"] - 1
        ne = self.rings["endoscope"] - 1
        out = self._rigid_bodies(named)
        out["sheath"] = _along_arc(named["sheath_base"], xi[1], xi[2], p.sheath_length, ns)
        out["endoscope"] = _along_arc(named["sheath_tip"], xi[4], xi[5], xi[3], ne)
        return out

    def ring_frames_plant(self, state: PlantState) -> dict[str, np.ndarray]:
        """Ring frames of every body along the plant's true notch-unit arcs."""
        out = self._rigid_bodies(state.frames)
        for body, units in (("sheath", state.sheath_frames), ("endoscope", state.inner_frames)):
            out[body] = _subdivide(units, self.subdivisions)
        return out

    # ---- vertices -----------------------------------------------------------------------
    def trimesh(self, frames: dict[str, np.ndarray]) -> dict[str, trimesh.Trimesh]:
        """One trimesh per body (each watertight)."""
        topo = self.topologies
        return {
            b: trimesh.Trimesh(topo[b].vertices(frames[b]), topo[b].faces, process=False)
            for b in BODIES
        }


def _subdivide(unit_frames: np.ndarray, k: int) -> np.ndarray:
    """Insert k-1 frames inside each unit arc between consecutive unit frames.

    Within a unit the arc is constant-curvature, so the relative transform T_j^-1 T_j+1 is an
    arc; its fractions are arcs with the same bend direction (recovered from the end tangent).
    """
    a, b = unit_frames[:-1], unit_frames[1:]
    rel = np.linalg.inv(a) @ b  # (K, 4, 4)
    tz = rel[:, :3, 2]  # end tangent in the unit's base frame = (f1 u, f1 v, cos t)
    theta = np.arctan2(np.hypot(tz[:, 0], tz[:, 1]), tz[:, 2])
    sin_t = np.hypot(tz[:, 0], tz[:, 1])
    scale = np.where(sin_t > 1e-12, theta / np.maximum(sin_t, 1e-300), 1.0)
    u, v = tz[:, 0] * scale, tz[:, 1] * scale
    # arc length from the chord: |p| = L * |(u f2, v f2, f1)|
    f1, f2 = shape_functions(u, v, derivatives=False)
    chord = np.linalg.norm(rel[:, :3, 3], axis=-1)
    length = chord / np.sqrt((theta * f2) ** 2 + f1**2)
    s = np.arange(k) / k
    parts = arc_transform(u[:, None] * s, v[:, None] * s, length[:, None] * s)  # (K, k, 4, 4)
    frames = (a[:, None] @ parts).reshape(-1, 4, 4)
    return np.concatenate([frames, unit_frames[-1:]])

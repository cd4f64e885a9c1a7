"""Meshes: the robot follows any configuration, the phantom and boards exist."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from robot import kinematics as K
from robot.meshes import (
    BODIES,
    RobotMesh,
    cair_board,
    default_phantom,
    linear_guide_board,
    pineal_marker_board,
    static_circle_board,
)
from robot.params import RobotParams, load
from robot.plant import Plant, PlantConfig
from robot.plant.characterise import random_configurations, settle

CONFIGS = [
    np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0]),  # straight, mode 1
    np.array([0.02, 1e-9, 0.3, 0.01, 1e-9, 0.0]),  # almost straight
    np.array([0.03, 1.5, 0.4, 0.035, 2.0, -2.0]),  # strongly bent S
]


@pytest.mark.parametrize("phi", CONFIGS + list(random_configurations(load(), 3, 11)))
def test_watertight_and_volume(params: RobotParams, phi: np.ndarray) -> None:
    mesh = RobotMesh(params)
    bodies = mesh.trimesh(mesh.ring_frames_phi(phi))
    lengths = {
        "rigid_tube": params.rigid_tube_length,
        "sheath": params.sheath_length,
        "endoscope": phi[3],
    }
    for name in BODIES:
        assert bodies[name].is_watertight, name
        assert bodies[name].is_winding_consistent, name
    for name, length in lengths.items():
        if length > 0:
            expected = np.pi * mesh.radii[name] ** 2 * length
            assert bodies[name].volume == pytest.approx(expected, rel=0.01), name


def _backbone_point(params: RobotParams, phi: np.ndarray, body: str, s: float) -> np.ndarray:
    """Independent reference: the kinematics of a robot whose segment ends at arc length s."""
    if body == "sheath":
        short = dataclasses.replace(params, sheath_length=s)
        th = phi[1] * s / params.sheath_length
        return K.frames(np.array([phi[0], th, phi[2], 0, 0, 0]), short)["sheath_tip"][:3, 3]
    th = phi[4] * s / phi[3]
    return K.frames(np.array([phi[0], phi[1], phi[2], s, th, phi[5]]), params)["inner_tip"][:3, 3]


@pytest.mark.parametrize("phi", CONFIGS[1:])
def test_centreline_follows_the_kinematics(params: RobotParams, phi: np.ndarray) -> None:
    mesh = RobotMesh(params)
    topo = mesh.topologies
    frames = mesh.ring_frames_phi(phi)
    for body, length in (("sheath", params.sheath_length), ("endoscope", phi[3])):
        verts = topo[body].vertices(frames[body])
        rings = verts[:-2].reshape(topo[body].rings, topo[body].sides, 3)
        centres = rings.mean(axis=1)  # centreline read off the mesh itself
        s = np.linspace(0, length, topo[body].rings)
        ref = np.array([_backbone_point(params, phi, body, si) for si in s[1:]])
        assert np.abs(centres[1:] - ref).max() <= 1e-5  # 0.01 mm


def test_mesh_from_the_plant_shape(params: RobotParams, plant_config: PlantConfig) -> None:
    mesh = RobotMesh(params)
    plant = Plant(params, plant_config)
    phi = CONFIGS[2]
    settle(plant, K.actuators(phi, params), 5.0)
    frames = mesh.ring_frames_plant(plant.state)
    assert {k: v.shape[0] for k, v in frames.items()} == mesh.rings  # same topology
    np.testing.assert_allclose(frames["endoscope"][-1], plant.state.frames["inner_tip"], atol=1e-12)
    bodies = mesh.trimesh(frames)
    assert all(b.is_watertight for b in bodies.values())
    # the subdivided rings lie on the unit arcs: each unit's end is hit exactly
    k = mesh.subdivisions
    np.testing.assert_allclose(frames["sheath"][::k], plant.state.sheath_frames, atol=1e-12)


def test_phantom(params: RobotParams) -> None:
    ph = default_phantom()
    parts = ph.meshes("base")
    assert all(m.is_watertight for m in parts.values())
    extents = parts["brain"].extents
    assert 0.10 < extents.min() and extents.max() < 0.20  # adult-sized
    fm = ph.foramen_of_monro
    assert 2 * fm.radius == pytest.approx(5.7e-3)
    # the burr hole is the base origin and the trajectory passes the foramen of Monro
    fm_base = ph.to_base(0.5 * (fm.p0 + fm.p1))
    assert np.hypot(fm_base[0], fm_base[1]) < 1e-9 and fm_base[2] > 0.03
    assert (
        ph.third_ventricle.contains(ph.pineal)
        or np.linalg.norm(ph.pineal - ph.third_ventricle.centre) < 0.03
    )
    assert params.insertion_range[1] > fm_base[2]  # the sheath can pass the foramen


def test_boards(params: RobotParams) -> None:
    static = static_circle_board(params)
    assert len(static.markers) == 6
    centres = np.array([m.centre for m in static.markers])
    angles = np.degrees(np.arctan2(centres[:, 1], centres[:, 0])) % 360
    np.testing.assert_allclose(np.diff(np.sort(angles)), 60.0)
    for board in (
        static,
        linear_guide_board(params),
        cair_board(params, (np.array([[0.0, 0.0], [1e-3, 2e-3]]),)),
        pineal_marker_board(default_phantom()),
    ):
        assert board.mesh().is_watertight
        corners = board.marker_corners(board.markers[0])
        assert corners.shape == (4, 3)
    # the boards stand 20 mm in front of the straight camera
    cam = K.camera_pose(np.zeros(6), params)
    assert static.pose[2, 3] - cam[2, 3] == pytest.approx(0.020)

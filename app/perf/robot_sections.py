"""Perf sections for the robot model: kinematics, plant, meshes."""

from __future__ import annotations

import itertools

from app.perf.timing import Timing, time_call
from robot import kinematics as K
from robot.meshes import RobotMesh
from robot.params import RobotParams
from robot.plant import Plant, load_plant_config
from robot.plant.characterise import random_configurations
from servo.scenarios.runner import FRAME_S


def robot_sections(params: RobotParams, n: int) -> list[Timing]:
    phis = random_configurations(params, 1000, seed=1)
    q = K.actuators(phis, params)
    q1 = q[0]
    out = [
        time_call("kinematics: jacobian_q (1 config)", lambda: K.jacobian_q(q1, params), n),
        time_call(
            "kinematics: camera_pose (1000 configs)",
            lambda: K.camera_pose(K.configuration(q, params), params),
            max(50, n // 10),
        ),
    ]
    plant = Plant(params, load_plant_config())
    k = itertools.count()
    out.append(time_call("plant: one frame", lambda: plant.step(q[next(k) % 1000], FRAME_S), n))
    mesh = RobotMesh(params)
    topo = mesh.topologies

    def update_mesh() -> None:
        frames = mesh.ring_frames_phi(phis[next(k) % 1000])
        for body, t in topo.items():
            t.vertices(frames[body])

    out.append(time_call("mesh: update for a new configuration", update_mesh, n))
    return out

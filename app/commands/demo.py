"""``microneuro demo``: the robot model at a glance (kinematics, plant, meshes)."""

from __future__ import annotations

import argparse

import numpy as np

from robot import kinematics as K
from robot.meshes import RobotMesh, default_phantom
from robot.params import load
from robot.plant import load_plant_config
from robot.plant.characterise import hysteresis_loop, open_loop_errors, reversal_dead_zone


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="kinematics and plant-simulator demonstration")
    p.add_argument("--params", help="device parameter TOML")
    p.add_argument("--plant", help="plant-effect TOML")
    p.add_argument("--export", metavar="DIR", help="write robot and phantom meshes (.glb) here")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    params = load(args.params)
    cfg = load_plant_config(args.plant)
    print("MicroNeuro robot model")
    print(
        f"  sheath z_s = {params.sheath_length * 1e3:.1f} mm, rho_s = "
        f"{params.sheath.cable_offset * 1e3:.2f} mm; endoscope extends 0-"
        f"{params.extension_range[1] * 1e3:.0f} mm, rho_e = "
        f"{params.endoscope.cable_offset * 1e3:.2f} mm"
    )
    examples = {
        "straight, mode 1": [0.02, 0.0, 0.0, 0.0, 0.0, 0.0],
        "sheath bent 60 deg toward +y, mode 1": [0.02, np.pi / 3, np.pi / 2, 0.0, 0.0, 0.0],
        "S-shape, mode 2": [0.02, np.pi / 4, np.pi / 2, 0.03, np.pi / 3, -np.pi / 2],
    }
    for name, phi in examples.items():
        phi = np.array(phi)
        q = K.actuators(phi, params)
        cam = K.camera_pose(phi, params, "inner")
        print(f"  {name}:")
        print(f"    q [mm] = {np.round(q * 1e3, 3)}")
        print(
            f"    inner camera at {np.round(cam[:3, 3] * 1e3, 2)} mm, looking along "
            f"{np.round(cam[:3, 2], 3)}"
        )
    err = open_loop_errors(params, cfg, n=8)
    print(
        f"  plant vs nominal open-loop tip error: median {np.median(err) * 100:.1f} % "
        f"(max {err.max() * 100:.1f} %) of the bending length"
    )
    loop = hysteresis_loop(params, cfg, steps=20, hold_s=0.3)
    print(
        f"  sheath hysteresis under cyclic bending: {loop.width_deg:.1f} deg wide, "
        f"{loop.area_deg2:.0f} deg^2"
    )
    print(f"  dead zone on cable reversal: {reversal_dead_zone(params, cfg) * 1e3:.2f} mm")
    if args.export:
        from pathlib import Path

        import trimesh

        out = Path(args.export)
        out.mkdir(parents=True, exist_ok=True)
        mesh = RobotMesh(params)
        bodies = mesh.trimesh(mesh.ring_frames_phi(np.array(examples["S-shape, mode 2"])))
        trimesh.Scene(bodies).export(out / "robot.glb")
        trimesh.Scene(default_phantom().meshes("base")).export(out / "phantom.glb")
        print(f"  meshes written to {out}/robot.glb and {out}/phantom.glb")
    return 0

"""Open-loop characterisation of the plant against the nominal model.

These are the acceptance figures of the plant (tests and ``microneuro demo`` print them):
the open-loop tip error of the nominal PCC model, the hysteresis loop of the sheath under a
cyclic bend command, and the dead zone when a cable reverses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot import kinematics as K
from robot.params import RobotParams
from robot.plant.config import PlantConfig
from robot.plant.simulator import Plant


def random_configurations(params: RobotParams, n: int, seed: int = 0) -> np.ndarray:
    """Configurations Phi (n, 6) spread over the workspace, inside the joint limits."""
    rng = np.random.default_rng(seed)
    z_e = rng.uniform(0.25, 1.0, n) * params.extension_range[1]
    return np.column_stack(
        [
            rng.uniform(0.2, 0.8, n) * params.insertion_range[1],
            rng.uniform(0.1, 0.7, n) * params.sheath_max_bend,
            rng.uniform(-np.pi, np.pi, n),
            z_e,
            rng.uniform(0.1, 0.7, n) * params.endoscope_max_curvature * z_e,
            rng.uniform(-np.pi, np.pi, n),
        ]
    )


def settle(plant: Plant, q: np.ndarray, seconds: float = 4.0, dt: float = 1 / 30) -> None:
    for _ in range(round(seconds / dt)):
        plant.step(q, dt)


def open_loop_errors(
    params: RobotParams, config: PlantConfig, n: int = 12, seed: int = 0
) -> np.ndarray:
    """Tip position error of the nominal model, as a fraction of the bending length
    (z_s + z_e), for ``n`` random configurations, each on a plant of another seed."""
    phis = random_configurations(params, n, seed)
    out = np.empty(n)
    for i, phi in enumerate(phis):
        plant = Plant(params, config.with_overrides({"seed": config.seed + i}))
        settle(plant, K.actuators(phi, params), 8.0)  # insertion up to 64 mm at 15 mm/s
        true_tip = plant.state.frames["inner_tip"][:3, 3]
        nominal = K.tip_pose(phi, params)[:3, 3]
        out[i] = np.linalg.norm(true_tip - nominal) / (params.sheath_length + phi[3])
    return out


def sheath_bend(plant: Plant) -> float:
    """True bend angle of the sheath [rad] from its tip frame."""
    tip = plant.state.frames["sheath_tip"]
    base = plant.state.frames["sheath_base"]
    c = float(np.clip(base[:3, 2] @ tip[:3, 2], -1.0, 1.0))
    return float(np.arccos(c))


@dataclass(frozen=True)
class HysteresisLoop:
    commanded: np.ndarray  # commanded sheath bend [rad]
    measured: np.ndarray  # true sheath bend [rad]
    area_deg2: float  # area enclosed by the loop
    width_deg: float  # largest gap between the loading and unloading branches


def hysteresis_loop(
    params: RobotParams,
    config: PlantConfig,
    amplitude: float = 1.2,
    steps: int = 60,
    hold_s: float = 0.3,
) -> HysteresisLoop:
    """Cycle the sheath's bend toward phi = 90 deg from 0 to ``amplitude`` [rad] and back
    (after one settling cycle), recording the true bend at each quasi-static step."""
    plant = Plant(params, config)
    up = np.linspace(0.0, amplitude, steps)
    path = np.concatenate([up, up[::-1]])

    def q_for(theta: float) -> np.ndarray:
        return K.actuators(np.array([0.0, theta, np.pi / 2, 0.0, 0.0, 0.0]), params)

    for th in path:  # settling cycle
        settle(plant, q_for(th), hold_s)
    measured = np.empty_like(path)
    for i, th in enumerate(path):
        settle(plant, q_for(th), hold_s)
        measured[i] = sheath_bend(plant)
    load, unload = measured[:steps], measured[steps:][::-1]
    area = float(np.trapezoid(load - unload, up) * -1.0) * (180 / np.pi) ** 2
    width = float(np.max(np.abs(unload - load))) * 180 / np.pi
    return HysteresisLoop(path, measured, abs(area), width)


def reversal_dead_zone(
    params: RobotParams, config: PlantConfig, theta: float = 0.8, probe_mm: float = 0.6
) -> float:
    """Cable travel [m] after a reversal before the sheath's bend starts to follow."""
    plant = Plant(params, config)
    q = K.actuators(np.array([0.0, theta, np.pi / 2, 0.0, 0.0, 0.0]), params)
    settle(plant, q, 3.0)
    start = sheath_bend(plant)
    direction = K.actuators(np.array([0.0, 1.0, np.pi / 2, 0.0, 0.0, 0.0]), params)
    direction /= np.abs(direction[2])  # unit travel of cable 2
    for travel in np.linspace(0.0, probe_mm, 61)[1:] * 1e-3:
        settle(plant, q - direction * travel, 0.5)  # release cable 2 (and its partners)
        if start - sheath_bend(plant) > np.deg2rad(0.2):
            return float(travel)
    return float(probe_mm * 1e-3)

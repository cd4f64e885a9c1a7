"""The simulated robot's hidden truth: per-seed geometry errors and unit stiffness spread."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot.params import CABLE_BEARINGS_RAD, MM, RobotParams
from robot.plant.config import PlantConfig
from robot.plant.mechanics import SegmentModel

DEG = np.pi / 180.0


@dataclass(frozen=True)
class PlantTruth:
    sheath: SegmentModel
    endoscope: SegmentModel
    sheath_length: float  # true z_s [m]
    extension_offset: float  # true z_e = commanded + offset [m]
    inner_roll: float  # roll of the endoscope in the sheath [rad]
    base_offset: np.ndarray  # (3,) registration error of the base [m]
    base_rotation: np.ndarray  # (3, 3) small registration rotation


def _rot_small(rv: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(rv))
    if theta < 1e-15:
        return np.eye(3)
    k = rv / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * kx @ kx


def draw_truth(params: RobotParams, cfg: PlantConfig) -> PlantTruth:
    """Draw the robot's true parameters from ``cfg.seed`` (deterministic)."""
    rng = np.random.default_rng(cfg.seed)
    ge, mech = cfg.geometry_errors, cfg.mechanics

    def u(scale: float, size: int | tuple[int, ...] | None = None) -> np.ndarray:
        draw = rng.uniform(-1.0, 1.0, size)  # always drawn: a seed means one robot
        return draw * scale if ge.enabled else draw * 0.0

    def segment(
        rho: float, n: int, ei_nmm2: float, max_curv: float, extra_bearing: float
    ) -> SegmentModel:
        # a systematic error (every cable of every robot, e.g. a wrong rho in the datasheet:
        # the curvature per unit of cable pull scales by 1 / (1 + bias)) plus the spread
        bias = ge.cable_offset_bias_pct / 100.0 if ge.enabled else 0.0
        rho_true = rho * (1.0 + bias + u(ge.cable_offset_pct / 100.0, 3))
        bearing = CABLE_BEARINGS_RAD + u(ge.cable_angle_deg * DEG, 3) + extra_bearing
        spread = rng.uniform(-1.0, 1.0, n) * mech.stiffness_spread_pct / 100.0
        weight = 1.0 + (spread if mech.stiffness_spread_enabled else 0.0 * spread)
        weight = weight / weight.mean()
        return SegmentModel(
            rho=rho_true,
            bearing=bearing,
            unit_weight=weight,
            bending_stiffness=ei_nmm2 * 1e-6,  # N mm^2 -> N m^2
            max_curvature=max_curv if mech.hard_stop_enabled else np.inf,
        )

    sheath = segment(
        params.sheath.cable_offset,
        params.sheath.notch_units,
        mech.sheath_bending_stiffness_Nmm2,
        params.sheath_max_bend / params.sheath_length,
        0.0,
    )
    endoscope = segment(
        params.endoscope.cable_offset,
        params.endoscope.notch_units,
        mech.endoscope_bending_stiffness_Nmm2,
        params.endoscope_max_curvature,
        0.0,
    )
    d_len = u(ge.length_mm * MM, 2)
    roll = float(u(ge.inner_roll_deg * DEG))
    base = u(ge.base_registration_mm * MM, 3)
    # a registration error of 0.75 mm at the burr hole comes with ~0.5 deg of tilt
    tilt = u(ge.base_registration_mm * MM / 0.08, 3) * np.array([1.0, 1.0, 0.0])
    return PlantTruth(
        sheath=sheath,
        endoscope=endoscope,
        sheath_length=params.sheath_length + float(d_len[0]),
        extension_offset=float(d_len[1]),
        inner_roll=roll,
        base_offset=base,
        base_rotation=_rot_small(tilt),
    )

"""What every visual-servoing controller takes and returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

SolveStatus = Literal["ok", "infeasible", "failed", "late"]


@dataclass(frozen=True)
class ServoInput:
    """One control step. Features are stacked (u1, v1, u2, v2, ...) in pixels."""

    q: np.ndarray  # (8,) current actuator setpoint [m]
    features: np.ndarray  # (2N,) measured s(k)
    goal: np.ndarray  # (2N,) desired s_G(k)
    jacobian: np.ndarray  # (2N, 8) estimate of d s / d q [px/m]
    dt: float  # control period [s]
    q_lo: np.ndarray  # (8,) actuator box at q
    q_hi: np.ndarray
    qdot_max: np.ndarray  # (8,) actuator speed limits [m/s]
    image_lo: np.ndarray | None = None  # (2,) feature bounds [px] (eq. outputconstrain)
    image_hi: np.ndarray | None = None
    camera_position: np.ndarray | None = None  # (3,) model camera position [m]
    camera_jacobian: np.ndarray | None = None  # (3, 8) d p_cam / d q
    camera_lo: np.ndarray | None = None  # (3,) camera box (eq. cameraconstraint)
    camera_hi: np.ndarray | None = None


@dataclass(frozen=True)
class ServoOutput:
    dq: np.ndarray  # (8,) actuator step to apply [m]; zeros when status != "ok"
    status: SolveStatus
    solve_time_s: float
    predicted: np.ndarray | None = None  # (Np, 2N) predicted features [px]
    predicted_dq: np.ndarray | None = None  # (Np, 8) cumulative actuator motion [m]
    active: tuple[str, ...] = field(default=())  # active constraint groups


class ServoController(Protocol):
    name: str

    def reset(self, features: np.ndarray) -> None: ...

    def step(self, inp: ServoInput) -> ServoOutput: ...

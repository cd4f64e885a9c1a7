"""What every visual-servoing controller takes and returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

SolveStatus = Literal["ok", "infeasible", "failed", "late"]


BUDGET_S = 0.02  # a solve that takes longer than this is "late" (sends nothing)
# the periods of the past kept for a late frame (its features paired with the plant when it
# was shot); the camera watchdog refuses a frame older than servo.toml's
# camera_max_age_periods (2) long before that
PAST_PERIODS = 8
SIMULATED_SOLVE_S = 0.0015  # the MPC's measured median solve on 2 cores (docs/servoing.md)


@dataclass(frozen=True)
class ComputeBudget:
    """Whether a solve came too late to be sent.

    On the robot (``simulated_solve_s`` None) the measured solve time counts against the
    budget. In the bench, which runs in simulated time, a solve is charged a fixed simulated
    compute time instead, so that a run gives the same numbers on an idle and on a busy
    machine; the measured time is still reported (``ServoOutput.solve_time_s``)."""

    budget_s: float
    simulated_solve_s: float | None = None

    def late(self, measured_s: float) -> bool:
        charged = measured_s if self.simulated_solve_s is None else self.simulated_solve_s
        return charged > self.budget_s

    def simulated(self, solve_s: float = SIMULATED_SOLVE_S) -> ComputeBudget:
        return ComputeBudget(self.budget_s, solve_s)


@dataclass(frozen=True)
class WallRow:
    """A part's clearance from the ventricle walls linearised at q, and the clearance the
    plan keeps: clearance_m + gradient @ (sum of the steps) >= keep_m."""

    clearance_m: float  # [m], negative in tissue
    gradient: np.ndarray  # (8,) d clearance / d q [m per m]
    keep_m: float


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
    # the ventricle walls (scenarios with an anatomy), linearised at q like the camera box:
    # the inner tip's clearance (the wall's normal through the camera's position Jacobian)
    # and each of the sheath's bending section's rings' (RobotClearance.sheath); no wall:
    # None and ()
    tip_wall: WallRow | None = None
    sheath_walls: tuple[WallRow, ...] = ()
    # the goal at each step of the horizon, s_G(k+1..k+Np) (Np, 2N), when the path ahead is
    # known (a trajectory); None: the goal holds where it is
    goal_ahead: np.ndarray | None = None
    # how many control periods before this step the features' frame was shot (the camera's
    # latency, as the frame's age tells it): s(k) shows the plant as it was then
    frame_delay: int = 0
    # the target's largest image step in a period [px]: what keeps its frames sharp enough
    # for its detector (the motion blur is the step times the shutter's share of the
    # period); None: unbounded
    image_step_px: float | None = None


@dataclass(frozen=True)
class ServoOutput:
    dq: np.ndarray  # (8,) actuator step to apply [m]; zeros when status != "ok"
    status: SolveStatus
    solve_time_s: float
    predicted: np.ndarray | None = None  # (Np, 2N) predicted features [px]
    predicted_dq: np.ndarray | None = None  # (Np, 8) cumulative actuator motion [m]
    active: tuple[str, ...] = field(default=())  # active constraint groups


class ServoController(Protocol):
    """A new controller is one new file with this shape, registered in
    ``servo.visual_servo.CONTROLLERS``."""

    name: str
    budget: ComputeBudget  # when a solve is too late to send

    def reset(self, features: np.ndarray) -> None: ...

    def step(self, inp: ServoInput) -> ServoOutput: ...

    def applied(self, dq: np.ndarray, jacobian: np.ndarray) -> None:
        """What the safety layer let through of the last step (an internal model follows
        the command the plant received)."""

    def drives_lag(self, time_constant_s: float) -> None:
        """The drives' position-loop lag [s] as their encoders tell it (an internal model
        that models the lag takes it)."""

    def coast(self, drives_moving: bool) -> None:
        """A period without a step. ``drives_moving``: no new frame came, so nothing was
        sent, and the drives finish the last step (an internal model follows them); else the
        loop held them (the target was lost) and the model stays where it was."""

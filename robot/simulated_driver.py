"""The simulated robot: a ``RobotDriver`` over the plant simulator."""

from __future__ import annotations

import threading

import numpy as np

from robot.driver import ActuatorLimits, AuxState, DriverHealth, RobotState
from robot.meshes.clearance import Walls
from robot.params import RobotParams
from robot.plant import Plant, PlantConfig, PlantState


class SimulatedRobot:
    """A ``RobotDriver`` over the plant simulator, advanced explicitly with ``advance(dt)``.

    Thread-safe: the control loop commands and reads while another thread may advance it.
    """

    def __init__(
        self,
        params: RobotParams,
        config: PlantConfig,
        q0: np.ndarray | None = None,
        walls: Walls | None = None,
    ) -> None:
        self.plant = Plant(params, config, q0, walls)
        self._limits = ActuatorLimits.from_params(params)
        self._setpoint = self.plant.state.motor_q.copy()
        self._lock = threading.Lock()
        self.aux = AuxState()

    @property
    def limits(self) -> ActuatorLimits:
        return self._limits

    def read_state(self) -> RobotState:
        with self._lock:
            st = self.plant.state
            return RobotState(st.t, st.measured_q.copy(), self._setpoint.copy(), st)

    def command(self, q: np.ndarray) -> None:
        q = np.asarray(q, float)
        if q.shape != (8,) or not np.all(np.isfinite(q)):
            raise ValueError(f"setpoint must be 8 finite numbers, got {q!r}")
        with self._lock:
            self._setpoint = np.clip(q, self._limits.q_min, self._limits.q_max)

    def stop(self) -> None:
        with self._lock:
            self._setpoint = self.plant.state.motor_q.copy()

    def health(self) -> DriverHealth:
        return DriverHealth(ok=True)

    def set_aux(self, aux: AuxState) -> None:
        self.aux = aux

    def advance(self, dt: float) -> PlantState:
        with self._lock:
            return self.plant.step(self._setpoint, dt)

"""The ``RobotDriver`` interface every robot backend implements, and the simulated one.

The control loop only talks to a ``RobotDriver``: read the state, send actuator setpoints,
stop. The simulated driver wraps the plant; the TCP bridge to a real robot (the console issue)
implements the same interface.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from robot.params import RobotParams
from robot.plant import Plant, PlantConfig, PlantState


@dataclass(frozen=True)
class ActuatorLimits:
    q_min: np.ndarray  # (8,) [m]
    q_max: np.ndarray  # (8,) [m]
    qdot_max: np.ndarray  # (8,) [m/s]

    @classmethod
    def from_params(cls, params: RobotParams) -> ActuatorLimits:
        return cls(params.q_min, params.q_max, params.qdot_max)


@dataclass(frozen=True)
class DriverHealth:
    ok: bool
    reason: str = ""
    last_state_age_s: float = 0.0


@dataclass(frozen=True)
class RobotState:
    t: float  # device time [s]
    q: np.ndarray  # (8,) measured actuators [m]
    setpoint: np.ndarray  # (8,) last accepted setpoint [m]
    truth: PlantState | None = field(default=None, repr=False)  # only a simulator has it


@runtime_checkable
class RobotDriver(Protocol):
    @property
    def limits(self) -> ActuatorLimits: ...

    def read_state(self) -> RobotState: ...

    def command(self, q: np.ndarray) -> None:
        """Send an actuator setpoint (8,) [m]; the driver rejects non-finite values."""
        ...

    def stop(self) -> None:
        """Hold the current measured position."""
        ...

    def health(self) -> DriverHealth: ...

    def set_aux(self, aux: AuxState) -> None:
        """The endoscope's auxiliary functions: illumination, irrigation, suction."""
        ...


@dataclass(frozen=True)
class AuxState:
    illumination: float = 1.0  # LED level 0..1
    irrigation: bool = False
    suction: bool = False


class SimulatedRobot:
    """A ``RobotDriver`` over the plant simulator, advanced explicitly with ``advance(dt)``.

    Thread-safe: the control loop commands and reads while another thread may advance it.
    """

    def __init__(
        self, params: RobotParams, config: PlantConfig, q0: np.ndarray | None = None
    ) -> None:
        self.plant = Plant(params, config, q0)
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

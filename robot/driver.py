"""The ``RobotDriver`` interface every robot backend implements.

The control loop only talks to a ``RobotDriver``: read the state, send actuator setpoints,
stop. Each backend is one file: the simulator (``robot.simulated_driver``), the TCP bridge to
a real robot (``robot.bridge``). This module knows no backend.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from robot.params import RobotParams

if TYPE_CHECKING:  # a type only: only the simulator fills it
    from robot.plant import PlantState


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
    # the drives' position-loop time constant [s] as their encoders tell it (robot/lag.py;
    # None: this driver does not identify it)
    drive_lag_s: float | None = None
    # (8,) the drives' own encoders [m] where ``q`` is not them (the play's inverse reads q
    # as the cables' positions, robot/transmission.py); None: q is the encoders
    drives_q: np.ndarray | None = field(default=None, repr=False)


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


class DriverWrapper:
    """A ``RobotDriver`` over ``inner`` that passes every call through; a wrapper (the lag's
    observer, the play's inverse) overrides only what it changes."""

    def __init__(self, inner: RobotDriver) -> None:
        self.inner = inner

    @property
    def limits(self) -> ActuatorLimits:
        return self.inner.limits

    def read_state(self) -> RobotState:
        return self.inner.read_state()

    def command(self, q: np.ndarray) -> None:
        self.inner.command(q)

    def stop(self) -> None:
        self.inner.stop()

    def health(self) -> DriverHealth:
        return self.inner.health()

    def set_aux(self, aux: AuxState) -> None:
        self.inner.set_aux(aux)

    def close(self) -> None:
        """Close the driver behind it where it holds a connection (the bridge's)."""
        close = getattr(self.inner, "close", None)
        if close is not None:
            close()

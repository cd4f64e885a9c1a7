"""Classic proportional IBVS (Chaumette & Hutchinson 2006) with damped least squares: the
baseline the paper improves on.

    dq = -lambda(|e|) dt J^T (J J^T + sigma I)^-1 e,    e = s - s_G

with a constant gain or ViSP's adaptive gain (vpAdaptiveGain):
    lambda(x) = (l0 - linf) exp(-l0' x / (l0 - linf)) + linf.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from servo.controllers.base import BUDGET_S, ComputeBudget, ServoInput, ServoOutput


@dataclass(frozen=True)
class AdaptiveGain:
    """vpAdaptiveGain: ``at_zero`` for small errors, ``at_infinity`` for large ones, and
    ``slope_at_zero`` the gain's slope at zero [1/s per px]."""

    at_zero: float = 4.0
    at_infinity: float = 1.0
    slope_at_zero: float = 0.05

    def __call__(self, error_norm: float) -> float:
        a = self.at_zero - self.at_infinity
        if a <= 0:
            return self.at_infinity
        return a * float(np.exp(-self.slope_at_zero * error_norm / a)) + self.at_infinity


@dataclass
class IBVSController:
    gain: float | AdaptiveGain = 2.0  # [1/s]
    damping: float = 1e2  # sigma [px^2], eq. (dls)
    name: str = "ibvs"
    budget: ComputeBudget = field(default_factory=lambda: ComputeBudget(BUDGET_S))

    def reset(self, features: np.ndarray) -> None:  # stateless
        return None

    def applied(self, dq: np.ndarray, jacobian: np.ndarray) -> None:  # no internal model
        return None

    def drives_lag(self, time_constant_s: float) -> None:  # no model of the drives
        return None

    def coast(self, drives_moving: bool) -> None:  # no internal model
        return None

    def step(self, inp: ServoInput) -> ServoOutput:
        t0 = time.perf_counter()
        e = np.asarray(inp.features, float) - np.asarray(inp.goal, float)
        # actuators with no room at all (the endoscope's cables while it is retracted) cannot
        # move: leave them out of the least-squares step instead of having it clipped away
        j = np.where((inp.q_hi - inp.q_lo > 1e-9)[None, :], np.asarray(inp.jacobian, float), 0.0)
        lam = self.gain(float(np.linalg.norm(e))) if callable(self.gain) else float(self.gain)
        jjt = j @ j.T + self.damping * np.eye(len(e))
        dq = -lam * inp.dt * (j.T @ np.linalg.solve(jjt, e))
        # speed limits scale the step as a whole (direction kept); the box clips per actuator
        active: tuple[str, ...] = ()
        over = np.abs(dq) / np.maximum(inp.qdot_max * inp.dt, 1e-15)
        if over.max() > 1.0:
            dq = dq / over.max()
            active = ("rate",)
        boxed = np.clip(inp.q + dq, inp.q_lo, inp.q_hi) - inp.q
        if np.any(boxed != dq):
            active = (*active, "actuator")
            dq = boxed
        elapsed = time.perf_counter() - t0
        if not np.all(np.isfinite(dq)):
            return ServoOutput(np.zeros(8), "failed", elapsed)
        if self.budget.late(elapsed):
            return ServoOutput(np.zeros(8), "late", elapsed)
        predicted = (inp.features + j @ dq)[None, :]
        return ServoOutput(dq, "ok", elapsed, predicted, predicted_dq=dq[None, :], active=active)

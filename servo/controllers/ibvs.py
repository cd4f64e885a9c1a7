"""Classic proportional IBVS (Chaumette & Hutchinson 2006) with damped least squares: the
baseline the paper improves on.

    dq = -lambda(|e|) dt J^T (J J^T + sigma I)^-1 e,    e = s - s_G

with a constant gain or ViSP's adaptive gain (vpAdaptiveGain):
    lambda(x) = (l0 - linf) exp(-l0' x / (l0 - linf)) + linf.

Beyond the textbook law, which has no bounds: a step over the speed limits is scaled as a
whole, and one that would leave the actuators' box is the same damped least-squares problem
solved within the box (scipy's bounded-variable least squares), so that the actuators with
room take up what a bound one cannot. Clipped per actuator instead, the baseline moved the
image elsewhere than it asked wherever a bound held (the letters' RMSE 15.6 against 6.5 px,
``bench cair --controller ibvs --seeds 5``, median): the MPC is compared with an IBVS that
handles its bounds as well as a least-squares step can, not with one handicapped by them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import lsq_linear

from servo.controllers.base import BUDGET_S, ComputeBudget, ServoInput, ServoOutput

# the share of the image's step asked that the actuators' box must cost before "actuator" is
# reported active (the shortfall latch reads it: servo/shortfall.py)
BOX_COST = 0.01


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
        free = inp.q_hi - inp.q_lo > 1e-9
        j = np.where(free[None, :], np.asarray(inp.jacobian, float), 0.0)
        lam = self.gain(float(np.linalg.norm(e))) if callable(self.gain) else float(self.gain)
        wanted = -lam * inp.dt * e  # the image's step asked for [px], eq. (dls)'s -lambda dt e
        jjt = j @ j.T + self.damping * np.eye(len(e))
        dq = j.T @ np.linalg.solve(jjt, wanted)
        # speed limits scale the step as a whole (direction kept)
        active: tuple[str, ...] = ()
        rate = np.maximum(inp.qdot_max * inp.dt, 1e-15)
        over = float(np.max(np.abs(dq) / rate))
        if over > 1.0:
            dq, wanted = dq / over, wanted / over
            active = ("rate",)
        room_lo, room_hi = inp.q_lo - inp.q, inp.q_hi - inp.q
        if np.any((dq < room_lo) | (dq > room_hi)):
            boxed = self._boxed(
                j, wanted, free, np.maximum(room_lo, -rate), np.minimum(room_hi, rate)
            )
            # a box that shrank past q (the endoscope retracting): back into it, as the box is
            boxed = np.clip(boxed, room_lo, room_hi)
            # the box holds the step back only where it costs the image part of the step
            # asked; the endoscope resting retracted against its 0 bound costs nothing
            cost = np.linalg.norm(j @ boxed - wanted) - np.linalg.norm(j @ dq - wanted)
            if cost > BOX_COST * np.linalg.norm(wanted):
                active = (*active, "actuator")
            dq = boxed
        elapsed = time.perf_counter() - t0
        if not np.all(np.isfinite(dq)):
            return ServoOutput(np.zeros(8), "failed", elapsed)
        if self.budget.late(elapsed):
            return ServoOutput(np.zeros(8), "late", elapsed)
        predicted = (inp.features + j @ dq)[None, :]
        return ServoOutput(dq, "ok", elapsed, predicted, predicted_dq=dq[None, :], active=active)

    def _boxed(
        self,
        j: np.ndarray,
        wanted: np.ndarray,
        free: np.ndarray,
        lo: np.ndarray,
        hi: np.ndarray,
    ) -> np.ndarray:
        """The damped least-squares step within [lo, hi]: argmin |J dq - wanted|^2 +
        sigma |dq|^2 over the box, the same objective whose unbounded minimum is eq. (dls)'s
        J^T (J J^T + sigma I)^-1 wanted. Clipping that minimum per actuator instead keeps the
        free actuators' share as if the bound one had moved, so the image moves elsewhere
        than asked: with the endoscope's cables at their bend limit (a goal 100-130 px off the
        image centre) the dynamic scenario's SD after capture was 6.8-8.9 px against 1.9 px at
        the centre. Here the free actuators take up what the bound ones cannot."""
        dq = np.zeros(len(free))
        if not free.any():
            return dq
        cols = np.flatnonzero(free)
        lo_f, hi_f = lo[cols], np.maximum(hi[cols], lo[cols] + 1e-15)  # lsq_linear: lo < hi
        a = np.vstack([j[:, cols], np.sqrt(self.damping) * np.eye(len(cols))])
        b = np.concatenate([wanted, np.zeros(len(cols))])
        dq[cols] = np.clip(lsq_linear(a, b, bounds=(lo_f, hi_f), method="bvls").x, lo_f, hi_f)
        return dq

"""Disturbances acting on the plant's tip (the hook used by scenarios)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


class TipDisturbance(Protocol):
    def force_tip_frame(self, t: float) -> np.ndarray:
        """Force on the endoscope tip at time t [s], in the tip frame [N], shape (3,)."""
        ...


@dataclass(frozen=True)
class ForcepsDisturbance:
    """Biopsy forceps pushed through the working channel: an axial push that bends the
    pre-curved distal segment plus a lateral shake while the jaws are worked.

    The force ramps in and out over ``ramp_s`` so it has no step.
    """

    start_s: float
    duration_s: float
    push_N: float = 0.05  # lateral reaction of the channel on the tip
    shake_N: float = 0.03
    shake_hz: float = 3.0
    ramp_s: float = 0.2
    seed: int = 0

    def force_tip_frame(self, t: float) -> np.ndarray:
        local = t - self.start_s
        if local < 0.0 or local > self.duration_s:
            return np.zeros(3)
        ramp = min(1.0, local / self.ramp_s, (self.duration_s - local) / self.ramp_s)
        rng = np.random.default_rng(self.seed)
        ph = rng.uniform(0, 2 * np.pi, 2)
        w = 2 * np.pi * self.shake_hz
        fx = self.push_N + self.shake_N * np.sin(w * local + ph[0])
        fy = 0.5 * self.push_N + self.shake_N * np.sin(1.37 * w * local + ph[1])
        return ramp * np.array([fx, fy, 0.0])

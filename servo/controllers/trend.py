"""The disturbance's trend for the MPC's internal model: how the predictive error will move.

The paper's internal-model controller holds the predictive error e(k) = s(k) - s_L(k) (what
the internal model does not explain: a disturbance, a model error) constant over the horizon,
eq. (referenceimage). That is offset-free for a constant disturbance but chases a moving one a
period late: under the biopsy forceps' push and shake the marker moves 8-22 px a frame. Here the
error's change per period is observed, smoothed and, once above the detector's noise, carried
forward with a damped trend:

    v(k)       = beta v(k-1) + (1 - beta) (e(k) - e(k-1))         the change per period [px]
    v(k)      <- v(k) max(0, 1 - delta / |v(k)|)                   below delta: detection noise
    e(k+i | k) = e(k) + v(k) (rho + rho^2 + ... + rho^i)          at most rho / (1 - rho) periods

rho = 0 is the paper's constant error. Measured (bench, MPC, 5 seeds, worst seed; rho 0 ->
0.3, beta 0.5, delta 1 px): the biopsy's peak under the forceps 29.5 -> 27.2 px, with -10 %
curvature 41.4 -> 32.6 px, with 20 N/mm cables 5 -> 1 steps over the MPE but a peak of 39.2 ->
42.1 px; the static terminal error 0.11 -> 0.11 px (docs/servoing.md has the rest). Stronger
trends lost the marker (rho 0.8 with beta 0: every biopsy seed; rho 0.8, beta 0.5: two of five
at -10 % curvature). A lower noise threshold read the patch tracker's re-key steps as a trend
(delta 0.5 px: a markerless seed's point back over 10 px at 5.3 s); with none, a static seed's
terminal error rose 0.10 -> 0.16 px. rho 0.2-0.4 (no threshold) gave biopsy peaks within 2 px
of each other: the value is not a knife edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TrendSettings:
    decay: float = 0.3  # rho: the predicted change's decay per period (0: the paper's model)
    smoothing: float = 0.5  # beta: the previous estimate's weight in the change per period
    noise_px: float = 1.0  # delta: changes per period below this are the detector's noise


class DisturbanceTrend:
    """e(k+i | k) - e(k) for i = 1..Np, from the predictive errors seen so far."""

    def __init__(self, settings: TrendSettings, horizon: int, n_features: int) -> None:
        self.s = settings
        # rho + rho^2 + ... + rho^i for i = 1..Np
        self._reach = np.cumsum(settings.decay ** np.arange(1, horizon + 1))
        self._shape = (horizon, n_features)
        self.reset()

    def reset(self) -> None:
        self._previous: np.ndarray | None = None  # e(k-1)
        self._change = np.zeros(self._shape[1])  # v(k) before the noise threshold

    def observe(self, error_px: np.ndarray) -> np.ndarray:
        """Take e(k); returns the predicted change over the horizon (Np, nf) [px]."""
        e = np.asarray(error_px, float)
        if self.s.decay > 0 and self._previous is not None:
            beta = self.s.smoothing
            self._change = beta * self._change + (1.0 - beta) * (e - self._previous)
        self._previous = e.copy()
        return self.predicted()

    def predicted(self) -> np.ndarray:
        """The predicted change over the horizon (Np, nf) [px], without a new observation."""
        size = float(np.sqrt(self._change @ self._change))  # |v|, as norm (a tenth its cost)
        if self.s.decay <= 0 or size <= self.s.noise_px:
            return np.zeros(self._shape)
        v = self._change * (size - self.s.noise_px) / size
        return self._reach[:, None] * v[None, :]

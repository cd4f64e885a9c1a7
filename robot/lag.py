"""The drives' position-loop lag, identified from their encoders while they move.

Each drive follows its setpoint as a first-order lag (robot/plant/simulator.py
``_advance_actuators``; the MPC's internal model, servo/controllers/mpc.py): over one period
T with the setpoint c held, the encoder goes from d(k) to

    d(k+1) - c = a (d(k) - c),    a = exp(-T / tau)

so every period in which a drive had somewhere to go is one sample of a, and the least-squares
a over recent samples (pooled over the drives, exponentially forgotten) gives tau. Two kinds
of sample are left out: a gap within a few encoder counts (quantisation, not the loop), and a
period in which the drive ran at its speed limit (there the loop is saturated, not first
order). Until the samples add up to ``min_excitation_m`` of gap the prior stands.

Why: the MPC's internal model needs the lag, and a model lag 20 ms off the plant's (the
robustness bench's 50 ms plant against the 30 ms assumed) made the converged servo
limit-cycle: each reversal's lead crossed the play late, the tip stood still while the servo
pushed, then moved too far (static 0.19 px against IBVS's 0.17 -> 0.13 px with the lag
identified; the biopsy's 3 steps and 46 px peak -> 1 step, 34 px).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TAU_RANGE_S = (1e-3, 1.0)  # what an estimate is clipped to (a position loop, not a stall)


@dataclass(frozen=True)
class LagSettings:
    period_s: float  # the loop's, over which a sample is taken
    prior_s: float  # the lag assumed until the encoders have told
    min_gap_m: float = 10e-6  # a sample's gap at least this (the encoders count 1 um)
    forgetting: float = 0.995  # per period with a sample: it follows a lag that changes
    # (forgotten at rest as well, a minute's pause lost the estimate and the MPC its model)
    min_excitation_m: float = 0.2e-3  # root of the summed squared gaps before it is used


class LagIdentifier:
    """Feed it each reading of the drives (``observe``); ``time_constant_s`` is the estimate."""

    def __init__(self, settings: LagSettings, speed_limit_m_s: np.ndarray) -> None:
        self.s = settings
        self._fast = 0.9 * np.asarray(speed_limit_m_s, float) * settings.period_s
        self._last: tuple[float, np.ndarray] | None = None  # (time, encoders) at the last read
        self._sxx = 0.0  # sum of (d(k) - c)^2, forgotten
        self._sxy = 0.0  # sum of (d(k) - c)(d(k+1) - c), forgotten
        self.samples = 0

    def observe(self, t: float, encoders: np.ndarray, setpoint: np.ndarray) -> None:
        """A reading at device time ``t``: the drives' ``encoders`` and the ``setpoint`` they
        have followed since the last reading (both (n,) [m])."""
        d = np.asarray(encoders, float)
        last, self._last = self._last, (t, d.copy())
        if last is None:
            return
        t0, d0 = last
        if not 0.75 * self.s.period_s <= t - t0 <= 1.25 * self.s.period_s:
            return  # not one period apart (a pause, a restart): no sample
        c = np.asarray(setpoint, float)
        x, y = d0 - c, d - c
        use = (np.abs(x) >= self.s.min_gap_m) & (np.abs(d - d0) < self._fast)
        if not use.any():
            return  # nothing learnt, nothing forgotten: drives at rest keep what they told
        self._sxx = self.s.forgetting * self._sxx + float(x[use] @ x[use])
        self._sxy = self.s.forgetting * self._sxy + float(x[use] @ y[use])
        self.samples += int(use.sum())

    @property
    def identified(self) -> bool:
        return self._sxx >= self.s.min_excitation_m**2

    @property
    def time_constant_s(self) -> float:
        """tau [s]: the least-squares one once identified, the prior before."""
        if not self.identified:
            return self.s.prior_s
        a = self._sxy / self._sxx
        if a <= 0.0:
            return TAU_RANGE_S[0]
        tau = -self.s.period_s / np.log(a) if a < 1.0 else TAU_RANGE_S[1]
        return float(np.clip(tau, *TAU_RANGE_S))

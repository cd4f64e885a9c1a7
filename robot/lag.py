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

import threading
from dataclasses import replace

import numpy as np

from robot.driver import DriverWrapper, RobotDriver, RobotState
from robot.params import LagIdentification


class LagIdentifier:
    """Feed it each reading of the drives (``observe``); ``time_constant_s`` is the estimate.
    ``period_s``: the loop's, over which a sample is taken; ``prior_s``: the lag assumed until
    the encoders have told; ``settings``: robot/params.toml ``[drives]``."""

    def __init__(
        self,
        settings: LagIdentification,
        period_s: float,
        prior_s: float,
        speed_limit_m_s: np.ndarray,
    ) -> None:
        self.s, self.period_s, self.prior_s = settings, period_s, prior_s
        self._fast = 0.9 * np.asarray(speed_limit_m_s, float) * period_s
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
        if not 0.75 * self.period_s <= t - t0 <= 1.25 * self.period_s:
            return  # not one period apart (a pause, a restart): no sample
        c = np.asarray(setpoint, float)
        x, y = d0 - c, d - c
        use = (np.abs(x) >= self.s.min_gap) & (np.abs(d - d0) < self._fast)
        if not use.any():
            return  # nothing learnt, nothing forgotten: drives at rest keep what they told
        self._sxx = self.s.forgetting * self._sxx + float(x[use] @ x[use])
        self._sxy = self.s.forgetting * self._sxy + float(x[use] @ y[use])
        self.samples += int(use.sum())

    @property
    def identified(self) -> bool:
        return self._sxx >= self.s.min_excitation**2

    @property
    def time_constant_s(self) -> float:
        """tau [s]: the least-squares one once identified, the prior before."""
        if not self.identified:
            return self.prior_s
        a = self._sxy / self._sxx
        lo, hi = self.s.tau_range
        if a <= 0.0:
            return lo
        tau = -self.period_s / np.log(a) if a < 1.0 else hi
        return float(np.clip(tau, lo, hi))


class LagObservingDriver(DriverWrapper):
    """``inner`` as it is, its every reading observed by a ``LagIdentifier`` and reported as
    ``RobotState.drive_lag_s``. It sits right on the drives (below the play's inverse,
    robot/transmission.py, which shifts what the loop reads by the lead): the lag is the
    drives' own."""

    def __init__(self, inner: RobotDriver, lag: LagIdentifier) -> None:
        super().__init__(inner)
        self.lag = lag
        self._lock = threading.Lock()  # the loop reads; a test or a bridge thread may too

    def read_state(self) -> RobotState:
        state = self.inner.read_state()
        with self._lock:
            self.lag.observe(state.t, state.q, state.setpoint)
            return replace(state, drive_lag_s=self.lag.time_constant_s)

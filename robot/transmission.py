"""The cables' play inverted at the driver boundary: a ``RobotDriver`` in cable positions over
a driver in drive positions.

A tendon transmission has play: on a reversal the drive moves by the play's width before the
cable follows. The plant models it as a dead band (robot/plant/simulator.py
``_advance_actuators``): the cable's effective position stays within half the play of its
drive and moves only when the drive pushes it. The classic inverse leads the drive by half
the play in the direction the cable last moved, ``drive = cable + d * play / 2`` (``d`` =
+-1), so that once the play is taken up the cable sits at its setpoint; and since the encoder
reads the drive, the cable's position is estimated as ``measured - d * play / 2``.

Everything above the driver (teleoperation, the servo, the wall fixture, the telemetry, the
retract trail, the recorder) works in cable positions through this one wrapper, so no two
readers disagree about where the robot is; only the drives' commands carry the lead. The
insertion stages (actuators 0 and 4) have no cable and no play. The play compensated is the
one identified on the device (``play_compensation_mm`` per segment, robot/params.toml), not the
plant's true one, which the bench varies (or the sheath's identified on the trial's plant
first: servo/play_identification.py).

On as shipped (0.1 mm, the plant's default play). Measured (``bench --seeds 5``, MPC, median
(worst seed), off -> on, 2026-12-20): CAIR's worst letter RMSE 2.09 (2.26) -> 0.54 (0.78) px,
dynamic SD after capture 1.46 (1.60) -> 1.08 (1.32) px, static 0.12 (0.16) -> 0.09 (0.11) px,
the biopsy's peak under the forceps 23.0 (28.6) -> 20.3 (29.5) px with no step over 30 px,
its RMS 10.7 (14.8) -> 11.7 (16.9) px. It shipped off until the plant's friction was found to
flip at once on any reversal (robot/plant/mechanics.py ``friction_direction``): the inverse
passes the servo's micrometre reversals through to the cables, and each flipped the whole
friction, so the markerless servo limit-cycled (2 <-> 17 px for 4 s).

A device with less play than compensated limit-cycles too: each reversal flips the lead, which
on its cables moves the tip, and the servo reverses on the next frame. A cable whose lead
flipped on ``play_cycle_flips`` commands in a row (robot/params.toml) has it suspended until
it travels a whole play one way (``cycling``; the console raises an alarm and offers the
calibration).
"""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np

from robot.driver import DriverWrapper, RobotDriver, RobotState
from robot.lag import LagIdentifier, LagObservingDriver
from robot.params import RobotParams

SHEATH_CABLES, INNER_CABLES = [1, 2, 3], [5, 6, 7]
# each segment's cables, in the order its plays are told ([sheath, endoscope]: telemetry play_mm)
SEGMENT_CABLES = {"sheath": SHEATH_CABLES, "endoscope": INNER_CABLES}
# a setpoint step smaller than this does not reverse a cable. The inverse is exact: a cable
# sent back by a micrometre flips its lead by the whole play. A hysteresis of a quarter of the
# play instead (a cable reversing only once its setpoint came that far back) left the cables
# that far off their setpoints: the static terminal error went 0.21 -> 2.48 px, and the
# biopsy lost its marker under the forceps (bench --seeds 5)
# Judged from the farthest setpoint since the cable last turned instead (so that sub-micrometre
# creep back flips the lead too, which per step it does not: the drive slides up to 20 um into
# the play), a settled servo's micrometre dither flipped the lead every few periods: its drives
# travelled 1.7-2.2 mm/s crossing the play back and forth (0.01-0.03 mm/s judged per step), and
# the static terminal error rose (docs/servoing.md, "settled drive travel"). Not kept. Nor was
# the per-step rule plus a flip once the setpoint crept back 5 or 10 um from its farthest: a
# settled servo's setpoint wanders by more than that inside the play, and each flip moved the
# drives across it (0.4-1.2 mm/s settled, terminal error 0.07-0.11 -> 0.14-0.29 px).
REVERSAL_M = 1e-6
# The estimate flips with the lead at once, though on a reversal the cable stays while the
# drive crosses the play. The dead band itself run on the encoder (the play operator, the
# plant's model) was tried as the estimate, with the drive sent to the side the gap between
# setpoint and estimate asks for: worse (bench --seeds 5, MPC, worst seed: static 0.32 ->
# 0.60 px, the biopsy's peak 36.9 -> 40.6 px; CAIR 0.80 -> 0.78 px, dynamic 1.13 -> 1.28 px),
# and worse again with a 5 um gap ignored (static 1.13 px)


class PlayCompensatedDriver(DriverWrapper):
    """``inner`` seen in cable positions; ``period_s``: the loop's period, which bounds how
    far the lead may move the drives in one command (their speed limits)."""

    def __init__(self, inner: RobotDriver, params: RobotParams, period_s: float) -> None:
        super().__init__(inner)
        self.half_play_m = np.zeros(8)
        self.half_play_m[SHEATH_CABLES] = 0.5 * params.sheath.play_compensation
        self.half_play_m[INNER_CABLES] = 0.5 * params.endoscope.play_compensation
        self.period_s = period_s
        self._direction = np.zeros(8)  # -1, 0 (not moved since the start) or +1 per actuator
        # a limit cycle's guard: the lead's flips in a row, where the cable last turned, and
        # the cables whose lead is suspended (``cycling``)
        self.cycle_flips = params.play_cycle_flips
        self._flips = np.zeros(8, int)
        self._turned_at = np.zeros(8)
        self._cycling = np.zeros(8, bool)
        self._lead = np.zeros(8)  # the lead the drives carry now (on its way to the direction's)
        self._cable_setpoint: np.ndarray | None = None  # None: the drives' own, less the lead
        self._lock = threading.Lock()

    def lead_m(self) -> np.ndarray:
        """The drives' lead over the cables [m] (8,)."""
        with self._lock:
            return self._lead.copy()

    def play_m(self) -> np.ndarray:
        """The play compensated on each actuator [m] (8,)."""
        with self._lock:
            return 2.0 * self.half_play_m

    def cycling(self) -> np.ndarray:
        """The actuators whose lead is suspended (8,) bool: flipped on ``cycle_flips``
        commands in a row (robot/params.toml ``play_cycle_flips``), until the cable travels a
        whole play one way. A drive that compensates more play than its cable has moves the
        tip at each flip, and the servo reverses: a limit cycle (a play-free plant under the
        device file's 0.1 mm: 8-17 px jumps every frame, the tag blurred away every other)."""
        with self._lock:
            return self._cycling.copy()

    def set_play(self, actuators: list[int], play_m: float) -> None:
        """Compensate ``play_m`` on ``actuators`` from the next command on (a play calibrated
        during a session): the lead moves to its new size as a reversal's does, at most one
        period's travel per command; a suspension there ends (``cycling``)."""
        if not (np.isfinite(play_m) and 0.0 <= play_m <= 0.005):
            raise ValueError(f"a play must be 0-5 mm, got {play_m!r} m")
        with self._lock:
            self.half_play_m[actuators] = 0.5 * play_m
            self._cycling[actuators], self._flips[actuators] = False, 0  # a new play, afresh

    def read_state(self) -> RobotState:
        state = self.inner.read_state()
        with self._lock:
            lead = self._lead
            cables = self._cable_setpoint
            setpoint = state.setpoint - lead if cables is None else cables.copy()
            return replace(state, q=state.q - lead, setpoint=setpoint, drives_q=state.q)

    def command(self, q: np.ndarray) -> None:
        """A cable setpoint (8,) [m]: the drives get it plus the lead. A reversal moves the
        lead toward its other side by at most what a drive may move in one period, on top
        of the step itself, which passes whole: a setpoint commanded once (the tracker's
        Jacobian steps) is reached, not cut at one period's travel (it was: the insertion
        stage's 1 mm step measured half the insertion's column)."""
        q = np.asarray(q, float)
        if q.shape != (8,) or not np.all(np.isfinite(q)):
            raise ValueError(f"setpoint must be 8 finite numbers, got {q!r}")
        with self._lock:
            last = self._cable_setpoint
            if last is None:
                last = self.inner.read_state().setpoint - self._lead
            step = q - last
            moved = (np.abs(step) > REVERSAL_M) & (self.half_play_m > 0)
            direction = np.where(moved, np.sign(step), self._direction)
            flipped = moved & (self._direction != 0) & (direction != self._direction)
            self._direction = direction
            self._turned_at = np.where(flipped, last, self._turned_at)
            self._flips = np.where(flipped, self._flips + 1, np.where(moved, 0, self._flips))
            self._cycling |= self._flips >= self.cycle_flips
            self._cycling &= np.abs(q - self._turned_at) < 2.0 * self.half_play_m
            bound = self.limits.qdot_max * self.period_s
            wanted = np.where(self._cycling, 0.0, self._direction * self.half_play_m)
            self._lead = self._lead + np.clip(wanted - self._lead, -bound, bound)
            drives = np.clip(q + self._lead, self.limits.q_min, self.limits.q_max)
            self._cable_setpoint = q.copy()
        self.inner.command(drives)

    def stop(self) -> None:
        """Hold: the drives where they are, the cables where the lead puts them. A hold in
        the tick that reversed a cable reads it a play away from where it stands (the lead
        flipped, the drive not yet across): a pausing servo tick sends nothing for that
        reason (servo/tick.py). A hold one tick later reads what is left of the crossing.
        The play operator on the encoders as the held reading was tried (2026-12-21): right
        for the reading, but the servo resumes from it after every lost frame, and the
        plant's cables do not follow the operator exactly (friction and stretch add lost
        motion): bench --seeds 5, MPC, worst seed, static 0.106 -> 0.131 px, the biopsy's
        seed 0 peak 18.6 -> 20.2 px. Not kept."""
        with self._lock:
            self._cable_setpoint = None
        self.inner.stop()


def compensated(
    driver: RobotDriver, params: RobotParams, period_s: float, lag_prior_s: float
) -> RobotDriver:
    """The driver the loop works with: ``driver``'s lag identified from its encoders
    (robot/lag.py; ``lag_prior_s`` until then, reported as ``RobotState.drive_lag_s``), and
    over that the play's inverse where a play is identified (cable positions)."""
    lag = LagIdentifier(params.lag_identification, period_s, lag_prior_s, driver.limits.qdot_max)
    observed = LagObservingDriver(driver, lag)
    plays = (params.sheath.play_compensation, params.endoscope.play_compensation)
    if max(plays) == 0:
        return observed
    return PlayCompensatedDriver(observed, params, period_s)


def play_compensation_of(driver: RobotDriver) -> PlayCompensatedDriver | None:
    """The play's inverse among ``driver``'s wrappers (None: no play compensated)."""
    while True:
        if isinstance(driver, PlayCompensatedDriver):
            return driver
        inner = getattr(driver, "inner", None)
        if inner is None:
            return None
        driver = inner

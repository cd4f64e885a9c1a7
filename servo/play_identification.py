"""The cables' play told from a record of the robot moving a tag on a still board.

On a reversal the drive crosses the play before the cable follows (the plant's dead band,
robot/plant/simulator.py), so the image stands still while the encoder moves. A bank of play
operators, one per candidate play, is run on the recorded encoders: each gives the cables'
positions that candidate implies. Each candidate's cable motion is then fitted to the
image's motion by least squares (the image Jacobian is unknown and changes along the path,
so the fit is local: windows of ``window_s``, with a constant term for the board's drift),
and the candidate whose fit leaves the least residual is the play. The image lags the
encoders by the camera's latency, which the fit tries (up to ``max_lag_frames``) rather than
assumes. The settings: servo/servo.toml [play_identification].

Only where the target stands still: a target moving of its own (the dynamic board, tissue)
puts its motion in the residual, and a bank run during such a trial picked 0.3-0.4 mm on a
0.1 mm plant (docs/servoing.md). So it runs as a calibration before the experiments, on a
board that does not move (servo/scenarios/calibration.py), as the device's play is
identified once and written to its parameters (robot/params.toml ``play_compensation_mm``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot.params import MM
from servo.config import PlayIdentificationConfig


@dataclass(frozen=True)
class PlayEstimate:
    play_mm: float  # the play to compensate: the prior, unless the data clearly say otherwise
    best_mm: float  # the candidate with the least residual
    candidates_mm: np.ndarray  # (C,)
    residual: np.ndarray  # (C,) each candidate's residual over the best's (the best is 1)
    frames: int  # frames with the tag seen that the fit used

    @property
    def margin(self) -> float:
        """The next-best candidate's residual over the best's, among those more than one
        grid step away (neighbours of the true play fit almost as well)."""
        step = float(np.min(np.diff(self.candidates_mm)))
        far = np.abs(self.candidates_mm - self.best_mm) > 1.5 * step
        return float(np.min(self.residual[far])) if far.any() else float("inf")


def cable_positions(motor_m: np.ndarray, half_play_m: np.ndarray) -> np.ndarray:
    """The play operator (a dead band of half-width h) run on the encoders ``motor_m`` (T,
    n) for each candidate half-play (C,): the cables' positions (C, T, n). Each cable starts
    centred on its drive."""
    h = np.asarray(half_play_m, float)[:, None]
    cables = np.empty((len(h), *motor_m.shape))
    cable = np.broadcast_to(motor_m[0], (len(h), motor_m.shape[1])).copy()
    for k, drive in enumerate(motor_m):  # a recursion in time: each step needs the last
        cable = np.clip(cable, drive - h, drive + h)
        cables[:, k] = cable
    return cables


def _residual(dx: np.ndarray, dy: np.ndarray, window: int) -> float:
    """Sum of squared residuals of dy ~ [dx, 1] fitted in windows of ``window`` rows, half
    overlapping (each window its own local Jacobian)."""
    total = 0.0
    for start in range(0, max(len(dx) - window, 0) + 1, window // 2):
        rows = slice(start, start + window)
        a = np.column_stack([dx[rows], np.ones(len(dx[rows]))])
        b = dy[rows]
        sol, *_ = np.linalg.lstsq(a, b, rcond=None)
        total += float(np.sum((a @ sol - b) ** 2))
    return total


def _fit(
    eff: np.ndarray, s: np.ndarray, seen: np.ndarray, max_gap: int, lags: range, window: int
) -> tuple[np.ndarray, int]:
    """Each candidate's residual (C,) (inf: too few steps), and the steps the fit used: the
    image's steps between frames ``seen`` at most ``max_gap`` apart against the candidate
    cables' steps between the frames ``lag`` earlier, the best lag per candidate."""
    near = np.diff(seen) <= max_gap
    before, after = seen[:-1][near], seen[1:][near]
    ds = s[after] - s[before]
    residual = np.full(len(eff), np.inf)
    used = 0
    for lag in lags:  # the image shows the plant ``lag`` frames late
        rows = before >= lag
        if rows.sum() < window:
            continue
        used = max(used, int(rows.sum()))
        d_eff = eff[:, after[rows] - lag] - eff[:, before[rows] - lag]
        for c in range(len(eff)):
            residual[c] = min(residual[c], _residual(d_eff[c], ds[rows], window))
    return residual, used


def identify_play(
    motor_m: np.ndarray,
    features_px: np.ndarray,
    cables: list[int],
    config: PlayIdentificationConfig,
    period_s: float,
    prior_mm: float | None = None,
) -> PlayEstimate:
    """The play of ``cables`` (columns of ``motor_m`` (T, 8) [m]) from the tag centre
    ``features_px`` (T, 2) in the same frames, one each ``period_s`` (NaN where unseen).
    ``config``: the candidates, the fit's window, the lags tried and the gaps bridged
    where too few steps are frame to frame (servo.toml [play_identification]).
    ``prior_mm``: the play identified before (the device file's), kept unless its residual
    is more than ``config.keep_prior_within`` times the best candidate's."""
    candidates_mm = config.candidates_mm()
    window = config.window_frames(period_s)
    lags = range(config.max_lag_frames + 1)
    motor = np.asarray(motor_m, float)[:, cables]
    s = np.asarray(features_px, float)
    if motor.shape[0] != s.shape[0] or s.shape[1:] != (2,):
        raise ValueError(
            f"expected (T, n) encoders and (T, 2) features, got {motor.shape}, {s.shape}"
        )
    eff = cable_positions(motor, 0.5 * np.asarray(candidates_mm) * MM)
    seen = np.flatnonzero(np.all(np.isfinite(s), axis=1))
    steps = int(np.sum(np.diff(seen) == 1))  # the image's steps frame to frame
    if steps < config.bridge_below * len(seen) and config.max_gap_frames > 1:
        # the tag lost every other frame (motion blur in a limit cycle: a drive compensating
        # more play than the cables have jumps the image at each reversal): steps across the
        # lost frames. Only then: a step across a frame lost in a fast approach is an
        # outlier, and two of them turned a 0.3 mm plant's 0.3 into 0.2 mm
        residual, used = _fit(eff, s, seen, config.max_gap_frames, lags, window)
    else:
        residual, used = _fit(eff, s, seen, 1, lags, window)
    if not np.isfinite(residual).any():
        raise ValueError(f"too few frames with the tag seen to tell the play ({used} < {window})")
    best = int(np.argmin(residual))
    ratio = residual / (residual[best] if residual[best] > 0 else 1.0)
    chosen = float(candidates_mm[best])
    if prior_mm is not None:
        prior = int(np.argmin(np.abs(np.asarray(candidates_mm) - prior_mm)))
        if ratio[prior] <= config.keep_prior_within:
            chosen = float(prior_mm)
    return PlayEstimate(chosen, float(candidates_mm[best]), np.asarray(candidates_mm), ratio, used)

"""The cables' play told from a record of the robot moving a tag on a still board.

On a reversal the drive crosses the play before the cable follows (the plant's dead band,
robot/plant/simulator.py), so the image stands still while the encoder moves. A bank of play
operators, one per candidate play, is run on the recorded encoders: each gives the cables'
positions that candidate implies. Each candidate's cable motion is then fitted to the
image's motion (the image Jacobian is unknown and changes along the path, so the fit is
local: windows of ``window_s``, with a constant term for the board's drift), and the
candidate whose fit leaves the least loss is the play. The loss is Huber's (``huber_k``): a
frame the detector got wrong weighs as its error, not its square, and cannot move the play
as under least squares one could. The image lags the encoders by the camera's latency,
which the fit tries (up to ``max_lag_frames``) rather than assumes.
The settings: servo/servo.toml [play_identification].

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

_IRLS_STEPS = 5  # Huber's reweighted least squares: the loss ratios settled to 1e-5 within 3
_MAD_TO_SD = 1.4826  # a normal distribution's standard deviation per median absolute deviation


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


def _windows(rows: int, window: int) -> np.ndarray:
    """Windows of ``window`` rows, half overlapping (W, window) (each its own local Jacobian)."""
    starts = np.arange(0, max(rows - window, 0) + 1, window // 2)
    return starts[:, None] + np.arange(window)


def _local_residuals(d_eff: np.ndarray, ds: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Each candidate's residuals (C, W, L, 2) of the image's steps ``ds`` (W, L, 2) fitted
    as ``[d_eff, 1] @ x`` per window and image axis (``d_eff`` (C, W, L, n), in mm so that
    its columns and the constant's are of one scale), each row weighted by ``weights`` (C, W,
    L, 2): a weighted least-squares solve per window and axis, all at once through their
    normal equations (the pseudo-inverse: a window where a cable stood still is rank short)."""
    a = np.concatenate([d_eff, np.ones((*d_eff.shape[:-1], 1))], axis=-1)  # (C, W, L, p)
    weighted = np.moveaxis(weights, -1, 2)[..., None] * a[:, :, None]  # (C, W, 2, L, p)
    normal = np.swapaxes(weighted, -1, -2) @ a[:, :, None]  # (C, W, 2, p, p)
    rhs = np.swapaxes(weighted, -1, -2) @ np.moveaxis(ds, -1, 1)[None, ..., None]  # (C, W, 2, p, 1)
    x = np.linalg.pinv(normal, hermitian=True) @ rhs
    return np.moveaxis((a[:, :, None] @ x)[..., 0], 2, -1) - ds[None]


def _huber(r: np.ndarray, k: float) -> np.ndarray:
    """Huber's loss of residuals ``r`` in units of their scale (quadratic to ``k``, then linear)."""
    a = np.abs(r)
    return np.where(a <= k, 0.5 * a**2, k * a - 0.5 * k**2)


def _fit(
    eff: np.ndarray,
    s: np.ndarray,
    seen: np.ndarray,
    max_gap: int,
    lags: range,
    window: int,
    huber_k: float,
) -> tuple[np.ndarray, int]:
    """Each candidate's loss (C,) (inf: too few steps), and the steps the fit used: the
    image's steps between frames ``seen`` at most ``max_gap`` apart against the candidate
    cables' steps between the frames ``lag`` earlier, the best lag per candidate. The loss is
    Huber's, linear past ``huber_k`` times the residuals' scale: one scale for every
    candidate, so that their losses compare, taken (the median absolute deviation) from the
    best candidate's least-squares fit. A step the detector got wrong then weighs as its
    size rather than its square: under least squares one such row could move the play."""
    near = np.diff(seen) <= max_gap
    before, after = seen[:-1][near], seen[1:][near]
    ds = s[after] - s[before]
    fits: list[tuple[np.ndarray, np.ndarray]] = []
    used = 0
    for lag in lags:  # the image shows the plant ``lag`` frames late
        rows = before >= lag
        if rows.sum() < window:
            continue
        used = max(used, int(rows.sum()))
        windows = _windows(int(rows.sum()), window)
        d_eff = (eff[:, after[rows] - lag] - eff[:, before[rows] - lag]) / MM
        fits.append((d_eff[:, windows], ds[rows][windows]))
    if not fits:
        return np.full(len(eff), np.inf), used
    squares = [_local_residuals(d, b, np.ones((*d.shape[:3], 2))) for d, b in fits]
    sse = np.array([np.sum(r**2, axis=(1, 2, 3)) for r in squares])  # (lags, C)
    lag, best = np.unravel_index(np.argmin(sse), sse.shape)
    scale = _MAD_TO_SD * float(np.median(np.abs(squares[lag][best])))
    if scale == 0.0:  # an exact fit: nothing to weigh down
        return sse.min(axis=0), used
    losses = []
    for (d, b), r in zip(fits, squares, strict=True):
        for _ in range(_IRLS_STEPS):  # Huber's weights: 1 inside k scales, k / |r| beyond
            weights = np.minimum(1.0, huber_k / np.maximum(np.abs(r / scale), 1e-12))
            r = _local_residuals(d, b, weights)
        losses.append(np.sum(_huber(r / scale, huber_k), axis=(1, 2, 3)))
    return np.min(losses, axis=0), used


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
    # the image's steps span up to max_gap_frames frames, across lost ones: in a limit
    # cycle (a drive compensating more play than the cables have jumps the image at each
    # reversal) the tag is blurred away every other frame, and no step is frame to frame.
    # Least squares could take them only then: two steps across frames lost in a fast
    # approach turned a 0.3 mm plant's 0.3 into 0.2 mm; under Huber's loss 0.3 (plant seeds
    # 0-4, 2026-12-22)
    residual, used = _fit(eff, s, seen, config.max_gap_frames, lags, window, config.huber_k)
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

"""The paper's metrics from traces, and the paper's reported numbers to compare with."""

from __future__ import annotations

import dataclasses

import numpy as np

from robot.params import MM
from servo.camera.model import MPE_PX
from servo.scenarios.runner import Trace

# Section V of the paper
PAPER = {
    "static": {"terminal_error_px": 21.8, "time_s": 11.25},
    "dynamic": {"capture_s": 6.0, "lowest_px": 2.23, "sd_after_capture_px": 21.3},  # 20.85/21.81
    "cair": {"rmse_px": 11.63},  # 11.66, 11.62, 11.30, 11.95
    "biopsy": {"recovery_steps": 10.0},
}


# ticks on which no new frame reached the servo: the camera lost it on its way ("repeat": the
# newest frame had been stepped on already) or it came too late to servo on ("stale"). The
# target was not looked for on them, so they hold the last frame's judgement. A frame in which
# it was looked for and not found ("lost"), and a paused servo, stay unseen (NaN), and the
# metrics count those as over the MPE. Counted as lost too, 4-9 % of frames dropped on the way
# read as 29-66 frames over the MPE in dynamic runs whose error never left 30 px, and as
# 10.7-11.6 s to settle on static boards that settled in 0.3-0.5 s (an unseen-camera sweep,
# 2026-12-25).
NO_NEW_FRAME = ("repeat", "stale")


def judged_error(trace: Trace) -> np.ndarray:
    """The error per tick as the servo could judge it: a tick without a new frame holds the
    last frame's error (a trace without statuses, a hand-made one, is taken as it is)."""
    err = np.asarray(trace.error_px, float)
    if len(trace.status) != len(err):
        return err
    held = np.isin(np.asarray(trace.status, dtype=object), NO_NEW_FRAME)
    last = np.maximum.accumulate(np.where(held, 0, np.arange(len(err))))
    return err[last]


def _stays_below(err: np.ndarray, bound: float) -> int | None:
    """First index after which the error stays below ``bound`` (lost frames count as above)."""
    above = ~(np.nan_to_num(err, nan=np.inf) < bound)
    if above[-1]:
        return None
    idx = np.nonzero(above)[0]
    return 0 if len(idx) == 0 else int(idx[-1] + 1)


def static_metrics(trace: Trace, capture_px: float) -> dict[str, float]:
    err = np.asarray(trace.error_px, float)
    n = round(1.0 / trace.period_s)
    tail = err[-n:]  # the frames seen: a held one would count twice
    k = _stays_below(judged_error(trace), capture_px)
    return {
        "terminal_error_px": float(np.nanmean(tail)) if np.isfinite(tail).any() else np.nan,
        "time_s": float("nan") if k is None else k * trace.period_s,
        "settled_drive_travel_mm_per_s": drive_travel_mm_per_s(trace, n),
    }


def drive_travel_mm_per_s(trace: Trace, frames: int) -> float:
    """How far the drives moved over the last ``frames`` (summed over the drives, per second
    [mm/s]). A settled servo's image can be still while its drives are not: an inverse of the
    play that flips its lead on every micrometre reversal crosses the play (0.1 mm) each time
    (NaN: no positions in the trace)."""
    q = np.asarray(trace.q)[-frames - 1 :]
    if len(q) < 2:
        return float("nan")
    return float(np.abs(np.diff(q, axis=0)).sum() / ((len(q) - 1) * trace.period_s) / MM)


def markerless_metrics(trace: Trace, capture_px: float) -> dict[str, float]:
    """A clicked point: the static metrics on where the point really is (the trace's truth),
    the patch tracker's drift from it over the last second, and the frames it was lost."""
    true = dataclasses.replace(trace, error_px=trace.true_error_px)
    static = static_metrics(true, capture_px)
    n = round(1.0 / trace.period_s)
    drift = np.linalg.norm(
        np.asarray(trace.feature[-n:]) - np.asarray(trace.true_feature[-n:]), axis=1
    )
    return {
        "patch_terminal_error_px": static["terminal_error_px"],
        "patch_time_s": static["time_s"],
        "patch_drift_px": float(np.nanmean(drift)) if np.isfinite(drift).any() else float("nan"),
    }


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """(start, length) of each run of True in ``flags``."""
    edges = np.diff(np.concatenate([[0], flags.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(int(a), int(b - a)) for a, b in zip(starts, ends, strict=True)]


def after_capture_metrics(
    judged: np.ndarray, err: np.ndarray, k: int | None, period_s: float
) -> dict[str, float]:
    """Everything after the capture frame ``k``, breaches included: the frames over the MPE
    (``judged``: a lost target counts as over, a tick without a new frame holds the last
    one's error), the longest such run, the time over, the worst error, and the SD and RMSE
    of what was seen (``err``, each frame once). Taken over the last seconds only, a run that
    went over the MPE at every stroke reversal looked steady."""
    if k is None:
        nan = float("nan")
        keys = ("over_mpe_frames", "longest_over_mpe_frames", "over_mpe_s", "max_after_capture_px")
        return {
            **dict.fromkeys(keys, nan),
            "sd_after_capture_px": nan,
            "rmse_after_capture_px": nan,
        }
    after = np.nan_to_num(judged[k:], nan=np.inf)
    over = ~(after < MPE_PX)
    runs = _runs(over)
    seen = err[k:][np.isfinite(err[k:])]
    return {
        "over_mpe_frames": float(over.sum()),
        "longest_over_mpe_frames": float(max((n for _, n in runs), default=0)),
        "over_mpe_s": float(over.sum()) * period_s,
        "max_after_capture_px": float(np.max(after)),
        "sd_after_capture_px": float(np.std(seen)) if len(seen) else float("nan"),
        "rmse_after_capture_px": float(np.sqrt(np.mean(seen**2))) if len(seen) else float("nan"),
    }


def dynamic_metrics(trace: Trace) -> dict[str, float]:
    """Capture: the first frame under the MPE (the paper's); then the whole rest of the run."""
    err = np.asarray(trace.error_px, float)
    under = np.flatnonzero(np.nan_to_num(err, nan=np.inf) < MPE_PX)
    k = int(under[0]) if len(under) else None
    return {
        "capture_s": float("nan") if k is None else k * trace.period_s,
        "lowest_px": float(np.nanmin(err)) if np.isfinite(err).any() else float("nan"),
        **after_capture_metrics(judged_error(trace), err, k, trace.period_s),
    }


def cair_metrics(trace: Trace) -> dict[str, float]:
    """The RMSE over the frames that follow the path. A frame the detector missed has no
    error and is left out (``lost_frames`` counts it); a path on which the servo stopped
    (a watchdog paused it: the target lost too long, say) was not followed, and its RMSE is
    NaN, not the RMSE of the stretch before the stop."""
    following = np.asarray(trace.following, bool)
    err = np.asarray(trace.error_px)[following]
    paused = np.asarray(trace.status, dtype=object)[following] == "paused"
    if len(err) == 0 or paused.any() or not np.isfinite(err).any():
        return {"rmse_px": float("nan")}
    return {"rmse_px": float(np.sqrt(np.nanmean(err**2)))}


def disturbance_recovery(
    err: np.ndarray, t: np.ndarray, start_s: float, until_s: float, period_s: float
) -> dict[str, float]:
    """One disturbance from ``start_s`` to ``until_s`` (the next one's start, or the end):
    steps from the first frame over the MPE until the error is back under it (0 if it never
    went over; NaN if it never came back), the peak, and the time back under. ``err`` is the
    judged error (``judged_error``)."""
    window = (t >= start_s) & (t < until_s)
    e = np.nan_to_num(err[window], nan=np.inf)  # a lost target counts as over the MPE
    if not len(e):
        return {"recovery_steps": float("nan"), "peak_px": float("nan"), "back_s": float("nan")}
    over = np.flatnonzero(e >= MPE_PX)
    if not len(over):
        steps, back = 0.0, 0.0
    else:
        below = np.flatnonzero(e[over[0] :] < MPE_PX)
        steps = float(below[0]) if len(below) else float("nan")
        back = (over[0] + steps) * period_s if len(below) else float("nan")
    return {"recovery_steps": steps, "peak_px": float(np.max(e)), "back_s": back}


def biopsy_metrics(trace: Trace, disturbances: list | None = None) -> dict[str, float]:
    """Every disturbance gets its own recovery (``disturbances``: the scenario's, each with
    ``start_s``); the headline figures are the worst of them."""
    raw = np.asarray(trace.error_px, float)
    judged = judged_error(trace)
    t = np.asarray(trace.t)
    disturbed = np.asarray(trace.disturbed)
    end = t[-1] if len(t) else float("-inf")  # a short run may end before a disturbance
    starts = sorted(d.start_s for d in disturbances or [] if d.start_s <= end)
    if not starts and disturbed.any():
        starts = [float(t[int(np.argmax(disturbed))])]
    if not starts:
        return {
            "recovery_steps": float("nan"),
            "max_error_px": float(np.nanmax(raw)),
            "rms_disturbed_px": float("nan"),
            "lost_disturbed_frames": 0.0,
        }
    out: dict[str, float] = {}
    ends = [*starts[1:], float("inf")]
    windows = zip(starts, ends, strict=True)
    per = [disturbance_recovery(judged, t, a, b, trace.period_s) for a, b in windows]
    for i, r in enumerate(per, start=1):
        out |= {f"disturbance_{i}_{k}": v for k, v in r.items()}
    steps = np.array([r["recovery_steps"] for r in per])
    during, after = raw[disturbed], raw[t >= starts[0]]
    seen_during = during[np.isfinite(during)]
    return {
        **out,
        "recovery_steps": float("nan") if np.isnan(steps).any() else float(steps.max()),
        # a target never seen again (paused, lost) has no peak: NaN, the worst there is
        "max_error_px": float(np.nanmax(after)) if np.isfinite(after).any() else float("nan"),
        "rms_disturbed_px": float(np.sqrt(np.mean(seen_during**2)))
        if len(seen_during)
        else float("nan"),
        "lost_disturbed_frames": float(np.isnan(judged[disturbed]).sum()),
    }


def safety_metrics(trace: Trace) -> dict[str, float]:
    # the solves that ran: not a lost target's, a stale or repeated frame's, nor a paused
    # trial's ticks
    status = np.asarray(trace.status)
    solve = np.asarray(trace.solve_s)[~np.isin(status, ("lost", "stale", "repeat", "paused"))]
    return {
        "limit_violation_mm": trace.limit_violation_m * 1e3,
        "out_of_bounds_frames": float(trace.out_of_bounds),
        "lost_frames": float(trace.status.count("lost")),
        "stale_frames": float(trace.status.count("stale")),  # not servoed on: nothing sent
        "repeated_frames": float(trace.status.count("repeat")),  # stepped on already: the same
        "solve_median_ms": float(np.median(solve) * 1e3) if len(solve) else float("nan"),
        "alarms": float(len(trace.alarms)),  # watchdogs that paused SERVO (as in the console)
        "held_short_s": trace.held_short_frames * trace.period_s,  # a limit before the target
        "realtime_factor": len(trace.t) * trace.period_s / max(trace.wall_s, 1e-9),
    }

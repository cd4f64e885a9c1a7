"""The paper's metrics from traces, and the paper's reported numbers to compare with."""

from __future__ import annotations

import numpy as np

from servo.camera.model import MPE_PX
from servo.scenarios.runner import Trace

# Section V of the paper
PAPER = {
    "static": {"terminal_error_px": 21.8, "time_s": 11.25},
    "dynamic": {"capture_s": 6.0, "lowest_px": 2.23, "sd_after_capture_px": 21.3},  # 20.85/21.81
    "cair": {"rmse_px": 11.63},  # 11.66, 11.62, 11.30, 11.95
    "biopsy": {"recovery_steps": 10.0},
}


def _stays_below(err: np.ndarray, bound: float) -> int | None:
    """First index after which the error stays below ``bound`` (lost frames count as above)."""
    above = ~(np.nan_to_num(err, nan=np.inf) < bound)
    if above[-1]:
        return None
    idx = np.nonzero(above)[0]
    return 0 if len(idx) == 0 else int(idx[-1] + 1)


def static_metrics(trace: Trace, capture_px: float) -> dict[str, float]:
    err = np.asarray(trace.error_px)
    tail = err[-round(1.0 / trace.period_s) :]
    k = _stays_below(err, capture_px)
    return {
        "terminal_error_px": float(np.nanmean(tail)),
        "time_s": float("nan") if k is None else k * trace.period_s,
    }


def dynamic_metrics(trace: Trace) -> dict[str, float]:
    err = np.asarray(trace.error_px)
    k = _stays_below(err, MPE_PX)
    after = err[k:] if k is not None else err[:0]
    return {
        "capture_s": float("nan") if k is None else k * trace.period_s,
        "lowest_px": float(np.nanmin(err)),
        "sd_after_capture_px": float(np.nanstd(after)) if len(after) else float("nan"),
    }


def cair_metrics(trace: Trace) -> dict[str, float]:
    err = np.asarray(trace.error_px)[np.asarray(trace.following)]
    return {"rmse_px": float(np.sqrt(np.nanmean(err**2))) if len(err) else float("nan")}


def biopsy_metrics(trace: Trace) -> dict[str, float]:
    """Frames (control steps) from the first frame over the MPE after the disturbance begins
    until the error is back under it; 0 if it never went over."""
    raw = np.asarray(trace.error_px)
    err = np.nan_to_num(raw, nan=np.inf)  # a lost target counts as over the MPE
    disturbed = np.asarray(trace.disturbed)
    if not disturbed.any():
        return {
            "recovery_steps": float("nan"),
            "max_error_px": float(np.nanmax(raw)),
            "rms_disturbed_px": float("nan"),
            "lost_disturbed_frames": 0.0,
        }
    start = int(np.argmax(disturbed))
    over = np.nonzero(err[start:] >= MPE_PX)[0]
    if len(over) == 0:
        steps = 0.0
    else:
        first = start + int(over[0])
        back = np.nonzero(err[first:] < MPE_PX)[0]
        steps = float(back[0]) if len(back) else float("nan")
    during = raw[disturbed]
    return {
        "recovery_steps": steps,
        "max_error_px": float(np.nanmax(raw[start:])),
        "rms_disturbed_px": float(np.sqrt(np.nanmean(during**2))),
        "lost_disturbed_frames": float(np.isnan(during).sum()),
    }


def safety_metrics(trace: Trace) -> dict[str, float]:
    solve = np.asarray(trace.solve_s)[np.asarray(trace.status) != "lost"]
    return {
        "limit_violation_mm": trace.limit_violation_m * 1e3,
        "out_of_bounds_frames": float(trace.out_of_bounds),
        "lost_frames": float(trace.status.count("lost")),
        "solve_median_ms": float(np.median(solve) * 1e3) if len(solve) else float("nan"),
        "alarms": float(len(trace.alarms)),  # watchdogs that paused SERVO (as in the console)
        "realtime_factor": len(trace.t) * trace.period_s / max(trace.wall_s, 1e-9),
    }

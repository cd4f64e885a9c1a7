"""The cables' play a session's console compensated over time (telemetry ``play_mm``): what a
re-run compensates (sessions/rerun.py), and what ``microneuro sessions play`` writes into a
device file so that a play calibrated in the console outlives the session."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sessions.reader import SessionError, load_checked


@dataclass(frozen=True)
class PlayChange:
    t_s: float  # the session's loop time from which this play was compensated
    sheath_mm: float
    endoscope_mm: float


def checked_plays(path: Path, plays: list[object]) -> np.ndarray:
    """Recorded plays (n, 2) [mm], [sheath, endoscope] a tick, checked: they are compensated
    again (a re-run) or written into a device file."""
    try:
        out = np.array(plays, float)
    except (TypeError, ValueError):
        out = np.empty(0)
    if out.ndim != 2 or out.shape[1] != 2 or not np.all((out >= 0) & (out <= 5)):
        raise SessionError(f"{path.name}: telemetry play_mm is not two plays of 0-5 mm a tick")
    return out


def play_history(path: Path) -> list[PlayChange]:
    """The play compensated at the session's first tick that recorded one, and at each change."""
    rows = [(m["t"], m.get("play_mm")) for _, m in load_checked(path, "/console/telemetry")]
    rows = [(t, play) for t, play in rows if play is not None]
    if not rows:
        raise SessionError(
            f"{path.name}: no play_mm in its telemetry (no play compensated, or recorded "
            f"before play_mm was)"
        )
    plays = checked_plays(path, [play for _, play in rows])
    changed = np.flatnonzero(np.r_[True, np.any(plays[1:] != plays[:-1], axis=1)])
    return [PlayChange(float(rows[i][0]), *map(float, plays[i])) for i in changed]

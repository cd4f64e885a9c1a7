""" "What would the other controller have done?": re-run a recorded servo segment in the
simulator with another controller, and compare the two side by side.

The segment is the session's first stretch of SERVO on a tag. The re-run starts the simulated
robot at the recorded configuration at its start, in the session's scenario world (moving
boards where they were at that moment), servos the same tag to the same desired point over
time, for as long as the recording did, with the cables' play compensated as the console
did (a play calibrated in the session, not the device file's). The result is itself a
session (replay it next to the original in two browser tabs), and a table of both runs'
figures.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from robot.params import RobotParams
from servo.camera.model import MPE_PX
from servo.scenarios.metrics import judged_error
from servo.scenarios.runner import FRAME_S, Trace, Trial
from servo.scenarios.schema import Scenario
from sessions.bench_record import TrialRecorder
from sessions.library import SessionLibrary
from sessions.play_history import checked_plays
from sessions.reader import SessionError, info, load_checked


@dataclass
class Segment:
    start_s: float  # loop time of the first SERVO tick (where moving boards were)
    t: np.ndarray  # (n,) time since the start [s], ticks times the loop period
    error_px: np.ndarray  # (n,) NaN where the target was not seen
    desired_px: np.ndarray  # (n, 2)
    q0: np.ndarray  # (8,) the measured actuators at the start
    target: int
    # (n, 2) the play compensated, [sheath, endoscope] [mm] (None: not recorded, an older
    # session, or a device that compensates none)
    play_mm: np.ndarray | None = None


def servo_segment(path: Path) -> Segment:
    tel = [m for _, m in load_checked(path, "/console/telemetry")]
    start = next(
        (i for i, m in enumerate(tel) if m["mode"] == "SERVO" and isinstance(m["target"], int)),
        None,
    )
    if start is None:
        raise SessionError(f"{path.name}: no SERVO on a tag in this session: nothing to re-run")
    end = start
    while end + 1 < len(tel) and tel[end + 1]["mode"] == "SERVO":
        end += 1
    seg = tel[start : end + 1]
    t0 = seg[0]["t"]
    err = [np.nan if m["error_px"] is None else m["error_px"] for m in seg]
    plays = [m.get("play_mm") for m in seg]
    play_mm = None if None in plays else checked_plays(path, plays)
    return Segment(
        t0,
        np.arange(len(seg)) * FRAME_S,  # one tick per frame (the loop's period)
        np.array(err, float),
        np.array([m["desired"] for m in seg], float),
        np.array(tel[max(start - 1, 0)]["q"], float),
        int(seg[0]["target"]),
        play_mm,
    )


def figures(t: np.ndarray, error_px: np.ndarray) -> dict[str, float]:
    seen = np.isfinite(error_px)
    under = np.flatnonzero(seen & (error_px < MPE_PX))
    return {
        "rms_error_px": float(np.sqrt(np.mean(error_px[seen] ** 2))) if seen.any() else np.nan,
        "final_error_px": float(error_px[seen][-1]) if seen.any() else np.nan,
        "time_to_mpe_s": float(t[under[0]]) if len(under) else np.nan,
        "frames_lost": int((~seen).sum()),
    }


@dataclass
class Comparison:
    recorded: dict[str, float]
    rerun: dict[str, float]
    recorded_controller: str
    rerun_controller: str
    output: Path
    segment: Segment
    trace: Trace


def rerun(
    path: Path, params: RobotParams, controller: str, out_dir: Path | None = None
) -> Comparison:
    meta = info(path).metadata
    if "scenario_json" not in meta:
        raise SessionError(f"{path.name}: no scenario in the metadata: cannot re-run it")
    scenario = Scenario.model_validate_json(meta["scenario_json"])
    seed = int(meta.get("plant_seed", "0"))
    seg = servo_segment(path)

    def at(t: float | np.ndarray) -> np.ndarray:  # the recorded tick at t (or at times t)
        return np.maximum(np.searchsorted(seg.t, t, "right") - 1, 0)

    def goal(t: float | np.ndarray) -> np.ndarray:  # the recorded goal at t (or at times t)
        return np.asarray(seg.desired_px)[at(t)]

    plays = seg.play_mm

    trial = Trial(
        scenario,
        params,
        seg.target,
        controller_kind=controller,
        seed=seed,
        q0=seg.q0,
        goal_fn=goal,
        t_offset_s=seg.start_s,
        # the play the console compensated (a calibration changes it): not the device file's
        play_mm_fn=None if plays is None else lambda t: plays[at(t)],
    )
    lib = SessionLibrary(out_dir or path.parent)
    out = lib.new_path(f"{Path(path).stem}_rerun-{controller}")
    recorder = TrialRecorder(
        out, params, scenario, trial.camera_model, f"rerun of {path.name} with {controller}", seed
    )
    trial.observer = recorder
    try:
        trace = trial.run(max(float(seg.t[-1]), FRAME_S))
    finally:
        recorder.close()
    return Comparison(
        figures(seg.t, seg.error_px),
        # a frame lost on its way holds the last one's error, as the console's telemetry does
        figures(np.asarray(trace.t), judged_error(trace)),
        scenario.controller.kind,
        controller,
        out,
        seg,
        trace,
    )

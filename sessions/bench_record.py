"""Recording a bench trial as a session, so a bench run can be replayed in the console.

The bench runs faster than real time, so the writer waits rather than drops, and the time
stamps are the trial's simulated time after the moment the trial started (a 20 s trial replays
as 20 s, however fast it ran).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from robot.driver import RobotState
from robot.params import RobotParams
from servo.camera.jpeg import jpeg
from servo.camera.model import CameraModel
from servo.readouts import MM_PER_PX, detection_dicts, predicted_camera_path
from servo.scenarios.runner import Trial
from servo.scenarios.schema import Scenario
from servo.visual_servo import ServoStep
from sessions.library import SessionLibrary, session_metadata
from sessions.tap import TickRecord
from sessions.writer import SessionWriter


class TrialRecorder:
    """Called once per simulated frame by ``Trial.run``; ``close`` finishes the file."""

    def __init__(
        self,
        path: Path,
        params: RobotParams,
        scenario: Scenario,
        camera: CameraModel,
        source: str,  # "bench ...", "rerun of ..."
        seed: int = 0,
    ) -> None:
        meta = session_metadata(params, scenario, {"inner": camera}, source, seed=seed)
        self.writer = SessionWriter(path, params, meta, block_when_full=True)
        self.params = params
        self.t0_ns = time.time_ns()
        self.camera = scenario.camera
        self.writer.event("info", source, self.t0_ns)

    def __call__(
        self,
        t: float,
        state: RobotState,
        image: np.ndarray,
        step: ServoStep,
        goal: np.ndarray,
        target: int,
    ) -> None:
        ns = self.t0_ns + round(t * 1e9)
        err = step.error_px if np.isfinite(step.error_px) else None
        telemetry = {
            "t": t,
            "mode": "SERVO",
            "q": state.q.tolist(),
            "desired": np.asarray(goal, float).tolist(),
            "path": None,
            "target": target,
            "error_px": err,
            "error_mm": None if err is None else err * MM_PER_PX,
            "predicted": None if step.predicted_px is None else step.predicted_px.tolist(),
            "predicted_tip": predicted_camera_path(step.predicted_q, self.params),
            "solve_ms": step.solve_time_s * 1e3,
            "status": str(step.status),
            "active": list(step.active),
            "loop_hz": 30.0,
            "missed": 0,
            "image_age_ms": 0.0,
            "detections": detection_dicts(step.detections),
            "aux": {"illumination": 1.0, "irrigation": False, "suction": False},
        }
        data = jpeg(image)
        self.writer.tap(
            TickRecord(
                wall_ns=ns,
                t=t,
                q=state.q,
                setpoint=state.setpoint,
                telemetry=telemetry,
                truth_frames=None if state.truth is None else dict(state.truth.frames),
                images={} if data is None else {self.camera: (ns, data)},
                command={
                    "source": "servo",
                    "requested": None if step.requested is None else step.requested.tolist(),
                    "commanded": step.command.tolist(),
                    "reasons": list(step.reasons),
                },
                features_px=step.features_px,
                jacobian_weight=step.jacobian_weight,
            )
        )

    def close(self) -> None:
        self.writer.close()


def recorders_in(
    directory: Path,
    params: RobotParams,
    scenario: Scenario,
    controller: str,
    jacobian: str,
    seed: int,
) -> Callable[[str, Trial], TrialRecorder]:
    """``run_scenario``'s ``recorders``: each trial as its own session file in ``directory``."""

    def recorder(label: str, trial: Trial) -> TrialRecorder:
        name = f"{scenario.name}_{controller}-{jacobian}_{label.replace(' ', '-')}_seed{seed}"
        return TrialRecorder(
            SessionLibrary(directory).new_path(name),
            params,
            scenario,
            trial.camera_model,
            f"bench {name} ({jacobian} Jacobian)",
            trial.seed,
        )

    return recorder

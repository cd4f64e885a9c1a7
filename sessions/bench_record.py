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

from robot.driver import AuxState, RobotState
from robot.params import RobotParams
from servo.camera.jpeg import jpeg
from servo.camera.model import CameraModel
from servo.scenarios.runner import Trial
from servo.scenarios.schema import Scenario
from servo.tick import ServoOutcome
from sessions.library import SessionLibrary, session_metadata
from sessions.tap import TickRecord
from sessions.telemetry import tick_telemetry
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
        outcome: ServoOutcome,
        goal: np.ndarray,
        target: int,
    ) -> None:
        ns = self.t0_ns + round(t * 1e9)
        step = outcome.step
        assert step is not None  # the trial calls only when a step ran
        telemetry = tick_telemetry(
            t=t,
            mode="SERVO",
            q=state.q,
            desired_px=goal,
            path_px=None,
            target=target,
            step=step,
            detections=step.detections,
            aux=AuxState(),
            params=self.params,
            loop_hz=None,  # no loop ran: simulated time
            missed=0,
            image_age_ms=0.0,
        )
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
                command=None if outcome.send is None else outcome.send.message(),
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

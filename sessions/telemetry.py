"""The telemetry message of one tick, built here and only here: the console's loop publishes
it (pages, recorder, replay) and the bench's trial recorder writes it (a bench run replays in
the console like a live session). Strict: a field the model does not name is an error."""

from __future__ import annotations

import numpy as np

from robot.driver import AuxState
from robot.meshes.clearance import ClearanceReading
from robot.params import MM, RobotParams
from servo.readouts import MM_PER_PX, detection_dicts, predicted_camera_path
from servo.safety import FIXTURE_REASONS
from servo.vision.apriltag import Detection
from servo.visual_servo import ServoStep
from sessions.schemas import TelemetryMsg


def wall_mm(clearance: ClearanceReading) -> list[float]:
    """The telemetry's clearances [mm]: [tip, whole body, the endoscope's exposed segment,
    the sheath] (the first two in this order since sessions were first recorded)."""
    c = clearance
    return [c.tip_m / MM, c.body_m / MM, c.segment_m / MM, c.sheath_m / MM]


def _servo_active(step: ServoStep) -> list[str]:
    """A servo step's active constraints: the controller's, and the wall fixture's cut (the
    controller's own wall constraint is the tip's; the fixture also guards the sheath)."""
    return [*step.active, *(r for r in step.reasons if r in FIXTURE_REASONS)]


def _status(step: ServoStep | None, stale: bool) -> str | None:
    if stale:
        return "stale"
    if step is None:
        return None
    return "settled" if step.settled else str(step.status)


def tick_telemetry(
    *,
    t: float,
    mode: str,
    q: np.ndarray,
    desired_px: np.ndarray,
    path_px: np.ndarray | None,
    target: int | None,
    step: ServoStep | None,
    detections: list[Detection] | list[dict],
    aux: AuxState,
    params: RobotParams,
    loop_hz: float | None,
    missed: int,
    image_age_ms: float | None,
    clearance: ClearanceReading | None = None,
    limits: tuple[str, ...] = (),
    stale: bool = False,
    play_mm: list[float] | None = None,
    play: str | None = None,
) -> dict:
    """``detections``: this tick's, or the dicts of an earlier tick's message (the overlay
    runs at 5 Hz); ``limits``: what the safety layer changed in a teleoperation command
    (shown among the active constraints, as the wall fixture's reasons for a servo step
    are); ``stale``: SERVO ran no step on a stale frame
    (status "stale"); ``play_mm``, ``play``: the play compensated and its source. Returns
    the message as a dict (validated against ``TelemetryMsg``)."""
    err = float("nan") if step is None else step.error_px
    seen = bool(np.isfinite(err))
    dets = detections if not detections or isinstance(detections[0], dict) else None
    msg = TelemetryMsg(
        t=t,
        mode=mode,
        q=np.asarray(q, float).tolist(),
        desired=np.asarray(desired_px, float).tolist(),
        path=None if path_px is None else np.asarray(path_px, float).tolist(),
        target=target,
        error_px=err if seen else None,
        error_mm=err * MM_PER_PX if seen else None,
        predicted=None if step is None or step.predicted_px is None else step.predicted_px.tolist(),
        predicted_tip=None if step is None else predicted_camera_path(step.predicted_q, params),
        solve_ms=None if step is None else step.solve_time_s * 1e3,
        status=_status(step, stale),
        active=[*([] if step is None else _servo_active(step)), *limits],
        loop_hz=loop_hz,
        missed=missed,
        image_age_ms=image_age_ms,
        wall_mm=None if clearance is None else wall_mm(clearance),
        play_mm=play_mm,
        play=play,
        held_short=None if step is None else step.held_short,
        detections=dets if dets is not None else detection_dicts(detections),  # type: ignore[arg-type]
        aux={
            "illumination": aux.illumination,
            "irrigation": aux.irrigation,
            "suction": aux.suction,
        },
    )
    return msg.model_dump()

"""What the loop publishes each tick: camera JPEGs, detections and the telemetry message."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from robot.driver import RobotState
from servo.camera.jpeg import LazyJpeg
from servo.camera.sources import Frame
from servo.readouts import MM_PER_PX, detection_dicts, predicted_camera_path
from servo.vision.apriltag import Detection

if TYPE_CHECKING:
    from app.console.loop import ControlLoop
    from servo.visual_servo import ServoStep


def new_frames(
    frames: dict[str, Frame], seqs: dict[str, int], clock: Callable[[], float] = time.monotonic
) -> dict[str, tuple[int, LazyJpeg, float]]:
    """The frames not yet published, to be JPEG-encoded off the loop (servo.camera.jpeg):
    name -> (seq, JPEG, capture wall time [s])."""
    out = {}
    for name, frame in frames.items():
        if seqs.get(name) != frame.seq:  # wall-clock capture time: latency, session stamps
            t_wall = time.time() - (clock() - frame.t_capture)
            out[name] = (frame.seq, LazyJpeg(frame.image), t_wall)
    return out


def build_telemetry(
    loop: ControlLoop,
    t: float,
    state: RobotState,
    frames: dict[str, Frame],
    step: ServoStep | None,
    detections: list[Detection] | None,
    previous: dict,
) -> dict:
    """The telemetry message of one tick (``detections`` None: the previous tick's)."""
    err = float("nan") if step is None else step.error_px
    ok = bool(np.isfinite(err))
    inner = frames.get("inner")
    return {
        "t": t,
        "mode": loop.mode,
        "q": state.q.tolist(),
        "desired": loop.desired.tolist(),
        "path": None if loop.path is None else loop.path[0].tolist(),
        "target": loop.servo.target if loop.mode == "SERVO" else None,
        "error_px": err if ok else None,
        "error_mm": err * MM_PER_PX if ok else None,
        "predicted": None
        if step is None or step.predicted_px is None
        else step.predicted_px.tolist(),
        "predicted_tip": None
        if step is None
        else predicted_camera_path(step.predicted_q, loop.params),
        "solve_ms": None if step is None else step.solve_time_s * 1e3,
        "status": None if step is None else str(step.status),
        "active": [] if step is None else list(step.active),
        "loop_hz": loop.rate_hz,
        "missed": loop.missed,
        "image_age_ms": None if inner is None else (loop.clock() - inner.t_capture) * 1e3,
        "detections": previous.get("detections", [])
        if detections is None
        else detection_dicts(detections),
        "aux": {
            "illumination": loop.illumination,
            "irrigation": loop.irrigation,
            "suction": loop.suction,
        },
    }

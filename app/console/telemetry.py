"""What the loop publishes each tick: camera JPEGs, detections and the telemetry message."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

from robot.driver import RobotState
from servo.camera.jpeg import LazyJpeg
from servo.camera.sources import Frame
from servo.vision.apriltag import Detection
from sessions.tap import TickRecord
from sessions.telemetry import tick_telemetry

if TYPE_CHECKING:
    from app.console.loop import ControlLoop
    from servo.tick import ServoOutcome
    from servo.visual_servo import ServoStep


class NewFrame(NamedTuple):
    """A camera frame not yet published: its sequence number, its JPEG and when it was shot."""

    seq: int
    jpeg: LazyJpeg
    t_wall_s: float  # the capture time on the wall clock [s] (latency, session stamps)


def new_frames(
    frames: dict[str, Frame],
    seqs: dict[str, int],
    clock: Callable[[], float] = time.monotonic,
    encoded: dict[str, tuple[int, LazyJpeg]] | None = None,
) -> dict[str, NewFrame]:
    """The frames not yet published, by camera name, JPEG-encoded off the loop
    (servo.camera.jpeg; already, if ``encoded`` holds the frame)."""
    out: dict[str, NewFrame] = {}
    for name, frame in frames.items():
        if seqs.get(name) != frame.seq:  # wall-clock capture time: latency, session stamps
            t_wall = time.time() - (clock() - frame.t_capture)
            ready = (encoded or {}).get(name)
            data = ready[1] if ready is not None and ready[0] == frame.seq else None
            out[name] = NewFrame(frame.seq, data or LazyJpeg(frame.image), t_wall)
    return out


def build_telemetry(
    loop: ControlLoop,
    t: float,
    state: RobotState,
    frames: dict[str, Frame],
    servoed: ServoOutcome | None,
    detections: list[Detection] | None,
    previous: dict,
) -> dict:
    """The telemetry message of one tick (``servoed``: the SERVO tick's outcome, None out of
    SERVO; ``detections`` None: the previous tick's)."""
    inner = frames.get("inner")
    last = loop.state.last_command
    teleop = last if last is not None and last.source == "teleop" else None
    return tick_telemetry(
        t=t,
        mode=loop.mode,
        q=state.q,
        desired_px=loop.state.desired_px,
        path_px=None if loop.state.path is None else loop.state.path.points_px,
        target=loop.servo.target if loop.mode == "SERVO" else None,
        step=None if servoed is None else servoed.step or servoed.repeat,  # a repeat: as before
        stale=servoed is not None and servoed.stale is not None,
        detections=previous.get("detections", []) if detections is None else detections,
        aux=loop.state.aux,
        params=loop.params,
        loop_hz=loop.rate_hz,
        missed=loop.missed,
        image_age_ms=None if inner is None else (loop.clock() - inner.t_capture) * 1e3,
        clearance=None if loop.clearance is None else loop.clearance.at(state.q),
        limits=teleop.reasons if loop.mode == "TELEOP" and teleop is not None else (),
        play_mm=loop.calibration.play_mm(),
        play=loop.calibration.status(t),
    )


def tick_record(
    loop: ControlLoop,
    t: float,
    state: RobotState,
    new: dict[str, NewFrame],
    step: ServoStep | None,
    telemetry: dict,
) -> TickRecord:
    """What the session recorder gets of one tick (``new``: the frames ``new_frames`` gave)."""
    truth = state.truth.frames if state.truth is not None else None
    return TickRecord(
        wall_ns=time.time_ns(),
        t=t,
        q=state.q,
        setpoint=state.setpoint,
        telemetry=telemetry,
        truth_frames=None if truth is None else dict(truth),
        images={n: (int(f.t_wall_s * 1e9), f.jpeg) for n, f in new.items()},
        command=None if loop.command_log is None else loop.command_log.message(),
        operator=loop.operator_log,
        features_px=None if step is None else step.features_px,
        jacobian_weight=None if step is None else step.jacobian_weight,
    )

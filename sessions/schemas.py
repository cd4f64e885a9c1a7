"""The session file's channels: one pydantic model per message type, JSON-encoded.

The models are the one source of truth: the JSON schema registered in the MCAP file is the
model's ``model_json_schema()``, and ``microneuro sessions verify`` validates every message
against the model of its channel. The ``foxglove.*`` models follow Foxglove's published
schemas (field names and meaning), so the images, transforms and log open in Foxglove as they
are; the ``microneuro.*`` ones are ours. Units are SI (metres, radians, seconds) except where
the field name says otherwise (``_px``, ``_ms``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field


@dataclass(frozen=True)
class AuditEntry:
    seq: int
    t: float  # time.monotonic() [s]
    client: str  # "loop" for the loop's own decisions (watchdogs)
    lease: int | None  # the lease id in force
    kind: str  # accepted, refused, lease, mode, alarm, warning, info
    text: str


Vec = list[float]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Time(_Model):
    sec: Annotated[int, Field(ge=0)]
    nsec: Annotated[int, Field(ge=0, le=999_999_999)]


# ---- foxglove --------------------------------------------------------------------------------
class CompressedImage(_Model):
    """foxglove.CompressedImage: a JPEG, time-stamped at capture."""

    timestamp: Time
    frame_id: str
    data: Annotated[str, Field(json_schema_extra={"contentEncoding": "base64"})]
    format: Literal["jpeg", "png", "webp"]


class Vector3(_Model):
    x: float
    y: float
    z: float


class Quaternion(_Model):
    x: float
    y: float
    z: float
    w: float


class FrameTransform(_Model):
    """foxglove.FrameTransform: parent -> child."""

    timestamp: Time
    parent_frame_id: str
    child_frame_id: str
    translation: Vector3
    rotation: Quaternion


class Log(_Model):
    """foxglove.Log: mode changes, alarms, refusals and operator events (level: 2 info,
    3 warning, 4 error)."""

    timestamp: Time
    level: Annotated[int, Field(ge=0, le=5)]
    message: str
    name: str
    file: str
    line: Annotated[int, Field(ge=0)]


# ---- microneuro ------------------------------------------------------------------------------
class RobotStateMsg(_Model):
    """Measured actuators, the accepted setpoint, the configuration Phi of eq. (angle_param)
    from the measured q, the tip pose of eq. (base2tip); the plant's true tip when simulated."""

    t: float  # loop time [s]
    q: Vec  # (8,) [m]
    setpoint: Vec  # (8,) [m]
    phi: Vec  # (6,) [m, rad, rad, m, rad, rad]
    tip_pose: list[Vec]  # 4x4, base frame [m]
    true_tip_pose: list[Vec] | None = None


class CommandMsg(_Model):
    """The setpoint the controller or teleop asked for and what the safety layer let through."""

    t: float
    source: Literal["servo", "teleop"]
    requested: Vec | None
    commanded: Vec
    reasons: list[str] = []


class Detection(_Model):
    id: int
    centre: Vec
    corners: list[Vec]


class DetectionsMsg(_Model):
    t: float
    camera: str
    detections: list[Detection]
    features_px: Vec | None = None  # s(k) of the servoed target


class TargetMsg(_Model):
    """The ROI (tag id or "patch"), the desired point and the drawn path, image pixels."""

    t: float
    roi: int | str | None
    desired_px: Vec
    path_px: list[Vec] | None = None


class ControllerMsg(_Model):
    t: float
    status: str | None
    solve_ms: float | None
    error_px: float | None
    predicted_px: list[Vec] | None = None
    jacobian_weight: float | None = None  # w of eq. (jhat)
    active: list[str] = []


class OperatorInputMsg(_Model):
    """The latest teleop input (browser gamepad, keyboard or on-screen)."""

    t: float
    x: float
    y: float
    insertion: float
    extension: float
    deadman: bool
    speed: float
    steering_mode: int
    source: str | None = None  # gamepad, keyboard or screen
    axes: list[float] | None = None  # a gamepad's raw axes, before mapping and deadzone
    buttons: list[bool] | None = None  # ... and its buttons


class AuditMsg(_Model):
    """One entry of the audit trail: who did what under which lease, in order."""

    seq: Annotated[int, Field(ge=0)]
    t_monotonic: float  # the console's monotonic clock [s]
    client: str  # "loop" for the loop's own decisions (watchdogs)
    lease: int | None
    kind: str  # accepted, refused, lease, mode, alarm, warning, info
    text: str


class RecorderStatsMsg(_Model):
    """What the recorder could not keep: never silent."""

    t: float
    dropped: int
    dropped_by_topic: dict[str, int]
    written: int


class AuxMsg(_Model):
    illumination: Annotated[float, Field(ge=0, le=1)]
    irrigation: bool
    suction: bool


class TelemetryMsg(_Model):
    """What the console page showed at this tick (replay draws the page from this): one model,
    built in one place (sessions/telemetry.py) for the live loop and the bench recording."""

    t: float  # the loop's time since it started [s]
    mode: Literal["HOLD", "TELEOP", "SERVO", "RETRACT", "ESTOP"]
    q: Vec  # measured actuators [m]
    desired: Vec  # the desired point [px]
    path: list[Vec] | None  # a drawn path [px], if any
    target: int | None  # the tag servoed (None: not in SERVO, or a markerless patch)
    error_px: float | None  # |s - s_G| of the target's centre, when seen
    error_mm: float | None  # ... at the working distance
    predicted: list[Vec] | None  # the MPC's predicted centre path [px]
    predicted_tip: list[Vec] | None  # the MPC's planned inner-camera path, base frame [m]
    solve_ms: float | None
    # the controller's, or "lost" / "idle" / "stale" (a frame not servoed on) / "settled" (the
    # servo has arrived and holds its setpoint: servo/settle.py)
    status: str | None
    active: list[str]  # active constraint groups
    loop_hz: float | None  # the measured loop rate (None: simulated time, the bench)
    missed: int  # deadlines missed so far (by lateness)
    image_age_ms: float | None  # the inner frame's age when the tick used it
    detections: list[Detection]  # tags in the inner image (the servo's, or the overlay's)
    aux: AuxMsg
    # clearance to the ventricle walls, [tip, whole body, the endoscope's exposed segment,
    # the sheath] [mm] (None: no anatomy, or a session recorded before it was measured;
    # sessions recorded before the segments were measured have [tip, whole body])
    wall_mm: Vec | None = None
    # the cables' play the drives compensate, [sheath, endoscope] [mm], and where it came
    # from or the calibration under way (None: none compensated, the bench, or a session
    # recorded before the console could calibrate it)
    play_mm: Vec | None = None
    play: str | None = None
    # the limits holding the servo short of its target (servo/shortfall.py; None: not held
    # short, or a session recorded before the console told)
    held_short: str | None = None


Channel = tuple[str, type[BaseModel]]  # schema name, model

CHANNELS: dict[str, Channel] = {
    "/camera/inner/image/compressed": ("foxglove.CompressedImage", CompressedImage),
    "/camera/sheath/image/compressed": ("foxglove.CompressedImage", CompressedImage),
    "/tf": ("foxglove.FrameTransform", FrameTransform),
    "/robot/state": ("microneuro.RobotState", RobotStateMsg),
    "/robot/command": ("microneuro.Command", CommandMsg),
    "/vision/detections": ("microneuro.Detections", DetectionsMsg),
    "/servo/target": ("microneuro.Target", TargetMsg),
    "/servo/controller": ("microneuro.Controller", ControllerMsg),
    "/operator/input": ("microneuro.OperatorInput", OperatorInputMsg),
    "/console/telemetry": ("microneuro.Telemetry", TelemetryMsg),
    "/events": ("foxglove.Log", Log),
    "/audit": ("microneuro.Audit", AuditMsg),
    "/recorder/stats": ("microneuro.RecorderStats", RecorderStatsMsg),
}


def json_schema(model: type[BaseModel]) -> dict[str, Any]:
    return model.model_json_schema()


def stamp(ns: int) -> dict[str, int]:
    """A foxglove Time from nanoseconds."""
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}

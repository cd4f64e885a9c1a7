"""Typed operator commands (browser -> console) and their validation.

Every command enters through ``parse_command``: unknown fields, non-finite or out-of-range
numbers and unknown types are rejected with a message naming the problem, and nothing changes.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from robot.params import format_validation_error

Unit = Annotated[float, Field(ge=-1.0, le=1.0, allow_inf_nan=False)]
Pixel = Annotated[float, Field(ge=-10_000, le=10_000, allow_inf_nan=False)]
Camera = Literal["inner", "sheath"]
Point = Annotated[list[Pixel], Field(min_length=2, max_length=2)]  # (u, v) [px]


class _Msg(BaseModel):
    # strict: no coercion (0 is not False, "1" is not 1); JSON numbers still fill floats
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class EStop(_Msg):
    type: Literal["estop"]


class Reset(_Msg):
    type: Literal["reset"]


class Hold(_Msg):
    type: Literal["hold"]
    reason: Annotated[str, Field(max_length=200)] | None = None


class Retract(_Msg):
    """Retract to safe: back out the way the robot came until the tip is clear of the walls."""

    type: Literal["retract"]


class CalibratePlay(_Msg):
    """Calibrate the cables' play: the servoed tag taken around a diamond (play_calibration.py)."""

    type: Literal["calibrate_play"]


class Click(_Msg):
    """Click on a camera image: servo the tag under or nearest it to the desired point."""

    type: Literal["click"]
    camera: Camera = "inner"
    x: Pixel
    y: Pixel


class Desired(_Msg):
    """Move the desired point (default: the image centre)."""

    type: Literal["desired"]
    x: Pixel
    y: Pixel


class Path(_Msg):
    """A path drawn on the image: SERVO follows it (the trajectory experiment)."""

    type: Literal["path"]
    points: Annotated[list[Point], Field(min_length=2, max_length=500)]
    speed_px_s: Annotated[float, Field(gt=0, le=500, allow_inf_nan=False)] = 25.0


class Teleop(_Msg):
    """Operator input, camera frame: x right, y up (stick up moves the view up)."""

    type: Literal["teleop"]
    x: Unit = 0.0
    y: Unit = 0.0
    insertion: Unit = 0.0
    extension: Unit = 0.0
    deadman: bool = False
    speed: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.5
    # strict: true and 1.0 are not 1 (the schema says enum [1, 2]: JSON Schema's integers
    # would include 1.0)
    steering_mode: Annotated[int, Field(ge=1, le=2, json_schema_extra={"enum": [1, 2]})] = 2
    # where the input came from, and a gamepad's raw state (for the session record)
    source: Literal["gamepad", "keyboard", "screen"] | None = None
    axes: Annotated[list[Unit], Field(max_length=16)] | None = None
    buttons: Annotated[list[bool], Field(max_length=32)] | None = None


class Aux(_Msg):
    """The device's auxiliary functions."""

    type: Literal["aux"]
    illumination: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] | None = None
    irrigation: bool | None = None
    suction: bool | None = None


ROBOT_COMMANDS = (EStop, Reset, Hold, Retract, Click, Desired, Path, Teleop, Aux, CalibratePlay)
Command = Annotated[  # the loop's
    EStop | Reset | Hold | Retract | Click | Desired | Path | Teleop | Aux | CalibratePlay,
    Field(discriminator="type"),
]
_ADAPTER: TypeAdapter[Any] = TypeAdapter(Command)
MAX_MESSAGE_BYTES = 64 * 1024


class CommandError(ValueError):
    pass


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:  # '{"type": "estop", "type": "reset"}' must not become a reset
            raise CommandError(f"duplicate key {key!r}")
        out[key] = value
    return out


def _no_constant(name: str) -> Any:
    raise CommandError(f"{name} is not JSON")


def strict_loads(data: str | bytes) -> Any:
    """Strict JSON: duplicate keys and NaN / Infinity are errors, invalid UTF-8 too."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise CommandError(f"message too large ({len(data)} bytes > {MAX_MESSAGE_BYTES})")
    try:
        text = data.decode("utf-8") if isinstance(data, bytes) else data
        return json.loads(text, object_pairs_hook=_unique_keys, parse_constant=_no_constant)
    except UnicodeDecodeError as err:
        raise CommandError(f"not UTF-8 text (byte {err.start})") from None
    except json.JSONDecodeError as err:
        raise CommandError(f"invalid JSON: {err.msg} at character {err.pos}") from None
    except RecursionError:
        raise CommandError("invalid JSON: nested too deeply") from None


def _parse(adapter: TypeAdapter[Any], data: str | bytes | dict) -> Any:
    if isinstance(data, str | bytes):
        data = strict_loads(data)
    if not isinstance(data, dict):
        raise CommandError("a message is a JSON object")
    try:
        return adapter.validate_python(data)
    except ValidationError as err:
        raise CommandError(format_validation_error(err, "(message)", "unknown field")) from None


def parse_command(data: str | bytes | dict) -> Command:
    """Validate one robot command; ``CommandError`` names what is wrong."""
    return _parse(_ADAPTER, data)


# ---- console-level messages: sessions and replay (they never reach the control loop) -------
Text = Annotated[str, Field(max_length=2000)]
FileName = Annotated[str, Field(min_length=1, max_length=200)]


class RecordStart(_Msg):
    type: Literal["record_start"]
    note: Text = ""


class RecordStop(_Msg):
    type: Literal["record_stop"]


class RecordNote(_Msg):
    """The surgeon's free-text note on the session being recorded."""

    type: Literal["record_note"]
    text: Text


class ReplayOpen(_Msg):
    type: Literal["replay_open"]
    file: FileName


class ReplayControl(_Msg):
    type: Literal["replay_control"]
    play: bool | None = None
    speed: Annotated[float, Field(ge=0.25, le=4.0, allow_inf_nan=False)] | None = None
    seek_s: Annotated[float, Field(ge=0.0, le=1e6, allow_inf_nan=False)] | None = None


class ReplayClose(_Msg):
    type: Literal["replay_close"]


class LeaseClaim(_Msg):
    """Ask for the control lease; ``takeover`` takes it from its holder (who is told)."""

    type: Literal["lease_claim"]
    takeover: bool = False


class LeaseRelease(_Msg):
    type: Literal["lease_release"]


class SceneImages(_Msg):
    """Show the camera images in the 3-D scene (off by default with a real camera)."""

    type: Literal["scene_images"]
    on: bool


Count = Annotated[float, Field(ge=0, le=2**53, allow_inf_nan=False)]


class FramesAck(_Msg):
    """Flow control of the streams: how many binary frames this page has decoded so far, and
    (optional) how many telemetry messages it has handled. A page that acks gets at most a
    few of each in flight (a slow page skips to the newest instead of queueing them behind
    the ones it has not read); one that never acks gets every one. Not a command: not
    audited."""

    type: Literal["frames_ack"]
    # counts, as JSON numbers (JSON Schema's integers include 3.0; they are truncated)
    received: Count
    telemetry: Count | None = None


SessionMessage = RecordStart | RecordStop | RecordNote | ReplayOpen | ReplayControl | ReplayClose
ConsoleMessage = LeaseClaim | LeaseRelease | SceneImages | FramesAck
Message = Annotated[Command | SessionMessage | ConsoleMessage, Field(discriminator="type")]
_MESSAGE_ADAPTER: TypeAdapter[Any] = TypeAdapter(Message)


def parse_message(data: str | bytes | dict) -> Command | SessionMessage | ConsoleMessage:
    """Validate any client message (a robot command or a session/replay message)."""
    return _parse(_MESSAGE_ADAPTER, data)

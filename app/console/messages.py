"""Typed operator commands (browser -> console) and their validation.

Every command enters through ``parse_command``: unknown fields, non-finite or out-of-range
numbers and unknown types are rejected with a message naming the problem, and nothing changes.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from robot.params import format_validation_error

Unit = Annotated[float, Field(ge=-1.0, le=1.0, allow_inf_nan=False)]
Pixel = Annotated[float, Field(ge=-10_000, le=10_000, allow_inf_nan=False)]
Camera = Literal["inner", "sheath"]


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class EStop(_Msg):
    type: Literal["estop"]


class Reset(_Msg):
    type: Literal["reset"]


class Hold(_Msg):
    type: Literal["hold"]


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
    points: Annotated[list[tuple[Pixel, Pixel]], Field(min_length=2, max_length=500)]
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
    steering_mode: Literal[1, 2] = 2


class Aux(_Msg):
    """The device's auxiliary functions."""

    type: Literal["aux"]
    illumination: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] | None = None
    irrigation: bool | None = None
    suction: bool | None = None


Command = Annotated[
    EStop | Reset | Hold | Click | Desired | Path | Teleop | Aux, Field(discriminator="type")
]
_ADAPTER: TypeAdapter[Any] = TypeAdapter(Command)
MAX_MESSAGE_BYTES = 64 * 1024


class CommandError(ValueError):
    pass


def parse_command(data: str | bytes | dict) -> Command:
    """Validate one command; ``CommandError`` names what is wrong."""
    if isinstance(data, str | bytes):
        if len(data) > MAX_MESSAGE_BYTES:
            raise CommandError(f"message too large ({len(data)} bytes > {MAX_MESSAGE_BYTES})")
        try:
            return _ADAPTER.validate_json(data)
        except ValidationError as err:
            raise CommandError(format_validation_error(err, "(message)", "unknown field")) from None
    try:
        return _ADAPTER.validate_python(data)
    except ValidationError as err:
        raise CommandError(format_validation_error(err, "(message)", "unknown field")) from None

"""The console's safety and access bounds: ``console.toml`` (the documented defaults, the one
place they are written; the servo tick's own, rate included, in servo/servo.toml) validated by
pydantic, with an optional override file merged over it;
an unknown key or a bad value names itself."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from robot.params import format_validation_error
from servo.config import ServoConfig, servo_defaults

DEFAULTS = Path(__file__).with_name("console.toml")
Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class _C(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class LoopConfig(_C):
    realtime_priority: Annotated[int, Field(ge=0, le=99)]
    fallback_nice: Annotated[int, Field(ge=-20, le=19)]
    process_nice: Annotated[int, Field(ge=-20, le=19)]
    background_priority: Annotated[int, Field(ge=0, le=99)]
    overrun_sleep_s: Annotated[float, Field(ge=0, le=0.1)]
    lock_memory: bool


class SceneConfig(_C):
    rate_hz: Annotated[float, Field(gt=0, le=240)]
    congested_rate_hz: Annotated[float, Field(gt=0, le=240)]
    image_rate_hz: Annotated[float, Field(gt=0, le=30)]


class StreamsConfig(_C):
    observer_frame_rate_hz: Annotated[float, Field(gt=0, le=240)]
    overlay_rate_hz: Annotated[float, Field(gt=0, le=240)]


class WatchdogConfig(_C):
    teleop_timeout_s: Pos
    teleop_release_hold_s: Pos
    bridge_silence_s: Pos
    tracking_error_max_m: Pos
    tracking_error_time_s: Pos
    web_silence_s: Pos
    web_busy_silence_s: Pos

    @model_validator(mode="after")
    def _busy_not_shorter(self) -> WatchdogConfig:
        if self.web_busy_silence_s < self.web_silence_s:
            raise ValueError("web_busy_silence_s must be at least web_silence_s")
        return self


class LinkConfig(_C):
    heartbeat_period_s: Pos
    heartbeat_priority: Annotated[int, Field(ge=0, le=99)]
    event_loop_stall_s: Pos
    controller_silence_s: Pos
    request_timeout_s: Pos
    publish_queue: Annotated[int, Field(ge=1, le=1000)]
    web_restarts_per_minute: Annotated[int, Field(ge=0, le=100)]
    web_stop_s: Pos
    controller_stop_s: Pos
    stop_report_s: Pos


class AccessConfig(_C):
    token_bytes: Annotated[int, Field(ge=16, le=128)]
    allowed_hosts: Annotated[
        list[Annotated[str, Field(min_length=1, max_length=253)]], Field(max_length=64)
    ]
    rate_limit_per_s: Pos
    rate_burst: Annotated[int, Field(ge=1)]
    refusal_summary_s: Pos
    header_timeout_s: Pos
    max_connections: Annotated[int, Field(ge=16, le=100_000)]
    max_per_address: Annotated[int, Field(ge=1, le=100_000)]
    listen_backlog: Annotated[int, Field(ge=16, le=65_535)]


class ConsoleConfig(_C):
    servo: ServoConfig  # the tick's rate and its watchdogs: servo/servo.toml
    loop: LoopConfig
    scene: SceneConfig
    streams: StreamsConfig
    watchdogs: WatchdogConfig
    access: AccessConfig
    link: LinkConfig


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out


def load_console_config(path: str | Path | None = None) -> ConsoleConfig:
    data = {"servo": servo_defaults(), **tomllib.loads(DEFAULTS.read_text())}
    source = str(DEFAULTS)
    if path is not None:
        p = Path(path)
        try:
            data = _merge(data, tomllib.loads(p.read_text()))
        except (OSError, tomllib.TOMLDecodeError) as err:
            raise ValueError(f"{p}: {err}") from None
        source = str(p)
    try:
        return ConsoleConfig.model_validate(data)
    except ValidationError as err:
        raise ValueError(f"{source}: {format_validation_error(err)}") from None

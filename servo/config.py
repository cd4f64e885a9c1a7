"""The servo tick's settings: ``servo.toml`` (the documented defaults, their one home),
validated by pydantic; an unknown key or a bad value names itself."""

from __future__ import annotations

import functools
import tomllib
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from robot.params import format_validation_error

DEFAULTS = Path(__file__).with_name("servo.toml")
Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class _C(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TickConfig(_C):
    rate_hz: Annotated[float, Field(gt=0, le=1000, allow_inf_nan=False)]


class ServoWatchdogConfig(_C):
    camera_max_age_periods: Pos
    camera_stale_max: Annotated[int, Field(ge=1)]
    target_lost_frames: Annotated[int, Field(ge=0)]
    solver_failures_max: Annotated[int, Field(ge=1)]
    limit_hold_s: Pos
    limit_push_min_m: Pos


class AnatomyConfig(_C):
    wall_slow_mm: Pos
    wall_margin_mm: Pos
    sheath_press_mm: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]
    sheath_plan_mm: Annotated[float, Field(ge=-1, le=1, allow_inf_nan=False)]
    sheath_creep_mm: Annotated[float, Field(ge=0, le=0.1, allow_inf_nan=False)]
    retract_clear_mm: Pos
    retract_speed: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)]
    trail_spacing_mm: Pos
    trail_points: Annotated[int, Field(ge=2, le=1_000_000)]

    @model_validator(mode="after")
    def _margin_inside_slowing(self) -> AnatomyConfig:
        if self.wall_margin_mm >= self.wall_slow_mm:
            raise ValueError("wall_margin_mm must be below wall_slow_mm")
        if self.sheath_plan_mm <= -self.sheath_press_mm:
            raise ValueError("sheath_plan_mm must be above -sheath_press_mm (the sheath's stop)")
        if self.retract_clear_mm <= self.wall_margin_mm:
            raise ValueError("retract_clear_mm must be above wall_margin_mm")
        return self


class PlayIdentificationConfig(_C):
    candidates_max_mm: Annotated[float, Field(gt=0, le=5, allow_inf_nan=False)]
    candidates_step_mm: Annotated[float, Field(gt=0, le=5, allow_inf_nan=False)]
    window_s: Annotated[float, Field(gt=0, le=60, allow_inf_nan=False)]
    max_lag_frames: Annotated[int, Field(ge=0, le=30)]
    max_gap_frames: Annotated[int, Field(ge=1, le=30)]
    keep_prior_within: Annotated[float, Field(ge=1, le=100, allow_inf_nan=False)]
    huber_k: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)]

    @model_validator(mode="after")
    def _a_grid(self) -> PlayIdentificationConfig:
        if self.candidates_max_mm / self.candidates_step_mm > 400:
            raise ValueError("candidates_step_mm gives more than 400 candidates")
        return self

    def candidates_mm(self) -> np.ndarray:
        """The candidate plays [mm]: 0 to ``candidates_max_mm`` in ``candidates_step_mm``."""
        n = int(np.floor(self.candidates_max_mm / self.candidates_step_mm + 1e-9))
        return np.round(np.arange(n + 1) * self.candidates_step_mm, 6)

    def window_frames(self, period_s: float) -> int:
        return max(2, round(self.window_s / period_s))


class SettleConfig(_C):
    enter_px: Pos
    leave_px: Pos
    frames: Annotated[int, Field(ge=1, le=300)]
    still_mm: Pos

    @model_validator(mode="after")
    def _hysteresis(self) -> SettleConfig:
        if self.leave_px < self.enter_px:
            raise ValueError("leave_px must be at least enter_px")
        return self


class ShortfallConfig(_C):
    hold_s: Pos
    min_error_px: Pos
    closing_px_s: Pos


class ServoConfig(_C):
    tick: TickConfig
    watchdogs: ServoWatchdogConfig
    settle: SettleConfig
    shortfall: ShortfallConfig
    anatomy: AnatomyConfig
    play_identification: PlayIdentificationConfig

    @property
    def period_s(self) -> float:
        """One tick: one camera frame [s]."""
        return 1.0 / self.tick.rate_hz


def servo_defaults() -> dict[str, Any]:
    """servo.toml as a table (the console merges its overrides over it)."""
    return tomllib.loads(DEFAULTS.read_text())


@functools.cache
def default_servo_config() -> ServoConfig:
    return load_servo_config()


def load_servo_config(data: dict[str, Any] | None = None) -> ServoConfig:
    try:
        return ServoConfig.model_validate(servo_defaults() if data is None else data)
    except ValidationError as err:
        raise ValueError(f"{DEFAULTS}: {format_validation_error(err)}") from None

"""``bench --robustness``: the plant's effects at the ends of their ranges (robustness.toml).

A *case* is a set of plant overrides. The cases are the default plant, each effect at its low
and at its high end (the others at their defaults), and, per scenario, every effect at the end
that was worse for that scenario's headline figure (``worst_case``). ``FLOORS`` are what the MPC
must hold on every case, on the worst seed (issue 14's point 3); ``judge`` says which fail.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from robot.params import format_validation_error, read_toml
from robot.plant import load_plant_config
from servo.scenarios.schema import ScenarioError

RANGES = Path(__file__).with_name("robustness.toml")
DEFAULT = "default plant"
ALL_WORST = "all at their worst"


class Effect(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: Annotated[str, Field(min_length=1, max_length=40)]
    key: Annotated[str, Field(pattern=r"^[a-z_]+\.[A-Za-z_0-9]+$")]  # table.key of plant.toml
    low: float
    high: float
    source: str

    @model_validator(mode="after")
    def _a_range_of_a_real_key(self) -> Effect:
        if not self.low < self.high:
            raise ValueError(f"{self.name}: low {self.low} is not below high {self.high}")
        for end in (self.low, self.high):  # the plant's own validation names a bad value
            load_plant_config().with_overrides(self.override(end), f"robustness {self.name}")
        return self

    def override(self, value: float) -> dict[str, Any]:
        table, key = self.key.split(".")
        return {table: {key: value}}


class Ranges(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    effect: Annotated[list[Effect], Field(min_length=1, max_length=30)]


@functools.cache
def load_ranges(path: Path = RANGES) -> tuple[Effect, ...]:
    try:
        return tuple(Ranges.model_validate(read_toml(path)).effect)
    except (ValidationError, ValueError) as err:
        text = format_validation_error(err) if isinstance(err, ValidationError) else str(err)
        raise ScenarioError(f"{path.name}: {text}") from None


@dataclass(frozen=True)
class Case:
    label: str
    plant: dict[str, Any]  # overrides of robot/plant.toml

    @property
    def point(self) -> dict[str, float]:
        """The case as a sweep point: ``{"plant.backlash.play_mm": 0.3, ...}``."""
        return {
            f"plant.{table}.{key}": value
            for table, values in self.plant.items()
            for key, value in values.items()
        }


def single_cases(effects: tuple[Effect, ...]) -> list[Case]:
    """The default plant, then each effect at its low and high end alone."""
    cases = [Case(DEFAULT, {})]
    for e in effects:
        for end in (e.low, e.high):
            cases.append(Case(f"{e.name} {end:g}", e.override(end)))
    return cases


# the figure each experiment is judged by (larger is worse), and the floors the MPC must
# hold on the worst seed, in every case; "default" floors hold on the default plant only
HEADLINE = {
    "static": "terminal_error_px",
    "dynamic": "sd_after_capture_px",
    "cair": "rmse_worst_path_px",
    "biopsy": "recovery_steps",
}
FLOORS: dict[str, dict[str, float]] = {
    "static": {"terminal_error_px": 1.0, "time_s": 1.0},
    "dynamic": {"sd_after_capture_px": 3.0, "capture_s": 1.0},
    "cair": {"rmse_worst_path_px": 3.0},
    "biopsy": {"recovery_steps": 3.0, "max_error_px": 35.0},
}
DEFAULT_FLOORS = {"cair": {"rmse_worst_path_px": 2.0}}
SAFETY = ("limit_violation_mm", "out_of_bounds_frames", "alarms")  # must be zero everywhere


def headline(metrics: dict[str, float], scenario: str) -> float:
    key = HEADLINE.get(scenario)
    value = metrics.get(key, math.nan) if key else math.nan
    return math.inf if math.isnan(value) else value  # never recovered: the worst there is


def worst_case(
    effects: tuple[Effect, ...], scenario: str, worst_of: dict[str, dict[str, float]]
) -> Case:
    """Every effect at the end that gave ``scenario`` the worse headline figure;
    ``worst_of``: case label -> the MPC's worst-seed metrics of that case."""
    plant: dict[str, Any] = {}
    for e in effects:
        low, high = (headline(worst_of[f"{e.name} {v:g}"], scenario) for v in (e.low, e.high))
        for table, values in e.override(e.high if high >= low else e.low).items():
            plant.setdefault(table, {}).update(values)
    return Case(ALL_WORST, plant)


def judge(scenario: str, case: str, mpc: dict[str, float], ibvs: dict[str, float] | None):
    """The floors this case misses, in words (empty: it holds)."""
    misses = []
    floors = {**FLOORS.get(scenario, {})}
    if case == DEFAULT:
        floors |= DEFAULT_FLOORS.get(scenario, {})
    for key, bound in floors.items():
        value = mpc.get(key, math.nan)
        if not value <= bound:  # NaN (never captured, never recovered) misses too
            misses.append(f"{key} {value:.2f} > {bound:g}")
    for key in SAFETY:
        if mpc.get(key, 0.0) > 0:
            misses.append(f"{key} {mpc[key]:g}")
    if ibvs is not None and headline(mpc, scenario) > headline(ibvs, scenario):
        misses.append(f"IBVS better on {HEADLINE.get(scenario)}")
    return misses

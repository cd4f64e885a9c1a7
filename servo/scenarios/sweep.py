"""``bench --sweep FILE``: many bench runs over scenario keys, controllers and seeds.

A sweep file (TOML) names the scenarios, controllers and seeds, and one design: a ``[grid]``
(every combination of the listed values), a ``[random]`` sample (``n`` points, each key uniform
in its ``[low, high]``, drawn from the sample's own ``seed``) or ``[[points]]``, each point's
values listed (``bench --robustness`` is such a sweep, built in code). A key is a dotted path
into the scenario's own keys (``plant.actuators.lag_time_constant_ms``, ``capture_px``, ...);
each run's scenario is validated like a scenario file, so a bad key or value is an error that
names it.

A run is one scenario, one point, one controller and one seed: its ``run_id`` is a digest of
exactly that (and the trial length), so a result file per run makes a sweep resumable and a
changed sweep reuses the runs it shares with the old one.
"""

from __future__ import annotations

import hashlib
import itertools
import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from robot.params import format_validation_error, load, read_toml
from robot.plant import load_plant_config
from robot.plant.config import deep_merge
from servo.scenarios.bench import run_scenario
from servo.scenarios.schema import ScenarioError, load_scenario, scenario_from_dict

# a list: a vector key (desired_px); a list of lists: a key of points (patches_px)
Value = bool | int | float | str | list[float] | list[list[float]]
RUNS_MAX = 10_000


class RandomSample(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    n: Annotated[int, Field(ge=1, le=RUNS_MAX)]
    seed: Annotated[int, Field(ge=0)] = 0
    ranges: dict[str, tuple[float, float]]  # dotted key -> [low, high]

    @model_validator(mode="after")
    def _ranges_ordered(self) -> RandomSample:
        for key, (low, high) in self.ranges.items():
            if not low <= high:
                raise ValueError(f"random.{key}: low {low} is above high {high}")
        return self


class Sweep(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{1,60}$")]
    scenarios: Annotated[list[str], Field(min_length=1, max_length=20)]
    controllers: Annotated[list[str], Field(min_length=1)] = ["mpc"]
    seeds: Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=1)] = [0]
    short_s: Annotated[float, Field(gt=0)] | None = None  # every trial cut to this long
    grid: dict[str, Annotated[list[Value], Field(min_length=1)]] = {}
    random: RandomSample | None = None
    points_listed: Annotated[
        list[dict[str, Value]], Field(alias="points", max_length=RUNS_MAX)
    ] = []

    @model_validator(mode="after")
    def _one_design(self) -> Sweep:
        if sum(map(bool, (self.grid, self.random is not None, self.points_listed))) > 1:
            raise ValueError("a sweep has one of a [grid], a [random] sample or [[points]]")
        bad = sorted(set(self.controllers) - {"mpc", "ibvs"})
        if bad:
            raise ValueError(f"controllers: {bad} (mpc, ibvs)")
        return self

    def points(self) -> list[dict[str, Value]]:
        """The swept values of each point (one empty point: no design)."""
        if self.points_listed:
            return list(self.points_listed)
        if self.random is not None:
            rng = np.random.default_rng(self.random.seed)
            keys = sorted(self.random.ranges)
            lows, highs = (np.array([self.random.ranges[k][i] for k in keys]) for i in (0, 1))
            draws = rng.uniform(lows, highs, size=(self.random.n, len(keys)))
            return [dict(zip(keys, map(float, row), strict=True)) for row in draws]
        keys = list(self.grid)
        return [
            dict(zip(keys, combo, strict=True)) for combo in itertools.product(*self.grid.values())
        ]


@dataclass(frozen=True)
class Run:
    scenario: str
    point: dict[str, Value]
    controller: str
    seed: int
    short_s: float | None
    params_sha: str = ""  # the device parameter file's digest ("": robot/params.toml)

    @property
    def run_id(self) -> str:
        text = json.dumps(asdict(self), sort_keys=True)
        return (
            f"{self.scenario}-{self.controller}-s{self.seed}-"
            + hashlib.sha1(text.encode()).hexdigest()[:10]
        )


def with_params(runs: list[Run], params_path: str | Path | None) -> list[Run]:
    """``runs`` with another device parameter file than the shipped one: their ids change,
    so that results made with one file are never taken for another's."""
    if params_path is None:
        return runs
    try:
        sha = hashlib.sha1(Path(params_path).read_bytes()).hexdigest()[:10]
    except OSError as err:
        raise ScenarioError(f"--params {params_path}: {err.strerror}") from None
    return [replace(r, params_sha=sha) for r in runs]


def nested(point: dict[str, Value]) -> dict[str, Any]:
    """``{"plant.backlash.play_mm": 0.2}`` -> ``{"plant": {"backlash": {"play_mm": 0.2}}}``."""
    out: dict[str, Any] = {}
    for dotted, value in point.items():
        *tables, key = dotted.split(".")
        node = out
        for t in tables:
            node = node.setdefault(t, {})
        node[key] = value
    return out


def load_sweep(path: str | Path) -> Sweep:
    """The sweep in ``path``, each of its points checked against its scenarios."""
    path = Path(path)
    try:
        data = read_toml(path)
        if isinstance(data.get("random"), dict):  # [random] n, seed, then key = [low, high]
            r = dict(data["random"])
            data["random"] = {
                "n": r.pop("n", None),
                "seed": r.pop("seed", 0),
                "ranges": r,
            }
        sweep = Sweep.model_validate(data)
    except (ValidationError, ValueError, OSError) as err:
        text = format_validation_error(err) if isinstance(err, ValidationError) else str(err)
        raise ScenarioError(f"{path.name}: {text}") from None
    check_runs(expand(sweep), path.name)
    return sweep


def check_runs(runs: list[Run], source: str) -> None:
    """Every distinct (scenario, point) of ``runs`` validated, before any of them runs: a bad
    key or value is one error that names ``source``, the point and the key."""
    if len(runs) > RUNS_MAX:
        raise ScenarioError(f"{source}: {len(runs)} runs, over {RUNS_MAX}")
    for run in {(r.scenario, json.dumps(r.point, sort_keys=True)): r for r in runs}.values():
        where = f"{source}: {run.scenario} at {run.point}"
        try:
            scenario = scenario_of(run, where)  # names a bad key or value ...
            load_plant_config().with_overrides(scenario.plant, where)  # ... the plant's too
        except ValueError as err:  # ParamsError, and the plant's own
            text = str(err)
            raise ScenarioError(text if text.startswith(source) else f"{where}: {text}") from None


def expand(sweep: Sweep) -> list[Run]:
    return [
        Run(name, point, ctrl, seed, sweep.short_s)
        for name in sweep.scenarios
        for point in sweep.points()
        for ctrl in sweep.controllers
        for seed in sweep.seeds
    ]


def scenario_of(run: Run, source: str = "sweep point"):
    base = load_scenario(run.scenario).model_dump()
    return scenario_from_dict(deep_merge(base, nested(run.point)), source)


@dataclass(frozen=True)
class RunResult:
    """What a run leaves: the bench's metrics, as ``bench --json`` gives them per seed, and
    what paused SERVO on its trials (``ScenarioResult.alarm_records``)."""

    metrics: dict[str, float]
    alarms: list[dict[str, object]]


def run_one(run: Run, params_path: str | None = None) -> RunResult:
    result = run_scenario(
        scenario_of(run), load(params_path), run.controller, run.seed, None, run.short_s
    )
    return RunResult(result.metrics, result.alarm_records())

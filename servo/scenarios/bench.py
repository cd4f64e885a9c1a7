"""Run a scenario's trials with one controller and one seed, and sum them up."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from robot.params import RobotParams
from servo.camera.model import default_camera
from servo.config import ServoConfig
from servo.scenarios import metrics as M
from servo.scenarios.calibration import identify_sheath_play
from servo.scenarios.runner import Trace, Trial
from servo.scenarios.schema import Scenario
from servo.scenarios.world import check_goals, check_targets


class TrialObserver(Protocol):
    """Sees every frame of a trial (``Trial.observer``); closed when the trial ends."""

    def __call__(self, *args: object) -> None: ...

    def close(self) -> None: ...


# breaches and safety: the summary reports the worst trial, never an average that hides one
WORST_OF_TRIALS = (
    "limit_violation_mm",
    "out_of_bounds_frames",
    "lost_frames",
    "stale_frames",
    "alarms",
    "held_short_s",
    "settled_drive_travel_mm_per_s",
)


@dataclass
class ScenarioResult:
    scenario: str
    controller: str
    jacobian: str
    seed: int
    metrics: dict[str, float]
    traces: dict[str, Trace] = field(default_factory=dict, repr=False)

    def alarms(self) -> list[tuple[str, float, str]]:
        """Why SERVO paused, trial by trial: (trial, t [s], the watchdog's words)."""
        return [(label, t, text) for label, tr in self.traces.items() for t, text in tr.alarms]

    def alarm_records(self) -> list[dict[str, object]]:
        """The same as JSON records (``bench --json``'s and a sweep's result file's)."""
        return [{"trial": a, "t_s": t, "text": w} for a, t, w in self.alarms()]


def run_scenario(
    scenario: Scenario,
    params: RobotParams,
    controller: str | None = None,
    seed: int = 0,
    jacobian: str | None = None,
    duration_s: float | None = None,
    max_trials: int | None = None,
    recorders: Callable[[str, Trial], TrialObserver] | None = None,
    wall_clock: bool = False,
    config: ServoConfig | None = None,
) -> ScenarioResult:
    """All trials of ``scenario`` (six markers, a trial per path, ...); ``duration_s`` and
    ``max_trials`` shorten it (the test suite's short form). With ``recorders`` (label, trial)
    -> an observer, e.g. ``sessions.bench_record.recorders_in(DIR, ...)``, each trial
    is recorded there as a session (replayable in the console). ``wall_clock``: judge solves
    late by the measured time (the default charges a simulated compute time: runner.py).
    ``config``: the servo tick's settings (its rate, its watchdogs; default servo.toml's).
    With ``[calibration] play = "identified"`` each trial first runs the play calibration on
    its plant (servo/scenarios/calibration.py), compensates the sheath's play found there and
    reports it (``identified_sheath_play_mm``)."""
    check_targets(scenario, params)
    check_goals(scenario, default_camera())
    ctrl = controller or scenario.controller.kind
    upd = jacobian or scenario.jacobian.update
    trials: list[tuple[str, int | None, str | None, tuple[float, float] | None]] = []
    if scenario.trajectory is not None:
        trials = [(f"path {x}", scenario.targets[0], x, None) for x in scenario.trajectory.paths]
    else:
        trials = [(f"marker {t}", t, None, None) for t in scenario.targets]
        for x, y in scenario.patches_px:
            trials.append((f"patch ({x:g}, {y:g})", None, None, (x, y)))
    trials = trials[:max_trials] if max_trials else trials
    traces: dict[str, Trace] = {}
    per: list[dict[str, float]] = []
    identify = scenario.calibration.play == "identified"
    for i, (label, target, letter, patch) in enumerate(trials):
        plant_seed = seed * 100 + i
        trial_params, found = params, None
        if identify:
            trial_params, found = identify_sheath_play(scenario, params, plant_seed, config)
        trial = Trial(scenario, trial_params, target, letter, ctrl, plant_seed, upd)
        if config is not None:  # the tick's rate and watchdogs (default: servo.toml's)
            trial.config = config
        trial.wall_clock, trial.patch_px = wall_clock, patch
        recorder = None if recorders is None else recorders(label, trial)
        trial.observer = recorder
        try:
            tr = trial.run(duration_s)
        finally:
            if recorder is not None:
                recorder.close()
        traces[label] = tr
        if patch is not None:
            m = M.markerless_metrics(tr, scenario.capture_px)
        elif scenario.board == "static_circle":
            m = M.static_metrics(tr, scenario.capture_px)
        elif scenario.motion is not None:
            m = M.dynamic_metrics(tr)
        elif scenario.trajectory is not None:
            m = {f"rmse_{letter}_px": M.cair_metrics(tr)["rmse_px"]}
        else:
            m = M.biopsy_metrics(tr, scenario.disturbances)
        if identify:  # NaN: not told, the device's value used
            m["identified_sheath_play_mm"] = float("nan") if found is None else found.play_mm
        per.append({**m, **M.safety_metrics(tr)})
    summary = summarise_trials(per, duration_s or scenario.duration_s)
    if scenario.trajectory is not None:  # the worst path: what the floors judge (NaN: one lost)
        paths = [
            summary[k] for k in (f"rmse_{x}_px" for x in scenario.trajectory.paths) if k in summary
        ]
        summary["rmse_worst_path_px"] = float(np.max(paths))
    return ScenarioResult(scenario.name, ctrl, upd, seed, summary, traces)


# figures a trial may lack without having failed (no solve ran, no play was told): their
# scenario value is the mean of the trials that have one
MEAN_OF_MEASURED = frozenset({"solve_median_ms", "realtime_factor", "identified_sheath_play_mm"})


def summarise_trials(per: list[dict[str, float]], duration_s: float) -> dict[str, float]:
    """A scenario's figures from its trials' (a marker, a letter or a patch each). Breaches:
    the worst trial. Times to capture: the mean, a trial never captured counted at the full
    duration. Every other figure: the mean over *all* the trials that report it, so a trial
    that could not measure it (NaN: its target never seen or lost, never captured) makes the
    scenario's figure NaN too; averaging the others would report, say, the terminal error of
    the one marker of six that was seen as the board's."""
    summary: dict[str, float] = {}
    for k in sorted({k for m in per for k in m}):
        vals = np.array([m[k] for m in per if k in m], float)
        if k in WORST_OF_TRIALS or k.startswith(("disturbance_", "over_mpe", "longest_", "max_")):
            summary[k] = float(np.max(vals))  # the worst trial (NaN: one never recovered)
        elif k in ("time_s", "patch_time_s"):  # never captured: the full duration
            summary[k] = float(np.mean(np.nan_to_num(vals, nan=duration_s)))
        elif k in MEAN_OF_MEASURED:
            summary[k] = float(np.nanmean(vals)) if np.isfinite(vals).any() else float("nan")
        else:
            summary[k] = float(np.mean(vals))
    return summary


# the metrics where more is better; for every other one a larger value (or NaN: never
# captured, never recovered) is the worse
HIGHER_IS_BETTER = frozenset({"realtime_factor"})


@dataclass(frozen=True)
class OverSeeds:
    """One scenario, controller and Jacobian update over its seeds: per metric the median
    (of the seeds that have a value), the worst seed's value and that seed."""

    median: dict[str, float]
    worst: dict[str, float]
    worst_seed: dict[str, int]


def over_seeds(results: list[ScenarioResult]) -> OverSeeds:
    keys = sorted({k for r in results for k in r.metrics})
    seeds = np.array([r.seed for r in results])
    median, worst, worst_seed = {}, {}, {}
    for k in keys:
        vals = np.array([r.metrics.get(k, np.nan) for r in results], float)
        finite = np.isfinite(vals)
        median[k] = float(np.median(vals[finite])) if finite.any() else float("nan")
        sign = -1.0 if k in HIGHER_IS_BETTER else 1.0
        i = int(np.argmax(np.where(finite, sign * vals, np.inf)))  # NaN: the worst there is
        worst[k], worst_seed[k] = float(vals[i]), int(seeds[i])
    return OverSeeds(median, worst, worst_seed)

"""A bench figure a trial could not measure is not averaged away: a target never seen makes
its scenario's figure NaN, a path the servo stopped on has no RMSE, and the report says
which watchdog paused which trial."""

from __future__ import annotations

import numpy as np
import pytest

from app.commands.bench import alarm_lines
from robot.params import RobotParams
from servo.scenarios import metrics as M
from servo.scenarios.bench import run_scenario, summarise_trials
from servo.scenarios.runner import Trace
from servo.scenarios.schema import load_scenario, scenario_from_dict

NAN = float("nan")


def test_a_trial_that_measured_nothing_makes_the_scenario_s_figure_nan() -> None:
    seen = {"terminal_error_px": 0.1, "time_s": 0.5, "solve_median_ms": 0.3, "alarms": 0.0}
    never = {"terminal_error_px": NAN, "time_s": NAN, "solve_median_ms": NAN, "alarms": 1.0}
    summary = summarise_trials([seen, seen, never], duration_s=12.0)
    assert np.isnan(summary["terminal_error_px"])  # not 0.1: one marker of three never seen
    assert summary["time_s"] == pytest.approx((0.5 + 0.5 + 12.0) / 3)  # counted at the end
    assert summary["solve_median_ms"] == pytest.approx(0.3)  # a timing: of the solves there were
    assert summary["alarms"] == 1.0  # the worst trial
    assert summarise_trials([seen, seen], 12.0)["terminal_error_px"] == pytest.approx(0.1)


def _path_trace(status: list[str], error_px: list[float]) -> Trace:
    tr = Trace(period_s=1 / 30)
    tr.status, tr.error_px, tr.following = status, error_px, [True] * len(status)
    return tr


def test_a_path_the_servo_stopped_on_has_no_rmse() -> None:
    missed_once = _path_trace(["ok"] * 10 + ["lost"] + ["ok"] * 9, [1.0] * 10 + [NAN] + [1.0] * 9)
    assert M.cair_metrics(missed_once)["rmse_px"] == pytest.approx(1.0)  # a detector miss
    stopped = _path_trace(["ok"] * 10 + ["lost"] * 6 + ["paused"] * 4, [1.0] * 10 + [NAN] * 10)
    assert np.isnan(M.cair_metrics(stopped)["rmse_px"])  # not 1.0: half the path not followed


def test_tags_too_small_to_see_give_nan_and_the_report_says_why(params: RobotParams) -> None:
    """1.5 mm tags 40 mm away are ~10 px across: no detector reads them, and the bench
    says so (a NaN, and the watchdog's words), rather than a figure from nothing."""
    static = load_scenario("static").model_dump()
    board = {"distance_mm": 40.0, "tag_size_mm": 1.5, "circle_radius_mm": 8.0}
    far = scenario_from_dict({**static, "name": "far", "board_layout": board})
    res = run_scenario(far, params, "mpc", seed=0, duration_s=1.0, max_trials=2)
    assert np.isnan(res.metrics["terminal_error_px"]) and res.metrics["alarms"] == 1.0
    assert [(trial, text) for trial, _, text in res.alarms()] == [
        ("marker 0", "target lost for more than 5 frames"),
        ("marker 1", "target lost for more than 5 frames"),
    ]
    row = {
        "controller": "mpc",
        "per_seed": [
            {"seed": 0, "alarms": [{"trial": a, "t_s": t, "text": w} for a, t, w in res.alarms()]}
        ],
    }
    assert alarm_lines([row]) == [
        "alarm (mpc, seed 0): marker 0: target lost for more than 5 frames",
        "alarm (mpc, seed 0): marker 1: target lost for more than 5 frames",
    ]

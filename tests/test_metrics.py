"""The bench's metrics on hand-made traces whose answers are known: breaches after capture
are counted over the whole run, every disturbance gets its own recovery, and a target that is
not on the board is refused."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from robot.params import RobotParams
from servo.scenarios import metrics as M
from servo.scenarios.bench import run_scenario
from servo.scenarios.runner import Trace
from servo.scenarios.schema import ScenarioError, load_scenario, scenario_from_dict

DT = 1 / 30


def trace_of(error_px: list[float], disturbed: list[bool] | None = None) -> Trace:
    tr = Trace(period_s=DT)
    tr.error_px = list(map(float, error_px))
    tr.t = list(np.arange(len(error_px)) * DT)
    tr.disturbed = disturbed or [False] * len(error_px)
    return tr


def test_breaches_at_every_reversal_are_counted_after_capture() -> None:
    # captured at frame 10; then over the MPE for 5 frames at each of three "reversals", and
    # calm (2 px) at the end: the last seconds alone would look steady
    err = [100.0] * 10 + ([2.0] * 40 + [45.0] * 5) * 3 + [2.0] * 90
    m = M.dynamic_metrics(trace_of(err))
    assert m["capture_s"] == pytest.approx(10 * DT)
    assert m["over_mpe_frames"] == 15 and m["longest_over_mpe_frames"] == 5
    assert m["over_mpe_s"] == pytest.approx(15 * DT)
    assert m["max_after_capture_px"] == 45.0
    after = np.array(err[10:])
    assert m["sd_after_capture_px"] == pytest.approx(after.std())
    assert m["rmse_after_capture_px"] == pytest.approx(np.sqrt(np.mean(after**2)))


def test_a_settled_servo_s_drive_travel_is_counted() -> None:
    """Still in the image, busy in the drives: one drive going 0.1 mm there and back, a frame
    each way, is 3 mm/s at 30 Hz; drives at rest are 0."""
    n = round(1 / DT)
    tr = trace_of([0.1] * 2 * n)
    q = np.zeros((2 * n, 8))
    tr.q = list(q)
    assert M.static_metrics(tr, 3.0)["settled_drive_travel_mm_per_s"] == 0.0
    q[1::2, 2] = 0.1e-3
    tr.q = list(q)
    assert M.static_metrics(tr, 3.0)["settled_drive_travel_mm_per_s"] == pytest.approx(3.0)
    assert np.isnan(M.static_metrics(trace_of([0.1] * n), 3.0)["settled_drive_travel_mm_per_s"])


def test_a_lost_target_after_capture_counts_as_over() -> None:
    m = M.dynamic_metrics(trace_of([50.0, 5.0, np.nan, np.nan, 5.0]))
    assert m["over_mpe_frames"] == 2 and m["longest_over_mpe_frames"] == 2


def with_status(tr: Trace, status: list[str]) -> Trace:
    tr.status = status
    return tr


def test_a_frame_lost_on_its_way_holds_the_last_judgement_a_lost_target_does_not() -> None:
    """No new frame (dropped on the way: "repeat"; too late: "stale") says nothing about the
    target: it holds the frame before's error. A frame searched and the target not found
    ("lost") counts as over the MPE."""
    nan = np.nan
    err = [50.0, 5.0, 6.0, nan, nan, 7.0, 40.0, nan, 5.0, nan]
    status = ["servo"] * 3 + ["repeat", "stale"] + ["servo"] * 2 + ["repeat", "servo", "lost"]
    m = M.dynamic_metrics(with_status(trace_of(err), status))
    # over: the 40 px frame, the repeat that holds it, the lost one
    assert m["over_mpe_frames"] == 3 and m["longest_over_mpe_frames"] == 2
    assert m["max_after_capture_px"] == np.inf  # the lost frame
    seen = np.array([5.0, 6.0, 7.0, 40.0, 5.0])  # each frame once, the held ones not again
    assert m["sd_after_capture_px"] == pytest.approx(seen.std())
    # the same trace, every NaN counted as lost (no statuses): five frames over
    assert M.dynamic_metrics(trace_of(err))["over_mpe_frames"] == 5


def test_a_settled_board_with_frames_dropped_on_the_way_has_settled() -> None:
    n = round(1 / DT)
    err = [40.0] * 12 + [0.2] * (3 * n)
    status = ["servo"] * len(err)
    for k in range(20, len(err), 7):  # a frame in seven dropped, to the last second
        err[k], status[k] = np.nan, "repeat"
    m = M.static_metrics(with_status(trace_of(err), status), 3.0)
    assert m["time_s"] == pytest.approx(12 * DT)
    assert m["terminal_error_px"] == pytest.approx(0.2)
    # counted as a lost target, the last dropped frame would set the time
    assert M.static_metrics(trace_of(err), 3.0)["time_s"] > 2.9


def test_a_disturbance_with_a_frame_dropped_on_the_way_is_not_over() -> None:
    err = [5.0] * 30 + [20.0, np.nan, 25.0, 20.0, np.nan] + [5.0] * 25
    status = ["servo"] * 31 + ["repeat", "servo", "servo", "lost"] + ["servo"] * 25
    disturbed = [30 <= k < 40 for k in range(len(err))]
    tr = with_status(trace_of(err, disturbed), status)
    m = M.biopsy_metrics(tr, [Push(30 * DT)])
    # the dropped frame holds 20 px; the lost one (frame 34) is one step over
    assert m["recovery_steps"] == 1 and m["lost_disturbed_frames"] == 1
    assert m["max_error_px"] == 25.0


def test_never_captured() -> None:
    m = M.dynamic_metrics(trace_of([50.0] * 20))
    assert np.isnan(m["capture_s"]) and np.isnan(m["over_mpe_frames"])


@dataclass
class Push:
    start_s: float


def test_each_disturbance_gets_its_own_recovery() -> None:
    # first push at frame 30: over for 4 frames (peak 40); second at frame 90: 14 frames
    err = [5.0] * 30 + [40.0] * 4 + [5.0] * 56 + [60.0] * 14 + [5.0] * 40
    disturbed = [30 <= k < 40 or 90 <= k < 110 for k in range(len(err))]
    m = M.biopsy_metrics(trace_of(err, disturbed), [Push(30 * DT), Push(90 * DT)])
    assert m["disturbance_1_recovery_steps"] == 4 and m["disturbance_1_peak_px"] == 40.0
    assert m["disturbance_2_recovery_steps"] == 14 and m["disturbance_2_peak_px"] == 60.0
    assert m["disturbance_2_back_s"] == pytest.approx(14 * DT)
    assert m["recovery_steps"] == 14  # the worst, not the first
    assert m["max_error_px"] == 60.0


def test_a_disturbance_never_recovered_is_nan_not_zero() -> None:
    err = [5.0] * 30 + [60.0] * 30
    m = M.biopsy_metrics(trace_of(err, [k >= 30 for k in range(60)]), [Push(30 * DT)])
    assert np.isnan(m["recovery_steps"])


def test_targets_not_on_the_board_are_refused(params: RobotParams) -> None:
    scenario = load_scenario("static").model_copy(update={"targets": [0, 41, 42]})
    with pytest.raises(ValueError, match=r"targets \[41, 42\] are not on its"):
        run_scenario(scenario, params, "mpc", duration_s=0.1)


@pytest.mark.parametrize(
    "scenario, update, named",
    [
        ("static", {"desired_px": [560.0, 200.0]}, r"desired_px reaches \(560, 200\) px"),
        ("cair", {"desired_px": [500.0, 355.0]}, r"trajectory path 'R' reaches \(591, 397\) px"),
    ],
)
def test_goals_outside_the_servo_s_reach_are_refused(
    params: RobotParams, scenario: str, update: dict, named: str
) -> None:
    """The output box (eq. outputconstrain) is 154-555 px: a goal past it is an error that
    names it, not a trial whose target is held at the box's edge (or lost at the rim)."""
    sc = load_scenario(scenario).model_copy(update=update)
    with pytest.raises(
        ValueError, match=named + r".*outside the servo's reach: x and y within 154-555"
    ):
        run_scenario(sc, params, "mpc", duration_s=0.1)
    inside = load_scenario("static").model_copy(update={"desired_px": [550.0, 200.0]})
    run_scenario(inside, params, "mpc", duration_s=0.1, max_trials=1)  # within reach: runs


def test_the_worst_seed_is_named_and_a_never_captured_seed_is_the_worst() -> None:
    from servo.scenarios.bench import ScenarioResult, over_seeds

    def result(seed: int, **m: float) -> ScenarioResult:
        return ScenarioResult("static", "mpc", "broyden", seed, m)

    nan = float("nan")
    summary = over_seeds(
        [
            result(100, time_s=0.4, realtime_factor=5.0),
            result(101, time_s=nan, realtime_factor=2.0),  # never captured
            result(102, time_s=0.9, realtime_factor=6.0),
        ]
    )
    assert summary.median["time_s"] == pytest.approx(0.65)  # of the seeds that captured
    assert np.isnan(summary.worst["time_s"]) and summary.worst_seed["time_s"] == 101
    # more is better for the real-time factor: its worst is the smallest
    assert summary.worst["realtime_factor"] == 2.0 and summary.worst_seed["realtime_factor"] == 101


@pytest.mark.parametrize(
    ("text", "seeds"),
    [("3", [0, 1, 2]), ("100-102", [100, 101, 102]), ("7,3,11", [7, 3, 11]), ("5-5", [5])],
)
def test_seeds_on_the_command_line(text: str, seeds: list[int]) -> None:
    from app.commands.bench import parse_seeds

    assert parse_seeds(text) == seeds


@pytest.mark.parametrize("text", ["0", "x", "4-2", "1,1", "-3", "1-100000", "2.5"])
def test_bad_seeds_are_refused(text: str) -> None:
    import argparse

    from app.commands.bench import parse_seeds

    with pytest.raises(argparse.ArgumentTypeError):
        parse_seeds(text)


def test_the_scenario_file_names_its_seeds_and_a_plant_seed_is_an_error() -> None:
    from servo.scenarios.schema import ScenarioError, scenario_from_dict

    base = load_scenario("static").model_dump()
    assert scenario_from_dict({**base, "seeds": [100, 101]}).seeds == [100, 101]
    with pytest.raises(ScenarioError, match="seeds"):
        scenario_from_dict({**base, "plant": {"seed": 3}})
    with pytest.raises(ScenarioError, match="seeds"):
        scenario_from_dict({**base, "seeds": []})


def test_a_markerless_trial_is_judged_by_where_the_point_really_is() -> None:
    """The tracker says 1 px while the tissue point sits 40 px off (it drifted): the figures
    come from the truth, and the drift is reported."""
    n = 90
    tr = trace_of([100.0] * 10 + [1.0] * (n - 10))  # what the tracker measured
    goal = np.array([355.0, 355.0])
    tr.feature = [goal + np.array([1.0, 0.0])] * n
    tr.true_feature = [goal + np.array([40.0, 0.0])] * n
    tr.true_error_px = [100.0] * 10 + [40.0] * (n - 10)
    m = M.markerless_metrics(tr, capture_px=10.0)
    assert m["patch_terminal_error_px"] == pytest.approx(40.0)
    assert np.isnan(m["patch_time_s"])  # never really within 10 px
    assert m["patch_drift_px"] == pytest.approx(39.0)
    # tracked true: captured at frame 10
    tr.true_error_px = list(tr.error_px)
    tr.true_feature = list(tr.feature)
    m = M.markerless_metrics(tr, capture_px=10.0)
    assert m["patch_time_s"] == pytest.approx(10 * DT) and m["patch_drift_px"] == 0.0


def test_the_markerless_scenario_reports_its_patches(params: RobotParams) -> None:
    sc = load_scenario("markerless")
    res = run_scenario(sc, params, "mpc", seed=0, duration_s=3.0, max_trials=1)
    assert list(res.traces) == ["patch (355, 245)"]
    assert res.metrics["patch_terminal_error_px"] < 10.0
    assert res.metrics["patch_drift_px"] < 10.0
    bad = sc.model_dump()
    with pytest.raises(ScenarioError, match="at least one tag id"):
        scenario_from_dict({**bad, "patches_px": []})
    with pytest.raises(ScenarioError, match="patches_px"):
        scenario_from_dict({**bad, "features": "corners"})

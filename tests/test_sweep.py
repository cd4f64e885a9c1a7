"""``bench --sweep``: a sweep file's runs, resumable, on the process pool and on a local Ray
instance started here, with the same numbers."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.commands.bench_sweep import run_sweep
from servo.scenarios.schema import ScenarioError
from servo.scenarios.sweep import check_runs, expand, load_sweep, with_params

pytestmark = pytest.mark.long_file(busy_s=230)  # a local Ray instance and its workers

SWEEP = """
name = "t"
scenarios = ["static"]
controllers = ["mpc"]
seeds = [0, 1]
short_s = 0.4
[grid]
"plant.actuators.lag_time_constant_ms" = [20.0, 50.0]
"desired_px" = [[355.0, 355.0], [330.0, 355.0]]
"""
MEASURED = ("realtime_factor", "solve_median_ms")  # wall-clock figures: machine-dependent


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "sweep.toml"
    path.write_text(text)
    return path


def test_a_grid_and_a_random_sample_expand_to_their_runs(tmp_path) -> None:
    grid = load_sweep(_write(tmp_path, SWEEP))
    runs = expand(grid)
    assert len(runs) == 8 and len({r.run_id for r in runs}) == 8
    sample = load_sweep(
        _write(
            tmp_path,
            'name = "r"\nscenarios = ["static", "dynamic"]\nseeds = [3]\n'
            '[random]\nn = 5\nseed = 7\n"plant.backlash.play_mm" = [0.1, 0.3]\n',
        )
    )
    runs = expand(sample)
    values = [r.point["plant.backlash.play_mm"] for r in runs]
    assert len(runs) == 10 and all(0.1 <= v <= 0.3 for v in values) and len(set(values)) == 5
    assert [r.run_id for r in expand(sample)] == [r.run_id for r in runs]  # drawn, not random


def test_listed_points_expand_to_their_runs_and_a_params_file_changes_the_ids(tmp_path) -> None:
    text = (
        'name = "p"\nscenarios = ["static"]\nseeds = [0]\n'
        '[[points]]\n"plant.backlash.play_mm" = 0.3\n'
        '[[points]]\n"plant.backlash.play_mm" = 0.1\ncapture_px = 5.0\n'
    )
    runs = expand(load_sweep(_write(tmp_path, text)))
    assert [r.point for r in runs] == [
        {"plant.backlash.play_mm": 0.3},
        {"plant.backlash.play_mm": 0.1, "capture_px": 5.0},
    ]
    params = tmp_path / "params.toml"
    params.write_text((Path(__file__).parents[1] / "robot" / "params.toml").read_text())
    other = with_params(runs, params)
    assert {r.run_id for r in other}.isdisjoint(r.run_id for r in runs)
    assert [r.run_id for r in with_params(runs, params)] == [r.run_id for r in other]


@pytest.mark.parametrize(
    ("text", "named"),
    [
        (
            'name = "b"\nscenarios = ["static"]\n[grid]\n"plant.backlash.play_mmm" = [0.1]\n',
            "play_mmm",
        ),
        ('name = "b"\nscenarios = ["static"]\n[grid]\ncapture_px = [-1.0]\n', "capture_px"),
        ('name = "b"\nscenarios = ["nowhere"]\n', "nowhere"),
        ('name = "b"\nscenarios = ["static"]\ncontrollers = ["pid"]\n', "pid"),
        (
            'name = "b"\nscenarios = ["static"]\n[grid]\ncapture_px = [5.0]\n'
            "[[points]]\ncapture_px = 5.0\n",
            "one of a",
        ),
        ('name = "b"\nscenarios = ["static"]\n[[points]]\ncapture_pxx = 5.0\n', "capture_pxx"),
        (
            'name = "b"\nscenarios = ["static"]\n[random]\nn = 2\n"capture_px" = [30.0, 10.0]\n',
            "capture_px",
        ),
    ],
)
def test_a_bad_sweep_is_an_error_that_names_it(tmp_path, text: str, named: str) -> None:
    with pytest.raises((ScenarioError, ValueError), match=named):
        load_sweep(_write(tmp_path, text))


def test_eight_runs_on_the_pool_and_on_a_local_ray_give_the_same_numbers(tmp_path) -> None:
    ray = pytest.importorskip("ray")
    path = _write(tmp_path, SWEEP)
    pool = run_sweep(path, tmp_path / "pool", 2, None, None)
    assert pool["runs"] == pool["ran"] == 8
    again = run_sweep(path, tmp_path / "pool", 2, None, None)
    assert again["ran"] == 0  # resumed: every result file is there
    (tmp_path / "pool" / "runs" / f"{expand(load_sweep(path))[3].run_id}.json").unlink()
    assert run_sweep(path, tmp_path / "pool", 2, None, None)["ran"] == 1

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = run_sweep(path, tmp_path / "ray", 2, "auto", None)
    finally:
        ray.shutdown()
    assert on_ray["ran"] == 8

    def figures(where: str) -> dict:
        out = {}
        for f in sorted((tmp_path / where / "runs").glob("*.json")):
            m = json.loads(f.read_text())["metrics"]
            out[f.name] = {k: v for k, v in m.items() if k not in MEASURED}
        return out

    assert figures("pool") == figures("ray") and len(figures("pool")) == 8
    assert (tmp_path / "ray" / "runs.csv").read_text().count("\n") == 9
    assert (tmp_path / "ray" / "plots" / "static.png").stat().st_size > 1000


SHIPPED_SWEEPS = sorted((Path(__file__).parents[1] / "servo/scenarios/sweeps").glob("*.toml"))


@pytest.mark.parametrize("path", SHIPPED_SWEEPS, ids=lambda p: p.stem)
def test_every_shipped_sweep_file_is_valid(path: Path) -> None:
    """The example and the unseen-case sweeps (docs/servoing.md) load, and every point of
    each is a valid scenario (and plant), checked as ``--sweep`` checks them before a run."""
    runs = expand(load_sweep(path))
    check_runs(runs, path.name)
    assert runs


def test_a_sweep_says_what_paused_its_runs_and_refuses_a_bad_record(tmp_path) -> None:
    """A point whose tags no detector reads (1.5 mm, 40 mm away): its summary row names the
    watchdog that paused each trial, from the run's result file; a result file whose alarms
    are not trial and text is an error naming it, not a traceback."""
    text = (
        'name = "far"\nscenarios = ["static"]\ncontrollers = ["mpc"]\nseeds = [0]\n'
        "short_s = 0.5\n[[points]]\n"
        '"board_layout.distance_mm" = 40.0\n"board_layout.tag_size_mm" = 1.5\n'
    )
    res = run_sweep(_write(tmp_path, text), tmp_path / "out", 1, None, None)
    (row,) = res["summary"]
    assert row["alarms"][0] == "alarm (mpc, seed 0): marker 0: target lost for more than 5 frames"
    assert len(row["alarms"]) == 6  # the six markers, each once
    (record,) = (tmp_path / "out" / "runs").glob("*.json")
    bad = json.loads(record.read_text())
    record.write_text(json.dumps({**bad, "alarms": [{"trial": 3}]}))
    with pytest.raises(ValueError, match=r"not a sweep result \(its alarms"):
        run_sweep(_write(tmp_path, text), tmp_path / "out", 1, None, None)

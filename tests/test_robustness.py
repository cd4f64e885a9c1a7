"""``bench --robustness``: the ranges file, the cases, the worst ends, the floors, the command."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from app.cli import main
from robot.plant import load_plant_config
from servo.scenarios.robustness import (
    ALL_WORST,
    DEFAULT,
    Effect,
    judge,
    load_ranges,
    single_cases,
    worst_case,
)
from servo.scenarios.schema import ScenarioError

ONE_EFFECT = """
[[effect]]
name = "backlash"
key = "backlash.play_mm"
low = 0.1
high = 0.3
source = "test"
"""


def test_the_shipped_ranges_are_plant_keys_and_each_end_is_applied() -> None:
    effects = load_ranges()
    assert len(effects) >= 7
    cases = single_cases(effects)
    assert cases[0].label == DEFAULT and len(cases) == 1 + 2 * len(effects)
    for e, (low, high) in zip(effects, zip(cases[1::2], cases[2::2], strict=True), strict=True):
        table, key = e.key.split(".")
        for case, value in ((low, e.low), (high, e.high)):
            plant = load_plant_config().with_overrides(case.plant)
            assert getattr(getattr(plant, table), key) == value, case


@pytest.mark.parametrize(
    "text, named",
    [
        (ONE_EFFECT.replace("play_mm", "nope"), "nope"),
        (ONE_EFFECT.replace("low = 0.1", "low = 0.5"), "not below high"),
        (ONE_EFFECT.replace("low = 0.1", "low = -1.0"), "play_mm"),
        (ONE_EFFECT + "colour = 1\n", "colour"),
    ],
)
def test_a_bad_ranges_file_names_what_is_wrong(tmp_path: Path, text: str, named: str) -> None:
    path = tmp_path / "ranges.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match=named):
        load_ranges(path)


def test_all_at_their_worst_takes_each_effect_s_worse_end() -> None:
    lag = Effect(name="lag", key="actuators.lag_time_constant_ms", low=20, high=50, source="")
    play = Effect(name="play", key="backlash.play_mm", low=0.1, high=0.3, source="")
    worst_of = {
        "lag 20": {"recovery_steps": 1.0},
        "lag 50": {"recovery_steps": 0.0},  # the low end was the worse one here
        "play 0.1": {"recovery_steps": 2.0},
        "play 0.3": {"recovery_steps": math.nan},  # never recovered: worse than any number
    }
    case = worst_case((lag, play), "biopsy", worst_of)
    assert case.label == ALL_WORST
    assert case.plant == {"actuators": {"lag_time_constant_ms": 20}, "backlash": {"play_mm": 0.3}}


def test_the_floors() -> None:
    good = {"rmse_worst_path_px": 1.8, "limit_violation_mm": 0.0, "alarms": 0.0}
    assert judge("cair", DEFAULT, good, {"rmse_worst_path_px": 15.0}) == []
    assert judge("cair", "lag 50", {**good, "rmse_worst_path_px": 2.5}, None) == []
    assert judge("cair", DEFAULT, {**good, "rmse_worst_path_px": 2.5}, None)  # 2 px on default
    misses = judge("cair", "lag 50", {**good, "alarms": 1.0}, {"rmse_worst_path_px": 1.0})
    assert any("alarms" in m for m in misses) and any("IBVS better" in m for m in misses)
    static = {"terminal_error_px": 0.4, "time_s": math.nan}  # never captured
    assert judge("static", DEFAULT, static, None) == ["time_s nan > 1"]


def test_the_command_runs_both_ends_then_the_worst(tmp_path: Path, capsys) -> None:
    ranges = tmp_path / "ranges.toml"
    ranges.write_text(ONE_EFFECT)
    argv = ["bench", "dynamic", "--robustness", "--ranges", str(ranges), "--seeds", "1"]
    argv += ["--short", "1", "--controller", "mpc", "--jobs", "1", "--json"]
    argv += ["--out", str(tmp_path / "out")]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    cases = [c["case"] for c in out["cases"]]
    assert cases == [DEFAULT, "backlash 0.1", "backlash 0.3", ALL_WORST]
    # with one effect, all at their worst is one of its ends: that run is not run twice
    assert out["runs"] == 4 and out["ran"] == 3
    worst = next(c for c in out["cases"] if c["case"] == ALL_WORST)
    assert worst["plant"]["backlash"]["play_mm"] in (0.1, 0.3)
    assert all(math.isfinite(c["worst_seed"]["mpc"]["sd_after_capture_px"]) for c in out["cases"])
    # a sweep: a result file per run, the CSV, a plot; run again, it reads them all
    assert len(list((tmp_path / "out" / "runs").glob("*.json"))) == 3
    assert (tmp_path / "out" / "runs.csv").read_text().count("\n") == 5
    assert (tmp_path / "out" / "plots" / "dynamic.png").stat().st_size > 1000
    assert main(argv) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["ran"] == 0 and again["cases"] == out["cases"]


@pytest.mark.parametrize(
    "argv, said",
    [
        (["--robustness", "--jacobian", "blend"], "drop --jacobian"),
        (["--ranges", "r.toml"], "--ranges goes with --robustness"),
        (["--out", "x"], "--out go with --sweep or --robustness"),
        (["--robustness", "--sweep", "s.toml"], "one or the other"),
    ],
)
def test_options_that_do_not_go_together_are_refused(argv: list[str], said: str, capsys) -> None:
    assert main(["bench", "static", *argv]) == 2
    err = capsys.readouterr().err
    assert said in err and "Traceback" not in err

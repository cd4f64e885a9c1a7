"""The servo tick's settings have one home (servo/servo.toml): the console's loop, its
watchdogs and the bench's trials all follow it, and an override names what it got wrong."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli import main
from app.console.clock import SimClock
from app.console.config import load_console_config
from app.console.factory import build_console
from robot.params import RobotParams
from servo.config import default_servo_config, load_servo_config, servo_defaults
from servo.scenarios.bench import run_scenario
from servo.scenarios.runner import Trial
from servo.scenarios.schema import load_scenario


def test_a_loop_rate_override_reaches_the_loop_the_watchdogs_and_the_mpc(
    tmp_path: Path, params: RobotParams
) -> None:
    over = tmp_path / "fast.toml"
    over.write_text(
        "[servo.tick]\nrate_hz = 60.0\n[servo.watchdogs]\ntarget_lost_frames = 9\n"
        "camera_stale_max = 5\n"
    )
    config = load_console_config(over)
    loop = build_console(params, load_scenario("static"), config=config, clock=SimClock()).loop
    assert loop.dt == pytest.approx(1 / 60)
    wd = loop.servo_tick.watchdogs
    assert wd.target_lost.max_frames == 9 and wd.camera.max_in_a_row == 5
    assert wd.camera.max_age_s == pytest.approx(config.servo.watchdogs.camera_max_age_periods / 60)
    assert loop.servo.controller.s.frame_s == pytest.approx(1 / 60)  # the reference trajectory


def test_the_bench_follows_the_same_setting(params: RobotParams) -> None:
    data = servo_defaults()
    data["tick"]["rate_hz"] = 15.0
    trial = Trial(load_scenario("static"), params, 0, config=load_servo_config(data))
    trace = trial.run(1.0)
    assert len(trace.t) == 15 and trace.period_s == pytest.approx(1 / 15)
    assert default_servo_config().tick.rate_hz == 30.0  # the documented default


@pytest.mark.parametrize(
    "text, named",
    [
        ("[servo.tick]\nrate_hz = 0\n", "servo.tick.rate_hz"),
        ("[servo.tick]\nrate_hz = 'fast'\n", "servo.tick.rate_hz"),
        ("[servo.watchdogs]\nlimit_hold = 1\n", "servo.watchdogs.limit_hold"),
        ("[loop]\nrate_hz = 30\n", "loop.rate_hz"),  # it moved: no second home
        ("[servo.play_identification]\nkeep_prior_within = 0.5\n", "keep_prior_within"),
        ("[servo.play_identification]\ncandidates_step_mm = 1e-5\n", "play_identification"),
        ("[servo.anatomy]\nsheath_plan_mm = 'near'\n", "servo.anatomy.sheath_plan_mm"),
        ("[servo.anatomy]\nsheath_plan_mm = -0.2\n", "sheath_plan_mm must be above"),
        ("[servo.settle]\nleave_px = 0.1\n", "leave_px must be at least enter_px"),
        ("[servo.settle]\nframes = 0\n", "servo.settle.frames"),
    ],
)
def test_a_bad_override_names_its_key(tmp_path: Path, text: str, named: str) -> None:
    over = tmp_path / "bad.toml"
    over.write_text(text)
    with pytest.raises(ValueError, match=named.replace(".", r"\.")):
        load_console_config(over)


def test_the_bench_runs_the_tick_with_a_console_override_file(
    tmp_path: Path, params: RobotParams, capsys
) -> None:
    """``bench --console-config FILE``: the tick the console would run with that file (e.g. a
    60 Hz camera), and a bad file one line naming the key before any work."""
    fast = tmp_path / "fast.toml"
    fast.write_text("[servo.tick]\nrate_hz = 60.0\n")
    config = load_console_config(fast).servo
    res = run_scenario(
        load_scenario("static"), params, "mpc", duration_s=0.5, max_trials=1, config=config
    )
    (trace,) = res.traces.values()
    assert trace.period_s == pytest.approx(1 / 60) and len(trace.t) == 30
    argv = ["bench", "static", "--controller", "mpc", "--short", "0.5", "--seeds", "1"]
    assert main([*argv, "--console-config", str(fast), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["simulated_s"] == pytest.approx(6 * 0.5)
    bad = tmp_path / "bad.toml"
    bad.write_text("[servo.tick]\nrate_hz = 0\n")
    assert main([*argv, "--console-config", str(bad)]) == 2
    assert "servo.tick.rate_hz" in capsys.readouterr().err

"""The cables' play told from a record (servo/play_identification.py) and the calibration that
records it on a trial's plant (servo/scenarios/calibration.py)."""

from __future__ import annotations

import numpy as np
import pytest

from robot.params import MM, RobotParams
from servo.config import default_servo_config, load_servo_config, servo_defaults
from servo.play_identification import cable_positions, identify_play
from servo.scenarios.bench import run_scenario
from servo.scenarios.calibration import identify_sheath_play
from servo.scenarios.schema import ScenarioError, load_scenario, scenario_from_dict

# the identification's settings (servo.toml [play_identification]) and the records' frame period
_SETTINGS = (default_servo_config().play_identification, 1 / 30.0)


def test_the_play_operator_holds_the_cable_until_the_drive_crosses_the_play() -> None:
    drive = np.array([0.0, 0.5, 1.0, 0.95, 0.85, 0.7, 0.9])[:, None] * MM
    cable = cable_positions(drive, np.array([0.0, 0.1 * MM]))
    assert np.allclose(cable[0], drive)  # no play: the cable is the drive
    expected = np.array([0.0, 0.4, 0.9, 0.9, 0.9, 0.8, 0.8]) * MM  # half-play 0.1 mm
    assert np.allclose(cable[1, :, 0], expected)


def _record(play_mm: float, lag: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Three cables driven back and forth at different rates (every one reverses), the image
    moving with the cables behind a ``play_mm`` dead band through a slowly turning Jacobian,
    seen ``lag`` frames late, with 0.1 px of detector noise and a few frames unseen."""
    t = np.arange(400) / 30.0
    motor = np.zeros((len(t), 8))
    for i, (cable, hz) in enumerate(zip([1, 2, 3], [0.31, 0.47, 0.23], strict=True)):
        motor[:, cable] = 0.4 * MM * np.sin(2 * np.pi * hz * t + i)
    cables = cable_positions(motor[:, [1, 2, 3]], np.array([0.5 * play_mm * MM]))[0]
    turn = 0.3 * np.sin(0.2 * t)
    jac = np.stack(
        [
            np.stack([np.cos(turn), np.sin(turn), -np.cos(turn)], -1),
            np.stack([-np.sin(turn), np.cos(turn), 0.5 * np.ones_like(t)], -1),
        ],
        1,
    )
    image = 355.0 + np.einsum("tij,tj->ti", jac, cables) / MM * 60.0  # 60 px per mm of cable
    rng = np.random.default_rng(seed)
    seen = np.roll(image, lag, axis=0) + rng.normal(0.0, 0.1, image.shape)
    seen[:lag] = np.nan
    seen[rng.choice(len(t), 10, replace=False)] = np.nan  # frames the tag was lost
    return motor, seen


@pytest.mark.parametrize(("play_mm", "lag"), [(0.1, 0), (0.2, 1), (0.3, 2)])
def test_the_play_is_told_from_a_record_whatever_the_camera_lag(play_mm: float, lag: int) -> None:
    motor, image = _record(play_mm, lag)
    found = identify_play(motor, image, [1, 2, 3], *_SETTINGS)
    assert found.best_mm == pytest.approx(play_mm) and found.play_mm == pytest.approx(play_mm)
    assert found.margin > 1.2 and found.frames > 300


def test_the_device_value_is_kept_unless_the_record_clearly_differs() -> None:
    near = identify_play(*_record(0.125, 1), [1, 2, 3], *_SETTINGS, prior_mm=0.1)
    assert near.best_mm == pytest.approx(0.125)
    far = identify_play(*_record(0.3, 1), [1, 2, 3], *_SETTINGS, prior_mm=0.1)
    assert far.play_mm == pytest.approx(0.3)  # the prior's fit is far worse
    assert far.residual[np.argmin(np.abs(far.candidates_mm - 0.1))] > _SETTINGS[0].keep_prior_within
    # the prior is kept exactly when its residual is within the bound of the best's
    kept = (
        near.residual[np.argmin(np.abs(near.candidates_mm - 0.1))] <= _SETTINGS[0].keep_prior_within
    )
    assert near.play_mm == pytest.approx(0.1 if kept else 0.125)


def test_the_settings_are_the_servo_files() -> None:
    """The candidates, the window, the lags and the prior's bound come from servo.toml: a
    bound of 10 keeps the device's 0.1 mm on a record of 0.3 mm; a grid to 0.2 mm cannot
    find 0.3 mm; no lag tried cannot fit a record seen two frames late as well."""
    cfg = default_servo_config().play_identification
    assert np.allclose(cfg.candidates_mm(), np.arange(17) * 0.025)  # 0 to 0.4 mm
    record = _record(0.3, 2)
    data = servo_defaults()
    data["play_identification"].update(keep_prior_within=10.0, candidates_max_mm=0.2)
    loose = load_servo_config(data).play_identification
    found = identify_play(*record, [1, 2, 3], loose, 1 / 30.0, prior_mm=0.1)
    assert found.play_mm == 0.1 and found.candidates_mm.max() == pytest.approx(0.2)
    data = servo_defaults()
    data["play_identification"]["max_lag_frames"] = 0
    no_lag = load_servo_config(data).play_identification
    lagged = identify_play(*record, [1, 2, 3], *_SETTINGS)
    unlagged = identify_play(*record, [1, 2, 3], no_lag, 1 / 30.0)
    assert lagged.best_mm == pytest.approx(0.3) and unlagged.best_mm != pytest.approx(0.3)


def test_a_tag_lost_every_other_frame_is_told_across_the_lost_frames() -> None:
    """Every other frame unseen (a limit cycle's motion blur): no two frames in a row, so
    steps across the lost frame tell the play; with no gap allowed the record is refused."""
    motor, image = _record(0.2, 1)
    image[1::2] = np.nan
    found = identify_play(motor, image, [1, 2, 3], *_SETTINGS)
    assert found.best_mm == pytest.approx(0.2) and found.frames > 150
    data = servo_defaults()
    data["play_identification"]["max_gap_frames"] = 1
    strict = load_servo_config(data).play_identification
    with pytest.raises(ValueError, match="too few frames"):
        identify_play(motor, image, [1, 2, 3], strict, 1 / 30.0)


@pytest.mark.parametrize("seed", range(5))
def test_frames_the_detector_got_wrong_do_not_move_the_play(seed: int) -> None:
    """Ten frames of a 0.3 mm record with the tag's centre 8 px off (a detector's glitch):
    under Huber's loss each weighs as its size, and 0.3 mm is found on every record. Least
    squares in effect (``huber_k`` 100) lets them move it on three: 0.225 mm on seed 2."""
    motor, image = _record(0.3, 1, seed)
    rng = np.random.default_rng(100 + seed)
    glitched = rng.choice(np.arange(5, 395), 10, replace=False)
    image[glitched] += rng.normal(0.0, 8.0, (10, 2))
    assert identify_play(motor, image, [1, 2, 3], *_SETTINGS).best_mm == pytest.approx(0.3)
    if seed == 2:
        data = servo_defaults()
        data["play_identification"]["huber_k"] = 100.0
        squares = load_servo_config(data).play_identification
        found = identify_play(motor, image, [1, 2, 3], squares, 1 / 30.0)
        assert found.best_mm == pytest.approx(0.225)


def test_a_drive_compensating_play_the_cables_lack_is_found_out(params: RobotParams) -> None:
    """A plant without play under the device file's 0.1 mm compensation (plant seed 2): held
    at the diamond's first corner the servo fell into a two-frame limit cycle (each reversal
    flips the drives' lead, which on these cables moves the tip), the tag blurred away every
    other frame (202 of 389 seen). The lead is now suspended on a cable that flips on every
    command (robot/transmission.py), and the tag is seen on most frames (332 of 389 then;
    303 after later detector changes, 299 since the tracked tag's window fits the tag: the
    blurred frames are marginal detections, which a window's placement decides now and
    then); the calibration tells the rest: no play, and the compensation goes. The bound
    is halfway between the limit cycle's 202 and those."""
    data = load_scenario("cair").model_dump()
    data["plant"] = {"backlash": {"play_mm": 0.0}}
    tuned, found = identify_sheath_play(scenario_from_dict(data), params, 2)
    assert found is not None and found.play_mm == 0.0 and found.frames > 250
    assert tuned.sheath.play_compensation == 0.0


def test_a_record_with_the_tag_hardly_seen_is_refused() -> None:
    motor, image = _record(0.1, 0)
    image[40:] = np.nan
    with pytest.raises(ValueError, match="too few frames with the tag seen"):
        identify_play(motor, image, [1, 2, 3], *_SETTINGS)
    with pytest.raises(ValueError, match="expected"):
        identify_play(motor, image[:, :1], [1, 2, 3], *_SETTINGS)


def test_the_calibration_finds_the_plants_play_and_keeps_the_device_file_s(
    params: RobotParams,
) -> None:
    """On the simulated plant (plant seed 1): 0.3 mm of play is found and compensated (the
    record has steps across lost frames, which under least squares gave 0.2 mm); on the
    default plant (0.1 mm, the device file's value) the parameters stay as they are."""
    data = load_scenario("cair").model_dump()
    data["plant"] = {"backlash": {"play_mm": 0.3}}
    worn = scenario_from_dict(data)
    tuned, found = identify_sheath_play(worn, params, 1)
    assert found.play_mm == pytest.approx(0.3)
    assert tuned.sheath.play_compensation == pytest.approx(0.3 * MM)
    assert tuned.endoscope == params.endoscope  # the calibration moves the sheath only
    same, kept = identify_sheath_play(load_scenario("cair"), params, 1)
    assert kept.play_mm == pytest.approx(0.1) and same is params


def test_the_calibration_key_is_checked() -> None:
    data = load_scenario("static").model_dump()
    assert scenario_from_dict(data).calibration.play == "device"
    data["calibration"] = {"play": "identified"}
    assert scenario_from_dict(data).calibration.play == "identified"
    data["calibration"] = {"play": "guessed"}
    with pytest.raises(ScenarioError, match=r"calibration\.play"):
        scenario_from_dict(data)


def test_a_bench_trial_with_its_play_identified_reports_it(params: RobotParams) -> None:
    """``[calibration] play = "identified"``: the bench calibrates each trial's plant first
    and reports the play it compensated (the default plant's, 0.1 mm, kept)."""
    data = load_scenario("static").model_dump()
    data["calibration"] = {"play": "identified"}
    result = run_scenario(scenario_from_dict(data), params, "mpc", 0, max_trials=1, duration_s=1)
    assert result.metrics["identified_sheath_play_mm"] == pytest.approx(0.1)
    plain = run_scenario(load_scenario("static"), params, "mpc", 0, max_trials=1, duration_s=1)
    assert "identified_sheath_play_mm" not in plain.metrics


def test_a_calibration_that_cannot_tell_keeps_the_device_file_s_play(
    params: RobotParams, monkeypatch: pytest.MonkeyPatch
) -> None:
    import servo.scenarios.calibration as calibration

    def refuse(*args, **kwargs):
        raise ValueError("too few frames with the tag seen to tell the play (12 < 60)")

    monkeypatch.setattr(calibration, "identify_play", refuse)
    same, found = calibration.identify_sheath_play(load_scenario("cair"), params, 1)
    assert same is params and found is None

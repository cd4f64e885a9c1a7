"""Device and plant parameter files: defaults load, bad files name the key."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from robot.params import DEFAULT_PATH, ParamsError, RobotParams, load
from robot.plant.config import DEFAULT_PATH as PLANT_DEFAULT
from robot.plant.config import load_plant_config


def _variant(tmp_path: Path, source: Path, old: str, new: str) -> Path:
    text = source.read_text()
    assert old in text, old
    out = tmp_path / "variant.toml"
    out.write_text(text.replace(old, new, 1))
    return out


def test_defaults_are_si(params: RobotParams) -> None:
    assert params.sheath_length == pytest.approx(0.022)
    assert params.extension_range == pytest.approx((0.0, 0.040))
    assert params.sheath_max_bend == pytest.approx(math.radians(120))
    assert 2 * params.sheath.outer_radius < 5.4e-3  # the paper's design goal
    assert params.q_min.shape == params.q_max.shape == params.qdot_max.shape == (8,)
    assert (params.q_max > params.q_min).all()


def test_a_user_file_equal_to_the_defaults_loads(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text(DEFAULT_PATH.read_text())
    assert load(path).sheath_length == load().sheath_length


@pytest.mark.parametrize(
    ("old", "new", "named"),
    [
        ("bending_length_mm = 22.0", "", "sheath.bending_length_mm: missing key"),
        (
            "bending_length_mm = 22.0",
            "bending_length_m = 0.022",
            "sheath.bending_length_m: unknown",
        ),
        ("cable_offset_mm = 2.2", "cable_offset_mm = -2.2", "sheath.cable_offset_mm"),
        ("cable_offset_mm = 2.2", 'cable_offset_mm = "2.2 mm"', "sheath.cable_offset_mm"),
        ("notch_units = 10", "notch_units = 10.5", "sheath.notch_units"),
        ("extension_max_mm = 40.0", "extension_max_mm = nan", "endoscope.extension_max_mm"),
        ("max_mm = 80.0", "max_mm = -1.0", "insertion: Value error, max_mm must be greater"),
        ("[cameras]", "[camera]", "camera: unknown"),
        ("lag_forgetting = 0.995", "lag_forgetting = 1.5", "drives.lag_forgetting"),
        ("lag_max_ms = 1000.0", "lag_max_ms = 0.5", "drives: Value error, lag_max_ms must be"),
        ("play_cycle_flips = 20", "play_cycle_flips = 1", "drives.play_cycle_flips"),
        ("play_cycle_flips = 20", "play_cycle_flips = 4.5", "drives.play_cycle_flips"),
    ],
)
def test_bad_device_file_names_the_key(tmp_path: Path, old: str, new: str, named: str) -> None:
    path = _variant(tmp_path, DEFAULT_PATH, old, new)
    with pytest.raises(ParamsError) as err:
        load(path)
    assert named in str(err.value)


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[sheath\nbending_length_mm = ")
    with pytest.raises(ParamsError, match="not valid TOML"):
        load(bad)
    with pytest.raises(ParamsError, match="no such file"):
        load(tmp_path / "absent.toml")


def test_plant_defaults_and_bad_plant_file(tmp_path: Path) -> None:
    cfg = load_plant_config()
    assert cfg.backlash.enabled and cfg.cables.friction_enabled
    off = cfg.all_off()
    assert not off.backlash.enabled and not off.geometry_errors.enabled
    path = _variant(tmp_path, PLANT_DEFAULT, "friction_coefficient = 0.12", "friction_coef = 0.1")
    with pytest.raises(ParamsError, match=r"cables\.friction_coef: unknown"):
        load_plant_config(path)
    with pytest.raises(ParamsError, match=r"backlash\.play_mm"):
        cfg.with_overrides({"backlash": {"play_mm": -1.0}})

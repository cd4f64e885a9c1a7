"""Plant-effect configuration: robot/plant.toml validated, with deep-merge overrides."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from robot.params import ParamsError, format_validation_error, read_toml

DEFAULT_PATH = Path(__file__).resolve().parent.parent / "plant.toml"

Num = Annotated[float, Field(allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Vec3 = Annotated[list[Num], Field(min_length=3, max_length=3)]


class _S(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Actuators(_S):
    lag_enabled: bool
    lag_time_constant_ms: Annotated[float, Field(gt=0, le=1000, allow_inf_nan=False)]
    quantisation_enabled: bool
    encoder_resolution_um: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)]


class Backlash(_S):
    enabled: bool
    play_mm: Annotated[float, Field(ge=0, le=5, allow_inf_nan=False)]


class Cables(_S):
    stretch_enabled: bool
    stiffness_N_per_mm: Annotated[float, Field(gt=0, le=1e6, allow_inf_nan=False)]
    friction_enabled: bool
    friction_coefficient: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]


class Mechanics(_S):
    sheath_bending_stiffness_Nmm2: Annotated[float, Field(gt=0, le=1e7, allow_inf_nan=False)]
    endoscope_bending_stiffness_Nmm2: Annotated[float, Field(gt=0, le=1e7, allow_inf_nan=False)]
    axial_stiffness_N_per_mm: Annotated[float, Field(gt=0, le=1e7, allow_inf_nan=False)]
    stiffness_spread_enabled: bool
    stiffness_spread_pct: Annotated[float, Field(ge=0, le=50, allow_inf_nan=False)]
    gravity_enabled: bool
    gravity_m_s2: Vec3
    linear_density_g_per_mm: NonNeg
    tip_load_N: Vec3
    hard_stop_enabled: bool


class GeometryErrors(_S):
    enabled: bool
    cable_offset_pct: Annotated[float, Field(ge=0, le=30, allow_inf_nan=False)]
    cable_offset_bias_pct: Annotated[float, Field(ge=-30, le=30, allow_inf_nan=False)]
    length_mm: Annotated[float, Field(ge=0, le=5, allow_inf_nan=False)]
    cable_angle_deg: Annotated[float, Field(ge=0, le=30, allow_inf_nan=False)]
    inner_roll_deg: Annotated[float, Field(ge=0, le=45, allow_inf_nan=False)]
    base_registration_mm: Annotated[float, Field(ge=0, le=10, allow_inf_nan=False)]


class Coupling(_S):
    enabled: bool
    uncompensated_pct: Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)]


class Contact(_S):
    enabled: bool
    wall_stiffness_N_per_mm: Annotated[float, Field(gt=0, le=1e3, allow_inf_nan=False)]
    max_indentation_mm: Annotated[float, Field(gt=0, le=5, allow_inf_nan=False)]


class Tracker(_S):
    noise_rms_mm: Annotated[float, Field(ge=0, le=10, allow_inf_nan=False)]


class PlantConfig(_S):
    seed: Annotated[int, Field(ge=0)]
    actuators: Actuators
    backlash: Backlash
    cables: Cables
    mechanics: Mechanics
    geometry_errors: GeometryErrors
    coupling: Coupling
    contact: Contact
    tracker: Tracker

    def with_overrides(self, overrides: dict[str, Any], source: str = "overrides") -> PlantConfig:
        """A new config with ``overrides`` deep-merged over this one, validated."""
        return plant_config_from_dict(deep_merge(self.model_dump(), overrides), source)

    def all_off(self) -> PlantConfig:
        """Every modelling effect disabled: the plant is the nominal PCC model."""
        return self.with_overrides(
            {
                "actuators": {"lag_enabled": False, "quantisation_enabled": False},
                "backlash": {"enabled": False},
                "cables": {"stretch_enabled": False, "friction_enabled": False},
                "mechanics": {
                    "stiffness_spread_enabled": False,
                    "gravity_enabled": False,
                    "tip_load_N": [0.0, 0.0, 0.0],
                    "hard_stop_enabled": False,
                },
                "geometry_errors": {"enabled": False},
                "coupling": {"enabled": False},
                "contact": {"enabled": False},
                "tracker": {"noise_rms_mm": 0.0},
            },
            "all effects off",
        )


def deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict merge; keys of ``over`` win. Unknown keys survive (validation names them)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def plant_config_from_dict(data: dict[str, Any], source: str = "<dict>") -> PlantConfig:
    try:
        return PlantConfig.model_validate(data)
    except ValidationError as err:
        raise ParamsError(f"{source}: {format_validation_error(err)}") from None


def load_plant_config(path: str | Path | None = None) -> PlantConfig:
    """Load plant effects; ``None`` gives the shipped defaults."""
    p = DEFAULT_PATH if path is None else Path(path)
    return plant_config_from_dict(read_toml(p), str(p))

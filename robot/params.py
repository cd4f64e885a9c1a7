"""Device parameters: the TOML file (mm, deg) validated and converted to SI once.

``load(path=None)`` reads ``robot/params.toml`` (the documented defaults) or a user file that
must give every key. Errors name the key: ``ParamsError("sheath.cable_offset_mm: ...")``.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tomlkit
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from tomlkit.items import Item, Table

DEFAULT_PATH = Path(__file__).with_name("params.toml")

# Cable bearings around the backbone, in each segment's material frame (see kinematics):
# pulling cable 2 (at +90 deg) alone bends the segment toward phi = +90 deg.
CABLE_BEARINGS_RAD = np.deg2rad([-30.0, 90.0, 210.0])

MM = 1e-3  # metres per millimetre: the one conversion (value_mm * MM is in metres)
DEG = math.pi / 180.0
MS = 1e-3  # seconds per millisecond (value_ms * MS is in seconds)


class ParamsError(ValueError):
    """A device parameter file is missing a key, has an unknown key or a bad value."""


def _num(lo: float, hi: float) -> Any:
    return Annotated[float, Field(ge=lo, le=hi, allow_inf_nan=False)]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=False, frozen=True)


class InsertionFile(_Section):
    min_mm: _num(-500, 500)
    max_mm: _num(-500, 500)
    speed_mm_s: _num(0.1, 200)

    @model_validator(mode="after")
    def _ordered(self) -> InsertionFile:
        if self.max_mm <= self.min_mm:
            raise ValueError("max_mm must be greater than min_mm")
        return self


class RigidTubeFile(_Section):
    length_mm: _num(1, 1000)
    outer_diameter_mm: _num(0.5, 20)


class _SegmentFile(_Section):
    """What both notched segments have: three cables at an offset, notch units, strokes."""

    cable_offset_mm: _num(0.05, 10)
    outer_diameter_mm: _num(0.3, 20)
    notch_units: Annotated[int, Field(ge=2, le=64, strict=True)]
    cable_stroke_mm: _num(0.01, 50)
    cable_speed_mm_s: _num(0.01, 100)
    play_compensation_mm: _num(0, 5)

    @model_validator(mode="after")
    def _cables_inside(self) -> _SegmentFile:
        if self.cable_offset_mm >= self.outer_diameter_mm / 2:
            raise ValueError("cable_offset_mm must be inside the outer radius")
        return self


class SheathFile(_SegmentFile):
    bending_length_mm: _num(2, 200)
    lumen_diameter_mm: _num(0.1, 20)
    max_bend_deg: _num(1, 270)

    @model_validator(mode="after")
    def _lumen_fits(self) -> SheathFile:
        if self.lumen_diameter_mm >= self.outer_diameter_mm:
            raise ValueError("lumen_diameter_mm must be below outer_diameter_mm")
        return self


class EndoscopeFile(_SegmentFile):
    extension_min_mm: _num(0, 200)
    extension_max_mm: _num(0.1, 200)
    extension_speed_mm_s: _num(0.1, 200)
    max_curvature_deg_per_mm: _num(0.01, 90)

    @model_validator(mode="after")
    def _ordered(self) -> EndoscopeFile:
        if self.extension_max_mm <= self.extension_min_mm:
            raise ValueError("extension_max_mm must be greater than extension_min_mm")
        return self


class CamerasFile(_Section):
    inner_offset_mm: _num(-10, 10)
    sheath_offset_mm: _num(-10, 10)


class DrivesFile(_Section):
    lag_min_gap_mm: _num(0, 10)
    lag_forgetting: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)]
    lag_min_excitation_mm: _num(0, 100)
    lag_min_ms: _num(0.01, 10_000)
    lag_max_ms: _num(0.01, 10_000)
    play_cycle_flips: Annotated[int, Field(ge=2, le=1000, strict=True)]

    @model_validator(mode="after")
    def _ordered(self) -> DrivesFile:
        if self.lag_max_ms <= self.lag_min_ms:
            raise ValueError("lag_max_ms must be greater than lag_min_ms")
        return self


class ParamsFile(_Section):
    insertion: InsertionFile
    rigid_tube: RigidTubeFile
    sheath: SheathFile
    endoscope: EndoscopeFile
    cameras: CamerasFile
    drives: DrivesFile

    @model_validator(mode="after")
    def _nested(self) -> ParamsFile:
        if self.endoscope.outer_diameter_mm >= self.sheath.lumen_diameter_mm:
            raise ValueError("endoscope.outer_diameter_mm must fit in sheath.lumen_diameter_mm")
        return self


@dataclass(frozen=True)
class SegmentParams:
    """One notched segment in SI units."""

    cable_offset: float  # rho [m]
    outer_radius: float  # [m]
    notch_units: int
    cable_stroke: float  # |l| limit [m]
    cable_speed: float  # [m/s]
    play_compensation: float  # the cables' play the drives invert (robot/transmission.py) [m]


@dataclass(frozen=True)
class LagIdentification:
    """How the drives' lag is identified from their encoders (robot/lag.py), in SI units."""

    min_gap: float  # a sample's gap at least this [m]
    forgetting: float  # per period with a sample
    min_excitation: float  # root of the summed squared gaps before the estimate is used [m]
    tau_range: tuple[float, float]  # an estimate is clipped to this [s]


@dataclass(frozen=True)
class RobotParams:
    """The device, in SI units (metres, radians, seconds). Build it with ``load()``."""

    insertion_range: tuple[float, float]  # z_b [m]
    insertion_speed: float  # [m/s]
    rigid_tube_length: float  # [m]
    rigid_tube_radius: float  # [m]
    sheath: SegmentParams
    sheath_length: float  # z_s [m]
    sheath_max_bend: float  # [rad]
    sheath_lumen_radius: float  # [m]
    endoscope: SegmentParams
    extension_range: tuple[float, float]  # z_e [m]
    extension_speed: float  # [m/s]
    endoscope_max_curvature: float  # [rad/m]
    inner_camera_offset: float  # d_e [m]
    sheath_camera_offset: float  # d_s [m]
    lag_identification: LagIdentification
    play_cycle_flips: int  # lead flips in a row that suspend a cable's play inverse
    source: str = "defaults"

    @property
    def q_min(self) -> np.ndarray:
        """Lower actuator limits, q = (z_b, l_s1..3, z_e, l_e1..3)."""
        s, e = self.sheath.cable_stroke, self.endoscope.cable_stroke
        return np.array([self.insertion_range[0], -s, -s, -s, self.extension_range[0], -e, -e, -e])

    @property
    def q_max(self) -> np.ndarray:
        s, e = self.sheath.cable_stroke, self.endoscope.cable_stroke
        return np.array([self.insertion_range[1], s, s, s, self.extension_range[1], e, e, e])

    @property
    def qdot_max(self) -> np.ndarray:
        s, e = self.sheath.cable_speed, self.endoscope.cable_speed
        return np.array([self.insertion_speed, s, s, s, self.extension_speed, e, e, e])

    @property
    def rho(self) -> np.ndarray:
        """(rho_s, rho_e) [m]."""
        return np.array([self.sheath.cable_offset, self.endoscope.cable_offset])


def format_validation_error(
    err: ValidationError,
    root: str = "(file)",
    unknown: str = "unknown key (units are part of key names, e.g. *_mm, *_deg)",
) -> str:
    """Pydantic's errors as one line each, naming the key (or field) at fault."""
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or root
        if e["type"] == "extra_forbidden":
            lines.append(f"{loc}: {unknown}")
        elif e["type"] == "missing":
            lines.append(f"{loc}: missing key")
        else:
            lines.append(f"{loc}: {e['msg']} (got {e.get('input')!r})")
    return "; ".join(lines)


def from_dict(data: dict[str, Any], source: str = "<dict>") -> RobotParams:
    """Validate a parsed parameter file and convert it to SI."""
    try:
        f = ParamsFile.model_validate(data)
    except ValidationError as err:
        raise ParamsError(f"{source}: {format_validation_error(err)}") from None
    s, e = f.sheath, f.endoscope
    return RobotParams(
        insertion_range=(f.insertion.min_mm * MM, f.insertion.max_mm * MM),
        insertion_speed=f.insertion.speed_mm_s * MM,
        rigid_tube_length=f.rigid_tube.length_mm * MM,
        rigid_tube_radius=f.rigid_tube.outer_diameter_mm * MM / 2,
        sheath=SegmentParams(
            cable_offset=s.cable_offset_mm * MM,
            outer_radius=s.outer_diameter_mm * MM / 2,
            notch_units=s.notch_units,
            cable_stroke=s.cable_stroke_mm * MM,
            cable_speed=s.cable_speed_mm_s * MM,
            play_compensation=s.play_compensation_mm * MM,
        ),
        sheath_length=s.bending_length_mm * MM,
        sheath_max_bend=s.max_bend_deg * DEG,
        sheath_lumen_radius=s.lumen_diameter_mm * MM / 2,
        endoscope=SegmentParams(
            cable_offset=e.cable_offset_mm * MM,
            outer_radius=e.outer_diameter_mm * MM / 2,
            notch_units=e.notch_units,
            cable_stroke=e.cable_stroke_mm * MM,
            cable_speed=e.cable_speed_mm_s * MM,
            play_compensation=e.play_compensation_mm * MM,
        ),
        extension_range=(e.extension_min_mm * MM, e.extension_max_mm * MM),
        extension_speed=e.extension_speed_mm_s * MM,
        endoscope_max_curvature=e.max_curvature_deg_per_mm * DEG / MM,
        inner_camera_offset=f.cameras.inner_offset_mm * MM,
        sheath_camera_offset=f.cameras.sheath_offset_mm * MM,
        lag_identification=LagIdentification(
            min_gap=f.drives.lag_min_gap_mm * MM,
            forgetting=f.drives.lag_forgetting,
            min_excitation=f.drives.lag_min_excitation_mm * MM,
            tau_range=(f.drives.lag_min_ms * MS, f.drives.lag_max_ms * MS),
        ),
        play_cycle_flips=f.drives.play_cycle_flips,
        source=source,
    )


def read_toml(path: Path) -> dict[str, Any]:
    """Parse a TOML file, turning I/O and syntax errors into ``ParamsError``."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ParamsError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as err:
        raise ParamsError(f"{path}: not valid TOML: {err}") from None


def with_play_compensation(text: str, sheath_mm: float, endoscope_mm: float, source: str) -> str:
    """A device file's ``text`` with each segment's ``play_compensation_mm`` set (a play
    calibrated in the console), its layout and comments kept; checked by loading it."""
    try:
        doc = tomlkit.parse(text)
    except tomlkit.exceptions.TOMLKitError as err:
        raise ParamsError(f"{source}: not valid TOML ({err})") from None
    for segment, value in (("sheath", sheath_mm), ("endoscope", endoscope_mm)):
        table = doc.get(segment)
        old = table.get("play_compensation_mm") if isinstance(table, Table) else None
        if not isinstance(old, Item):
            raise ParamsError(f"{source}: no {segment}.play_compensation_mm to set")
        new = tomlkit.item(round(float(value), 6))
        new.trivia.comment, new.trivia.comment_ws = old.trivia.comment, old.trivia.comment_ws
        table["play_compensation_mm"] = new
    out = tomlkit.dumps(doc)
    from_dict(tomllib.loads(out), source)  # a bad value (out of 0-5 mm) names its key
    return out


def load(path: str | Path | None = None) -> RobotParams:
    """Load device parameters; ``None`` gives the shipped, documented defaults."""
    p = DEFAULT_PATH if path is None else Path(path)
    return from_dict(read_toml(p), source=str(p) if path is not None else "defaults")

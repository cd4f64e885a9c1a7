"""Camera files in ROS ``camera_info`` YAML (what camera_calibration and OpenCV users write).

Read with PyYAML and validated field by field; an error names the field:
``CameraFileError("camera.yaml: camera_matrix.data: expected 9 numbers, got 8")``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from robot.params import format_validation_error
from servo.camera.model import CameraModel

Finite = Annotated[float, Field(allow_inf_nan=False)]


class CameraFileError(ValueError):
    """A camera file is unreadable or has a bad field."""


class _Matrix(BaseModel):
    model_config = ConfigDict(extra="forbid")
    rows: Annotated[int, Field(ge=1, le=4)]
    cols: Annotated[int, Field(ge=1, le=8)]
    data: list[Finite]

    @model_validator(mode="after")
    def _size(self) -> _Matrix:
        if len(self.data) != self.rows * self.cols:
            raise ValueError(
                f"expected {self.rows * self.cols} numbers (rows x cols), got {len(self.data)}"
            )
        return self


class CameraInfoFile(BaseModel):
    # ROS tools add fields of their own (binning, roi): accept and ignore those two only
    model_config = ConfigDict(extra="forbid")
    image_width: Annotated[int, Field(ge=8, le=16384)]
    image_height: Annotated[int, Field(ge=8, le=16384)]
    camera_name: str = "camera"
    camera_matrix: _Matrix
    distortion_model: str
    distortion_coefficients: _Matrix
    rectification_matrix: _Matrix | None = None
    projection_matrix: _Matrix | None = None
    field_radius_px: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None

    @model_validator(mode="after")
    def _check(self) -> CameraInfoFile:
        k = self.camera_matrix
        if (k.rows, k.cols) != (3, 3):
            raise ValueError("camera_matrix must be 3 x 3")
        if k.data[0] <= 0 or k.data[4] <= 0:
            raise ValueError("camera_matrix: focal lengths must be positive")
        if self.distortion_model not in ("plumb_bob", "rational_polynomial"):
            raise ValueError(
                f"distortion_model must be plumb_bob or rational_polynomial, "
                f"got {self.distortion_model!r}"
            )
        n = len(self.distortion_coefficients.data)
        if n not in (4, 5, 8):
            raise ValueError(f"distortion_coefficients: expected 4, 5 or 8 numbers, got {n}")
        return self


def camera_to_dict(cam: CameraModel) -> dict:
    k = cam.K
    p = np.hstack([k, np.zeros((3, 1))])
    out = {
        "image_width": cam.width,
        "image_height": cam.height,
        "camera_name": cam.name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in k.ravel()]},
        "distortion_model": "plumb_bob" if len(cam.dist) <= 5 else "rational_polynomial",
        "distortion_coefficients": {
            "rows": 1,
            "cols": len(cam.dist),
            "data": [float(v) for v in cam.dist],
        },
        "rectification_matrix": {
            "rows": 3,
            "cols": 3,
            "data": [float(v) for v in np.eye(3).ravel()],
        },
        "projection_matrix": {"rows": 3, "cols": 4, "data": [float(v) for v in p.ravel()]},
    }
    if cam.field_radius_px is not None:
        out["field_radius_px"] = float(cam.field_radius_px)
    return out


def camera_from_dict(data: object, source: str = "<dict>") -> CameraModel:
    if not isinstance(data, dict):
        raise CameraFileError(f"{source}: expected a YAML mapping of camera_info fields")
    data = {k: v for k, v in data.items() if k not in ("binning_x", "binning_y", "roi")}
    try:
        f = CameraInfoFile.model_validate(data)
    except ValidationError as err:
        raise CameraFileError(f"{source}: {format_validation_error(err)}") from None
    k = f.camera_matrix.data
    return CameraModel(
        name=f.camera_name,
        width=f.image_width,
        height=f.image_height,
        fx=k[0],
        fy=k[4],
        cx=k[2],
        cy=k[5],
        dist=np.array(f.distortion_coefficients.data, float),
        field_radius_px=f.field_radius_px,
    )


def save_camera(cam: CameraModel, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(camera_to_dict(cam), sort_keys=False))


def load_camera(path: str | Path) -> CameraModel:
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text())
    except FileNotFoundError:
        raise CameraFileError(f"{p}: no such file") from None
    except yaml.YAMLError as err:
        raise CameraFileError(f"{p}: not valid YAML: {err}") from None
    return camera_from_dict(data, str(p))

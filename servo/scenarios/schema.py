"""Declarative scenario files (TOML), validated: an unknown key or a bad value names itself.

Units are part of the key names (mm, deg, s, px). See servo/scenarios/data/*.toml.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from robot.meshes.boards import BoardLayout
from robot.params import MM, ParamsError, format_validation_error, read_toml
from servo.render.renderer import RenderSettings

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Pixel2 = Annotated[list[Finite], Field(min_length=2, max_length=2)]
Fraction = Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)]

DATA = Path(__file__).with_name("data")  # the shipped scenarios
PATHS = Path(__file__).with_name("paths") / "letters.toml"  # the shipped paths


class ScenarioError(ParamsError):
    """A scenario file is missing a key, has an unknown key or a bad value."""


class _S(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Start(_S):
    """Initial configuration Phi, in mm and degrees."""

    insertion_mm: Finite = 0.0
    sheath_bend_deg: NonNeg = 0.0
    sheath_direction_deg: Finite = 0.0
    extension_mm: NonNeg = 0.0
    endoscope_bend_deg: NonNeg = 0.0
    endoscope_direction_deg: Finite = 0.0


class Motion(_S):
    """The target board reciprocates along ``axis`` (board frame) at ``speed_mm_s``."""

    axis: Annotated[list[Finite], Field(min_length=3, max_length=3)] = [1.0, 0.0, 0.0]
    speed_mm_s: Positive
    stroke_mm: Positive
    start_offset_mm: Finite = 0.0  # where on the stroke the board starts (0: centre)


class Polyline(_S):
    """A path: key points in board millimetres (x right, y down) around its own centre;
    ``offset_mm`` places it on the board (the image: times ``px_per_mm``, from ``origin_px``)."""

    points_mm: Annotated[list[Pixel2], Field(min_length=2, max_length=500)]
    offset_mm: Pixel2 = [0.0, 0.0]


PathName = Annotated[str, Field(pattern=r"^[A-Za-z0-9_]{1,16}$")]


@functools.cache
def shipped_paths() -> dict[str, Polyline]:
    """The letters C, A, I, R (paths/letters.toml), the form a scenario's own paths take."""
    data = read_toml(PATHS)
    try:
        return {k: Polyline.model_validate(v) for k, v in data.items()}
    except ValidationError as err:
        raise ScenarioError(f"letters.toml: {format_validation_error(err)}") from None


class Trajectory(_S):
    """The desired point runs along paths in the image, one trial each (experiment 3: the
    letters). A name is the scenario's own (``polylines``) or a shipped letter."""

    paths: Annotated[list[PathName], Field(min_length=1, max_length=26)]
    polylines: dict[PathName, Polyline] = {}  # this scenario's own paths
    px_per_mm: Positive = 14.0  # path size in the image
    speed_px_s: Positive = 25.0
    settle_s: NonNeg = 3.0  # time at the first key point before the path starts
    origin_px: Pixel2 | None = None  # where the board's origin falls (default: desired_px)

    @model_validator(mode="after")
    def _paths_known(self) -> Trajectory:
        known = {**shipped_paths(), **self.polylines}
        unknown = [p for p in self.paths if p not in known]
        if unknown:
            raise ValueError(
                f"paths {unknown} are neither in [trajectory.polylines] nor shipped "
                f"(shipped: {sorted(shipped_paths())})"
            )
        return self

    def polyline(self, name: str) -> Polyline:
        return self.polylines.get(name) or shipped_paths()[name]


class Disturbance(_S):
    kind: Literal["forceps"]
    start_s: NonNeg
    duration_s: Positive
    push_N: NonNeg = 0.05
    shake_N: NonNeg = 0.03
    shake_hz: Positive = 3.0


class BoardCfg(_S):
    """The planar boards' layout, in mm and degrees. A key left out keeps the paper's
    (robot/meshes/boards.py ``BoardLayout``); the circle keys are the static board's."""

    distance_mm: Annotated[float, Field(ge=5, le=80, allow_inf_nan=False)] | None = None
    tag_size_mm: Annotated[float, Field(ge=1, le=10, allow_inf_nan=False)] | None = None
    markers: Annotated[int, Field(ge=1, le=36)] | None = None  # ids 0..markers-1
    circle_radius_mm: Annotated[float, Field(ge=0, le=30, allow_inf_nan=False)] | None = None
    spacing_deg: Annotated[float, Field(gt=0, le=360, allow_inf_nan=False)] | None = None
    start_deg: Finite | None = None  # the first tag's angle (0: right, 90: down as printed)

    def layout(self) -> BoardLayout:
        given = self.model_dump(exclude_none=True)
        si = {k.removesuffix("_mm"): v * MM if k.endswith("_mm") else v for k, v in given.items()}
        return dataclasses.replace(BoardLayout(), **si)

    @model_validator(mode="after")
    def _tags_apart(self) -> BoardCfg:
        lay = self.layout()
        if lay.closest_tags() < np.sqrt(2) * lay.tag_size:  # two tags would overlap
            raise ValueError(
                f"tags {lay.closest_tags() / MM:.1f} mm apart overlap ({lay.tag_size / MM:g} mm "
                "tags): raise circle_radius_mm or spacing_deg, or lower markers or tag_size_mm"
            )
        return self


class CameraEffects(_S):
    """What the simulated camera adds, in the bench and the simulated console alike. A key
    left out keeps the renderer's default (servo/render/renderer.py ``RenderSettings``)."""

    latency_frames: Annotated[int, Field(ge=0, le=30)] = 0  # frames from shutter to the tick
    dropped_fraction: Annotated[float, Field(ge=0, le=0.9, allow_inf_nan=False)] = 0.0
    noise_sigma: Annotated[float, Field(ge=0, le=60, allow_inf_nan=False)] | None = None  # grey
    exposure: Fraction | None = None  # the shutter's share of the frame period: motion blur
    gain: Annotated[float, Field(gt=0, le=4, allow_inf_nan=False)] | None = None  # brightness
    vignetting: Fraction | None = None  # brightness lost at the rim of the field

    def render_settings(self, base: RenderSettings) -> RenderSettings:
        keys = ("noise_sigma", "exposure", "gain", "vignetting")
        return dataclasses.replace(
            base, **{k: v for k in keys if (v := getattr(self, k)) is not None}
        )


class Controller(_S):
    kind: Literal["mpc", "ibvs"] = "mpc"
    horizon: Annotated[int, Field(ge=1, le=40)] = 10
    q_weight: Pixel2 = [1.0, 1.0]
    r_weight: Positive = 20.0
    rate_weight: NonNeg = 50.0
    insertion_weight: NonNeg = 50.0
    reference_time_s: NonNeg = 0.07  # MPC reference trajectory (0: the paper's step)
    preview: bool = True  # MPC: plan along the goal's path ahead when known (false: the paper)
    # MPC: the actuators' position-loop time constant its internal model assumes [s] (0: the
    # paper's model, no lag); the device's identified value, not the simulated plant's truth
    lag_time_constant_s: NonNeg = 0.03
    # MPC: the predictive error's trend over the horizon (servo/controllers/trend.py): its
    # decay per period (0: held constant, the paper's), the smoothing of its change per period,
    # and the change below which it is the detector's noise [px per period]
    trend_decay: Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)] = 0.3
    trend_smoothing: Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)] = 0.5
    trend_noise_px: NonNeg = 1.0
    # MPC: the motion blur the detector still reads, a streak [px] (0: unbounded); the target's
    # image step per period is kept to this over the shutter's share of the period
    # (camera_effects.exposure)
    blur_px: NonNeg = 5.0
    gain_per_s: Positive = 2.0  # IBVS constant gain, or lambda(inf) when adaptive
    adaptive_gain: bool = True  # IBVS: ViSP's vpAdaptiveGain
    gain_at_zero_per_s: Positive = 4.0
    output_margin_px: NonNeg = 60.0  # eq. (outputconstrain): keep off the distorted rim
    camera_box: bool = True  # eq. (cameraconstraint), from the scenario's box


class JacobianCfg(_S):
    update: Literal["analytic", "blend", "broyden"] = "broyden"
    depth: Literal["desired", "current"] = "desired"
    desired_depth_mm: Positive | None = None  # z* (default: the board's distance)
    # J_hat(0): the model's, or measured by the EM tracker on the inner tip before the run
    # (eq. j+, jhat0: +-steps of each actuator, the plant's tracker noise, plant.toml [tracker])
    initial: Literal["model", "tracker"] = "model"
    tracker_steps_mm: Annotated[list[Positive], Field(min_length=8, max_length=8)] = [
        *[1.0, 0.2, 0.2, 0.2] * 2
    ]  # insertion, sheath cables 1-3, extension, endoscope cables 1-3
    tracker_samples: Annotated[int, Field(ge=1, le=1000)] = 64  # readings averaged per point
    tracker_settle_s: Positive = 1.0  # after each step, before reading


class Calibration(_S):
    """What is identified on a trial's plant before it runs (the device file gives the
    rest). ``play``: "device" compensates the sheath cables' play of robot/params.toml;
    "identified" first takes a marker around a diamond on a still board on the same plant
    (servo/scenarios/play_calibration.toml) and compensates the play told from that
    (servo/play_identification.py; the device's value is kept unless the data clearly
    differ)."""

    play: Literal["device", "identified"] = "device"


class Scenario(_S):
    name: str
    description: str = ""
    duration_s: Positive
    # the plant seeds ``microneuro bench`` runs by default (``--seeds`` overrides them)
    seeds: Annotated[list[Annotated[int, Field(ge=0)]], Field(min_length=1)] = [0]
    camera: Literal["inner", "sheath"] = "inner"
    camera_effects: CameraEffects = CameraEffects()
    board: Literal["static_circle", "linear_guide", "cair", "pineal"]
    board_layout: BoardCfg = BoardCfg()  # a planar board's (the pineal's place is anatomy)
    targets: Annotated[list[Annotated[int, Field(ge=0, le=586)]], Field(max_length=64)] = []
    # markerless targets: points clicked on the first frame (tissue, print), each a trial of
    # its own, tracked as the console tracks a click off the tags (Lucas-Kanade)
    patches_px: Annotated[list[Pixel2], Field(max_length=20)] = []
    desired_px: Pixel2 = [355.0, 355.0]
    features: Literal["centre", "corners"] = "centre"  # one point (the paper) or four
    capture_px: Positive = 10.0  # "done" when the error stays below this
    start: Start = Start()
    plant: dict[str, Any] = {}  # overrides of robot/plant.toml (its seed comes from ``seeds``)
    camera_box_mm: Annotated[list[Finite], Field(min_length=6, max_length=6)] | None = None
    motion: Motion | None = None
    trajectory: Trajectory | None = None
    disturbances: list[Disturbance] = []
    controller: Controller = Controller()
    jacobian: JacobianCfg = JacobianCfg()
    calibration: Calibration = Calibration()

    @model_validator(mode="after")
    def _something_to_servo(self) -> Scenario:
        if not self.targets and not self.patches_px:
            raise ValueError("targets: give at least one tag id (or a point in patches_px)")
        if self.patches_px and (self.trajectory is not None or self.features != "centre"):
            raise ValueError(
                "patches_px: a markerless point is one feature held still (features = "
                "'centre', no trajectory)"
            )
        return self

    @model_validator(mode="after")
    def _layout_on_a_planar_board(self) -> Scenario:
        if self.board == "pineal" and self.board_layout != BoardCfg():
            raise ValueError(
                "board_layout: the pineal marker's place is the phantom's, not a layout's"
            )
        return self

    def desired_depth_m(self) -> float:
        """z* of eq. (jacobian): the scenario's, else the board's distance (the tag sits
        there when the servo is done)."""
        z = self.jacobian.desired_depth_mm
        return self.board_layout.layout().distance if z is None else z * MM

    @model_validator(mode="after")
    def _tracker_on_the_inner_tip(self) -> Scenario:
        if self.jacobian.initial == "tracker" and self.camera != "inner":
            raise ValueError(
                "jacobian.initial = 'tracker' needs camera = 'inner' (the tracker is on the "
                "inner tip: it cannot measure the sheath camera's motion)"
            )
        return self

    @field_validator("plant")
    @classmethod
    def _no_plant_seed(cls, plant: dict[str, Any]) -> dict[str, Any]:
        if "seed" in plant:  # each trial sets it: an override here would be silently lost
            raise ValueError("no 'seed' here: the plant's seeds are the scenario's 'seeds' list")
        return plant


def scenario_from_dict(data: dict[str, Any], source: str = "<dict>") -> Scenario:
    try:
        return Scenario.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(f"{source}: {format_validation_error(err)}") from None


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A shipped scenario by name (``static``) or a TOML file by path."""
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        if str(name_or_path) not in shipped():
            raise ValueError(
                f"no scenario {str(name_or_path)!r}: the shipped ones are {', '.join(shipped())}"
                " (or give a TOML file's path)"
            )
        p = DATA / f"{name_or_path}.toml"
    return scenario_from_dict(read_toml(p), str(p))


def shipped() -> list[str]:
    return sorted(p.stem for p in DATA.glob("*.toml"))

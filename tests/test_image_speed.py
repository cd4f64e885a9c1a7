"""The MPC keeps a tag's image step within what its detector reads through the motion blur
(``controller.blur_px`` over the shutter's share of the period; docs/servoing.md,
"Controllers"): an approach that stepped faster lost every other frame to the blur, the
drives held on each, and went in stops and starts."""

from __future__ import annotations

import numpy as np
import pytest

from robot.params import RobotParams
from servo.camera import sources
from servo.camera.model import default_camera
from servo.scenarios.runner import Trial
from servo.scenarios.schema import load_scenario, scenario_from_dict
from servo.visual_servo import VisualServo


def _approach(params: RobotParams, blur_px: float, exposure: float | None = None):
    """Static board, marker 1 (about 100 px off its goal), MPC, 1 s: each frame's status and
    the camera's image motion over the period before it [px] (what the renderer blurs)."""
    data = load_scenario("static").model_dump()
    data["controller"]["blur_px"] = blur_px
    data["camera_effects"]["exposure"] = exposure
    motions: list[float] = []
    image_motion = sources.SimulatedCamera._image_motion

    def recorded(camera: sources.SimulatedCamera, pose: np.ndarray) -> np.ndarray | None:
        motion = image_motion(camera, pose)
        motions.append(np.nan if motion is None else float(np.hypot(*motion)))
        return motion

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(sources.SimulatedCamera, "_image_motion", recorded)
        trace = Trial(scenario_from_dict(data), params, 1, controller_kind="mpc").run(1.0)
    return np.asarray(trace.status), np.asarray(motions[: len(trace.status)])


def test_a_paced_approach_keeps_its_frames_sharp_and_an_unpaced_one_loses_them(
    params: RobotParams,
) -> None:
    status, motion = _approach(params, 0.0)  # unbounded: steps of 13-17 px, then held
    assert (status == "lost").sum() >= 3 and np.nanmax(motion) > 13.0
    status, motion = _approach(params, 5.0)  # shipped: 5 px of blur at exposure 0.5
    # the first steps are planned on the model's Jacobian, 12.9 px where 10 were planned
    # (that frame is lost); once the estimate has been updated, within 4 % of the bound
    assert (status == "lost").sum() <= 1 and np.nanmax(motion[3:]) <= 10.0 * 1.1
    assert status[-1] in ("ok", "settled")


def test_the_bound_is_the_blur_over_the_shutter_s_share_of_the_period(params) -> None:
    data = load_scenario("static").model_dump()
    for exposure, step_px in ((None, 10.0), (0.25, 20.0), (0.0, None)):  # (None: 0.5)
        data["camera_effects"]["exposure"] = exposure
        servo = VisualServo(params, default_camera(), scenario_from_dict(data))
        assert servo.tag_step_px == step_px
    data["camera_effects"]["exposure"] = 0.5
    data["controller"]["blur_px"] = 0.0
    assert VisualServo(params, default_camera(), scenario_from_dict(data)).tag_step_px is None

"""Perf sections for the cameras: rendering a 710 x 710 frame, detecting tags in it, and
tracking a clicked tissue patch (the markerless servo's Lucas-Kanade) from frame to frame."""

from __future__ import annotations

import itertools

import numpy as np

from app.perf.timing import Timing, time_call
from robot import kinematics as K
from robot.meshes import default_phantom, pineal_marker_board, static_circle_board
from robot.params import RobotParams
from servo.camera.model import default_camera
from servo.render.renderer import EndoscopeRenderer, Scene
from servo.render.textures import board_texture
from servo.vision.apriltag import TagDetector
from servo.vision.patch_tracker import PatchTracker


def _pineal_view(phantom) -> np.ndarray:
    """A camera 15 mm in front of the pineal marker, looking at it from the foramen."""
    fm = phantom.to_base(0.5 * (phantom.foramen_of_monro.p0 + phantom.foramen_of_monro.p1))
    pin = phantom.to_base(phantom.pineal)
    z = (pin - fm) / np.linalg.norm(pin - fm)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    pose[:3, 3] = pin - 0.015 * z
    return pose


def _patch_tracking(renderer: EndoscopeRenderer, brain: Scene, view: np.ndarray):
    """A call that tracks a tissue patch through the next of 60 frames of a camera sliding
    0.05 mm a frame across the ventricle wall beside the pineal marker (restarted at the end)."""
    frames = []
    for k in range(60):
        pose = view.copy()
        pose[:3, 3] += pose[:3, 0] * 0.05e-3 * k
        frames.append(renderer.render(pose, brain))
    tracker = PatchTracker(renderer.output)
    steps = itertools.cycle(range(len(frames) - 1))  # frame k -> k + 1
    click = np.array([200.0, 355.0])  # tissue left of the marker

    def track() -> None:
        k = next(steps)
        if k == 0 and tracker.start(frames[0], click).state != "tracking":
            raise RuntimeError(f"nothing to track at {click} px in the perf scene")
        tracker.update(frames[k + 1])

    return track


def vision_sections(params: RobotParams, n: int) -> list[Timing]:
    cam = default_camera()
    renderer = EndoscopeRenderer(cam)
    bench = Scene(planes=[board_texture(static_circle_board(params))])
    straight = K.camera_pose(np.zeros(6), params)
    rng = np.random.default_rng(0)

    def bench_pose() -> np.ndarray:
        pose = straight.copy()
        pose[:2, 3] += rng.uniform(-3e-3, 3e-3, 2)
        return pose

    phantom = default_phantom()
    brain = Scene(
        planes=[board_texture(pineal_marker_board(phantom))], cavities=phantom.cavities("base")
    )
    view = _pineal_view(phantom)
    frame = renderer.render(straight, bench)
    detector = TagDetector(cam)
    return [
        time_call("render: 710x710 bench frame", lambda: renderer.render(bench_pose(), bench), n),
        time_call("render: 710x710 phantom frame", lambda: renderer.render(view, brain), n),
        time_call(
            "detect: AprilTags in a 710x710 frame", lambda: detector.detect(frame), max(50, n // 4)
        ),
        time_call(
            "track: a tissue patch, frame to frame",
            _patch_tracking(renderer, brain, view),
            max(50, n // 4),
        ),
    ]

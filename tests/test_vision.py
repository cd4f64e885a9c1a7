"""Vision on rendered frames: tag detection accuracy and its search windows, sources,
calibration. Markerless tracking: tests/test_patch_tracking.py."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from app.cli import main
from robot import kinematics as K
from robot.meshes import static_circle_board
from robot.params import RobotParams
from servo.calibration import BoardSpec, CalibrationError
from servo.camera.model import default_camera
from servo.camera.rosyaml import load_camera
from servo.camera.sources import CameraError, OpenCVCamera
from servo.render.renderer import EndoscopeRenderer, RenderSettings, Scene
from servo.render.textures import (
    board_texture,
    checkerboard_texture,
)
from servo.scenarios.runner import Trial
from servo.scenarios.schema import load_scenario, scenario_from_dict
from servo.vision.apriltag import TagDetector


def _look(rot_vec: np.ndarray, pos: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = cv2.Rodrigues(np.asarray(rot_vec, float))[0]
    t[:3, 3] = pos
    return t


def _board_views(params: RobotParams, seed: int, views: list[tuple[float, float, float]]):
    """The static board rendered from each view (dx, dy [m], tilt [rad]) off the straight
    robot's camera: (image, tag id -> its true centre in the camera frame [m])."""
    cam = default_camera()
    board = static_circle_board(params)
    scene = Scene(planes=[board_texture(board)])
    renderer = EndoscopeRenderer(cam, RenderSettings(seed=seed))
    straight = K.camera_pose(np.zeros(6), params)
    for dx, dy, tilt in views:
        pose = straight @ _look([tilt, -tilt / 2, 0.3 * tilt], [dx, dy, 0.0])
        inv = np.linalg.inv(pose)

        def centre(tag_id: int, inv: np.ndarray = inv) -> np.ndarray:
            marker = next(m for m in board.markers if m.tag_id == tag_id)
            return inv[:3, :3] @ board.to_base(marker.centre[None])[0] + inv[:3, 3]

        yield renderer.render(pose, scene), centre


def test_the_tracked_tag_s_window_fits_the_tag_and_its_motion(params: RobotParams) -> None:
    """The servo searches its tag first in a window sized by the tag's image and its last
    motion (servo/visual_servo.py); a tag that jumped past it is found in the whole frame."""
    from servo.scenarios.runner import start_q
    from servo.visual_servo import (
        ROI_HALF_PX,
        WINDOW_MARGIN_PX,
        WINDOW_MOTION_SCALE,
        WINDOW_TAG_SCALE,
        VisualServo,
    )

    sc = load_scenario("static")
    target = sc.targets[0]
    servo = VisualServo(params, default_camera(), sc, "mpc", None, target, {})
    q = start_q(sc, params)
    views = [(0, 0, 0), (0, 0, 0), (6e-3, -4e-3, 0.0)]
    goal = np.array([355.0, 355.0])
    halves, tags = [], []
    for image, _ in _board_views(params, 3, views):
        step = servo.step(image, q, q, goal, 1 / 30)
        assert step.centre_px is not None  # found in every view
        tags.append(next(d for d in step.detections if d.tag_id == target))
        halves.append(servo.search_half_px)

    def reach(d) -> float:
        return float(np.max(np.abs(d.corners_px - d.centre_px)))

    # at rest: the tag's own size and its quiet zone, far less than the whole window
    rest = WINDOW_TAG_SCALE * reach(tags[1]) + WINDOW_MARGIN_PX
    assert halves[1] == pytest.approx(rest, abs=1.0) and halves[1] < 0.7 * ROI_HALF_PX
    # the jump left that window, tag and all: found by the whole-frame search, and the
    # next window allows for twice the jump
    moved = float(np.hypot(*(tags[2].centre_px - tags[1].centre_px)))
    assert moved > halves[1] + reach(tags[2])
    grown = WINDOW_TAG_SCALE * reach(tags[2]) + WINDOW_MOTION_SCALE * moved + WINDOW_MARGIN_PX
    assert halves[2] == pytest.approx(min(grown, ROI_HALF_PX))


def test_tag_centres_within_half_a_pixel_across_the_field(params: RobotParams) -> None:
    cam = default_camera()
    det = TagDetector(cam)
    errors, depths = [], []
    views = [
        (0, 0, 0),
        (4e-3, 0, 0.1),
        (-5e-3, 3e-3, -0.15),
        (2e-3, -6e-3, 0.2),
        (-3e-3, -3e-3, 0.0),
        (6e-3, 5e-3, -0.1),
    ]
    for image, true_centre in _board_views(params, 3, views):
        found = det.detect(image)
        assert len(found) >= 5
        for d in found:
            centre = true_centre(d.tag_id)
            errors.append(np.linalg.norm(d.centre_px - cam.project(centre[None])[0]))
            depths.append((d.depth, centre[2]))
            # the pose: tag z points away from the camera, into the print (a 3 mm tag seen
            # nearly frontally leaves IPPE's two planar solutions close: allow ~35 deg)
            assert d.pose[:3, 2] @ np.array([0, 0, 1.0]) > 0.8
    assert np.median(errors) <= 0.5
    est, true = np.array(depths).T
    np.testing.assert_allclose(est, true, rtol=0.05)


def test_opencv_source_reads_a_video_file(tmp_path: Path) -> None:
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (400, 400))
    assert writer.isOpened()
    for i in range(8):
        frame = np.full((400, 400, 3), 20 * i, np.uint8)
        cv2.putText(frame, str(i), (150, 250), cv2.FONT_HERSHEY_SIMPLEX, 4, (255, 255, 255), 8)
        writer.write(frame)
    writer.release()
    cam = default_camera()
    src = OpenCVCamera(str(path), cam, stale_after_s=0.15)
    try:
        import time

        deadline = time.monotonic() + 5.0
        while src.latest() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        frame = src.latest()
        assert frame is not None and frame.image.shape == (710, 710, 3)
        while src.state == "ok" and time.monotonic() < deadline:
            time.sleep(0.02)
        assert src.state == "error" and "stopped" in src.error  # the file ended
        assert src.latest().seq == 8
    finally:
        src.close()
    assert src.state == "closed"
    with pytest.raises(CameraError, match="could not be opened"):
        OpenCVCamera(str(tmp_path / "missing.avi"), cam)


def _render_calibration_images(folder: Path, n: int = 12) -> None:
    cam = default_camera()
    pose0 = np.eye(4)
    pose0[2, 3] = 0.018
    plane = checkerboard_texture(9, 6, 2e-3, pose0)
    renderer = EndoscopeRenderer(cam, RenderSettings(seed=9, vignetting=0.2))
    rng = np.random.default_rng(4)
    for i in range(n):
        tilt = rng.uniform(-0.35, 0.35, 3) * np.array([1, 1, 0.5])
        # spread the views over the field: the periphery pins down the distortion
        shift = [rng.uniform(-5e-3, 5e-3), rng.uniform(-5e-3, 5e-3), rng.uniform(-3e-3, 3e-3)]
        board_pose = pose0 @ _look(tilt, shift)
        img = renderer.render(np.eye(4), Scene(planes=[plane.with_pose(board_pose)]))
        cv2.imwrite(str(folder / f"board_{i}.png"), img)


def test_calibration_recovers_the_camera(tmp_path: Path, capsys) -> None:
    _render_calibration_images(tmp_path)
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.zeros((710, 710, 3), np.uint8))
    images = sorted(str(p) for p in tmp_path.glob("*.png"))
    out = tmp_path / "camera.yaml"
    assert main(["calibrate", *images, "--board", "checkerboard:9x6:2.0mm", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "skipped" in printed and "blank.png" in printed
    cam, truth = load_camera(out), default_camera()
    assert cam.fx == pytest.approx(truth.fx, rel=0.01)
    assert cam.fy == pytest.approx(truth.fy, rel=0.01)
    mean_err = float(printed.split("mean reprojection error ")[1].split(" px")[0])
    assert mean_err <= 0.3


def test_calibration_errors(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="checkerboard:COLSxROWS"):
        BoardSpec.parse("chessboard:9x6")
    _render_calibration_images(tmp_path, n=2)
    from servo.calibration import calibrate

    with pytest.raises(CalibrationError, match="at least 4"):
        calibrate(sorted(tmp_path.glob("*.png")), BoardSpec.parse("checkerboard:9x6:2.0mm"))


def test_a_tag_found_straightened_is_where_the_plain_search_finds_it(
    params: RobotParams,
) -> None:
    """``detect_undistorted`` (the servo's last look for a tag the lens bends past the quad
    fit) returns the image's pixels, as ``detect`` does: the same tags, centres within half a
    pixel of the truth across the field, depths within 5 %."""
    cam = default_camera()
    det = TagDetector(cam)
    errors = []
    views = [(0, 0, 0), (5e-3, -3e-3, 0.15), (-6e-3, 4e-3, -0.2)]
    for image, true_centre in _board_views(params, 4, views):
        plain = det.detect(image)
        assert len(plain) >= 5
        for d in plain:
            again = [
                s for s in det.detect_undistorted(image, d.centre_px, 90) if s.tag_id == d.tag_id
            ]
            assert len(again) == 1, f"tag {d.tag_id} at {d.centre_px} not found straightened"
            centre = true_centre(d.tag_id)
            errors.append(np.linalg.norm(again[0].centre_px - cam.project(centre[None])[0]))
            assert again[0].depth == pytest.approx(centre[2], rel=0.05)
    assert np.median(errors) <= 0.5 and max(errors) <= 1.0, errors


@pytest.mark.parametrize("desired_px", [(510.0, 170.0), (540.0, 220.0), (520.0, 160.0)])
def test_the_pineal_marker_servoed_near_the_field_s_rim_stays_in_view(
    params: RobotParams, desired_px: tuple[float, float]
) -> None:
    """The biopsy's marker servoed into the field's outer ring (58-60 deg off the axis),
    inside the servo's reach, with no forceps. The lens simulated before stretched that
    ring (its magnification rose again past 50 deg, to 1.7 at the rim), the tag reached
    past the rim, and both goals lost it for 6 frames on the way; with a barrel's
    magnification (falling out to the rim) it is seen in every frame and brought within
    10 px (the second goal then closes slowly: 4 px after 5 s; since the MPC keeps the tag's
    image step within what its detector reads through the motion blur, 2026-12-25, its
    approach is slower and it reaches the wall elsewhere: within 10 px after 4 s, 8.6 px
    after 5 s; not looked into). At the
    third the tag is whole and clear, but its paper reaches past the rim, whose dark met
    the tag's border at a corner: lost for good until the detector lit the dark beyond the
    rim (apriltag.py, ``TagDetector._window``)."""
    base = load_scenario("biopsy").model_dump()
    sc = scenario_from_dict({**base, "disturbances": [], "desired_px": list(desired_px)})
    trace = Trial(sc, params, target=30).run(duration_s=4.0)
    assert not trace.alarms
    assert set(trace.status) <= {"ok", "settled"}, sorted(set(trace.status))
    assert trace.error_px[-1] < 10.0

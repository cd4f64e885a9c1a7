"""Vision on rendered frames: tag detection accuracy, markerless tracking, sources, calibration."""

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
    TexturedPlane,
    board_texture,
    checkerboard_texture,
    tissue_texture,
)
from servo.scenarios.runner import Trial
from servo.scenarios.schema import load_scenario, scenario_from_dict
from servo.vision.apriltag import TagDetector
from servo.vision.patch_anchor import AnchorSettings, PatchAnchor
from servo.vision.patch_tracker import PatchTracker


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


def _tissue_plane(distance: float) -> TexturedPlane:
    pose = np.eye(4)
    pose[2, 3] = distance
    tex = tissue_texture(512, seed=2)
    tex = np.tile(tex, (3, 3, 1))  # 1536 px at 20 px/mm: 77 mm of wall
    return TexturedPlane("wall", pose, (tex.shape[1] / 20e3, tex.shape[0] / 20e3), tex)


def test_patch_tracker_follows_a_50px_motion_then_loses_it() -> None:
    cam = default_camera()
    plane = _tissue_plane(0.02)
    scene = Scene(planes=[plane])
    renderer = EndoscopeRenderer(cam, RenderSettings(seed=5))
    tracker = PatchTracker(cam)
    target = np.array([0.0, 0.0, 0.02])  # the wall point under the clicked pixel
    pose = np.eye(4)
    res = tracker.start(renderer.render(pose, scene), cam.project(target[None])[0])
    assert res.state == "tracking"
    step = 50.0 / 10 / cam.fx * 0.02  # camera shift per frame for ~5 px of image motion
    errors = []
    for k in range(1, 11):
        pose[0, 3] = k * step
        res = tracker.update(renderer.render(pose, scene))
        assert res.state == "tracking" and res.confidence > 0.3
        truth = cam.project((target - pose[:3, 3])[None])[0]
        errors.append(np.linalg.norm(res.point_px - truth))
    moved = np.linalg.norm(cam.project((target - pose[:3, 3])[None])[0] - cam.centre)
    assert moved >= 49.0
    assert max(errors) < 2.0
    # keep moving until the patch leaves the circular field: an explicit, latched "lost"
    for k in range(11, 200):
        pose[0, 3] = k * step * 4
        res = tracker.update(renderer.render(pose, scene))
        if res.state == "lost":
            break
    assert res.state == "lost" and res.point_px is None
    assert tracker.update(renderer.render(np.eye(4), scene)).state == "lost"


def test_features_strung_on_a_line_have_a_small_aspect() -> None:
    """The edge check (min_aspect): features on a line, which Lucas-Kanade cannot follow along
    it, have a small aspect, a round patch of texture a large one."""
    from servo.vision.patch_tracker import _aspect

    line = np.column_stack([np.linspace(0, 40, 20), 0.5 * np.sin(np.arange(20))])
    disc = np.random.default_rng(0).uniform(-20, 20, (40, 2))
    assert _aspect(line) < 0.05 and _aspect(disc) > 0.6


@pytest.mark.parametrize("texture_check", [True, False], ids=["refused", "check-off"])
def test_a_click_on_blank_paper_is_refused_not_followed_along_the_light(
    params: RobotParams, texture_check: bool
) -> None:
    """A click on the static board's blank paper, 30 px inside its rim (480, 300) px: the
    square window's SD is 17 grey levels (the rim in its corners, the light's gradient), but
    the disc's texture is sensor noise (texture-to-noise 0.51). Its features, noise, follow
    the light, which moves with the camera: with the check off the servo holds a point that
    slides 160 px from the true one, with no alarm. With it the click is refused at once."""
    import servo.vision.patch_tracker as patch_tracker

    sc = scenario_from_dict(
        {**load_scenario("static").model_dump(), "targets": [], "patches_px": [[480.0, 300.0]]}
    )
    trial = Trial(sc, params, None, seed=300)
    trial.patch_px = (480.0, 300.0)
    if not texture_check:
        original = patch_tracker.PatchTracker.__init__

        def without(self, camera, **kw) -> None:
            original(self, camera, **{**kw, "min_texture_to_noise": 0.0})

        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(patch_tracker.PatchTracker, "__init__", without)
            trace = trial.run(duration_s=1.0)
        seen = np.asarray(trace.true_error_px)[np.asarray(trace.status) == "ok"]
        tracked = np.asarray(trace.error_px)[np.asarray(trace.status) == "ok"]
        assert not trace.alarms and np.max(np.abs(seen - tracked)) > 100.0  # what it prevents
        return
    trace = trial.run(duration_s=1.0)
    assert trace.alarms and "nothing to track" in trace.alarms[0][1]
    assert not np.any(np.asarray(trace.status) == "ok")


def _tissue_frame(size: int) -> np.ndarray:
    grey = cv2.cvtColor(np.tile(tissue_texture(512, seed=4), (2, 2, 1)), cv2.COLOR_BGR2GRAY)
    return grey[:size, :size].copy()


def test_the_anchor_finds_the_clicked_point_under_a_scaled_turned_patch() -> None:
    """The click's template aligned (ECC, affine) to a frame in which the patch is 8 % larger,
    turned 6 deg and moved (26, -17) px: from a start 4 px off (the features' motion with
    an error in it), the point lands within 0.3 px. Told a motion 10 px wrong while the point
    barely moved, the alignment would move it 10 px, more than a settled frame's bound (3 px
    plus a quarter of the motion): not kept, and the point stays where the motion put it."""
    cam = default_camera()
    frame0 = _tissue_frame(cam.width)
    click = np.array([355.0, 355.0])
    warp = cv2.getRotationMatrix2D(tuple(click), 6.0, 1.08)
    warp[:, 2] += [26.0, -17.0]
    frame1 = cv2.warpAffine(frame0, warp, (cam.width, cam.height), flags=cv2.INTER_LINEAR)
    truth = warp @ np.append(click, 1.0)
    anchor = PatchAnchor(cam, frame0, click, 30.0, AnchorSettings())
    assert PatchAnchor.fits(cam, click, 30.0) and not PatchAnchor.fits(cam, [20.0, 355.0], 30.0)
    point = anchor.follow(frame1, truth - click + [3.0, -2.6])
    assert anchor.aligned and np.linalg.norm(point - truth) < 0.3
    assert anchor.last_correlation > 0.95
    still = PatchAnchor(cam, frame0, click, 30.0, AnchorSettings())
    told = np.array([10.0, 0.0])  # the features' motion, 10 px wrong: the point did not move
    point = still.follow(frame0, told)
    assert not still.aligned and still.last_step_px > 9.0
    assert np.allclose(point, click + told)
    blank = PatchAnchor(cam, frame0, click, 30.0, AnchorSettings())
    point = blank.follow(np.full_like(frame0, 128), np.zeros(2))  # nothing to align to
    assert not blank.aligned and np.allclose(point, click)


def test_the_anchor_counts_alignments_not_kept_in_a_row() -> None:
    """The rule, with ECC's answers given: a kept alignment resets the count, one not kept
    adds to it, a frame it could not run on (the crop off the image) does neither; 10 in a
    row is a disagreement (which loses the patch)."""
    cam = default_camera()
    frame = _tissue_frame(cam.width)
    click = np.array([355.0, 355.0])
    answers: list[tuple[float, np.ndarray] | None] = []

    class Given(PatchAnchor):
        def _align(self, grey: np.ndarray, w0: np.ndarray) -> tuple[float, np.ndarray] | None:
            return answers.pop(0)

    anchor = Given(cam, frame, click, 30.0, AnchorSettings())
    here = np.hstack([np.eye(2), np.zeros((2, 1))])
    far = here + np.array([[0, 0, 12.0], [0, 0, 0]])  # 12 px from W0: over a settled frame's bound
    answers += [(0.9, far)] * 9 + [None] + [(0.9, here)] + [(0.5, here)] * 9 + [(0.9, far)]
    counts = []
    for _ in range(len(answers)):
        anchor.follow(frame, np.zeros(2))
        counts.append((anchor.rejected_in_a_row, anchor.disagrees))
    assert counts[8] == (9, False) and counts[9] == (9, False)  # ECC did not run: no change
    assert counts[10] == (0, False)  # kept
    assert counts[19] == (9, False) and counts[20] == (10, True)  # low correlation, then far


def test_a_markerless_point_the_features_carry_off_is_lost_not_held(
    params: RobotParams, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A click on the static board at (280, 200) px (seed 700, a tag's neighbourhood): the
    features carried the point away while the click's template disagreed frame after frame,
    and the servo held it "on target" 70 px from the true point with no alarm. Ten frames
    of disagreement in a row lose the patch: SERVO pauses with "target lost"."""
    import dataclasses
    import functools

    import servo.visual_servo as visual_servo

    sc = scenario_from_dict(
        {**load_scenario("static").model_dump(), "targets": [], "patches_px": [[280.0, 200.0]]}
    )

    def run(settings: AnchorSettings) -> tuple[list[tuple[float, str]], np.ndarray, np.ndarray]:
        tracker = functools.partial(PatchTracker, anchor=settings)
        monkeypatch.setattr(visual_servo, "PatchTracker", tracker)
        trial = Trial(sc, params, None, seed=700)
        trial.patch_px = (280.0, 200.0)
        trace = trial.run(duration_s=2.0)
        off = np.asarray(trace.true_feature) - np.asarray(trace.feature)
        return trace.alarms, np.asarray(trace.t), np.linalg.norm(off, axis=1)

    alarms, _, _ = run(AnchorSettings())
    assert len(alarms) == 1 and "target lost" in alarms[0][1]
    lost_s = alarms[0][0]
    # the rule off: held on, far from the true point, well past that. (Later, the features
    # themselves may fail: on one machine held 2 s, on another (another CPU, so other
    # rounding in OpenCV's optical flow) lost after 1.7 s, 2026-12-23.)
    alarms, t, off_px = run(dataclasses.replace(AnchorSettings(), max_rejected_frames=10**6))
    held_s = alarms[0][0] if alarms else np.inf
    assert held_s > lost_s + 0.3
    assert np.nanmax(off_px[t < lost_s]) > 30.0


def test_a_markerless_point_brought_to_the_centre_does_not_drift_silently(
    params: RobotParams, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A click at (300, 450) px on seed 701 (a seed the bench never runs), brought to the
    centre through re-keyed frames: the tracker's features alone hold it "on target" while
    the true point is 10 px away, with no alarm. Corrected against the click's own template,
    the tracked point stays within 3 px of the true one over the last 0.5 s. (Until
    2026-12-22, from the scenario's earlier start pose: (300, 525) px on seed 700, 12 px.)"""
    import functools

    import servo.visual_servo as visual_servo

    def gap(anchor: AnchorSettings | None) -> float:
        tracker = functools.partial(PatchTracker, anchor=anchor)
        monkeypatch.setattr(visual_servo, "PatchTracker", tracker)
        trial = Trial(load_scenario("markerless"), params, None, seed=701)
        trial.patch_px = (300.0, 450.0)
        trace = trial.run(duration_s=1.5)
        assert not trace.alarms
        last = slice(-round(0.5 / trace.period_s), None)
        off = np.asarray(trace.true_feature)[last] - np.asarray(trace.feature)[last]
        return float(np.max(np.linalg.norm(off, axis=1)))

    assert gap(AnchorSettings()) < 3.0
    assert gap(None) > 8.0  # the features alone: what it was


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
    10 px (the second goal then closes slowly, 4 px after 5 s: not looked into). At the
    third the tag is whole and clear, but its paper reaches past the rim, whose dark met
    the tag's border at a corner: lost for good until the detector lit the dark beyond the
    rim (apriltag.py, ``TagDetector._window``)."""
    base = load_scenario("biopsy").model_dump()
    sc = scenario_from_dict({**base, "disturbances": [], "desired_px": list(desired_px)})
    trace = Trial(sc, params, target=30).run(duration_s=1.5)
    assert not trace.alarms
    assert set(trace.status) <= {"ok", "settled"}, sorted(set(trace.status))
    assert trace.error_px[-1] < 10.0

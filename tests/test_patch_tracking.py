"""Markerless tracking of a clicked tissue point on rendered frames: the Lucas-Kanade
patch tracker, its template anchor, and the servo's markerless points in the bench."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from robot.params import RobotParams
from servo.camera.model import default_camera
from servo.render.renderer import EndoscopeRenderer, RenderSettings, Scene
from servo.render.textures import TexturedPlane, tissue_texture
from servo.scenarios.runner import Trial
from servo.scenarios.schema import load_scenario, scenario_from_dict
from servo.vision.patch_anchor import AnchorSettings, PatchAnchor
from servo.vision.patch_tracker import PatchTracker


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
    assert trace.alarms[0][1].endswith("no texture, only the sensor's noise")
    assert not np.any(np.asarray(trace.status) == "ok")


def _tissue_frame(size: int) -> np.ndarray:
    grey = cv2.cvtColor(np.tile(tissue_texture(512, seed=4), (2, 2, 1)), cv2.COLOR_BGR2GRAY)
    return grey[:size, :size].copy()


def test_a_patch_too_bright_or_too_dark_is_refused_with_what_to_do() -> None:
    """Tissue clipped white by the light (or lost in the dark) has too little contrast to
    track, and the refusal says which, and what to change: the same tissue under 0.7 of the
    light is taken. Sensor noise alone is refused as no texture, bright or not."""
    cam = default_camera()
    tissue = _tissue_frame(cam.width).astype(float)
    click = np.array([355.0, 355.0])
    rng = np.random.default_rng(0)

    def shot(scene: np.ndarray, light: float = 1.0) -> np.ndarray:  # with the sensor's noise
        return np.clip(light * scene + rng.normal(0, 2, scene.shape), 0, 255).astype(np.uint8)

    assert PatchTracker(cam).start(shot(tissue), click).state == "tracking"
    clipped = PatchTracker(cam).start(shot(tissue + 100), click)  # 83 % of it at 255
    assert clipped.state == "lost"
    assert clipped.refused.startswith("too bright") and clipped.refused.endswith("dim the light")
    assert PatchTracker(cam).start(shot(tissue + 100, light=0.7), click).state == "tracking"
    dark = PatchTracker(cam).start(shot(tissue, light=0.05), click)
    assert dark.state == "lost" and dark.refused.endswith("raise the light")
    for level in (128.0, 250.0):
        blank = PatchTracker(cam).start(shot(np.full(tissue.shape, level)), click)
        assert blank.state == "lost" and blank.refused == "no texture, only the sensor's noise"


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

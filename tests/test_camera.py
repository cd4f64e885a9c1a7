"""Camera model, interaction matrix, camera files, renderer basics."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from robot import kinematics as K
from robot.meshes import static_circle_board
from robot.params import RobotParams
from servo.camera.model import (
    default_camera,
    interaction_matrix,
    pixel_interaction_matrix,
    translational_block,
)
from servo.camera.rosyaml import CameraFileError, camera_to_dict, load_camera, save_camera
from servo.camera.sources import SimulatedCamera
from servo.render.renderer import EndoscopeRenderer, RenderSettings, Scene
from servo.render.textures import board_texture


def _rot(rv: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(rv, float))[0]


def test_default_intrinsics_match_the_papers_mpe() -> None:
    cam = default_camera()
    assert (cam.width, cam.height) == (710, 710)
    # 2.6 mm seen at 20 mm spans 30 px at the image centre
    px = cam.project(np.array([[-1.3e-3, 0, 0.02], [1.3e-3, 0, 0.02]]))
    assert px[1, 0] - px[0, 0] == pytest.approx(30.0, rel=2e-3)
    native = cam.scaled(400, 400)
    assert native.fx == pytest.approx(130.01, rel=1e-4)


def test_project_unproject_round_trip(rng: np.random.Generator) -> None:
    cam = default_camera()
    xy = rng.uniform(-1.0, 1.0, (500, 2))
    z = rng.uniform(0.005, 0.05, 500)
    pts = np.column_stack([xy * z[:, None], z])
    px = cam.project(pts)
    assert cam.in_field(px).mean() > 0.5
    np.testing.assert_allclose(cam.unproject(px, z), pts, atol=1e-9)


def test_interaction_matrix_against_finite_differences(rng: np.random.Generator) -> None:
    cam = default_camera()
    dt = 1e-6
    for _ in range(20):
        p = np.append(rng.uniform(-0.6, 0.6, 2) * 0.02, 0.02)
        twist = rng.normal(size=6) * np.array([0.01, 0.01, 0.01, 0.3, 0.3, 0.3])
        v, w = twist[:3], twist[3:]
        # the camera moves by (v, w) dt: the point in the new camera frame
        p_new = _rot(-w * dt) @ (p - v * dt)
        fd = (cam.project(p_new[None]) - cam.project(p[None]))[0] / dt
        px = cam.project(p[None])
        lo = pixel_interaction_matrix(cam, px, p[2])[0]
        np.testing.assert_allclose(lo @ twist, fd, rtol=2e-4, atol=1e-3)
    lm = translational_block(interaction_matrix(np.zeros((1, 2)), 0.02))[0]
    np.testing.assert_allclose(lm, [[-50, 0, 0], [0, -50, 0]])  # eq. (lo) at the centre


def test_camera_file_round_trip(tmp_path: Path) -> None:
    cam = default_camera("sheath")
    save_camera(cam, tmp_path / "cam.yaml")
    back = load_camera(tmp_path / "cam.yaml")
    assert back.name == "sheath" and back.width == 710
    np.testing.assert_allclose(back.K, cam.K)
    np.testing.assert_allclose(back.dist, cam.dist)
    written = yaml.safe_load((tmp_path / "cam.yaml").read_text())
    assert written["distortion_model"] == "rational_polynomial"  # the simulated lens's 8
    five = replace(cam, dist=np.array([-0.2, 0.04, 0.0, 0.0, 0.0]))  # a calibration's 5
    save_camera(five, tmp_path / "five.yaml")
    assert yaml.safe_load((tmp_path / "five.yaml").read_text())["distortion_model"] == "plumb_bob"
    np.testing.assert_allclose(load_camera(tmp_path / "five.yaml").dist, five.dist)


def test_the_simulated_lens_is_a_barrel_out_to_the_field_s_rim() -> None:
    """The radial magnification d r_d / d r falls monotonically from the centre to the rim
    of the circular field, which is 70 deg off the axis. (The polynomial k1 = -0.25,
    k2 = 0.05 simulated before fell to 0.44 at 50 deg and rose to 1.7 at the rim: its outer
    ring stretched 4x, and a tag servoed there reached past the rim.) Within 45 deg it is
    that polynomial still, to 0.05 px."""
    cam = default_camera()
    angle = np.radians(np.linspace(0.0, 75.0, 1501))
    rays = np.column_stack([np.tan(angle), np.zeros_like(angle), np.ones_like(angle)])
    radius_px = cam.project(rays)[:, 0] - cam.cx
    inside = radius_px <= cam.field_radius_px
    magnification = np.gradient(radius_px, rays[:, 0])[inside] / cam.fx
    assert np.all(np.diff(magnification) < 0) and magnification.min() > 0.3
    assert 69.0 <= np.degrees(angle[inside][-1]) <= 71.0
    before = replace(cam, dist=np.array([-0.25, 0.05, 0.0, 0.0, 0.0]))
    central = angle <= np.radians(45.0)
    drift_px = np.abs(before.project(rays[central])[:, 0] - cam.cx - radius_px[central])
    assert drift_px.max() < 0.05


@pytest.mark.parametrize(
    ("change", "named"),
    [
        (lambda d: d["camera_matrix"].update(data=[1.0] * 8), "camera_matrix.*expected 9 numbers"),
        (lambda d: d.pop("image_width"), "image_width: missing"),
        (lambda d: d.update(distortion_model="fisheye9"), "distortion_model"),
        (lambda d: d.update(lens="wide"), "lens: unknown"),
        (lambda d: d["camera_matrix"]["data"].__setitem__(0, -5.0), "focal lengths"),
    ],
)
def test_bad_camera_file_names_the_field(tmp_path: Path, change, named: str) -> None:
    data = camera_to_dict(default_camera())
    change(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(CameraFileError, match=named):
        load_camera(path)
    path.write_text("image_width: [unclosed")
    with pytest.raises(CameraFileError, match="not valid YAML"):
        load_camera(path)


def test_renderer_follows_pose_light_and_latency(params: RobotParams) -> None:
    cam = default_camera()
    scene = Scene(planes=[board_texture(static_circle_board(params))])
    pose = K.camera_pose(np.zeros(6), params)
    renderer = EndoscopeRenderer(cam, RenderSettings(noise_sigma=0.0, exposure=0.0))
    a = renderer.render(pose, scene)
    assert a.shape == (710, 710, 3) and a.dtype == np.uint8
    moved = pose.copy()
    moved[0, 3] += 1e-3
    b = renderer.render(moved, scene)
    assert np.abs(a.astype(int) - b).mean() > 1.0
    dim = renderer.render(pose, scene, illumination=0.3)
    assert dim.mean() < 0.5 * a.mean()
    # the circular field: corners are black
    assert a[:20, :20].max() == 0
    # one frame of latency delivers the previous pose's image
    poses = iter([pose, moved, moved])
    sim = SimulatedCamera(cam, scene, lambda: next(poses), renderer, latency_frames=1)
    first = sim.grab().image
    second = sim.grab().image
    np.testing.assert_array_equal(first, second)  # still the first pose
    assert np.abs(sim.grab().image.astype(int) - b).max() == 0


def test_motion_blur_softens_edges(params: RobotParams) -> None:
    cam = default_camera()
    scene = Scene(planes=[board_texture(static_circle_board(params))])
    pose = K.camera_pose(np.zeros(6), params)
    r = EndoscopeRenderer(cam, RenderSettings(noise_sigma=0.0))
    sharp = r.render(pose, scene).astype(float)
    blurred = r.render(pose, scene, motion_px=np.array([30.0, 0.0])).astype(float)
    assert np.abs(np.diff(blurred, axis=1)).mean() < 0.8 * np.abs(np.diff(sharp, axis=1)).mean()


def test_wall_tissue_is_drawn_where_the_geometry_puts_it(params: RobotParams) -> None:
    """The walls' texture coordinates are cast on a coarse grid and upsampled: at each pixel
    they must match the ray through that pixel's centre, or the bench judges a tracker
    against a point the renderer did not draw there. With the grid spaced corner to corner
    the tissue was drawn a median 2.6 px (90th percentile 5.3 px) from its place."""
    from servo.render.renderer import COARSE
    from servo.render.walls import wall_texture
    from servo.scenarios.runner import simulated_robot
    from servo.scenarios.schema import load_scenario
    from servo.scenarios.world import World

    sc = load_scenario("markerless")  # in the ventricle: tissue fills the view
    pose = simulated_robot(sc, params, 0).plant.state.frames[f"{sc.camera}_camera"]
    cavities = World.build(sc, params, None).scene.cavities
    renderer = EndoscopeRenderer(default_camera(), RenderSettings(grey=True))
    rot, origin = pose[:3, :3], pose[:3, 3]

    def unit(d: np.ndarray) -> np.ndarray:
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    coarse = unit(renderer._coarse_rays.reshape(-1, 3) @ rot.T)
    assert coarse.shape == (COARSE * COARSE, 3)
    drawn = renderer._half_res_maps(wall_texture(cavities, origin, coarse)[0])
    s = renderer.sensor
    h, w = drawn.shape[:2]
    gx, gy = np.meshgrid(np.arange(w) * 2 + 0.5, np.arange(h) * 2 + 0.5)  # half-res centres
    xy = s.normalise(np.stack([gx, gy], -1).reshape(-1, 2))
    rays = unit(np.column_stack([xy, np.ones(len(xy))]) @ rot.T)
    exact, _, hit = wall_texture(cavities, origin, rays)
    exact = exact.reshape(h, w, 2)
    # texture px per output px, from the exact map's neighbours (a half-res pixel is two
    # sensor pixels; the output is the sensor resized to 710 px)
    out_px_per_cell = 2 * default_camera().width / s.width
    per_px = np.linalg.norm(np.diff(exact, axis=1), axis=-1)[:-1] / out_px_per_cell
    err_tex = np.linalg.norm(drawn - exact, axis=-1)[:-1, :-1]
    inside = (np.hypot(gx - s.cx, gy - s.cy) < 0.9 * s.field_radius_px)[:-1, :-1]
    inside &= (hit.reshape(h, w) >= 0)[:-1, :-1] & (per_px < 3 * np.median(per_px))  # no seam
    err_px = err_tex[inside] / per_px[inside]
    assert np.median(err_px) < 1.0 and np.percentile(err_px, 90) < 1.5, (
        np.median(err_px),
        np.percentile(err_px, 90),
    )


def test_sensor_noise_is_added_with_saturation(params: RobotParams) -> None:
    """The noise bank's frames, kept as the levels each raises and those it lowers, add to
    the noiseless frame as the signed noise would, clipped to 0..255: a frame rendered with
    noise is the noiseless one plus one of the bank's frames, circularly shifted by rows."""
    cam = default_camera()
    scene = Scene(planes=[board_texture(static_circle_board(params))])
    pose = K.camera_pose(np.zeros(6), params)
    noisy = EndoscopeRenderer(cam, RenderSettings(noise_sigma=6.0, seed=5, grey=True))
    clean = EndoscopeRenderer(cam, RenderSettings(noise_sigma=0.0, seed=5, grey=True))
    clean.output = noisy.output = noisy.sensor  # compare on the sensor, before the resize
    base = clean.render(pose, scene).astype(int)
    got = noisy.render(pose, scene).astype(int)
    assert base.min() == 0 and base.max() > 200  # dark rim: the saturation is exercised
    signed = [up.astype(int) - down.astype(int) for up, down in noisy._noise_bank]
    assert max(np.abs(s).max() for s in signed) > 10
    assert all((np.minimum(up, down) == 0).all() for up, down in noisy._noise_bank)
    matches = [
        np.array_equal(got, np.clip(base + np.roll(s, shift, axis=0), 0, 255))
        for s in signed
        for shift in range(1, s.shape[0])
    ]
    assert sum(matches) == 1

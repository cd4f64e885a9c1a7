"""The 3-D scene in viser: the phantom, the robot following the plant's true shape, camera
frustums with their live images, the targets and the camera-position box. View-only: nothing
in it commands the robot. It runs in the web process and reads only the controller's snapshots
(link.py): the true shape where a simulator publishes one, else the model at the measured q.

The robot is one skinned mesh per body (one bone per ring); each update only moves bones,
inside ``server.atomic()``, never re-sending the mesh.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import cv2
import numpy as np
import viser
import viser.transforms as vtf

from app.console.access import check_port_free
from app.console.config import SceneConfig
from app.console.link import ControllerLink
from app.console.proximity import ROBOT_COLOURS, robot_colours
from app.console.scene_views import FRUSTUM_SCALE_M, OVERVIEW, ViewPresets
from app.console.viser_proxy import admit_only_the_proxy, make_scene_key
from robot import kinematics as K
from robot.meshes import RobotMesh, default_phantom
from robot.params import RobotParams
from servo.safety import SHEATH_STOP
from servo.scenarios.world import World
from sessions.replay import Replay

# (colour, opacity) per phantom part. Each translucent layer costs a full PBR fragment per
# pixel it covers, and a browser without a GPU pays that on its CPU: see _add_phantom.
PHANTOM_COLOURS = {
    "brain": ((230, 190, 190), 0.07),  # a hint of the brain: the robot shows through
    "lateral_ventricle_right": ((120, 170, 240), 0.35),
    "lateral_ventricle_left": ((120, 170, 240), 0.35),
    "third_ventricle": ((120, 170, 240), 0.35),
    "anterior_third_ventricle": ((120, 170, 240), 0.35),
    "foramen_of_monro": ((250, 220, 90), 0.6),
    "pineal_region": ((200, 90, 230), 0.45),  # the biopsy target: violet, unlike the robot
    "burr_hole": ((200, 200, 200), 0.5),
}


def _wxyz(rot: np.ndarray) -> np.ndarray:
    return vtf.SO3.from_matrix(rot).wxyz


class Scene3D:
    def __init__(
        self,
        link: ControllerLink,
        params: RobotParams,
        world: World,
        config: SceneConfig,
        host: str = "127.0.0.1",
        port: int = 8080,
    ) -> None:
        self.link, self.params, self.world = link, params, world
        check_port_free(host, port, "the 3-D scene", "--viser-port")  # viser would move on
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.port = self.server.get_port()
        # only the backend's /viser proxy, which knows this key, gets the scene
        self.proxy_key = make_scene_key()
        self.refused: Callable[[str], None] = lambda _: None  # for the audit summary
        admit_only_the_proxy(self.server, self.proxy_key, lambda text: self.refused(text))
        # one ring per notch unit is smooth enough on screen and keeps bone updates cheap
        self.mesh = RobotMesh(params, subdivisions=1)
        self.config = config
        self.rate_hz = self.config.rate_hz  # the current update rate (it yields when congested)
        # () -> whether the pages keep up with the camera stream (streams.StreamMonitor)
        self.keeping_up: Callable[[], bool] = lambda: True
        # while a session is replayed the scene follows it: () -> the newest open Replay
        self.replay_source: Callable[[], Replay | None] = lambda: None
        self.shown_q: np.ndarray | None = None  # the actuators the robot mesh shows
        self.images_on: Callable[[], bool] = lambda: True  # camera images on the frustums
        # the wall fixture's (margin, slowing, sheath press) [mm] for the proximity colours
        # (None: no anatomy)
        self.wall_bounds_mm: tuple[float, float, float] | None = None
        self._shown_colours = robot_colours(None, 0.0, 0.0, 0.0)
        self._stop = threading.Event()
        self._sent: dict[str, np.ndarray] = {}  # per body: the bone poses last sent
        self._build()
        self._thread = threading.Thread(target=self._run, name="scene3d", daemon=True)

    def _build(self) -> None:
        # dark, no viser branding; viser's own panel folded away: the scene is the point
        self.server.gui.configure_theme(dark_mode=True, show_logo=False, show_share_button=False)
        self.server.gui.main_panel.minimize()
        self._latest = self._frames()
        self.views = ViewPresets(self.server, self._centreline, lambda: self._camera_pose("sheath"))
        start = self.views.pose(OVERVIEW)  # the robot in the anatomy, from the side
        cam = self.server.initial_camera
        cam.look_at, cam.position = tuple(start.look_at), tuple(start.position)
        cam.up = tuple(start.up)
        cam.near = 0.001
        s = self.server.scene
        s.add_light_ambient("/lights/ambient", intensity=0.6)  # nothing in the scene is in shade
        # no shadow maps: they add nothing in a translucent phantom, and a browser without a GPU
        # re-renders them for seconds after every camera move or resize
        s.configure_default_lights(cast_shadow=False)
        # no environment map (viser's default is an HDRI): it adds reflections nobody needs
        # here, and on software WebGL it cost 2.6x the frame time of the scene without it
        s.configure_environment_map(hdri=None)
        if self.world.scenario.board == "pineal":
            self._add_phantom()
        board = self.world.board.mesh()
        s.add_mesh_simple("/targets/board", board.vertices, board.faces, color=(240, 240, 240))
        box = self.world.scenario.camera_box_mm
        if box is not None:
            lo, hi = np.array(box[:3]) * 1e-3, np.array(box[3:]) * 1e-3
            s.add_box(
                "/constraints/camera_box",
                (80, 200, 120),
                tuple(hi - lo),
                wireframe=True,
                position=tuple((lo + hi) / 2),
            )
        self.bones = {}
        topo = self.mesh.topologies
        frames = self._frames()
        for body, t in topo.items():
            rest = frames[body]
            weights = np.zeros((t.n_vertices, t.rings))
            weights[np.arange(t.n_vertices), t.skin_indices()] = 1.0
            handle = s.add_mesh_skinned(
                f"/robot/{body}",
                t.vertices(rest),
                t.faces,
                bone_wxyzs=np.array([_wxyz(f[:3, :3]) for f in rest]),
                bone_positions=rest[:, :3, 3],
                skin_weights=weights,
                color=ROBOT_COLOURS[body],
            )
            self.bones[body] = (handle, rest)
        self.predicted = None  # the MPC's planned camera path, drawn when servoing
        self.frustums = {
            name: s.add_camera_frustum(
                f"/cameras/{name}",
                fov=np.deg2rad(113),
                aspect=1.0,
                scale=FRUSTUM_SCALE_M,
                thickness=1.5,  # px: viser's default is 20 mm thick in world units
                thickness_units="screen",
                color=(255, 80, 80),
            )
            for name in ("inner", "sheath")
        }

    def _add_phantom(self) -> None:
        """The phantom's parts, translucent, in viser's three-tone toon material: shaded, and
        a fraction of the standard material's cost per pixel. The ventricles show both faces
        (seen from the tip, inside one, its walls are back faces); the brain, which fills most
        of the view as a hint, only its outside. Measured in headless Chromium on software GL
        (the biopsy scene at 1920x1080): 0.4 frames/s before, 2-4 after."""
        for name, mesh in default_phantom().meshes("base").items():
            colour, opacity = PHANTOM_COLOURS[name]
            self.server.scene.add_mesh_simple(
                f"/phantom/{name}",
                mesh.vertices,
                mesh.faces,
                color=colour,
                opacity=opacity,
                material="toon3",
                side="front" if name == "brain" else "double",
            )

    def _centreline(self) -> np.ndarray:
        """The robot's centreline, base to tip [m] (N, 3), as last shown."""
        f = self._latest
        return np.vstack([f[b][:, :3, 3] for b in ("rigid_tube", "sheath", "endoscope")])

    def _frames(self, replay: Replay | None = None) -> dict[str, np.ndarray]:
        """Ring frames: the plant's true shape live in simulation; the model's shape at the
        measured (or, in replay, recorded) actuators otherwise."""
        snap = self.link.snapshot() if replay is None else replay.snapshot()
        self.shown_bodies = snap.bodies if replay is None else None
        q = snap.telemetry.get("q")
        self.shown_q = np.zeros(8) if q is None else np.asarray(q, float)
        if self.shown_bodies is not None:
            return self.mesh.ring_frames_plant(self.shown_bodies)
        return self.mesh.ring_frames_phi(K.configuration(self.shown_q, self.params))

    def _camera_pose(self, name: str) -> np.ndarray:
        if self.shown_bodies is not None:
            return self.shown_bodies.frames[f"{name}_camera"]
        phi = K.configuration(self.shown_q, self.params)
        return K.camera_pose(phi, self.params, name)

    def update(self, with_images: bool) -> None:
        replay = self.replay_source()
        frames = self._latest = self._frames(replay)
        self.views.follow()
        snap = self.link.snapshot() if replay is None else replay.snapshot()
        with self.server.atomic():
            for body, (handle, _) in self.bones.items():
                f = frames[body]
                quats = vtf.SO3.from_matrix(f[:, :3, :3]).wxyz  # all bones in one call
                for i in self._moved(body, quats, f[:, :3, 3]):  # a still robot costs nothing
                    handle.bones[i].wxyz = quats[i]
                    handle.bones[i].position = f[i, :3, 3]
            tel = snap.telemetry
            self._show_proximity(tel.get("wall_mm"), SHEATH_STOP in (tel.get("active") or ()))
            path = tel.get("predicted_tip")
            if path and len(path) >= 2:
                if self.predicted is None:
                    self.predicted = self.server.scene.add_spline_catmull_rom(
                        "/mpc/predicted_camera_path",
                        np.array(path),
                        color=(255, 160, 0),
                        thickness=0.0003,
                    )
                else:
                    self.predicted.points = np.array(path)
                self.predicted.visible = True
            elif self.predicted is not None:
                self.predicted.visible = False
            for name, fr in self.frustums.items():
                pose = self._camera_pose(name)
                fr.wxyz, fr.position = _wxyz(pose[:3, :3]), pose[:3, 3]
                jpeg = snap.jpeg.get(name)
                if with_images and jpeg and self.images_on():
                    img = cv2.imdecode(
                        np.frombuffer(jpeg, np.uint8), cv2.IMREAD_REDUCED_COLOR_4
                    )  # decoded at 1/4 size
                    fr.image = img[..., ::-1]

    def _show_proximity(self, wall_mm: list[float] | None, sheath_stopped: bool) -> None:
        bounds = self.wall_bounds_mm
        colours = robot_colours(
            None if bounds is None else wall_mm, *(bounds or (0.0, 0.0, 0.0)), sheath_stopped
        )
        for body, colour in colours.items():
            if colour != self._shown_colours[body]:  # sent only on a change
                self.bones[body][0].color = colour
                self._shown_colours[body] = colour

    def _moved(self, body: str, quats: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """Indices of the bones of ``body`` that moved since they were last sent (all bones
        compared in one step; viser's own per-bone check costs ~0.1 ms a bone)."""
        pose = np.hstack([quats, positions * 1e3])  # quaternion and millimetres: tol 1e-5
        last = self._sent.setdefault(body, np.full_like(pose, np.inf))
        moved = np.flatnonzero(np.abs(pose - last).max(axis=1) > 1e-5)
        last[moved] = pose[moved]  # compared with what was sent: slow drifts still show
        return moved

    def _run(self) -> None:
        cfg = self.config
        last_image = last_check = 0.0
        while not self._stop.is_set():
            t0 = time.monotonic()
            if t0 - last_check >= 1.0:  # the camera stream first: yield while pages lag
                self.rate_hz = cfg.rate_hz if self.keeping_up() else cfg.congested_rate_hz
                last_check = t0
            images = t0 - last_image >= 1.0 / cfg.image_rate_hz
            try:
                self.update(with_images=images)
            except Exception:  # the scene is only a view: it must never stop the console
                pass
            if images:
                last_image = t0
            self._stop.wait(max(0.0, 1.0 / self.rate_hz - (time.monotonic() - t0)))

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.server.stop()

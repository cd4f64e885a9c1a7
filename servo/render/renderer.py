"""The simulated endoscope image: what a camera sees from its pose, as pixels to be read.

Per camera, once: the undistorted ray of every sensor pixel (``cv2.undistortPoints``), a coarse
ray grid, and the lens's vignetting with the circular field. Per frame:

1. walls (walls.py): the coarse rays are cast against the phantom's cavities (ellipsoids);
   the hits give texture coordinates on a tileable tissue texture and a distance;
2. printed planes: each plane's texture coordinates for every pixel are a homography of the
   undistorted rays (``cv2.perspectiveTransform``), sampled with ``cv2.remap`` over the walls;
3. light: the tip LED's falloff with distance (inverse square, from the coarse distances),
   vignetting, illumination level, then motion blur at speed, sensor noise, and the resize from
   the 400 x 400 sensor to the output size (710 x 710).

Nothing of the scene's truth leaves the renderer but the image.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

from robot.meshes.phantom import Ellipsoid
from servo.camera.model import SENSOR_SIZE, CameraModel
from servo.render.textures import TexturedPlane, tissue_texture
from servo.render.walls import wall_hits, wall_texture

COARSE = 32  # coarse ray grid for walls and lighting (upsampled: smooth quantities only)


@dataclass(frozen=True)
class RenderSettings:
    illumination: float = 1.0  # LED level 0..1 (the console's slider)
    reference_distance: float = 0.02  # [m] distance at which the LED gives full exposure
    noise_sigma: float = 2.0  # sensor noise [grey levels]
    vignetting: float = 0.35  # brightness lost at the rim of the field
    exposure: float = 0.5  # fraction of the frame period the shutter is open (motion blur)
    gain: float = 1.0  # the sensor's gain: brightness x nominal (< 1 under-, > 1 over-exposed)
    grey: bool = False  # one channel (headless runs: the detector reads grey anyway)
    seed: int = 0


@dataclass
class Scene:
    """What the cameras can see, in the robot's base frame."""

    planes: list[TexturedPlane] = field(default_factory=list)
    cavities: list[Ellipsoid] = field(default_factory=list)  # walls seen from inside
    background_bgr: tuple[int, int, int] = (40, 45, 55)  # bench scenes: a dark table far away
    background_distance: float = 0.08


def surface_point(scene: Scene, cam_pose: np.ndarray, ray_cam: np.ndarray) -> np.ndarray | None:
    """The point of the scene seen along one ray (camera frame) [m, base frame], as the
    renderer draws it: a print in front of the camera (prints cover the walls), else the wall
    where the ray leaves the fluid; None: the background (nothing there to follow)."""
    rot, origin = cam_pose[:3, :3], cam_pose[:3, 3]
    d = rot @ np.asarray(ray_cam, float)
    d /= np.linalg.norm(d)
    best = np.inf
    for plane in scene.planes:
        n, p0 = plane.pose[:3, 2], plane.pose[:3, 3]
        if n @ (p0 - origin) <= 0 or abs(n @ d) < 1e-12:  # behind the print, or along it
            continue
        t = n @ (p0 - origin) / (n @ d)
        x, y = (origin + t * d - p0) @ plane.pose[:3, :2]
        if t > 0 and abs(x) <= plane.size[0] / 2 and abs(y) <= plane.size[1] / 2:
            best = min(best, t)
    if np.isfinite(best):
        return origin + best * d
    if scene.cavities:
        t_wall, hit = wall_hits(scene.cavities, origin, d[None])
        if hit[0] >= 0:
            return origin + t_wall[0] * d
    return None


def _coarse_grid(model: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Coarse pixel grid (COARSE, COARSE, 2) spanning the sensor, and its undistorted rays.

    Sample i sits where ``cv2.resize`` puts it when it upsamples a COARSE grid to the sensor:
    at the centre of the i-th of COARSE equal cells, (i + 0.5) W / COARSE - 0.5. (Spaced
    corner to corner, 0 .. W - 1, the upsampled texture coordinates were stretched 3 % about
    the centre: the wall's tissue drawn up to 9 px, median 2.6 px, from where the geometry
    puts it, and the markerless bench's truth off by as much.)"""
    lin = (np.arange(COARSE) + 0.5) * model.width / COARSE - 0.5
    gx, gy = np.meshgrid(lin, lin)
    px = np.stack([gx, gy], -1).reshape(-1, 2)
    xy = model.normalise(px)
    rays = np.column_stack([xy, np.ones(len(xy))]).reshape(COARSE, COARSE, 3)
    return px.reshape(COARSE, COARSE, 2), rays


def _sensor_rays(s: CameraModel) -> np.ndarray:
    key = (s.width, s.height, s.fx, s.fy, s.cx, s.cy, tuple(np.asarray(s.dist, float)))
    return _sensor_rays_cached(key)


@functools.lru_cache(maxsize=4)
def _sensor_rays_cached(key: tuple) -> np.ndarray:
    """Undistorted rays of every sensor pixel, computed once per camera (0.3 s each)."""
    w, h, fx, fy, cx, cy, dist = key
    cam = CameraModel("rays", w, h, fx, fy, cx, cy, np.array(dist))
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h))
    rays = cam.normalise(np.stack([gx, gy], -1).reshape(-1, 2)).astype(np.float32)
    rays.flags.writeable = False
    return rays.reshape(-1, 1, 2)


@functools.lru_cache(maxsize=4)
def _tissue(size: int, seed: int, grey: bool = False) -> np.ndarray:
    """The tileable tissue texture (size x size), one texel of its own wrap added on the
    right and at the bottom: a sample between its last and first texel needs no border
    mode (``cv2.remap``'s BORDER_WRAP took 0.6 ms a frame; wrapped maps and this 0.2 ms)."""
    tex = tissue_texture(size, seed)
    if grey:
        tex = cv2.cvtColor(tex, cv2.COLOR_BGR2GRAY)
    tex = np.pad(tex, ((0, 1), (0, 1)) + ((0, 0),) * (tex.ndim - 2), mode="wrap")
    tex.flags.writeable = False
    return tex


def _wrapped(maps: np.ndarray, period: float) -> np.ndarray:
    """``maps`` modulo ``period``, into [0, period) (np.mod is 15 times slower here)."""
    w = maps * np.float32(1.0 / period)
    np.floor(w, out=w)
    w *= np.float32(-period)
    w += maps
    return w


def _raise_and_lower(noise: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed noise (grey levels, within +-127) as the levels it raises and those it lowers."""
    return np.maximum(noise, 0).astype(np.uint8), np.maximum(-noise, 0).astype(np.uint8)


def _line_kernel(streak: np.ndarray) -> np.ndarray:
    """Normalised line kernel along ``streak`` (dx, dy) pixels, at most 31 px long."""
    length = min(float(np.hypot(*streak)), 31.0)
    size = int(np.ceil(length)) | 1
    k = np.zeros((size, size), np.float32)
    c = size // 2
    d = streak / max(np.hypot(*streak), 1e-9) * (length / 2)
    cv2.line(
        k,
        (round(c - d[0]), round(c - d[1])),
        (round(c + d[0]), round(c + d[1])),
        1.0,
        1,
        cv2.LINE_AA,
    )
    return k / k.sum()


class EndoscopeRenderer:
    """Renders one camera. ``model`` is the *output* camera (e.g. 710 x 710); the image is
    formed on the 400 x 400 sensor and resized, as in the paper."""

    def __init__(self, model: CameraModel, settings: RenderSettings | None = None) -> None:
        self.output = model
        self.sensor = model.scaled(SENSOR_SIZE, SENSOR_SIZE)
        self.settings = settings or RenderSettings()
        s = self.sensor
        gx, gy = np.meshgrid(np.arange(s.width, dtype=np.float64), np.arange(s.height))
        self._xy = _sensor_rays(s)  # undistorted ray of every pixel (N, 1, 2)
        self._coarse_px, self._coarse_rays = _coarse_grid(s)
        self._coarse_xy = self._coarse_rays[..., :2].reshape(-1, 1, 2).astype(np.float32)
        r = np.hypot(gx - s.cx, gy - s.cy)
        radius = s.field_radius_px or np.inf
        edge = np.clip((radius - r) / 1.5, 0.0, 1.0)  # soft rim of the circular field
        rel = np.clip(r / (radius if np.isfinite(radius) else s.width / 2), 0, 1)
        self._lens = (edge * (1.0 - self.settings.vignetting * rel**2)).astype(np.float32)
        self._channels = 1 if self.settings.grey else 3
        self._tissue = _tissue(512, self.settings.seed, self.settings.grey)
        self._rng = np.random.default_rng(self.settings.seed)
        # sensor noise: a bank of pre-drawn frames, picked and shifted per frame (drawing 480k
        # normals per frame would cost more than the whole render). Each is kept as the
        # grey levels it raises and those it lowers, two uint8 frames: a saturating add and
        # subtract of those is the saturating sum with the signed noise, exactly (a pixel is
        # raised or lowered, never both), and takes 0.08 ms a colour frame where cv2.add of
        # uint8 and int16 took 0.9 ms (idle; 0.03 and 0.6 ms grey)
        self._noise_bank = [
            _raise_and_lower(
                np.round(
                    self._rng.normal(0.0, self.settings.noise_sigma, self._shape(s.height, s.width))
                ).clip(-127, 127)
            )
            for _ in range(4)
        ]

    # ---- layers -------------------------------------------------------------------------
    def _shape(self, h: int, w: int) -> tuple[int, ...]:
        return (h, w) if self._channels == 1 else (h, w, 3)

    def _texture(self, plane: TexturedPlane) -> np.ndarray:
        """The plane's print in this renderer's channels (grey versions cached per texture)."""
        if self._channels == 3:
            return plane.texture
        cache = self.__dict__.setdefault("_grey_textures", {})
        key = id(plane.texture)
        if key not in cache or cache[key][0] is not plane.texture:
            cache[key] = (plane.texture, cv2.cvtColor(plane.texture, cv2.COLOR_BGR2GRAY))
        return cache[key][1]

    def _background(self, bgr: tuple[int, int, int]) -> np.ndarray:
        """A cached full frame of one colour (numpy's broadcast fill of a 3-vector is slow)."""
        if getattr(self, "_bg_key", None) != bgr:
            s = self.sensor
            self._bg_img = np.empty(self._shape(s.height, s.width), np.uint8)
            colour = np.asarray(bgr, np.uint8)
            self._bg_img[:] = (
                round(float(colour @ [0.114, 0.587, 0.299])) if self._channels == 1 else colour
            )
            self._bg_key = bgr
        return self._bg_img

    def _half_res_maps(self, uv_coarse: np.ndarray) -> np.ndarray:
        """The coarse grid's texture coordinates (COARSE^2, 2) at every pixel of the half
        resolution sensor (tissue is soft: it is sampled there)."""
        s = self.sensor
        maps = uv_coarse.reshape(COARSE, COARSE, 2).astype(np.float32)
        return cv2.resize(maps, (s.width // 2, s.height // 2), interpolation=cv2.INTER_LINEAR)

    def _walls(self, cam: np.ndarray, scene: Scene, img: np.ndarray) -> np.ndarray:
        """Tissue on the cavity walls into ``img``; returns coarse distances (COARSE^2,)."""
        rot, origin = cam[:3, :3], cam[:3, 3]
        d = self._coarse_rays.reshape(-1, 3) @ rot.T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        dist = np.full(len(d), scene.background_distance)
        if not scene.cavities:
            np.copyto(img, self._background(scene.background_bgr))
            return dist
        uv, t_now, hit_e = wall_texture(scene.cavities, origin, d)
        dist = np.where(hit_e >= 0, t_now, scene.background_distance)
        maps = self._half_res_maps(uv)
        s = self.sensor
        period = self._tissue.shape[0] - 1  # the texture's size without its wrapped texel
        small = cv2.remap(
            self._tissue,
            _wrapped(maps, period),
            None,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        cv2.resize(small, (s.width, s.height), dst=img, interpolation=cv2.INTER_LINEAR)
        no_wall = (hit_e < 0).reshape(COARSE, COARSE).astype(np.uint8)
        if no_wall.any():
            mask = cv2.resize(no_wall, (s.width, s.height), interpolation=cv2.INTER_NEAREST) > 0
            where = mask if self._channels == 1 else mask[..., None]
            np.copyto(img, self._background(scene.background_bgr), where=where)
        return dist

    def _plane(self, cam: np.ndarray, plane: TexturedPlane, img: np.ndarray, dist: np.ndarray):
        """Sample one printed plane over ``img``; update the coarse distances."""
        cam_from_plane = np.linalg.inv(cam) @ plane.pose
        r, t = cam_from_plane[:3, :3], cam_from_plane[:3, 3]
        n = r[:, 2]  # plane normal in the camera frame
        if n @ t <= 0:  # the camera is behind the print
            return
        h_img_plane = np.column_stack([r[:, 0], r[:, 1], t])  # plane (x, y, 1) -> ray
        g = plane.texture_from_plane() @ np.linalg.inv(h_img_plane)
        # coarse pass: which rays land on the print in front of the camera, and how far
        ray = self._coarse_rays.reshape(-1, 3)
        denom = ray @ n
        depth = (n @ t) / np.where(np.abs(denom) > 1e-12, denom, np.nan)
        front = depth > 0
        tex = cv2.perspectiveTransform(self._coarse_xy, g).reshape(-1, 2)
        texture = self._texture(plane)
        th, tw = texture.shape[:2]
        on = front & (tex[:, 0] >= 0) & (tex[:, 1] >= 0) & (tex[:, 0] < tw) & (tex[:, 1] < th)
        dist[on] = np.minimum(dist[on], (depth * np.linalg.norm(ray, axis=1))[on])
        # fine pass, only over the print's bounding box (one coarse cell of margin)
        s = self.sensor
        step = s.width / COARSE
        pts = self._coarse_px.reshape(-1, 2)[on]  # (col, row) of coarse rays on the print
        # a small print can fall between coarse rays: add where its corners project
        corners = np.array([[0, 0, 1], [tw, 0, 1], [tw, th, 1], [0, th, 1]], float)
        hom = corners @ np.linalg.inv(g).T
        if np.all(hom[:, 2] > 0):
            ray = np.column_stack([hom[:, :2] / hom[:, 2:], np.ones(4)])
            pts = np.concatenate([pts, s.project(ray)])
        inside = (pts[:, 0] > -step) & (pts[:, 1] > -step)
        inside &= (pts[:, 0] < s.width + step) & (pts[:, 1] < s.height + step)
        pts = pts[inside]
        if len(pts) == 0:
            return
        c0, r0 = np.maximum(np.floor(pts.min(0) - step), 0).astype(int)
        c1, r1 = np.minimum(np.ceil(pts.max(0) + step) + 1, [s.width, s.height]).astype(int)
        xy = self._xy.reshape(s.height, s.width, 2)[r0:r1, c0:c1].reshape(-1, 1, 2)
        maps = cv2.perspectiveTransform(xy, g).reshape(r1 - r0, c1 - c0, 2)
        if not front.all():
            bad = (
                cv2.resize(
                    (~front).reshape(COARSE, COARSE).astype(np.uint8),
                    (s.width, s.height),
                    interpolation=cv2.INTER_NEAREST,
                )
                > 0
            )
            maps[bad[r0:r1, c0:c1]] = -1e6
        roi = np.ascontiguousarray(img[r0:r1, c0:c1])
        cv2.remap(texture, maps, None, cv2.INTER_LINEAR, dst=roi, borderMode=cv2.BORDER_TRANSPARENT)
        img[r0:r1, c0:c1] = roi

    # ---- the frame ----------------------------------------------------------------------
    def render(
        self,
        cam_pose: np.ndarray,
        scene: Scene,
        motion_px: np.ndarray | None = None,
        illumination: float | None = None,
    ) -> np.ndarray:
        """BGR (or grey) uint8 image (output size) of the camera at ``cam_pose`` (base <- cam).

        ``motion_px`` (2,) is the image motion over one frame period in output pixels (blurred
        over the exposure); ``illumination`` overrides the LED level.
        """
        st, s = self.settings, self.sensor
        img = np.empty(self._shape(s.height, s.width), np.uint8)
        dist = self._walls(cam_pose, scene, img)
        for plane in scene.planes:
            self._plane(cam_pose, plane, img, dist)
        level = st.illumination if illumination is None else float(np.clip(illumination, 0, 1))
        falloff = np.clip((st.reference_distance / np.maximum(dist, 1e-4)) ** 2, 0.0, 1.6)
        falloff *= level * st.gain
        light = cv2.resize(
            falloff.reshape(COARSE, COARSE).astype(np.float32),
            (s.width, s.height),
            interpolation=cv2.INTER_LINEAR,
        )
        # light in 8-bit fixed point (gain * 128, up to 1.99): one saturating multiply
        gain = cv2.convertScaleAbs(cv2.multiply(light, self._lens), alpha=128.0)
        gain_c = gain if self._channels == 1 else cv2.merge([gain, gain, gain])
        out = cv2.multiply(img, gain_c, scale=1.0 / 128.0)
        if motion_px is not None:
            streak = np.asarray(motion_px, float) * st.exposure * s.width / self.output.width
            length = float(np.hypot(*streak))
            if length >= 1.5:
                out = cv2.filter2D(out, -1, _line_kernel(streak))
        if st.noise_sigma > 0:
            up, down = self._noise_bank[int(self._rng.integers(len(self._noise_bank)))]
            shift = int(self._rng.integers(1, up.shape[0]))
            rest = up.shape[0] - shift
            noisy = np.empty_like(out)
            # a circular shift of the bank frame, added with saturation to 0..255
            for dst, src, bank in (
                (noisy[:shift], out[:shift], slice(-shift, None)),
                (noisy[shift:], out[shift:], slice(0, rest)),
            ):
                cv2.add(src, up[bank], dst=dst)
                cv2.subtract(dst, down[bank], dst=dst)
            out = noisy
        sensor = out
        o = self.output
        if (o.width, o.height) == (s.width, s.height):
            return sensor
        return cv2.resize(sensor, (o.width, o.height), interpolation=cv2.INTER_LINEAR)

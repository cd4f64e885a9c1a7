"""Camera sources: one interface, a simulated camera and any OpenCV ``VideoCapture`` source.

A source is read with ``latest()``: the newest frame or None, never blocking for long. A real
source runs its capture in its own thread (newest frame wins); one that cannot be opened raises
``CameraError`` naming the source, one that stops delivering reports ``state == "stale"``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import cv2
import numpy as np

from servo.camera import CameraError
from servo.camera.model import CameraModel
from servo.render.renderer import EndoscopeRenderer, Scene

SourceState = Literal["ok", "stale", "closed", "error"]


@dataclass(frozen=True)
class Frame:
    image: np.ndarray  # BGR uint8, the camera model's size
    t_capture: float  # time.monotonic() at capture [s]
    seq: int
    pose: np.ndarray | None = None  # a simulated camera's true pose when shot (base <- camera)


@runtime_checkable
class CameraSource(Protocol):
    model: CameraModel

    def latest(self) -> Frame | None: ...

    @property
    def state(self) -> SourceState: ...

    def close(self) -> None: ...


class SimulatedCamera:
    """Renders the scene from a pose given by ``pose_fn()`` (base <- camera) on each ``grab``.

    ``latency_frames = 1`` delivers the previous frame (a one-frame pipeline delay).
    ``dropped_fraction``: that share of the frames (drawn from ``drop_seed``) is lost on its
    way; the newest frame that arrived stays the one delivered, older by a period each time.
    """

    def __init__(
        self,
        model: CameraModel,
        scene: Scene,
        pose_fn: Callable[[], np.ndarray],
        renderer: EndoscopeRenderer | None = None,
        latency_frames: int = 0,
        clock: Callable[[], float] = time.monotonic,
        dropped_fraction: float = 0.0,
        drop_seed: int = 0,
    ) -> None:
        self.model = model
        self.scene = scene
        self.pose_fn = pose_fn
        self.renderer = renderer or EndoscopeRenderer(model)
        self.latency_frames = latency_frames
        self.dropped_fraction = dropped_fraction
        self.illumination = 1.0
        self._clock = clock
        self._drops = np.random.default_rng(drop_seed)
        self._queue: list[Frame | None] = []  # captured, on their way (None: lost)
        self._delivered: Frame | None = None
        self._seq = 0
        self._last_pose: np.ndarray | None = None
        self._state: SourceState = "ok"

    def grab(self, at: float | None = None, pose: np.ndarray | None = None) -> Frame:
        """Render a new frame of the scene as it is now (the simulated shutter), stamped
        ``at`` (the simulated time it shows; default: the clock's now), and return the newest
        that has arrived. ``pose``: the camera's pose when the shutter opened (base <- camera),
        taken by a caller that renders later on another thread; default ``pose_fn()`` now."""
        pose = np.asarray(self.pose_fn() if pose is None else pose, float)
        motion = self._image_motion(pose)
        self._last_pose = pose  # the shutter opened, whether or not the frame arrives
        self._seq += 1
        lost = self.dropped_fraction > 0 and self._drops.random() < self.dropped_fraction
        if lost and self._delivered is not None:  # (the very first frame always arrives)
            self._queue.append(None)  # not rendered: nobody would see it
        else:
            image = self.renderer.render(pose, self.scene, motion, self.illumination)
            stamp = self._clock() if at is None else at
            self._queue.append(Frame(image, stamp, self._seq, pose))
        self._queue = self._queue[-(self.latency_frames + 1) :]
        if (arrived := self._queue[0]) is not None:  # (the first frame, until one arrives)
            self._delivered = arrived
        assert self._delivered is not None
        return self._delivered

    def _image_motion(self, pose: np.ndarray) -> np.ndarray | None:
        """Image motion of the view centre since the last frame [px]."""
        if self._last_pose is None:
            return None
        depth = self.renderer.settings.reference_distance
        ahead = self._last_pose[:3, :3] @ np.array([0.0, 0.0, depth]) + self._last_pose[:3, 3]
        inv = np.linalg.inv(pose)
        p = inv[:3, :3] @ ahead + inv[:3, 3]
        if p[2] <= 1e-6:
            return None
        return self.model.project(p[None])[0] - self.model.centre

    def latest(self) -> Frame | None:
        return self._delivered

    @property
    def state(self) -> SourceState:
        return self._state

    def close(self) -> None:
        self._state = "closed"


def parse_source(spec: str) -> int | str:
    """``"0"`` -> device index 0; anything else is a file path or stream URL."""
    return int(spec) if spec.strip().isdigit() else spec


class OpenCVCamera:
    """Any ``cv2.VideoCapture`` source (device index, video file, stream URL).

    Frames are resized to the camera model's size (the paper: 400 -> 710). A background thread
    keeps only the newest frame. ``state`` is "stale" when no frame arrived for
    ``stale_after_s`` and "error" when the source ended or failed.
    """

    def __init__(
        self,
        source: int | str,
        model: CameraModel,
        open_timeout_s: float = 5.0,
        stale_after_s: float = 0.2,
        loop_file: bool = False,
    ) -> None:
        self.model = model
        self.source = source
        self.stale_after_s = stale_after_s
        self.loop_file = loop_file
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._error = ""
        self._stop = threading.Event()
        opened = threading.Event()
        self._cap: cv2.VideoCapture | None = None

        def _open() -> None:
            # OpenCV's own warnings about a device or file it cannot open would only repeat,
            # in its words, the one error raised below
            cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
            cap = cv2.VideoCapture(source)
            self._cap = cap
            opened.set()

        # VideoCapture can block on an unreachable URL: open in a thread, bounded wait
        threading.Thread(target=_open, daemon=True).start()
        if not opened.wait(open_timeout_s):
            raise CameraError(f"camera source {source!r}: no answer within {open_timeout_s} s")
        if self._cap is None or not self._cap.isOpened():
            raise CameraError(f"camera source {source!r} could not be opened")
        self._fps = self._cap.get(cv2.CAP_PROP_FPS) or 30.0
        self._thread = threading.Thread(target=self._run, name=f"camera-{source}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        is_file = isinstance(self.source, str) and "://" not in self.source
        period = 1.0 / self._fps if is_file and 0 < self._fps < 1000 else 0.0
        while not self._stop.is_set():
            t0 = time.monotonic()
            ok, img = self._cap.read()
            if not ok or img is None:
                if is_file and self.loop_file:
                    self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    continue
                with self._lock:
                    self._error = "source stopped delivering frames"
                break
            if img.ndim == 2:
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
            if img.shape[:2] != (self.model.height, self.model.width):
                img = cv2.resize(img, (self.model.width, self.model.height))
            seq += 1
            with self._lock:
                self._frame = Frame(img, time.monotonic(), seq)
            if period:  # play files at their own rate
                time.sleep(max(0.0, period - (time.monotonic() - t0)))

    def latest(self) -> Frame | None:
        with self._lock:
            return self._frame

    @property
    def state(self) -> SourceState:
        with self._lock:
            if self._stop.is_set():
                return "closed"
            frame, err = self._frame, self._error
        if frame is not None and time.monotonic() - frame.t_capture > self.stale_after_s:
            return "error" if err else "stale"
        if err:
            return "error"
        return "ok" if frame is not None else "stale"

    @property
    def error(self) -> str:
        with self._lock:
            return self._error

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        if self._cap is not None:
            self._cap.release()

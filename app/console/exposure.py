"""Which camera frames a tick reads, and when the simulated ones are rendered.

A real camera (an OpenCV source) delivers frames on its own thread: the tick takes the newest.
A simulated camera renders on demand, and rendering is the simulator's work, not the
controller's: once the tick has written its command and the simulated plant has advanced one
period, the scene is as it will be at the next tick, so it is exposed then (the moving world
put at the next tick's time, then each camera rendered, stamped with that time) while the
loop sleeps, on a worker thread (``start``), or inline when the loop is ticked by hand. The
next tick waits for it (it is long done: a render is ~6 ms of a 33 ms period). The frames are
the ones an in-tick render would give, number for number; the tick's time no longer holds
them, as ros2_control's read() holds no simulator. On the worker, each frame is also JPEG-
encoded right away (``jpegs``): the pages get it without waiting for an encoder after the tick.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

from app.console.realtime import prioritise_this_thread
from servo.camera.jpeg import LazyJpeg
from servo.camera.sources import CameraSource, Frame

SHEATH_EVERY = 3  # the sheath camera renders every third tick (it is only shown)


class Exposure:
    def __init__(
        self,
        cameras: dict[str, CameraSource],
        on_world: Callable[[float], None] | None = None,  # the world at a loop time [s]
    ) -> None:
        self.cameras = cameras
        self.on_world = on_world
        self._pending: Future[dict[str, Frame]] | dict[str, Frame] | None = None
        self._worker: ThreadPoolExecutor | None = None
        self.jpegs: dict[str, tuple[int, LazyJpeg]] = {}  # camera -> (frame seq, its JPEG)
        # any camera rendered on demand: waiting for its frame is the simulator's time
        self.simulated = any(hasattr(cam, "grab") for cam in cameras.values())

    def start(self, priority: int, nice: int) -> None:
        """Expose on a worker thread from now on (below the loop's priority and the link
        publisher's, which sends the tick's snapshot while the next frame renders)."""

        def prioritise() -> None:
            prioritise_this_thread(max(priority - 2, 0), nice)

        self._worker = ThreadPoolExecutor(1, "sim-camera", initializer=prioritise)

    def stop(self) -> None:
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None

    def frames(self, t_loop: float, stamp: float, tick: int, illumination: float) -> dict:
        """This tick's frames: the exposure made for it, else (the first tick) one now."""
        pending, self._pending = self._pending, None
        if pending is None:
            exposed = self._expose(t_loop, stamp, tick, illumination)
        else:
            exposed = pending.result() if isinstance(pending, Future) else pending
        frames = dict(exposed)
        for name, cam in self.cameras.items():
            if name not in frames and (frame := cam.latest()) is not None:
                frames[name] = frame  # a real camera's newest, or a simulated one's last
        return frames

    def schedule(self, t_loop: float, stamp: float, tick: int, illumination: float) -> None:
        """After the tick: expose the next tick's frames (the scene at loop time ``t_loop``,
        stamped ``stamp`` on the loop's clock)."""
        if self._worker is None:
            self._pending = self._expose(t_loop, stamp, tick, illumination)
        else:
            self._pending = self._worker.submit(self._expose, t_loop, stamp, tick, illumination)

    def _expose(self, t_loop: float, stamp: float, tick: int, illumination: float) -> dict:
        if self.on_world is not None:
            self.on_world(t_loop)
        out = {}
        for name, cam in self.cameras.items():
            grab = getattr(cam, "grab", None)  # simulated cameras render on demand
            if grab is None or (name != "inner" and tick % SHEATH_EVERY):
                continue
            if hasattr(cam, "illumination"):
                cam.illumination = illumination
            out[name] = frame = grab(at=stamp)
            if self._worker is not None:  # on the worker's time: encoded before it is needed
                encoded = LazyJpeg(frame.image)
                encoded.bytes()
                self.jpegs[name] = (frame.seq, encoded)
        return out

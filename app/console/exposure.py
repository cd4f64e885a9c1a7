"""Which camera frames a tick reads, and when the simulated ones are rendered.

A real camera (an OpenCV source) delivers frames on its own thread: the tick takes the newest.
A simulated camera renders on demand, and rendering is the simulator's work, not the
controller's: once the tick has written its command and the simulated plant has advanced one
period, the scene is as it will be at the next tick, so it is exposed then (the moving world
put at the next tick's time, then each camera rendered from the pose it has now, stamped with
that time) while the loop sleeps, on a worker thread (``start``), or inline when the loop is
ticked by hand. On the worker, each frame is also JPEG-encoded right away (``jpegs``): the
pages get it without waiting for an encoder after the tick.

The tick never waits for the worker, as it never waits for a real camera: a render that is
not done when the tick reads leaves that camera's last frame in place, a period older, and
the camera's next exposure is scheduled once that one is done. The servo steps only on a
frame it has not stepped on (servo/tick.py), and the camera watchdog judges the frame's age,
as for a real camera that is late. Waiting instead put the worker's lateness into the loop's:
ticks of 34-46 ms, 5 ms of them the loop's own work, the rest the wait (7 deadlines missed in
695 ticks of ``test_twenty_thousand_random_messages_with_the_loop_at_rate`` on an idle 2-core
machine, with the web process validating 1,000 messages a second beside it).

Each camera is exposed on its own: one job per camera, in turn on the one worker, each putting
the world at its frame's time first (so the world never moves mid-render). The sheath camera's
render (every third tick, ~15 ms; only shown) therefore never holds up the endoscope's frame
(~14 ms, JPEG included, on an idle 2-core machine with the servo running), which is taken as
soon as it is rendered: exposed together in one job, the endoscope's frame came late every
third tick. (A worker per camera was measured too: the two renders then ran side by side on
the two cores and slowed each other, and the loop, so the endoscope's came late more often.)
The pose is taken on the loop's thread when the exposure is scheduled, so a render that starts
late still shows the robot where it stood at the frame's stamp. Ticked by hand, the frames are
the ones an in-tick render would give, number for number.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from app.console.realtime import prioritise_this_thread
from servo.camera.jpeg import LazyJpeg
from servo.camera.sources import CameraSource, Frame, SimulatedCamera

SERVOED = "inner"  # the endoscope's camera, the one the servo steps on
SHEATH_EVERY = 3  # the other (the sheath camera) renders every third tick (it is only shown)


class Exposure:
    def __init__(
        self,
        cameras: dict[str, CameraSource],
        on_world: Callable[[float], None] | None = None,  # the world at a loop time [s]
    ) -> None:
        self.cameras = cameras
        self.on_world = on_world
        # camera -> its exposure for a coming tick: rendering (a future) or rendered
        self._pending: dict[str, Future[Frame] | Frame] = {}
        self._first = True  # no exposure scheduled yet: the first tick's is made then
        self._worker: ThreadPoolExecutor | None = None
        self.jpegs: dict[str, tuple[int, LazyJpeg]] = {}  # camera -> (frame seq, its JPEG)
        # any camera rendered on demand: an inline render is the simulator's time
        self.simulated = any(isinstance(cam, SimulatedCamera) for cam in cameras.values())

    def start(self, priority: int, nice: int) -> None:
        """Expose on a worker thread from now on (below the loop's priority and the link
        publisher's, which sends the tick's snapshot while the next frame renders)."""
        fifo = max(priority - 2, 0)
        self._worker = ThreadPoolExecutor(
            1, "sim-camera", initializer=prioritise_this_thread, initargs=(fifo, nice)
        )

    def stop(self) -> None:
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None

    def frames(self, t_loop: float, stamp: float, tick: int, illumination: float) -> dict:
        """This tick's frames: each camera's exposure made for it if it is rendered (the
        first tick: made now), else the camera's newest (a real camera's, a simulated one's
        last)."""
        if self._first:
            self._first = False
            for name, cam in self._due(tick).items():
                pose = cam.pose_fn()
                self._pending[name] = self._expose(cam, name, pose, t_loop, stamp, illumination)
        frames: dict[str, Frame] = {}
        for name, cam in self.cameras.items():
            job = self._pending.get(name)
            if isinstance(job, Frame) or (job is not None and job.done()):
                del self._pending[name]
                frames[name] = job if isinstance(job, Frame) else job.result()
            elif (frame := cam.latest()) is not None:  # never waited for: the newest there
                frames[name] = frame  # is (this exposure's if rendered, its JPEG under way)
        return frames

    def schedule(self, t_loop: float, stamp: float, tick: int, illumination: float) -> None:
        """After the tick: expose the next tick's frames (the scene at loop time ``t_loop``,
        stamped ``stamp`` on the loop's clock), each camera's unless its last is rendering."""
        self._first = False
        for name, cam in self._due(tick).items():
            job = self._pending.get(name)
            if isinstance(job, Future) and not job.done():
                continue  # one exposure per camera at a time: the next once that one is done
            args = (cam, name, cam.pose_fn(), t_loop, stamp, illumination)  # the pose now
            if self._worker is None:
                self._pending[name] = self._expose(*args)
            else:
                self._pending[name] = self._worker.submit(self._expose, *args)

    def _due(self, tick: int) -> dict[str, SimulatedCamera]:
        """The simulated cameras that render for this tick."""
        return {
            name: cam
            for name, cam in self.cameras.items()
            if isinstance(cam, SimulatedCamera) and (name == SERVOED or tick % SHEATH_EVERY == 0)
        }

    def _expose(
        self,
        cam: SimulatedCamera,
        name: str,
        pose: np.ndarray,  # base <- camera, taken when scheduled
        t_loop: float,
        stamp: float,
        illumination: float,
    ) -> Frame:
        if self.on_world is not None:
            self.on_world(t_loop)
        cam.illumination = illumination
        frame = cam.grab(at=stamp, pose=pose)
        if self._worker is not None:  # on the worker's time: encoded before it is needed
            encoded = LazyJpeg(frame.image)
            encoded.bytes()
            self.jpegs[name] = (frame.seq, encoded)
        return frame

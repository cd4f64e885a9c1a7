"""The loop's publish phase (ros2_control's "publish" after read, update, write): each tick's
telemetry, camera frames and body frames become one new ``Snapshot``, replaced whole so readers
never block the loop, and the tick goes to the session recorder's non-blocking tap."""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import numpy as np

from app.console.snapshot import BodyFrames, Snapshot
from app.console.telemetry import NewFrame, build_telemetry, new_frames, tick_record
from robot.driver import RobotState
from servo.camera.jpeg import LazyJpeg, LazyJpegs
from servo.camera.sources import Frame
from servo.tick import ServoOutcome
from servo.visual_servo import ServoStep

if TYPE_CHECKING:
    from app.console.loop import ControlLoop

ERRORS_KEPT = 300  # the servo error's history kept, in ticks
ERRORS_ON_PAGE = 150  # of which the page's plot gets the newest


class Publisher:
    def __init__(self, loop: ControlLoop) -> None:
        self.loop = loop
        self._snapshot = Snapshot()
        self._lock = threading.Lock()
        self._jpegs: dict[str, LazyJpeg] = {}  # each camera's newest frame
        self.errors_px: list[float] = []  # the servo error's history (cleared on SERVO)
        # outside SERVO the overlay is offered a frame every this many ticks (at 30 Hz and
        # 5 Hz: 6), on the ticks 1, 1 + n, ... (the first tick's frame is searched at once)
        rate_hz = loop.config.streams.overlay_rate_hz
        self._overlay_every = max(1, round(1.0 / (rate_hz * loop.dt)))

    def snapshot(self) -> Snapshot:
        with self._lock:
            return self._snapshot

    def publish(
        self, t: float, state: RobotState, frames: dict[str, Frame], servoed: ServoOutcome | None
    ) -> None:
        lp = self.loop
        step = None if servoed is None else servoed.step
        prev = self._snapshot
        jseq, jtime = dict(prev.jpeg_seq), dict(prev.jpeg_time)
        new = new_frames(frames, jseq, lp.clock, lp.exposure.jpegs)  # or on first read
        for name, f in new.items():
            self._jpegs[name], jseq[name], jtime[name] = f.jpeg, f.seq, f.t_wall_s
        jpeg = LazyJpegs(self._jpegs)
        overlay_tick = (lp.ticks - 1) % self._overlay_every == 0
        if step is None and "inner" in frames and overlay_tick:
            lp.overlay.offer(frames["inner"].image)
        detections = step.detections if step is not None else lp.overlay.take()
        if step is not None and np.isfinite(step.error_px):
            self.errors_px.append(step.error_px)
            del self.errors_px[:-ERRORS_KEPT]
        telemetry = build_telemetry(lp, t, state, frames, servoed, detections, prev.telemetry)
        self.record(t, state, new, step, telemetry)
        page = {  # the recorded message is the strict one; the page also gets these
            **telemetry,
            "errors": self.errors_px[-ERRORS_ON_PAGE:],
            "events": [
                {"t": e.t - lp.t0, "kind": e.kind, "text": e.text, "client": e.client}
                for e in lp.audit.for_page()
            ],
        }
        truth = state.truth
        bodies = None
        if truth is not None:
            bodies = BodyFrames(truth.sheath_frames, truth.inner_frames, dict(truth.frames))
        with self._lock:
            self._snapshot = Snapshot(prev.seq + 1, page, jpeg, jseq, jtime, bodies)
        for notify in lp.on_publish:
            notify()

    def record(
        self,
        t: float,
        state: RobotState,
        new: dict[str, NewFrame],
        step: ServoStep | None,
        telemetry: dict,
    ) -> None:
        """Hand this tick to the session recorder, if one is attached (a non-blocking put;
        perf's session section times this call)."""
        recorder = self.loop.recorder
        if recorder is not None:
            recorder.tap(tick_record(self.loop, t, state, new, step, telemetry))

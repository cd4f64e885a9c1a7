"""The tags shown on the inner image outside SERVO, found off the control loop's thread.

A full-frame tag search costs ~10 ms: too much to do inline at 5 Hz without missing loop
deadlines. The loop offers a frame (newest wins, never waits); a worker thread with its own
detector (pupil-apriltags releases the GIL while it searches) finds the tags, and the loop
picks the result up in a later tick. Not started (a loop ticked by hand, as in the tests),
the search runs inline, so results stay deterministic.
"""

from __future__ import annotations

import threading

import numpy as np

from servo.camera.model import CameraModel
from servo.vision.apriltag import Detection, TagDetector


class TagOverlay:
    def __init__(self, camera: CameraModel) -> None:
        self._detector = TagDetector(camera, private=True)
        self._cv = threading.Condition()
        self._image: np.ndarray | None = None
        self._found: list[Detection] | None = None
        self._thread: threading.Thread | None = None
        self._stop = False

    def start(self) -> None:
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="tag-overlay", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def offer(self, image: np.ndarray) -> None:
        """A frame to search (replaces one not yet searched)."""
        if self._thread is None:
            self._found = self._detector.detect(image)
            return
        with self._cv:
            self._image = image
            self._cv.notify()

    def take(self) -> list[Detection] | None:
        """The tags found since the last call, or None (nothing new)."""
        with self._cv:
            found, self._found = self._found, None
        return found

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._image is None and not self._stop:
                    self._cv.wait()
                if self._stop:
                    return
                image, self._image = self._image, None
            try:
                found = self._detector.detect(image)
            except Exception:  # an overlay only: a bad frame shows no tags, the loop goes on
                found = []
            with self._cv:
                self._found = found

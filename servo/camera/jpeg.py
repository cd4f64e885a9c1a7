"""Camera images as JPEG, encoded once and never on the control loop's time.

``LazyJpeg`` holds a frame and encodes it the first time someone needs the bytes: the
controller's link publisher, the session writer, a page sender in one process. Whoever comes
first pays (OpenCV releases the GIL while it encodes); the others get the same bytes. The
image is never written after capture (renderers and sources return fresh arrays).
"""

from __future__ import annotations

import threading
from collections.abc import Iterator, Mapping

import cv2
import numpy as np

JPEG_QUALITY = 80


def jpeg(image: np.ndarray) -> bytes | None:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return buf.tobytes() if ok else None


class LazyJpeg:
    __slots__ = ("_data", "_image", "_lock")

    def __init__(self, image: np.ndarray) -> None:
        self._image: np.ndarray | None = image
        self._data: bytes | None = None
        self._lock = threading.Lock()

    def bytes(self) -> bytes:
        """The JPEG (empty if the image could not be encoded)."""
        with self._lock:
            if self._image is not None:
                self._data, self._image = jpeg(self._image) or b"", None
            return self._data or b""


class LazyJpegs(Mapping[str, bytes]):
    """camera name -> JPEG bytes, each encoded on first access."""

    def __init__(self, frames: Mapping[str, LazyJpeg]) -> None:
        self.frames = dict(frames)

    def __getitem__(self, name: str) -> bytes:
        return self.frames[name].bytes()

    def __iter__(self) -> Iterator[str]:
        return iter(self.frames)

    def __len__(self) -> int:
        return len(self.frames)

"""What the console's loop produced in one tick (and what a replay reproduces): its telemetry,
the newest camera frames and, in simulation, the robot's true shape. Read-only once made."""

from __future__ import annotations

import json
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from sessions.jsonio import finite

CAMERA_BYTE = {"inner": 0, "sheath": 1}


@dataclass(frozen=True)
class BodyFrames:
    """The robot's true shape, where a simulator knows it (for the 3-D scene): the plant's
    notch-unit boundaries and named frames, base frame [m]. Duck-types the parts of
    ``PlantState`` that ``RobotMesh.ring_frames_plant`` reads."""

    sheath_frames: np.ndarray  # (n_s + 1, 4, 4)
    inner_frames: np.ndarray  # (n_e + 1, 4, 4)
    frames: dict[str, np.ndarray]  # name -> (4, 4)


@dataclass
class Snapshot:
    """What the loop produced in its latest tick (read-only for everyone else)."""

    seq: int = 0
    telemetry: dict = field(default_factory=dict)
    jpeg: Mapping[str, bytes] = field(default_factory=dict)  # may encode on first access
    jpeg_seq: dict[str, int] = field(default_factory=dict)
    jpeg_time: dict[str, float] = field(default_factory=dict)  # capture, wall clock [s]
    bodies: BodyFrames | None = None
    _json: str | None = field(default=None, init=False, repr=False, compare=False)
    _frames: dict[str, bytes] = field(default_factory=dict, init=False, repr=False, compare=False)

    def telemetry_json(self) -> str:
        """The telemetry message as JSON text, encoded once for all the clients."""
        if self._json is None:  # a race only encodes it twice
            self._json = json.dumps({"type": "telemetry", **finite(self.telemetry)})
        return self._json

    def frame_message(self, name: str) -> bytes:
        """A camera frame as the pages' binary message (streams.py), built once for all of
        them: one byte for the camera, the capture time (float64, little-endian), the JPEG."""
        msg = self._frames.get(name)
        if msg is None:
            stamp = struct.pack("<d", self.jpeg_time.get(name, 0.0))
            msg = self._frames[name] = bytes([CAMERA_BYTE[name]]) + stamp + self.jpeg[name]
        return msg

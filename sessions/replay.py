"""Replaying a session: a clock over the recorded time, and the page's view at that time.

A ``Replay`` holds no robot, driver or loop: it is read-only by construction. It serves the
same ``Snapshot`` the live loop does (telemetry, camera JPEGs and their capture times), drawn
from the file at the replay clock, so the page, the plots and the 3-D scene follow the recorded
time with the code they use live.
"""

from __future__ import annotations

import base64
import bisect
import dataclasses
import json
import threading
import time
from pathlib import Path
from typing import Any

from sessions.reader import SessionError, info, iter_messages
from sessions.snapshot import Snapshot

CAMERAS = ("inner", "sheath")
IMAGE_TOPIC = "/camera/{}/image/compressed"
IMAGE_WINDOW_NS = 500_000_000  # images fetched (decompressed) half a second at a time
SPEEDS = (0.25, 0.5, 1.0, 2.0, 4.0)


class Replay:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.info = info(self.path)
        if not self.info.complete:
            raise SessionError(
                f"{self.path.name}: the recording was interrupted; run "
                f"'microneuro sessions recover {self.path}' and open the recovered file"
            )
        self._tel_ns: list[int] = []
        self._tel: list[bytes] = []
        self._errors: list[float | None] = []  # the plot's history
        self._events: list[tuple[int, dict]] = []
        self._image_ns: dict[str, list[int]] = {c: [] for c in CAMERAS}
        topics = {IMAGE_TOPIC.format(c): c for c in CAMERAS}
        for topic, ns, data in iter_messages(self.path):
            if topic == "/console/telemetry":
                self._tel_ns.append(ns)
                self._tel.append(data)
                self._errors.append(json.loads(data).get("error_px"))
            elif topic in topics:
                self._image_ns[topics[topic]].append(ns)
            elif topic == "/events":
                self._events.append((ns, json.loads(data)))
        if not self._tel_ns:
            raise SessionError(f"{self.path.name}: no console telemetry in this session")
        self.start_ns, self.end_ns = self._tel_ns[0], self._tel_ns[-1]
        self._event_ns = [e[0] for e in self._events]
        self._lock = threading.Lock()
        self._playing, self._speed = False, 1.0
        self._anchor_pos, self._anchor_wall = 0.0, time.monotonic()
        self._cache: dict[str, dict[int, bytes]] = {c: {} for c in CAMERAS}
        self._cache_range: dict[str, tuple[int, int]] = {c: (0, -1) for c in CAMERAS}
        self._last: tuple[tuple, Snapshot] | None = None

    # ---- the clock -------------------------------------------------------------------------
    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) * 1e-9

    def position_s(self) -> float:
        with self._lock:
            pos = self._anchor_pos
            if self._playing:
                pos += (time.monotonic() - self._anchor_wall) * self._speed
            if pos >= self.duration_s and self._playing:  # the end: pause there
                self._playing, self._anchor_pos = False, self.duration_s
            return min(max(pos, 0.0), self.duration_s)

    def control(
        self, play: bool | None = None, speed: float | None = None, seek_s: float | None = None
    ) -> None:
        pos = self.position_s()
        with self._lock:
            if speed is not None:
                if not SPEEDS[0] <= speed <= SPEEDS[-1]:
                    raise ValueError(f"speed {speed}: expected {SPEEDS[0]} to {SPEEDS[-1]}")
                self._speed = speed
            if seek_s is not None:
                pos = min(max(seek_s, 0.0), self.duration_s)
            if play is not None:
                if play and pos >= self.duration_s:
                    pos = 0.0  # play at the end starts over
                self._playing = play
            self._anchor_pos, self._anchor_wall = pos, time.monotonic()

    def status(self) -> dict[str, Any]:
        return {
            "file": self.path.name,
            "position_s": self.position_s(),
            "duration_s": self.duration_s,
            "playing": self._playing,
            "speed": self._speed,
            "scenario": self.info.scenario,
            "note": self.info.note,
        }

    # ---- the view at the clock ---------------------------------------------------------------
    def _image(self, camera: str, ns: int) -> bytes | None:
        lo, hi = self._cache_range[camera]
        if not lo <= ns <= hi:
            topic = IMAGE_TOPIC.format(camera)
            end = ns + IMAGE_WINDOW_NS
            self._cache[camera] = {
                t: base64.b64decode(json.loads(d)["data"])
                for _, t, d in iter_messages(self.path, [topic], ns, end + 1)
            }
            self._cache_range[camera] = (ns, end)
        return self._cache[camera].get(ns)

    def telemetry_at(self, pos_s: float) -> tuple[int, dict[str, Any]]:
        ns = self.start_ns + round(pos_s * 1e9)
        k = max(bisect.bisect_right(self._tel_ns, ns) - 1, 0)
        return k, json.loads(self._tel[k])

    def snapshot(self) -> Snapshot:
        """The page's view at the replay clock (the same snapshot is returned until the
        telemetry or an image changes)."""
        k, tel = self.telemetry_at(self.position_s())
        ns = self._tel_ns[k]
        frames = {}
        for cam in CAMERAS:
            i = bisect.bisect_right(self._image_ns[cam], ns) - 1
            if i >= 0:
                frames[cam] = i
        key = (k, tuple(frames.items()))
        if self._last is not None and self._last[0] == key:  # a copy: snapshots are read-only
            snap = self._last[1]  # (and cache their JSON), the status is the clock's now
            return dataclasses.replace(snap, telemetry={**snap.telemetry, "replay": self.status()})
        tel["errors"] = [e for e in self._errors[max(0, k - 149) : k + 1] if e is not None]
        j = bisect.bisect_right(self._event_ns, ns)
        tel["events"] = [_event(t - self.start_ns, e) for t, e in self._events[max(0, j - 12) : j]]
        tel["replay"] = self.status()
        jpeg, jseq, jtime = {}, {}, {}
        for cam, i in frames.items():
            t_ns = self._image_ns[cam][i]
            data = self._image(cam, t_ns)
            if data is not None:
                jpeg[cam], jseq[cam], jtime[cam] = data, i, t_ns * 1e-9
        seq = 1 if self._last is None else self._last[1].seq + 1
        snap = Snapshot(seq, tel, jpeg, jseq, jtime)
        self._last = (key, snap)
        return snap


def _event(t_ns: int, log: dict) -> dict:
    kind, _, text = log["message"].partition(": ")
    return {"t": t_ns * 1e-9, "kind": kind, "text": text}

"""Recording and replay as the console offers them.

- ``Recording`` (the controller process): start/stop/note a recording of the live loop. The
  control loop only sees a ``SessionWriter`` appear as its recorder (one attribute, read once
  per tick) and disappear; files are opened and closed in the controller's link thread.
- ``Replays`` (the web process): list the sessions directory, open a session for one page's
  read-only replay. Replays read files and never touch the robot.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.console.loop import ControlLoop
from sessions.library import SessionLibrary
from sessions.reader import SessionError
from sessions.replay import Replay
from sessions.writer import SessionWriter


@dataclass
class Recording:
    loop: ControlLoop
    library: SessionLibrary
    metadata: Callable[[str], dict[str, str]]  # note -> the session's metadata record
    label: str = "session"  # in the file name (the scenario)
    writer: SessionWriter | None = None
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def start(self, note: str = "") -> Path:
        with self._lock:
            if self.writer is not None:
                raise SessionError(f"already recording to {self.writer.path.name}")
            self.writer = SessionWriter(
                self.library.new_path(self.label), self.loop.params, self.metadata(note)
            )
            self.writer.event("info", f"recording started: {self.writer.path.name}")
            self.loop.recorder = self.writer
            return self.writer.path

    def stop(self) -> Path:
        with self._lock:
            writer = self.writer
            if writer is None:
                raise SessionError("not recording")
            self.loop.recorder = None  # the loop stops feeding it from its next tick
            self.writer = None
        writer.event("info", "recording stopped")
        writer.close()
        return writer.path

    def note(self, text: str) -> None:
        writer = self.writer
        if writer is None:
            raise SessionError("not recording: start a recording to add a note")
        writer.note(text)

    def status(self) -> dict[str, Any]:
        w = self.writer
        if w is None:
            return {"recording": False}
        s = w.stats
        return {
            "recording": True,
            "file": w.path.name,
            "written": s.written,
            "dropped": s.dropped,
        }

    def close(self) -> None:
        if self.writer is not None:
            self.stop()


@dataclass
class Replays:
    library: SessionLibrary
    replays: list[Replay] = field(default_factory=list)  # open replays, newest last
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def open_replay(self, name: str) -> Replay:
        replay = Replay(self.library.resolve(name))
        with self._lock:
            self.replays.append(replay)
        return replay

    def close_replay(self, replay: Replay) -> None:
        with self._lock:
            if replay in self.replays:
                self.replays.remove(replay)

    def active_replay(self) -> Replay | None:
        """The newest open replay (the 3-D scene follows it)."""
        with self._lock:
            return self.replays[-1] if self.replays else None

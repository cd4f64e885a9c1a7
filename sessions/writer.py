"""The session recorder: one MCAP file, written by its own thread behind a bounded queue.

The control loop calls ``tap`` (a non-blocking put) and ``event``; it never waits on the disk.
If the writer falls behind, what the queue cannot take is counted per kind and written into
the file (``/recorder/stats``), never dropped silently. Chunks are zstd-compressed, about
1 MiB, and flushed at least twice a second; mode changes, alarms and other events are flushed
as soon as they are written, so a ``kill -9`` loses at most the last second of stream data and
no event. (Flushed once a second, with the writer waking every 0.1 s, the flush came 1.0-1.1 s
apart, and a kill just before one lost more than a second: 1.02 s once on a slow machine.)
``close`` writes the summary and footer.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from robot.params import RobotParams

if TYPE_CHECKING:
    from sessions.tap import AuditEntry
from sessions.jsonio import dumps
from sessions.schemas import CHANNELS, json_schema, stamp
from sessions.tap import Message, TickRecord, audit_messages, event_message, tick_messages

PROFILE = ""  # plain JSON channels (no ROS profile)
FLUSH_PERIOD_S = 0.5  # so that a flush, a wake late, stays well within the promised second
CHUNK_BYTES = 1024 * 1024


@dataclass
class RecorderStats:
    written: int = 0
    dropped: int = 0
    dropped_by_topic: dict[str, int] = field(default_factory=dict)
    flushes: int = 0


class SessionWriter:
    def __init__(
        self,
        path: str | Path,
        params: RobotParams,
        metadata: dict[str, str],
        queue_size: int = 120,  # 4 s of ticks at 30 Hz
        block_when_full: bool = False,  # offline recording (the bench): wait, never drop
    ) -> None:
        self.path = Path(path)
        self.params = params
        self.stats = RecorderStats()
        self._queue: collections.deque[TickRecord] = collections.deque()
        self._queue_size = queue_size
        self._block = block_when_full
        self._lock = threading.Lock()
        self._room = threading.Condition(self._lock)
        self._pending_note: str | None = None
        self._events: collections.deque[tuple[Message, bool]] = collections.deque()  # urgent?
        self._wake = threading.Event()
        self._stop = threading.Event()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "xb")  # "x": never overwrites; closed in close()
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="microneuro-console")
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = collections.defaultdict(int)
        schema_ids: dict[str, int] = {}
        for topic, (name, model) in CHANNELS.items():
            if name not in schema_ids:
                schema_ids[name] = self._writer.register_schema(
                    name, SchemaEncoding.JSONSchema, dumps(json_schema(model))
                )
            self._channels[topic] = self._writer.register_channel(
                topic, MessageEncoding.JSON, schema_ids[name]
            )
        self._writer.add_metadata("session", metadata)
        self._writer.flush()  # header, schemas, channels and metadata are on disk at once
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="session-writer", daemon=True)
        self._thread.start()

    # ---- called from the control loop: never blocks ----------------------------------------
    def tap(self, record: TickRecord) -> None:
        with self._lock:
            while self._block and len(self._queue) >= self._queue_size:
                self._room.wait(1.0)
            if len(self._queue) >= self._queue_size:
                self._drop("tick")
                return
            self._queue.append(record)
        self._wake.set()

    def event(self, kind: str, text: str, wall_ns: int | None = None) -> None:
        """The recorder's own events (start, stop, notes): never dropped, flushed at once."""
        self._events.append((event_message(wall_ns or time.time_ns(), kind, text), True))
        self._wake.set()

    def audit(self, entry: AuditEntry) -> None:
        """An audit entry: never dropped; mode changes, alarms, refusals and lease changes
        are flushed at once (accepted commands with the next flush)."""
        for msg in audit_messages(time.time_ns(), entry):
            self._events.append((msg, entry.kind != "accepted"))
        self._wake.set()

    def note(self, text: str) -> None:
        """The surgeon's free-text note (the last one written is the session's note)."""
        self.event("info", f"note: {text}")
        with self._lock:
            self._pending_note = text

    def _drop(self, what: str) -> None:
        self.stats.dropped += 1
        self.stats.dropped_by_topic[what] = self.stats.dropped_by_topic.get(what, 0) + 1

    # ---- the writer thread -------------------------------------------------------------------
    def _write(self, topic: str, ns: int, payload: dict[str, Any]) -> None:
        seq = self._sequence[topic]
        self._sequence[topic] = seq + 1
        self._writer.add_message(self._channels[topic], ns, dumps(payload), ns, seq)
        self.stats.written += 1

    def _stats_message(self) -> Message:
        ns = time.time_ns()
        s = self.stats
        body = {"t": ns * 1e-9, "dropped": s.dropped, "dropped_by_topic": s.dropped_by_topic}
        return ("/recorder/stats", ns, {**body, "written": s.written})

    def _drain(self) -> None:
        flush = False
        while self._events:
            msg, urgent = self._events.popleft()
            self._write(*msg)
            flush = flush or urgent
        while True:
            with self._lock:
                if not self._queue:
                    break
                rec = self._queue.popleft()
                self._room.notify_all()
            for msg in tick_messages(rec, self.params):
                self._write(*msg)
            if self._events:  # an event arrived meanwhile: it goes out first
                break
        note = self._pending_note
        if note is not None:
            self._pending_note = None
            self._writer.add_metadata("note", {"note": note, "time": str(stamp(time.time_ns()))})
            flush = True
        if flush:
            self._flush()

    def _flush(self) -> None:
        if self.stats.dropped:
            self._write(*self._stats_message())
        self._writer.flush()
        self.stats.flushes += 1
        self._last_flush = time.monotonic()

    def _run(self) -> None:
        self._last_flush = time.monotonic()
        while not self._stop.is_set():
            self._wake.wait(0.1)
            self._wake.clear()
            self._drain()
            if time.monotonic() - self._last_flush >= FLUSH_PERIOD_S:
                self._flush()

    def close(self) -> None:
        """Write what is queued, the recorder's statistics, the summary and the footer."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=10.0)
        self._drain()
        self._write(*self._stats_message())
        self._writer.finish()
        self._file.close()

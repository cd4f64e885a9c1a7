"""Reading session files: info, messages, verification and crash recovery.

A complete file (summary and footer written) is read through the mcap package's indexed
reader. A file whose recorder was killed has no footer: ``scan`` reads it record by record up
to the first damaged or missing byte, and ``recover`` writes what was readable into a new,
complete file next to it (the original is never modified).
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from pydantic import ValidationError

from sessions.schemas import CHANNELS

MAGIC = b"\x89MCAP0\r\n"
# a damaged chunk may fail its CRC or, first, its decompression (zstd, the writer's default)
READ_ERRORS = (
    McapError,
    struct.error,
    zlib.error,
    zstandard.ZstdError,
    ValueError,
    EOFError,
    MemoryError,
    OSError,
)


OnMessage = Callable[["Scan", Channel | None, Message], None]


class SessionError(ValueError):
    """A session file that cannot be read as asked; the message says what is wrong."""


@dataclass
class Scan:
    """What a sequential read found."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    messages: int = 0
    complete: bool = False  # the footer was reached
    error: str | None = None  # why reading stopped early


def check_file(path: str | Path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise SessionError(f"{p}: no such session file")
    with open(p, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC:
        raise SessionError(f"{p}: not an MCAP session file (it does not start with MCAP's magic)")
    return p


def scan(path: str | Path, on_message: OnMessage | None = None) -> Scan:
    """Read every record in order, validating chunk CRCs, up to the first damage;
    ``on_message(scan_so_far, channel, message)`` sees each message."""
    p = check_file(path)
    out = Scan()
    with open(p, "rb") as f:
        reader = StreamReader(f, validate_crcs=True, record_size_limit=256 * 2**20)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    out.schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    out.channels[rec.id] = rec
                elif isinstance(rec, Metadata):
                    out.metadata.append(rec)
                elif isinstance(rec, Message):
                    out.messages += 1
                    if on_message is not None:
                        on_message(out, out.channels.get(rec.channel_id), rec)
                elif isinstance(rec, Footer):
                    out.complete = True
        except READ_ERRORS as err:
            kind = type(err).__name__
            where = f"at byte {f.tell()} of {p.stat().st_size}"
            out.error = f"{kind} {where}: {err}" if str(err) else f"{kind} {where} (truncated?)"
    return out


def _reader(path: Path):
    """The indexed reader of a complete file, or a clear error."""
    f = open(path, "rb")
    try:
        reader = make_reader(f)
        summary = reader.get_summary()
    except READ_ERRORS as err:
        f.close()
        raise SessionError(
            f"{path}: no readable summary ({err}); if the recording was interrupted, run "
            f"'microneuro sessions recover {path}'"
        ) from None
    if summary is None:
        f.close()
        raise SessionError(
            f"{path}: the file has no summary (the recording was interrupted?); "
            f"run 'microneuro sessions recover {path}'"
        )
    return f, reader, summary


def iter_messages(
    path: str | Path,
    topics: list[str] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log_time ns, JSON bytes) in log-time order, from a complete file."""
    f, reader, _ = _reader(check_file(path))
    try:
        for _, channel, msg in reader.iter_messages(
            topics, starting_at=start_ns, ending_before=end_ns
        ):
            yield channel.topic, msg.log_time, msg.data
    except READ_ERRORS as err:
        raise SessionError(f"{path}: damaged data ({type(err).__name__}: {err})") from None
    finally:
        f.close()


def load(path: str | Path, topic: str) -> list[tuple[int, dict[str, Any]]]:
    return [(ns, json.loads(data)) for _, ns, data in iter_messages(path, [topic])]


def load_checked(path: str | Path, topic: str) -> list[tuple[int, dict[str, Any]]]:
    """``load``, each message checked against its channel's schema first (what is computed
    from it, a re-run or a device file, must not meet a field that is missing or wrong)."""
    model = CHANNELS[topic][1]
    out = []
    for i, (_, ns, data) in enumerate(iter_messages(path, [topic])):
        try:
            out.append((ns, model.model_validate_json(data).model_dump(mode="json")))
        except ValidationError as err:
            raise SessionError(f"{Path(path).name}: {topic} message {i}: {_first(err)}") from None
    return out


def _first(err: ValidationError) -> str:
    """A schema error's first problem, as ``field.path: what``."""
    first = err.errors()[0]
    return f"{'.'.join(str(x) for x in first['loc'])}: {first['msg']}"


@dataclass
class SessionInfo:
    path: Path
    size_bytes: int
    complete: bool
    start: datetime | None
    duration_s: float
    counts: dict[str, int]
    metadata: dict[str, str]
    note: str
    error: str | None = None

    @property
    def scenario(self) -> str:
        return self.metadata.get("scenario", "?")

    def row(self) -> dict[str, Any]:
        return {
            "file": self.path.name,
            "start": None if self.start is None else self.start.isoformat(timespec="seconds"),
            "duration_s": round(self.duration_s, 2),
            "size_mb": round(self.size_bytes / 2**20, 2),
            "scenario": self.scenario,
            "note": self.note,
            "complete": self.complete,
            "error": self.error,
        }


def info(path: str | Path) -> SessionInfo:
    p = check_file(path)
    counts: dict[str, int] = {}
    times: list[int] = []

    def count(_: Scan, channel: Channel | None, msg: Message) -> None:
        topic = channel.topic if channel else "?"
        counts[topic] = counts.get(topic, 0) + 1
        if not times:
            times.append(msg.log_time)
        times[1:] = [max(times[-1], msg.log_time)]

    try:
        f, reader, summary = _reader(p)
        with f:
            stats = summary.statistics
            by_id = {cid: ch.topic for cid, ch in summary.channels.items()}
            counts = {
                by_id[c]: n for c, n in (stats.channel_message_counts if stats else {}).items()
            }
            times = [stats.message_start_time, stats.message_end_time] if stats else []
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
        complete, error = True, None
    except SessionError:
        found = scan(p, count)
        meta = {m.name: m.metadata for m in found.metadata}
        complete, error = False, found.error or "no summary"
    session = meta.get("session", {})
    note = meta.get("note", {}).get("note", session.get("note", ""))
    start = datetime.fromtimestamp(times[0] * 1e-9, UTC) if times else None
    duration = (times[-1] - times[0]) * 1e-9 if times else 0.0
    return SessionInfo(p, p.stat().st_size, complete, start, duration, counts, session, note, error)


def verify(path: str | Path) -> list[str]:
    """Everything wrong with a file: damage (chunk CRCs, truncation), messages that do not
    match their channel's schema, time stamps out of order within a channel. Empty: all good."""
    problems: list[str] = []
    last: dict[str, int] = {}

    def check(_: Scan, channel: Channel | None, msg: Message) -> None:
        if len(problems) > 50:
            return
        if channel is None:
            problems.append(f"message on unknown channel id {msg.channel_id}")
            return
        entry = CHANNELS.get(channel.topic)
        if entry is None:
            problems.append(f"{channel.topic}: not a channel of this console")
            return
        try:
            entry[1].model_validate_json(msg.data)
        except ValidationError as err:
            problems.append(f"{channel.topic} seq {msg.sequence}: {_first(err)}")
        if msg.log_time < last.get(channel.topic, 0):
            problems.append(f"{channel.topic} seq {msg.sequence}: log time goes backwards")
        last[channel.topic] = msg.log_time

    found = scan(path, check)
    if found.error:
        problems.insert(0, f"damaged or truncated: {found.error}")
    elif not found.complete:
        problems.insert(0, "no footer: the recording was interrupted")
    return problems


def recover(path: str | Path, out: str | Path | None = None) -> tuple[Path, Scan]:
    """Copy everything readable from an interrupted or damaged file into a complete one."""
    src = check_file(path)
    dst = Path(out) if out else src.with_name(src.stem + ".recovered.mcap")
    if dst.exists():
        raise SessionError(f"{dst} exists: not overwriting it")
    with open(dst, "xb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(library="microneuro-console (recovered)")
        ids: dict[int, int] = {}
        schema_ids: dict[int, int] = {}

        def copy(seen: Scan, channel: Channel | None, msg: Message) -> None:
            if channel is None:
                return
            if channel.id not in ids:
                schema = seen.schemas.get(channel.schema_id)
                if schema is not None and schema.id not in schema_ids:
                    schema_ids[schema.id] = writer.register_schema(
                        schema.name, schema.encoding, schema.data
                    )
                ids[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schema_ids.get(channel.schema_id, 0)
                )
            writer.add_message(
                ids[channel.id], msg.log_time, msg.data, msg.publish_time, msg.sequence
            )

        found = scan(src, copy)
        for m in found.metadata:
            writer.add_metadata(m.name, m.metadata)
        writer.add_metadata("recovery", {"source": src.name, "stopped": found.error or "footer"})
        writer.finish()
    return dst, found

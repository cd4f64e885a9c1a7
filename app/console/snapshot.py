"""The recorder the loop can feed (its snapshot type: sessions.snapshot; its modes: modes.py)."""

from __future__ import annotations

from typing import Protocol

from sessions.snapshot import BodyFrames, Snapshot
from sessions.tap import AuditEntry, TickRecord

__all__ = ["BodyFrames", "Recorder", "Snapshot"]


class Recorder(Protocol):
    """Where the loop's ticks and events go when a session is being recorded."""

    def tap(self, record: TickRecord) -> None: ...  # must not block

    def audit(self, entry: AuditEntry) -> None: ...  # an audit entry: never dropped

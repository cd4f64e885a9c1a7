"""The loop's outputs: its latest snapshot, and the recorder it can feed."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal, Protocol

from sessions.jsonio import finite
from sessions.tap import TickRecord

if TYPE_CHECKING:
    from app.console.access import AuditEntry

Mode = Literal["HOLD", "TELEOP", "SERVO", "ESTOP"]


@dataclass
class Snapshot:
    """What the loop produced in its latest tick (read-only for everyone else)."""

    seq: int = 0
    telemetry: dict = field(default_factory=dict)
    jpeg: dict[str, bytes] = field(default_factory=dict)
    jpeg_seq: dict[str, int] = field(default_factory=dict)
    jpeg_time: dict[str, float] = field(default_factory=dict)  # capture, wall clock [s]
    _json: str | None = field(default=None, init=False, repr=False, compare=False)

    def telemetry_json(self) -> str:
        """The telemetry message as JSON text, encoded once for all the clients."""
        if self._json is None:  # a race only encodes it twice
            self._json = json.dumps({"type": "telemetry", **finite(self.telemetry)})
        return self._json


class Recorder(Protocol):
    """Where the loop's ticks and events go when a session is being recorded."""

    def tap(self, record: TickRecord) -> None: ...  # must not block

    def audit(self, entry: AuditEntry) -> None: ...  # an audit entry: never dropped

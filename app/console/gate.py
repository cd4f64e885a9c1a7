"""The controller's side of every client message: the control lease, the audit trail, the
session recorder, then the loop's command queue.

The web process (dispatch.py) validates and rate-limits what a page or REST caller sends and
forwards robot, lease and recording messages here with the client's id. ``CommandGate.handle``
re-validates (the web side is not trusted with the robot), checks the lease, audits, and
queues the command; it answers with the same ``ack`` / ``error`` replies the page reads. It
runs in the controller's link thread, never in the control loop, and never blocks on a client.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from app.console.access import Lease, LeaseError, RefusalSummary
from app.console.loop import ControlLoop
from app.console.messages import (
    ROBOT_COMMANDS,
    CommandError,
    EStop,
    Hold,
    LeaseClaim,
    LeaseRelease,
    RecordNote,
    RecordStart,
    RecordStop,
    parse_message,
)
from app.console.sessions_api import Recording
from sessions.reader import SessionError

Reply = dict[str, Any]


def error_reply(kind: str, command: str | None, text: str) -> Reply:
    return {"type": "error", "kind": kind, "command": command, "error": text}


@dataclass
class CommandGate:
    loop: ControlLoop
    recording: Recording | None = None
    # (client id, message) -> that client's page: lease_lost notifications
    notify: Callable[[str, dict], None] = lambda client, msg: None
    clients: set[str] = field(default_factory=set)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.lease = Lease(self.loop.audit, notify=lambda c, m: self.notify(c, m))
        # a page without the lease whose operator holds a key sends teleop 25 times a second:
        # each refusal is answered, the same one audited once a window, the rest counted
        self.refusals = RefusalSummary(
            self.loop.config.access.refusal_summary_s, clock=self.loop.clock
        )

    # ---- clients -----------------------------------------------------------------------------
    def connect(self, client: str) -> None:
        with self._lock:
            self.clients.add(client)
        self.loop.audit.log("info", f"{client} connected", client, None)

    def disconnect(self, client: str) -> None:
        with self._lock:
            self.clients.discard(client)
        if self.lease.disconnected(client):  # the holder left: hold until re-armed
            self._hold(f"lease holder {client} disconnected", client)

    def disconnect_all(self, why: str) -> None:
        """A web process went away or was replaced: its pages are gone (the lease goes stale,
        the robot holds); they reconnect as new clients."""
        with self._lock:
            gone = sorted(self.clients)
        if gone:
            self.loop.audit.log("info", f"{why}: {len(gone)} client(s) dropped", "loop", None)
        for client in gone:
            self.disconnect(client)

    def lease_status(self) -> dict:
        """The lease as every client sees it (each page adds ``you`` for itself)."""
        s = self.lease.status("")
        return {"holder": s["holder"], "lease": s["lease"], "stale": s["stale"]}

    def _hold(self, reason: str, client: str) -> None:
        self.loop.submit(Hold(type="hold", reason=reason), client, self.lease.lease_id)

    # ---- messages ----------------------------------------------------------------------------
    def handle(self, data: str | bytes | dict, client: str) -> Reply:
        try:
            msg = parse_message(data)
        except CommandError as err:
            self.loop.audit.log("refused", f"invalid message: {str(err)[:300]}", client, None)
            return error_reply("invalid", None, str(err))
        try:
            reply = self._act(msg, client)
        except (LeaseError, SessionError, ValueError) as err:
            text = f"{msg.type}: {err}"
            self.refusals.audit(self._log_refused, client, text, text)
            return error_reply("refused", msg.type, str(err))
        return {"type": "ack", "command": msg.type, **reply}

    def _log_refused(self, kind: str, text: str, client: str) -> None:
        self.loop.audit.log(kind, text, client, self.lease.lease_id)

    def _act(self, msg: Any, client: str) -> dict[str, Any]:
        audit = self.loop.audit
        if isinstance(msg, LeaseClaim):
            previous = self.lease.holder
            lease = self.lease.claim(client, msg.takeover)
            if previous not in (None, client):  # whatever the old holder started stops
                self._hold(f"{client} took over control from {previous}", client)
            return {"lease": lease}
        if isinstance(msg, LeaseRelease):
            self.lease.release(client)
            self._hold(f"{client} released control", client)  # no motion without a lease
            return {}
        if isinstance(msg, EStop):  # from any authenticated client, always
            audit.log("accepted", "estop", client, self.lease.lease_id)
            self.loop.submit(msg, client, self.lease.lease_id)
            return {}
        lease = self.lease.check(client)
        if isinstance(msg, RecordStart | RecordStop | RecordNote):
            reply = self._record(msg)
            audit.log("accepted", msg.type, client, lease)
            return reply
        if not isinstance(msg, ROBOT_COMMANDS):  # replay, scene images: the web side's
            raise ValueError(f"{msg.type}: not a controller message")
        audit.log("accepted", msg.type, client, lease)
        self.loop.submit(msg, client, lease)
        return {}

    def _record(self, msg: Any) -> dict[str, Any]:
        if self.recording is None:
            raise SessionError("this console has no sessions directory")
        if isinstance(msg, RecordStart):
            return {"file": self.recording.start(msg.note).name}
        if isinstance(msg, RecordStop):
            return {"file": self.recording.stop().name}
        self.recording.note(msg.text)
        return {}

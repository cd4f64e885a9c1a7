"""The one place client messages enter: validation, rate limit, lease, then the loop.

``Dispatcher.handle(data, client)`` takes a raw message from any authenticated client (a
WebSocket page or a REST caller), and answers with an ``ack`` or an ``error`` naming the
problem; a refused message changes nothing. Robot commands need the control lease (E-STOP
excepted); replay and lease messages act on the client's own view; every acceptance and
refusal goes into the audit trail with the client and lease ids.
"""

from __future__ import annotations

import collections
import itertools
import threading
from dataclasses import dataclass, field
from typing import Any

from app.console.access import Lease, LeaseError, RateLimiter
from app.console.config import AccessConfig
from app.console.loop import ControlLoop
from app.console.messages import (
    CommandError,
    EStop,
    FramesAck,
    Hold,
    LeaseClaim,
    LeaseRelease,
    RecordNote,
    RecordStart,
    RecordStop,
    ReplayClose,
    ReplayControl,
    ReplayOpen,
    SceneImages,
    parse_message,
)
from app.console.sessions_api import SessionControl
from sessions.reader import SessionError
from sessions.replay import Replay

OUTBOX_MAX = 32
FRAME_WINDOW = 2  # camera frames in flight to a page that acks them


@dataclass
class Client:
    """One connected page or REST caller."""

    id: str
    replay: Replay | None = None
    outbox: collections.deque = field(default_factory=lambda: collections.deque(maxlen=OUTBOX_MAX))
    frames_sent: int = 0
    frames_acked: int | None = None  # None: the client does no flow control

    def may_send_frame(self) -> bool:
        return self.frames_acked is None or self.frames_sent - self.frames_acked < FRAME_WINDOW


@dataclass
class Dispatcher:
    loop: ControlLoop
    sessions: SessionControl | None
    access: AccessConfig
    scene_images: dict[str, bool] = field(default_factory=lambda: {"on": True})
    clients: dict[str, Client] = field(default_factory=dict)
    _ids: itertools.count = field(default_factory=lambda: itertools.count(1))
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.lease = Lease(self.loop.audit, notify=self._notify)
        self.limiter = RateLimiter(self.access.rate_limit_per_s, self.access.rate_burst)

    # ---- clients ---------------------------------------------------------------------------
    def connect(self, name: str | None = None) -> Client:
        with self._lock:
            cid = name or f"client-{next(self._ids)}"
            client = self.clients.setdefault(cid, Client(cid))
        self.loop.audit.log("info", f"{cid} connected", cid, None)
        return client

    def disconnect(self, client: Client) -> None:
        with self._lock:
            self.clients.pop(client.id, None)
        self.limiter.forget(client.id)
        if client.replay is not None and self.sessions is not None:
            self.sessions.close_replay(client.replay)
        if self.lease.disconnected(client.id):  # the holder left: hold until re-armed
            self._hold(f"lease holder {client.id} disconnected", client.id)

    def _hold(self, reason: str, client_id: str) -> None:
        self.loop.submit(Hold(type="hold", reason=reason), client_id, self.lease.lease_id)

    def _notify(self, client_id: str, msg: dict) -> None:
        with self._lock:
            client = self.clients.get(client_id)
        if client is not None:
            client.outbox.append(msg)

    # ---- messages ----------------------------------------------------------------------------
    def handle(self, data: str | bytes | dict, client: Client) -> dict[str, Any] | None:
        """Validate and act on one message; the reply names what happened or what was wrong
        (None: nothing to answer, a stream's flow-control ack)."""
        audit = self.loop.audit
        try:
            msg = parse_message(data)
        except CommandError as err:
            audit.log("refused", f"invalid message: {str(err)[:300]}", client.id, None)
            return {"type": "error", "kind": "invalid", "error": str(err)}
        if isinstance(msg, FramesAck):  # flow control, not a command: no audit, no reply
            client.frames_acked = min(int(msg.received), client.frames_sent)
            return None
        if not isinstance(msg, EStop) and not self.limiter.allow(client.id):
            audit.log("refused", f"{msg.type}: rate limit", client.id, None)
            return {
                "type": "error",
                "kind": "rate_limited",
                "command": msg.type,
                "error": "rate limit: slow down",
            }
        try:
            reply = self._act(msg, client)
        except (LeaseError, SessionError, ValueError) as err:
            audit.log("refused", f"{msg.type}: {err}", client.id, self.lease.lease_id)
            return {"type": "error", "kind": "refused", "command": msg.type, "error": str(err)}
        return {"type": "ack", "command": msg.type, **reply}

    def _act(self, msg: Any, client: Client) -> dict[str, Any]:
        if isinstance(msg, LeaseClaim):
            previous = self.lease.holder
            lease = self.lease.claim(client.id, msg.takeover)
            if previous not in (None, client.id):  # whatever the old holder started stops
                self._hold(f"{client.id} took over control from {previous}", client.id)
            return {"lease": lease}
        if isinstance(msg, LeaseRelease):
            self.lease.release(client.id)
            self._hold(f"{client.id} released control", client.id)  # no motion without a lease
            return {}
        if isinstance(msg, ReplayOpen | ReplayControl | ReplayClose):
            return self._replay(msg, client)
        if isinstance(msg, EStop):  # from any authenticated client, always
            self.loop.audit.log("accepted", "estop", client.id, self.lease.lease_id)
            self.loop.submit(msg, client.id, self.lease.lease_id)
            return {}
        if client.replay is not None:
            raise SessionError("replay is read-only: close the replay to command the robot")
        lease = self.lease.check(client.id)
        if isinstance(msg, SceneImages):
            self.scene_images["on"] = msg.on
            self.loop.audit.log(
                "info", f"scene images {'on' if msg.on else 'off'}", client.id, lease
            )
            return {}
        if isinstance(msg, RecordStart | RecordStop | RecordNote):
            return self._record(msg)
        self.loop.audit.log("accepted", msg.type, client.id, lease)
        self.loop.submit(msg, client.id, lease)
        return {}

    def _record(self, msg: Any) -> dict[str, Any]:
        if self.sessions is None:
            raise SessionError("this console has no sessions directory")
        if isinstance(msg, RecordStart):
            return {"file": self.sessions.start(msg.note).name}
        if isinstance(msg, RecordStop):
            return {"file": self.sessions.stop().name}
        self.sessions.note(msg.text)
        return {}

    def _replay(self, msg: Any, client: Client) -> dict[str, Any]:
        if self.sessions is None:
            raise SessionError("this console has no sessions directory")
        if isinstance(msg, ReplayOpen):
            replay = self.sessions.open_replay(msg.file)  # a bad file leaves the view as it was
            if client.replay is not None:
                self.sessions.close_replay(client.replay)
            client.replay = replay
            return {"replay": replay.status()}
        if client.replay is None:
            raise SessionError("no replay open")
        if isinstance(msg, ReplayClose):
            self.sessions.close_replay(client.replay)
            client.replay = None
            return {}
        client.replay.control(msg.play, msg.speed, msg.seek_s)
        return {"replay": client.replay.status()}

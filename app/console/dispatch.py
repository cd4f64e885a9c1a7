"""The one place client messages enter the web process: validation, rate limit, then the
controller (robot, lease and recording messages) or this process (a page's own replay, the 3-D
scene's images, frame flow control).

``Dispatcher.handle(data, client)`` takes a raw message from any authenticated client (a
WebSocket page or a REST caller), and answers with an ``ack`` or an ``error`` naming the
problem; a refused message changes nothing. What reaches the controller is already validated,
small and rate-limited; the controller checks the lease and audits (gate.py). Replay messages
act on the client's own view and are audited here.
"""

from __future__ import annotations

import collections
import itertools
import threading
from dataclasses import dataclass, field
from typing import Any

from app.console.access import RateLimiter, RefusalSummary
from app.console.config import ConsoleConfig
from app.console.gate import Reply, error_reply
from app.console.link import ControllerLink
from app.console.messages import (
    CommandError,
    EStop,
    FramesAck,
    ReplayClose,
    ReplayControl,
    ReplayOpen,
    SceneImages,
    parse_message,
)
from app.console.sessions_api import Replays
from sessions.reader import SessionError
from sessions.replay import Replay

OUTBOX_MAX = 32
FRAME_WINDOW = 2  # camera frames in flight to a page that acks them
TELEMETRY_WINDOW = 2  # telemetry messages in flight to a page that acks them
REST_CLIENTS_MAX = 16  # REST caller ids kept (each is a lease identity)


@dataclass
class Client:
    """One connected page or REST caller."""

    id: str
    shared_limit: str | None = None  # a rate limit it shares with others (REST callers)
    replay: Replay | None = None
    outbox: collections.deque = field(default_factory=lambda: collections.deque(maxlen=OUTBOX_MAX))
    frames_sent: int = 0
    frames_acked: int | None = None  # None: the client does no flow control
    last_frame_t: dict[str, float] = field(default_factory=dict)  # camera -> monotonic [s]
    telemetry_sent: int = 0
    telemetry_acked: int | None = None  # None: the client does no flow control of it

    @property
    def rate_key(self) -> str:
        """Whose rate limit its messages draw on."""
        return self.shared_limit or self.id

    def may_send_frame(self) -> bool:
        return self.frames_acked is None or self.frames_sent - self.frames_acked < FRAME_WINDOW

    def may_send_telemetry(self) -> bool:
        """A page that acks telemetry gets the newest once it has handled all but a few: one
        that falls behind (a starved browser) skips to the present instead of reading
        seconds-old telemetry, and its WebSocket's keepalive pings are not queued behind
        it (a ping unanswered for 20 s closes the page's connection)."""
        acked = self.telemetry_acked
        return acked is None or self.telemetry_sent - acked < TELEMETRY_WINDOW

    def frame_due(self, camera: str, now: float, min_period_s: float) -> bool:
        """At most one frame of ``camera`` per ``min_period_s`` (0: every frame)."""
        return now - self.last_frame_t.get(camera, float("-inf")) >= min_period_s


@dataclass
class Dispatcher:
    link: ControllerLink
    replays: Replays | None
    config: ConsoleConfig
    scene_images: dict[str, bool] = field(default_factory=lambda: {"on": True})
    clients: dict[str, Client] = field(default_factory=dict)
    _ids: itertools.count = field(default_factory=lambda: itertools.count(1))
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        access = self.config.access
        self.limiter = RateLimiter(access.rate_limit_per_s, access.rate_burst)
        self._rest: dict[str, Client] = {}  # REST callers by name, least recently seen first
        self.refusals = RefusalSummary(access.refusal_summary_s)  # the server's too

    # ---- clients ---------------------------------------------------------------------------
    def rest_client(self, header_id: str | None) -> Client:
        """A REST caller, by the ``X-Client-Id`` it sends (its lease identity). The id is the
        caller's choice, so all REST callers share one rate limit, and at most
        ``REST_CLIENTS_MAX`` ids are kept (the least recently seen is dropped)."""
        name = f"rest:{header_id or 'default'}"  # never the id of a WebSocket client
        with self._lock:
            client = self._rest.pop(name, None)
            if client is not None:
                self._rest[name] = client  # most recently seen last
                return client
        while len(self._rest) >= REST_CLIENTS_MAX:
            with self._lock:
                oldest = self._rest.pop(next(iter(self._rest)))
            self.disconnect(oldest)
        client = self.connect(name)
        client.shared_limit = "rest"
        with self._lock:
            self._rest[name] = client
        return client

    def connect(self, name: str | None = None) -> Client:
        with self._lock:
            cid = name or f"client-{next(self._ids)}"
            client = self.clients.setdefault(cid, Client(cid))
        self.link.connect(cid)
        return client

    def disconnect(self, client: Client) -> None:
        with self._lock:
            self.clients.pop(client.id, None)
        self.limiter.forget(client.id)
        if client.replay is not None and self.replays is not None:
            self.replays.close_replay(client.replay)
        self.link.disconnect(client.id)

    def lease_status(self, client: Client) -> dict:
        return self.link.lease_status(client.id)

    # ---- messages ----------------------------------------------------------------------------
    def handle(self, data: str | bytes | dict, client: Client) -> Reply | None:
        """Validate and act on one message; the reply names what happened or what was wrong
        (None: nothing to answer, a stream's flow-control ack)."""
        try:
            msg = parse_message(data)
        except CommandError as err:  # rate-limited like a valid message; summarised
            if not self.limiter.allow(client.rate_key):
                return error_reply("rate_limited", None, "rate limit: slow down")
            self.refusals.audit(
                self.link.audit, client.id, "invalid", f"invalid message: {str(err)[:300]}"
            )
            return error_reply("invalid", None, str(err))
        if isinstance(msg, FramesAck):  # flow control, not a command: no audit, no reply
            client.frames_acked = min(int(msg.received), client.frames_sent)
            if msg.telemetry is not None:
                client.telemetry_acked = min(int(msg.telemetry), client.telemetry_sent)
            return None
        if not isinstance(msg, EStop) and not self.limiter.allow(client.rate_key):
            self.refusals.audit(self.link.audit, client.id, "rate", f"{msg.type}: rate limit")
            return error_reply("rate_limited", msg.type, "rate limit: slow down")
        try:
            if isinstance(msg, ReplayOpen | ReplayControl | ReplayClose):
                reply = self._replay(msg, client)
                self.link.audit("accepted", msg.type, client.id)
                return {"type": "ack", "command": msg.type, **reply}
            if not isinstance(msg, EStop) and client.replay is not None:
                raise SessionError("replay is read-only: close the replay to command the robot")
            if isinstance(msg, SceneImages):
                return self._scene_images(msg, client)
        except (SessionError, ValueError) as err:
            self.link.audit("refused", f"{msg.type}: {err}", client.id)
            return error_reply("refused", msg.type, str(err))
        return self.link.command(msg.model_dump(mode="json"), client.id)

    def _scene_images(self, msg: SceneImages, client: Client) -> Reply:
        lease = self.link.lease_status(client.id)
        if not lease["you"]:
            raise ValueError("scene images: only the lease holder may switch them")
        self.scene_images["on"] = msg.on
        self.link.audit("info", f"scene images {'on' if msg.on else 'off'}", client.id)
        return {"type": "ack", "command": msg.type}

    def _replay(self, msg: Any, client: Client) -> dict[str, Any]:
        if self.replays is None:
            raise SessionError("this console has no sessions directory")
        if isinstance(msg, ReplayOpen):
            replay = self.replays.open_replay(msg.file)  # a bad file leaves the view as it was
            if client.replay is not None:
                self.replays.close_replay(client.replay)
            client.replay = replay
            return {"replay": replay.status()}
        if client.replay is None:
            raise SessionError("no replay open")
        if isinstance(msg, ReplayClose):
            self.replays.close_replay(client.replay)
            client.replay = None
            return {}
        client.replay.control(msg.play, msg.speed, msg.seek_s)
        return {"replay": client.replay.status()}

"""The web process's end of the link (ipc.py): ``RemoteLink``, a ``ControllerLink``.

Three threads of its own: one receives snapshots (and wakes the page senders), one sends the
heartbeat, and requests go out from whichever thread forwards a message (under a lock, with
``request_timeout_s``). The heartbeat is sent only while the web process's event loop is alive
(``beat_from_event_loop``, called by the server every few tens of milliseconds): a web process
whose event loop hangs goes silent to the controller, as a dead one does.
"""

from __future__ import annotations

import itertools
import json
import os
import secrets
import threading
import time
from collections.abc import Callable

import zmq

from app.console.config import LinkConfig
from app.console.gate import Reply, error_reply
from app.console.ipc import NOTE, TICK, Endpoints, decode_tick
from app.console.link import ControllerInfo, personal_lease
from app.console.realtime import prioritise_this_thread
from app.console.snapshot import Snapshot


class ControllerUnavailable(RuntimeError):
    pass


class RemoteLink:
    def __init__(
        self,
        endpoints: Endpoints,
        config: LinkConfig,
        connect_timeout_s: float = 30.0,
        observer: bool = False,
    ) -> None:
        """``observer``: watch without attaching (no heartbeat; the attached web process is
        left alone), e.g. a monitoring tool or a test."""
        self.endpoints, self.config, self.observer = endpoints, config, observer
        self.web_id = f"web-{secrets.token_hex(4)}"
        self.context = zmq.Context()
        self.on_publish: list[Callable[[], None]] = []
        self._snapshot = Snapshot()
        self._header: dict = {}
        self._last_tick = float("-inf")
        self._event_loop_t: float | None = None  # None: no event loop to watch (headless)
        self._notes: dict[str, list[dict]] = {}
        self._ids = itertools.count(1)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.dealer = self._socket(zmq.DEALER, endpoints.command)
        self.info = self._hello(connect_timeout_s)
        self._threads = [threading.Thread(target=self._receive, name="link-receive", daemon=True)]
        if not observer:
            self._threads.append(threading.Thread(target=self._beat, name="link-beat", daemon=True))
        for thread in self._threads:
            thread.start()

    def _socket(self, kind: int, address: str) -> zmq.Socket:
        sock = self.context.socket(kind)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(address)
        return sock

    def _hello(self, timeout_s: float) -> ControllerInfo:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            reply = self._request(
                {"op": "hello", "web": self.web_id, "observe": self.observer, "pid": os.getpid()}
            )
            if reply is not None:
                i = reply["info"]
                return ControllerInfo(
                    tuple(i["image_size"]),
                    tuple(i["centre"]),
                    i["mpe_px"],
                    i["rate_hz"],
                    i["scenario"],
                    i["sheath_press_mm"],
                    tuple(i["reach_px"]),
                )
        raise ControllerUnavailable(
            f"no controller answered at {self.endpoints.command} within {timeout_s:.0f} s"
        )

    def close(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self.context.destroy(linger=0)

    # ---- threads ---------------------------------------------------------------------------
    def _receive(self) -> None:
        sub = self._socket(zmq.SUB, self.endpoints.state)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.setsockopt(zmq.RCVHWM, 4)
        while not self._stop.is_set():
            if not sub.poll(100):
                continue
            parts = sub.recv_multipart()
            if parts[0] == NOTE and len(parts) == 3:
                with self._lock:
                    self._notes.setdefault(parts[1].decode(), []).append(json.loads(parts[2]))
                continue
            if parts[0] != TICK:
                continue
            while sub.poll(0):  # behind: skip to the newest snapshot
                newer = sub.recv_multipart()
                if newer[0] == TICK:
                    parts = newer
            try:
                tick = decode_tick(parts[1:])
            except (ValueError, KeyError, TypeError):
                continue
            self._snapshot, self._header = tick.snapshot, tick.header
            self._last_tick = time.monotonic()
            for notify in self.on_publish:
                notify()
        sub.close(linger=0)

    def _beat(self) -> None:
        prioritise_this_thread(self.config.heartbeat_priority, 0)  # busy is not dead
        push = self._socket(zmq.PUSH, self.endpoints.heartbeat)
        push.setsockopt(zmq.SNDHWM, 2)
        while not self._stop.wait(self.config.heartbeat_period_s):
            t = self._event_loop_t
            if t is not None and time.monotonic() - t > self.config.event_loop_stall_s:
                continue  # the event loop hangs: let the controller see silence
            # the time it was sent: a controller thread slow to read it must not make
            # the web process look alive for longer than it was (one clock machine-wide)
            beat = json.dumps({"web": self.web_id, "sent": time.monotonic()}).encode()
            try:
                push.send(beat, zmq.NOBLOCK)
            except zmq.Again:
                pass
        push.close(linger=0)

    def beat_from_event_loop(self) -> None:
        self._event_loop_t = time.monotonic()

    # ---- requests -------------------------------------------------------------------------
    def _request(self, body: dict, wait: bool = True) -> dict | None:
        rid = next(self._ids)
        data = json.dumps({"id": rid, **body, "noreply": not wait}).encode()
        with self._lock:
            self.dealer.send(data)
            if not wait:
                return None
            end = time.monotonic() + self.config.request_timeout_s
            while (left := end - time.monotonic()) > 0:
                if not self.dealer.poll(int(left * 1e3) + 1):
                    break
                reply = json.loads(self.dealer.recv())
                if reply.get("id") == rid:  # a late reply to an earlier request is dropped
                    return reply
        return None

    # ---- ControllerLink --------------------------------------------------------------------
    @property
    def up(self) -> bool:
        return time.monotonic() - self._last_tick < self.config.controller_silence_s

    def snapshot(self) -> Snapshot:
        return self._snapshot

    def command(self, message: dict, client: str) -> Reply:
        kind = message.get("type")
        if not self.up:
            return error_reply("refused", kind, "controller down: nothing can be commanded")
        reply = self._request({"op": "command", "client": client, "message": message})
        if reply is None:
            return error_reply("refused", kind, "the controller did not answer in time")
        return reply["reply"]

    def connect(self, client: str) -> None:
        self._request({"op": "connect", "client": client}, wait=False)

    def disconnect(self, client: str) -> None:
        self._request({"op": "disconnect", "client": client}, wait=False)
        with self._lock:
            self._notes.pop(client, None)

    def lease_status(self, client: str) -> dict:
        public = self._header.get("lease", {"holder": None, "lease": 0, "stale": False})
        return personal_lease(public, client)

    def audit(self, kind: str, text: str, client: str) -> None:
        self._request({"op": "audit", "kind": kind, "text": text, "client": client}, wait=False)

    def audit_tail(self, n: int) -> list[dict]:
        reply = self._request({"op": "audit_tail", "n": n})
        return [] if reply is None else reply["entries"]

    def health(self) -> dict:
        return dict(self._header.get("health", {}))

    def recording(self) -> dict:
        return dict(self._header.get("recording", {"recording": False}))

    def notifications(self, client: str) -> list[dict]:
        if client not in self._notes:
            return []
        with self._lock:
            return self._notes.pop(client, [])

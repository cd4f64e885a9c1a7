"""The controller's end of the link (ipc.py): a publisher thread and a request thread.

Neither runs in the control loop. The loop only sets an event after each snapshot
(``on_publish``); the publisher sends the newest snapshot when it wakes, so a slow web process
costs the loop nothing. Requests are answered by ``CommandGate`` (lease, audit, the loop's
bounded command queue) in the request thread; heartbeats only stamp a time the loop reads.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from dataclasses import dataclass, field

import zmq

from app.console.config import LinkConfig
from app.console.gate import CommandGate, error_reply
from app.console.ipc import NOTE, Endpoints, encode_tick
from app.console.link import ControllerInfo, audit_dicts, health_of
from app.console.liveness import process_running
from app.console.loop import ControlLoop
from app.console.realtime import prioritise_this_thread
from app.console.sessions_api import Recording
from sessions.jsonio import finite

MAX_REQUEST_BYTES = 2**17  # the web side caps messages at 64 KiB; requests wrap one
WEB_AUDIT_KINDS = ("refused", "accepted", "info")  # never mode changes or alarms


@dataclass
class ControllerServer:
    loop: ControlLoop
    gate: CommandGate
    recording: Recording | None
    info: ControllerInfo
    config: LinkConfig
    endpoints: Endpoints
    web: str | None = None  # the web process instance attached (its last hello)
    web_pid: int | None = None  # its process id (its hello's), for liveness.process_running
    last_heartbeat: float = field(default_factory=time.monotonic)
    published: int = 0
    bad_requests: int = 0
    _notes: queue.SimpleQueue = field(default_factory=queue.SimpleQueue)
    _wake: threading.Event = field(default_factory=threading.Event)
    _stop: threading.Event = field(default_factory=threading.Event)
    _threads: list[threading.Thread] = field(default_factory=list)

    def start(self) -> None:
        self.context = zmq.Context()
        self.pub = self.context.socket(zmq.PUB)
        self.pub.setsockopt(zmq.SNDHWM, self.config.publish_queue)
        self.pub.setsockopt(zmq.LINGER, 0)
        self.pub.bind(self.endpoints.state)
        self.router = self.context.socket(zmq.ROUTER)
        self.router.setsockopt(zmq.LINGER, 0)
        self.router.setsockopt(zmq.MAXMSGSIZE, MAX_REQUEST_BYTES)
        self.router.bind(self.endpoints.command)
        self.pull = self.context.socket(zmq.PULL)
        self.pull.setsockopt(zmq.LINGER, 0)
        self.pull.setsockopt(zmq.MAXMSGSIZE, 1024)
        self.pull.bind(self.endpoints.heartbeat)
        self.gate.notify = lambda client, msg: (self._notes.put((client, msg)), self._wake.set())
        self.loop.on_publish.append(self._wake.set)
        self.loop.web_heartbeat = lambda: self.last_heartbeat
        self.loop.web_running = lambda: process_running(self.web_pid)
        for target, name in ((self._publish, "link-publish"), (self._serve, "link-requests")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self.context.destroy(linger=0)

    # ---- out: snapshots and notifications -------------------------------------------------
    def _publish(self) -> None:
        # just below the loop, above the simulated cameras' exposure (exposure.py): a snapshot
        # goes out as soon as the tick made it, not after the next frame's render
        loop_cfg = self.loop.config.loop
        prioritise_this_thread(max(loop_cfg.realtime_priority - 1, 0), loop_cfg.fallback_nice)
        seq = -1
        while not self._stop.is_set():
            self._wake.wait(0.1)
            self._wake.clear()
            while not self._notes.empty():
                client, msg = self._notes.get()
                self.pub.send_multipart([NOTE, client.encode(), json.dumps(msg).encode()])
            snap = self.loop.snapshot()
            if snap.seq == seq:
                continue
            seq = snap.seq
            extra = {
                "lease": self.gate.lease_status(),
                "recording": {"recording": False}
                if self.recording is None
                else self.recording.status(),
                "health": health_of(self.loop),
            }
            self.pub.send_multipart(encode_tick(snap, extra), copy=False)
            self.published += 1

    # ---- in: requests and heartbeats --------------------------------------------------------
    def _serve(self) -> None:
        poller = zmq.Poller()
        poller.register(self.router, zmq.POLLIN)
        poller.register(self.pull, zmq.POLLIN)
        while not self._stop.is_set():
            ready = dict(poller.poll(100))
            if self.pull in ready:
                while self.pull.poll(0):
                    self._heartbeat(self.pull.recv())
            if self.router in ready:
                while self.router.poll(0):
                    parts = self.router.recv_multipart()
                    reply = self._request(parts[-1])
                    if reply is not None:
                        self.router.send_multipart([parts[0], json.dumps(finite(reply)).encode()])

    def _heartbeat(self, data: bytes) -> None:
        try:
            beat = json.loads(data)
            web, sent = beat["web"], float(beat["sent"])
        except (ValueError, KeyError, TypeError):
            self.bad_requests += 1
            return
        if web == self.web:  # only the attached web process keeps the robot moving
            # alive when it sent this (ipc:// is local: CLOCK_MONOTONIC is one clock), never
            # later than now; a NaN or a stale time only shortens the link's life
            alive_at = min(sent, time.monotonic()) if math.isfinite(sent) else float("-inf")
            self.last_heartbeat = max(self.last_heartbeat, alive_at)

    def _request(self, data: bytes) -> dict | None:
        try:
            req = json.loads(data)
            rid, op = req["id"], req["op"]
        except (ValueError, KeyError, TypeError):
            self.bad_requests += 1
            return None
        try:
            reply = self._answer(op, req)
        except (KeyError, TypeError, ValueError) as err:
            self.bad_requests += 1
            reply = error_reply("invalid", None, f"bad request {op!r}: {err}")
        return None if req.get("noreply") else {"id": rid, **reply}

    def _answer(self, op: str, req: dict) -> dict:
        gate = self.gate
        if op == "hello":
            web = str(req["web"])
            if web != self.web and not req.get("observe", False):
                if self.web is not None:  # a restarted web process: the old pages are gone
                    gate.disconnect_all(f"web process {self.web} replaced by {web}")
                self.loop.audit.log("info", f"web process {web} attached", "loop", None)
                self.web = web
                pid = req.get("pid")
                self.web_pid = pid if isinstance(pid, int) and not isinstance(pid, bool) else None
                self.last_heartbeat = time.monotonic()
            return {"info": self.info.as_dict()}
        if op == "command":
            return {"reply": gate.handle(req["message"], str(req["client"]))}
        if op == "connect":
            gate.connect(str(req["client"]))
        elif op == "disconnect":
            gate.disconnect(str(req["client"]))
        elif op == "audit":  # the web side's own refusals and replay actions
            if req["kind"] not in WEB_AUDIT_KINDS:
                raise ValueError(f"audit kind {req['kind']!r}")
            client = str(req["client"])[:80]  # its lease is the controller's to say
            self.loop.audit.log(
                req["kind"], str(req["text"])[:500], client, gate.lease.held_by(client)
            )
        elif op == "audit_tail":
            return {"entries": audit_dicts(self.loop, max(1, min(int(req["n"]), 2000)))}
        else:
            raise ValueError("unknown op")
        return {}

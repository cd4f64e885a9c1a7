"""What leaves the console for each page: telemetry and camera frames over its WebSocket.

Each page's sender sleeps until something is new: the loop published a snapshot (the loop
calls ``Wakeups.from_loop_thread``, which only schedules a wake-up on the event loop and never
waits), the page acked a frame, or a replay's clock moved (polled). A page that acks frames
(``frames_ack``) has at most ``FRAME_WINDOW`` of them in flight and skips to the newest when it
is slow, and likewise ``TELEMETRY_WINDOW`` telemetry messages when it acks those too; a slow
page never slows the loop.

Binary frame: one byte for the camera (0 inner, 1 sheath), the capture time (float64,
little-endian, Unix seconds), the JPEG.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time

from fastapi import WebSocket, WebSocketDisconnect

from app.console.dispatch import Client, Dispatcher
from app.console.link import ControllerLink

POLL_S = 1 / 60  # replay clocks and outboxes without a wake-up


class Wakeups:
    """Wakes every sender on the event loop when the control loop has published."""

    def __init__(self) -> None:
        self.events: set[asyncio.Event] = set()
        self._aio: asyncio.AbstractEventLoop | None = None

    def add(self) -> asyncio.Event:
        self._aio = asyncio.get_running_loop()
        event = asyncio.Event()
        self.events.add(event)
        return event

    def remove(self, event: asyncio.Event) -> None:
        self.events.discard(event)

    def from_loop_thread(self) -> None:
        aio = self._aio
        if aio is not None and self.events:
            with contextlib.suppress(RuntimeError):  # the event loop has closed
                aio.call_soon_threadsafe(self._set_all)

    def _set_all(self) -> None:
        for event in self.events:
            event.set()


async def send_stream(
    socket: WebSocket,
    link: ControllerLink,
    dispatcher: Dispatcher,
    client: Client,
    wake: asyncio.Event,
) -> None:
    seq, jseq, source, up = -1, {}, None, None
    try:
        while True:
            client.outbox.extend(link.notifications(client.id))
            while client.outbox:
                await socket.send_text(json.dumps(client.outbox.popleft()))
            if link.up != up:  # the controller went down or came back: the page says so
                up = link.up
                await socket.send_text(json.dumps({"type": "controller", "up": up}))
            replay = client.replay  # a replay reads its file: off the event loop
            snap = link.snapshot() if replay is None else await asyncio.to_thread(replay.snapshot)
            if replay is not source:  # switched between live and replay: send everything
                source, seq, jseq = replay, -1, {}
            # the frames first (the image's latency matters most); observers are capped, so
            # that the operator's page is served first
            watching = replay is None and not dispatcher.lease_status(client)["you"]
            period = 1.0 / dispatcher.config.streams.observer_frame_rate_hz if watching else 0.0
            now = time.monotonic()
            for name in snap.jpeg:  # the newest frame; a slow page skips some
                if (
                    jseq.get(name) != snap.jpeg_seq.get(name)
                    and client.may_send_frame()
                    and client.frame_due(name, now, period)
                ):
                    jseq[name] = snap.jpeg_seq.get(name)
                    client.frames_sent += 1
                    client.last_frame_t[name] = now
                    await socket.send_bytes(snap.frame_message(name))
            if snap.seq != seq and client.may_send_telemetry():  # the newest, when due
                seq = snap.seq
                client.telemetry_sent += 1
                lease = json.dumps(dispatcher.lease_status(client))
                await socket.send_text(f'{snap.telemetry_json()[:-1]}, "lease": {lease}}}')
            wake.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(wake.wait(), POLL_S)
    except (WebSocketDisconnect, RuntimeError, asyncio.CancelledError):
        return


class StreamMonitor:
    """Whether the pages that do flow control receive (nearly) every camera frame the loop
    publishes; polled about once a second (by the 3-D scene, which yields when they lag)."""

    def __init__(self, link: ControllerLink, dispatcher: Dispatcher, share: float = 0.9) -> None:
        self.link, self.dispatcher, self.share = link, dispatcher, share
        self._published = 0
        self._sent: dict[str, int] = {}
        self.delivered_share = 1.0  # the slowest page's share, at the last poll

    def keeping_up(self) -> bool:
        published = sum(self.link.snapshot().jpeg_seq.values())
        clients = [c for c in list(self.dispatcher.clients.values()) if c.frames_acked is not None]
        new = published - self._published
        known = [c for c in clients if c.id in self._sent]  # a new page: from its 2nd second
        worst = min(((c.frames_sent - self._sent[c.id]) / new for c in known), default=1.0)
        worst = worst if new > 0 else 1.0
        self.delivered_share = worst
        self._published = published
        self._sent = {c.id: c.frames_sent for c in clients}
        return worst >= self.share

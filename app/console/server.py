"""The console's backend: FastAPI (REST + one WebSocket), serving the surgeon's page.

Every client message, from REST and WebSocket alike, is validated by ``parse_message`` and
handled by ``Dispatcher.handle`` (the one place messages enter): robot commands go to
``ControlLoop.submit``, session and replay messages to ``SessionControl`` and the client's own
view. Telemetry and camera frames come from the loop's latest snapshot, or from the client's
replay; a slow client only misses frames, it never slows the loop.

WebSocket ``/ws``: text messages from the client are JSON messages; the server sends
telemetry as JSON text (about 30 Hz) and camera frames as binary messages: one byte for the
camera (0 inner, 1 sheath), the capture time (float64, little-endian, Unix seconds), the JPEG.
"""

from __future__ import annotations

import asyncio
import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi import Body, FastAPI, HTTPException, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from app.console.loop import ControlLoop
from app.console.messages import (
    CommandError,
    EStop,
    RecordNote,
    RecordStart,
    RecordStop,
    ReplayClose,
    ReplayControl,
    ReplayOpen,
    parse_message,
)
from app.console.sessions_api import SessionControl
from sessions.jsonio import finite
from sessions.reader import SessionError
from sessions.replay import Replay

ASSETS = Path(__file__).resolve().parent.parent.parent / "web_assets"
CAMERA_BYTE = {"inner": 0, "sheath": 1}
SEND_PERIOD_S = 1 / 30


@dataclass
class ClientView:
    """One connected page: it watches the live loop, or its own replay."""

    replay: Replay | None = None


@dataclass
class Dispatcher:
    loop: ControlLoop
    sessions: SessionControl | None

    def handle(self, data: str | bytes | dict, view: ClientView) -> dict[str, Any]:
        """Validate and act on one message; the reply names what happened or what was wrong."""
        try:
            msg = parse_message(data)
        except CommandError as err:
            return {"type": "error", "error": str(err)}
        try:
            reply = self._act(msg, view)
        except (SessionError, ValueError) as err:
            return {"type": "error", "command": msg.type, "error": str(err)}
        return {"type": "ack", "command": msg.type, **reply}

    def _act(self, msg: Any, view: ClientView) -> dict[str, Any]:
        if isinstance(msg, ReplayOpen | ReplayControl | ReplayClose):
            return self._replay(msg, view)
        if isinstance(msg, RecordStart | RecordStop | RecordNote):
            if self.sessions is None:
                raise SessionError("this console has no sessions directory")
            if isinstance(msg, RecordStart):
                return {"file": self.sessions.start(msg.note).name}
            if isinstance(msg, RecordStop):
                return {"file": self.sessions.stop().name}
            self.sessions.note(msg.text)
            return {}
        if view.replay is not None and not isinstance(msg, EStop):
            raise SessionError("replay is read-only: close the replay to command the robot")
        self.loop.submit(msg)
        return {}

    def _replay(self, msg: Any, view: ClientView) -> dict[str, Any]:
        if self.sessions is None:
            raise SessionError("this console has no sessions directory")
        if isinstance(msg, ReplayOpen):
            if view.replay is not None:
                self.sessions.close_replay(view.replay)
            view.replay = self.sessions.open_replay(msg.file)
            return {"replay": view.replay.status()}
        if view.replay is None:
            raise SessionError("no replay open")
        if isinstance(msg, ReplayClose):
            self.sessions.close_replay(view.replay)
            view.replay = None
            return {}
        view.replay.control(msg.play, msg.speed, msg.seek_s)
        return {"replay": view.replay.status()}


def create_app(
    loop: ControlLoop, viser_url: str | None = None, sessions: SessionControl | None = None
) -> FastAPI:
    app = FastAPI(
        title="MicroNeuro Console",
        description="Teleoperation and visual servoing of the MicroNeuro endoscope. "
        "Commands: POST /api/command or text messages on /ws.",
        version="0.1.0",
    )
    app.mount("/static", StaticFiles(directory=ASSETS), name="static")
    dispatcher = Dispatcher(loop, sessions)
    rest_view = ClientView()  # REST clients watch the live loop

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(ASSETS / "index.html")

    @app.get("/api/state", summary="latest telemetry")
    def state() -> dict:
        return finite(loop.snapshot().telemetry)

    @app.get("/api/config", summary="what the page needs to know")
    def config() -> dict:
        m = loop.model
        return {
            "image_size": [m.width, m.height],
            "mpe_px": 30.0,
            "viser_url": viser_url,
            "centre": m.centre.tolist(),
        }

    @app.post("/api/command", summary="send one message (the same JSON as on /ws)")
    def command(body: dict = Body(...)) -> dict:  # noqa: B008 - FastAPI's idiom
        reply = dispatcher.handle(body, rest_view)
        if reply["type"] == "error":
            raise HTTPException(status_code=422, detail=reply["error"])
        return {"accepted": True, **reply}

    @app.get("/api/sessions", summary="the sessions directory, newest first")
    def list_sessions() -> dict:
        if sessions is None:
            return {"sessions": [], "recording": {"recording": False}}
        return {"sessions": sessions.library.list(), "recording": sessions.status()}

    @app.websocket("/ws")
    async def ws(socket: WebSocket) -> None:
        await socket.accept()
        view = ClientView()
        sender = asyncio.create_task(_send(socket, loop, view))
        try:
            while True:
                text = await socket.receive_text()
                reply = await asyncio.to_thread(dispatcher.handle, text, view)
                await socket.send_text(json.dumps(finite(reply)))
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            sender.cancel()
            if view.replay is not None and sessions is not None:
                sessions.close_replay(view.replay)

    return app


async def _send(socket: WebSocket, loop: ControlLoop, view: ClientView) -> None:
    seq, jseq, source = -1, {}, None
    try:
        while True:
            replay = view.replay
            snap = loop.snapshot() if replay is None else replay.snapshot()
            if replay is not source:  # switched between live and replay: send everything
                source, seq, jseq = replay, -1, {}
            if snap.seq != seq:
                seq = snap.seq
                await socket.send_text(json.dumps({"type": "telemetry", **finite(snap.telemetry)}))
                for name, data in snap.jpeg.items():
                    if jseq.get(name) != snap.jpeg_seq.get(name):
                        jseq[name] = snap.jpeg_seq.get(name)
                        stamp = struct.pack("<d", snap.jpeg_time.get(name, 0.0))
                        await socket.send_bytes(bytes([CAMERA_BYTE[name]]) + stamp + data)
            await asyncio.sleep(SEND_PERIOD_S / 2)
    except (WebSocketDisconnect, RuntimeError, asyncio.CancelledError):
        return

"""The console's backend: FastAPI (REST + one WebSocket), serving the surgeon's page.

Commands from REST and WebSocket alike go through ``parse_command`` then ``ControlLoop.submit``
(the one place commands enter). Telemetry and camera frames come from the loop's latest
snapshot; a slow client only misses frames, it never slows the loop.

WebSocket ``/ws``: text messages from the client are commands (JSON); the server sends
telemetry as JSON text (about 30 Hz) and camera frames as binary messages: one byte for the
camera (0 inner, 1 sheath), the capture time (float64, little-endian, Unix seconds), the JPEG.
"""

from __future__ import annotations

import asyncio
import json
import math
import struct
from pathlib import Path
from typing import Any

from fastapi import Body, FastAPI, HTTPException, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from app.console.loop import ControlLoop
from app.console.messages import CommandError, parse_command

ASSETS = Path(__file__).resolve().parent.parent.parent / "web_assets"
CAMERA_BYTE = {"inner": 0, "sheath": 1}
SEND_PERIOD_S = 1 / 30


def _finite(obj: Any) -> Any:
    """JSON has no NaN: replace non-finite floats by null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def create_app(loop: ControlLoop, viser_url: str | None = None) -> FastAPI:
    app = FastAPI(
        title="MicroNeuro Console",
        description="Teleoperation and visual servoing of the MicroNeuro endoscope. "
        "Commands: POST /api/command or text messages on /ws.",
        version="0.1.0",
    )
    app.mount("/static", StaticFiles(directory=ASSETS), name="static")

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(ASSETS / "index.html")

    @app.get("/api/state", summary="latest telemetry")
    def state() -> dict:
        return _finite(loop.snapshot().telemetry)

    @app.get("/api/config", summary="what the page needs to know")
    def config() -> dict:
        m = loop.model
        return {
            "image_size": [m.width, m.height],
            "mpe_px": 30.0,
            "viser_url": viser_url,
            "centre": m.centre.tolist(),
        }

    @app.post("/api/command", summary="send one operator command (see the schema of /ws)")
    def command(body: dict = Body(...)) -> dict:  # noqa: B008 - FastAPI's idiom
        try:
            cmd = parse_command(body)
        except CommandError as err:
            raise HTTPException(status_code=422, detail=str(err)) from None
        loop.submit(cmd)
        return {"accepted": True, "type": cmd.type}

    @app.websocket("/ws")
    async def ws(socket: WebSocket) -> None:
        await socket.accept()
        sender = asyncio.create_task(_send(socket, loop))
        try:
            while True:
                text = await socket.receive_text()
                try:
                    cmd = parse_command(text)
                except CommandError as err:
                    await socket.send_text(json.dumps({"type": "error", "error": str(err)}))
                    continue
                loop.submit(cmd)
                await socket.send_text(json.dumps({"type": "ack", "command": cmd.type}))
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            sender.cancel()

    return app


async def _send(socket: WebSocket, loop: ControlLoop) -> None:
    seq, jseq = -1, {}
    try:
        while True:
            snap = loop.snapshot()
            if snap.seq != seq:
                seq = snap.seq
                await socket.send_text(json.dumps({"type": "telemetry", **_finite(snap.telemetry)}))
                for name, data in snap.jpeg.items():
                    if jseq.get(name) != snap.jpeg_seq.get(name):
                        jseq[name] = snap.jpeg_seq.get(name)
                        stamp = struct.pack("<d", snap.jpeg_time.get(name, 0.0))
                        await socket.send_bytes(bytes([CAMERA_BYTE[name]]) + stamp + data)
            await asyncio.sleep(SEND_PERIOD_S / 2)
    except (WebSocketDisconnect, RuntimeError, asyncio.CancelledError):
        return

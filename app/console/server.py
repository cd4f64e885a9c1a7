"""The console's backend: FastAPI (REST + one WebSocket), serving the surgeon's page.

Access (access.py): every route but the page shell, its static files and the API reference
needs the token (``?token=``, ``Authorization: Bearer`` or ``X-Token``); the WebSocket
handshake is checked before ``accept()`` (token, and the Origin against the allow-list) and
refused with close code 1008. Every message then goes through ``Dispatcher.handle`` (the one
place messages enter: validation, rate limit) to the controller (lease, audit, the loop).
Telemetry and camera frames come from the controller's latest snapshot (link.py), or from the
client's replay; a slow client only misses frames, it never slows the controller. This process
holds no robot state.

WebSocket ``/ws``: text messages from the client are JSON messages; the server sends
telemetry as JSON text (each loop tick, with the client's ``lease`` status), replies and
notifications (``lease_lost``) as JSON text, and camera frames as binary messages
(streams.py: the format, and the flow control a page can ask for with ``frames_ack``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
from collections.abc import AsyncIterator, Callable, Iterable
from pathlib import Path

from fastapi import (
    APIRouter,
    Depends,
    FastAPI,
    Header,
    HTTPException,
    Query,
    Request,
    WebSocket,
    WebSocketDisconnect,
    status,
)
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel

from app.console.access import pick_token, token_ok
from app.console.config import ConsoleConfig
from app.console.connections import guarded_protocol
from app.console.dispatch import Dispatcher
from app.console.edge import BodyGuard, HostGuard
from app.console.gate import error_reply
from app.console.link import ControllerLink
from app.console.messages import MAX_MESSAGE_BYTES, CommandError, Message, strict_loads
from app.console.sessions_api import Replays
from app.console.streams import Wakeups, send_stream
from app.console.viser_proxy import PREFIX, SceneUpstream, mount_viser_proxy
from sessions.jsonio import finite

ASSETS = Path(__file__).resolve().parent.parent.parent / "web_assets"
# frame acks are answered in this process (the page sends one per frame); every other message
# waits for the controller or opens files, in a worker thread: the event loop never waits
FRAME_ACK = '"frames_ack"'
# uvicorn's settings for this app: client messages are small (the 64 KiB cap), and no
# permessage-deflate: JPEG frames do not compress, and deflating 40 of them a second per page
# costs both ends CPU for nothing. uvloop: under a flood of 20,000 token-less connections
# (`microneuro perf --serve --idle-connections 20000`) asyncio's own loop spent most of the
# process on accepting and closing them, and the token holder's /api/health took up to
# 0.5-1.4 s; with uvloop the same flood left it under 30 ms (docs/safety.md)
UVICORN_OPTIONS = {
    "loop": "uvloop",
    "log_level": "warning",
    "ws_max_size": 2**16,
    "ws_per_message_deflate": False,
}


def uvicorn_options(config: ConsoleConfig) -> dict:
    """uvicorn's settings: the message cap, and the connection bounds (connections.py)."""
    a = config.access
    return {
        **UVICORN_OPTIONS,
        "http": guarded_protocol(a.header_timeout_s, a.max_connections, a.max_per_address),
        "backlog": a.listen_backlog,
    }


class ErrorReply(BaseModel):
    detail: str  # what was wrong, in words


async def strict_json(request: Request) -> None:
    """The body as /ws reads it (duplicate keys, NaN, bad UTF-8 are errors), before FastAPI's
    own parse of it (which keeps the last of duplicate keys)."""
    try:
        strict_loads(await request.body())
    except CommandError as err:
        raise HTTPException(422, str(err)) from None


def create_app(
    link: ControllerLink,
    token: str,
    config: ConsoleConfig,
    scene: SceneUpstream | None = None,
    replays: Replays | None = None,
    origins: set[str] | None = None,
    scene_rate: Callable[[], float] | None = None,
    event_loop_beat_s: float | None = None,
    hosts: Iterable[str] = (),
) -> FastAPI:
    """``origins``: the allowed Origins of a browser's WebSocket handshake (the console's own
    by default); a handshake without an Origin (not a browser) needs only the token.
    ``scene_rate``: () -> the 3-D scene's current update rate [Hz], for ``/api/health``.
    ``scene``: viser's loopback port and the key its guard admits; the page gets it through
    ``/viser/<token>/`` (authenticated), never viser's port itself.
    ``event_loop_beat_s``: tell the link every so often that the event loop runs (its
    heartbeat to the controller stops when it hangs)."""

    @contextlib.asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        async def beat(period_s: float) -> None:
            while True:
                link.beat_from_event_loop()
                await asyncio.sleep(period_s)

        task = None if event_loop_beat_s is None else asyncio.create_task(beat(event_loop_beat_s))
        yield
        if task is not None:
            task.cancel()

    app = FastAPI(
        lifespan=lifespan,
        title="MicroNeuro Console",
        description="Teleoperation and visual servoing of the MicroNeuro endoscope. Every route "
        "needs the access token (?token=, Authorization: Bearer, or X-Token). Messages: "
        "POST /api/command or text messages on /ws (the same JSON).",
        version="0.1.0",
    )
    app.mount("/static", StaticFiles(directory=ASSETS), name="static")
    dispatcher = Dispatcher(link, replays, config)
    wakeups = Wakeups()
    link.on_publish.append(wakeups.from_loop_thread)

    @app.exception_handler(RequestValidationError)
    async def invalid(_: Request, err: RequestValidationError) -> JSONResponse:
        """A malformed request: 422 naming each problem (the same words as on /ws)."""
        problems = [
            f"{'.'.join(str(x) for x in e['loc'][1:]) or e['loc'][0]}: {e['msg']}"
            for e in err.errors()[:10]
        ]
        text = f"invalid request: {'; '.join(problems)[:300]}"
        dispatcher.refusals.audit(link.audit, "rest", "invalid", text)
        return JSONResponse({"detail": "; ".join(problems)}, status_code=422)

    app.state.dispatcher = dispatcher
    # the token and the body cap, from the headers, before anything is read (edge.py)
    app.add_middleware(BodyGuard, token=token, max_body_bytes=MAX_MESSAGE_BYTES)
    # outermost, checked first: the Host names this console (loopback, ``hosts``: the address
    # it serves on, and console.toml's allowed_hosts)
    app.add_middleware(HostGuard, allowed=frozenset([*hosts, *config.access.allowed_hosts]))

    def authorised(
        token_q: str | None = Query(None, alias="token"),
        authorization: str | None = Header(None),
        x_token: str | None = Header(None),
    ) -> None:
        if not token_ok(pick_token(token_q, authorization, x_token), token):
            raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing or wrong access token")

    api = APIRouter(
        prefix="/api",
        dependencies=[Depends(authorised)],
        responses={
            400: {"model": ErrorReply, "description": "the body is not JSON"},
            401: {"model": ErrorReply, "description": "missing or wrong access token"},
            422: {"model": ErrorReply, "description": "malformed request: what is wrong"},
        },
    )

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(ASSETS / "index.html")

    @api.get("/state", summary="latest telemetry")
    def state() -> dict:
        return finite(link.snapshot().telemetry)

    @api.get("/config", summary="what the page needs to know")
    def config() -> dict:
        i = link.info
        return {
            "image_size": list(i.image_size),
            "mpe_px": i.mpe_px,
            "viser_url": None if scene is None else PREFIX + "/",  # the page adds its token
            "centre": list(i.centre),
            "sheath_press_mm": i.sheath_press_mm,
            "reach_px": list(i.reach_px),
        }

    @api.post(
        "/command",
        summary="send one message (the same JSON as on /ws)",
        responses={
            409: {"model": ErrorReply, "description": "refused in this state (lease, mode...)"},
            429: {"model": ErrorReply, "description": "rate limit"},
        },
    )
    def command(
        msg: Message,
        x_client_id: str | None = Header(None, max_length=64),
        _: None = Depends(strict_json),
    ) -> dict:
        client = dispatcher.rest_client(x_client_id)
        reply = dispatcher.handle(msg.model_dump(), client) or {"type": "ack"}
        if reply["type"] == "error":  # valid but refused in this state: 409; too fast: 429
            code = {"invalid": 422, "rate_limited": 429}.get(reply["kind"], 409)
            raise HTTPException(status_code=code, detail=reply["error"])
        return {"accepted": True, **reply}

    @api.get("/lease", summary="who holds the control lease")
    def lease(x_client_id: str | None = Header(None, max_length=64)) -> dict:
        return link.lease_status(f"rest:{x_client_id or 'default'}")

    @api.get("/sessions", summary="the sessions directory, newest first")
    def list_sessions() -> dict:
        listed = [] if replays is None else replays.library.list()
        return {"sessions": listed, "recording": link.recording()}

    @api.get("/health", summary="loop rate, missed deadlines, scheduling, clients, scene rate")
    def health() -> dict:
        return finite(
            {
                **link.health(),
                "controller_up": link.up,
                "web_pid": os.getpid(),
                "clients": len(dispatcher.clients),
                "scene_hz": None if scene_rate is None else scene_rate(),
            }
        )

    @api.get("/audit", summary="the latest audit entries")
    def audit(n: int = Query(100, ge=1, le=2000)) -> list[dict]:
        return link.audit_tail(n)

    app.include_router(api)
    if scene is not None:
        mount_viser_proxy(
            app,
            scene,
            token,
            origins or set(),
            lambda text: dispatcher.refusals.audit(link.audit, "?", "scene", text),
        )

    @app.websocket("/ws")
    async def ws(socket: WebSocket) -> None:
        given = pick_token(
            socket.query_params.get("token"),
            socket.headers.get("authorization"),
            socket.headers.get("x-token"),
        )
        origin = socket.headers.get("origin")
        allowed = origins if origins is not None else set()
        if not token_ok(given, token) or (origin is not None and origin not in allowed):
            why = "bad token" if not token_ok(given, token) else f"origin {origin} not allowed"
            dispatcher.refusals.audit(link.audit, "?", "handshake", f"WebSocket handshake: {why}")
            await socket.close(code=status.WS_1008_POLICY_VIOLATION)  # before accept()
            return
        await socket.accept()
        client = dispatcher.connect()
        wake = wakeups.add()
        sender = asyncio.create_task(send_stream(socket, link, dispatcher, client, wake))
        closed = "the connection dropped"
        try:
            while True:
                message = await socket.receive()
                if message["type"] == "websocket.disconnect":
                    closed = close_words(message.get("code"), message.get("reason"))
                    break
                text = message.get("text")
                if text is None:  # a binary frame: this API speaks JSON text only
                    reply = error_reply("invalid", None, "binary frame: send JSON text")
                    await socket.send_text(json.dumps(reply))
                    continue
                if FRAME_ACK in text and len(text) < 100:  # handled here, ~25 us: inline
                    reply = dispatcher.handle(text, client)
                else:  # a round trip to the controller, or file I/O: off the event loop
                    reply = await asyncio.to_thread(dispatcher.handle, text, client)
                if reply is None:  # a frame ack: the sender may send the next frame
                    wake.set()
                else:
                    await socket.send_text(json.dumps(finite(reply)))
        except WebSocketDisconnect as err:
            closed = close_words(err.code, err.reason)
        except RuntimeError:
            pass
        finally:
            sender.cancel()
            wakeups.remove(wake)
            # who went away and how (1000/1001: the page closed; 1006: no close frame; 1011:
            # the keepalive ping went unanswered): why a page lost its lease, in the trail
            link.audit("info", f"{client.id}: WebSocket closed, {closed}", client.id)
            dispatcher.disconnect(client)

    return app


def close_words(code: int | None, reason: str | None) -> str:
    """A WebSocket's close code and reason in one line of the audit trail."""
    return f"code {code}" + (f" ({reason})" if reason else "")

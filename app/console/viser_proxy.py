"""The 3-D scene, reachable only through the authenticated backend.

Viser has no authentication or Origin check of its own. So:

- viser binds to 127.0.0.1, and ``admit_only_the_proxy`` closes every WebSocket to viser's
  own port that does not carry this process's secret key (a header only the proxy sends)
  before viser sends it anything. What viser's port still answers without the key is its
  generic client bundle (the same for every viser install, no scene data, no image).
- ``mount_viser_proxy`` serves the scene under ``/viser/<token>/``. The token is in the path
  because viser's client opens its WebSocket at its page's own path (query dropped), which
  is ``/viser/<token>``; a cookie would not reach an iframe on the page's other loopback name
  (another site), where the page puts the scene so that its WebGL renders in its own process.
  The token and the Origin are checked before ``accept()``; then messages are relayed both
  ways, with the key added upstream.
"""

from __future__ import annotations

import asyncio
import secrets
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass

import viser
from fastapi import FastAPI, HTTPException, WebSocket, WebSocketDisconnect, status
from fastapi.responses import Response
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from app.console.access import token_ok

PREFIX = "/viser"
KEY_HEADER = "x-microneuro-scene-key"
FORWARD_HEADERS = ("content-type", "cache-control", "etag", "last-modified")
# viser's client raises toasts (e.g. "Software WebGL rendering detected") over the top-left of
# the scene; the console's own status and events say what the operator needs, so the scene's
# page comes without them (Mantine's notification container, viser 1.1.1)
SCENE_STYLE = b"<style>.mantine-Notifications-root{display:none!important}</style>"
WS_POLICY = status.WS_1008_POLICY_VIOLATION


def make_scene_key() -> str:
    return secrets.token_urlsafe(32)


@dataclass(frozen=True)
class SceneUpstream:
    """Where the proxy finds viser, and the key viser's guard admits."""

    port: int
    key: str


def admit_only_the_proxy(
    server: viser.ViserServer, key: str, refused: Callable[[str], None] = lambda _: None
) -> None:
    """Close a WebSocket to viser's port without ``key`` before its first message: viser's
    connect callbacks run before its senders start (viser 1.1.1, pinned; it has no public
    handshake hook, hence the two private names). Call it before the scene has content."""
    websock = server._websock_server

    async def check(conn: viser.infra.WebsockClientConnection) -> None:
        live = websock._live_connections.get(conn.client_id)
        if live is not None and not token_ok(live.request.headers.get(KEY_HEADER), key):
            refused("3-D scene: a connection to viser's own port (not through /viser)")
            await live.close(WS_POLICY, "the 3-D scene is served only through /viser/<token>/")

    websock.on_client_connect(check)


def mount_viser_proxy(
    app: FastAPI,
    scene: SceneUpstream,
    token: str,
    origins: set[str],
    refused: Callable[[str], None],
) -> None:
    """``refused(text)``: a refused connection, for the (summarised) audit trail."""
    upstream, key = f"127.0.0.1:{scene.port}", scene.key

    def _fetch(path: str) -> tuple[int, bytes, dict[str, str]]:
        request = urllib.request.Request(f"http://{upstream}/{path}", headers={KEY_HEADER: key})
        try:
            with urllib.request.urlopen(request, timeout=10) as r:
                headers = {k: v for k, v in r.headers.items() if k.lower() in FORWARD_HEADERS}
                return r.status, r.read(), headers
        except urllib.error.HTTPError as err:
            return err.code, err.read(), {}
        except OSError as err:
            raise HTTPException(502, f"3-D scene unreachable: {err}") from None

    @app.get(PREFIX + "/{given}/{path:path}", include_in_schema=False)
    async def http(given: str, path: str) -> Response:
        if not token_ok(given, token):
            raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing or wrong access token")
        code, body, headers = await asyncio.to_thread(_fetch, path)
        if any(
            k.lower() == "content-type" and v.startswith("text/html") for k, v in headers.items()
        ):
            body = body.replace(b"</head>", SCENE_STYLE + b"</head>", 1)
        return Response(body, status_code=code, headers=headers)

    @app.websocket(PREFIX + "/{given}")
    async def ws(socket: WebSocket, given: str) -> None:
        origin = socket.headers.get("origin")
        if not token_ok(given, token) or (origin is not None and origin not in origins):
            refused("3-D scene WebSocket: bad token or origin")
            await socket.close(code=WS_POLICY)
            return
        protocols = list(socket.scope.get("subprotocols", []))
        try:
            up = await connect(
                f"ws://{upstream}",
                subprotocols=protocols or None,
                additional_headers={KEY_HEADER: key},
                max_size=None,
                open_timeout=5,
            )
        except (OSError, TimeoutError) as err:
            await socket.close(code=status.WS_1011_INTERNAL_ERROR, reason=f"scene down: {err}")
            return
        async with up:
            await socket.accept(subprotocol=up.subprotocol)
            await _relay(socket, up)


async def _relay(socket: WebSocket, up: ClientConnection) -> None:
    """Both ways until either side closes, then close the other."""

    async def down() -> None:
        async for msg in up:
            if isinstance(msg, bytes):
                await socket.send_bytes(msg)
            else:
                await socket.send_text(msg)

    async def upward() -> None:
        while (msg := await socket.receive())["type"] != "websocket.disconnect":
            await up.send(msg["bytes"] if msg.get("bytes") is not None else msg["text"])

    tasks = [asyncio.create_task(down()), asyncio.create_task(upward())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    try:
        await socket.close()
    except (RuntimeError, WebSocketDisconnect, ConnectionClosed):
        pass  # already closed by the browser

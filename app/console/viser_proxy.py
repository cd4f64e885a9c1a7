"""The 3-D scene through the authenticated backend: a reverse proxy of viser's HTTP and
WebSocket under ``/viser``.

Viser has no authentication or Origin check of its own, so it binds to 127.0.0.1 only; a
browser on another machine reaches it through here. ``/viser/?token=...`` checks the token and
sets it as a cookie (HttpOnly, SameSite=Strict, path /viser), because viser's client opens its
WebSocket at the page's own address without the query; the WebSocket handshake is checked
(cookie token and Origin) before ``accept()``, then bytes are relayed both ways.
"""

from __future__ import annotations

import asyncio
import urllib.error
import urllib.request
from collections.abc import Callable

from fastapi import FastAPI, HTTPException, Request, WebSocket, status
from fastapi.responses import Response

from app.console.access import token_ok

COOKIE = "microneuro_token"
PREFIX = "/viser"
FORWARD_HEADERS = ("content-type", "cache-control", "etag", "last-modified")


def mount_viser_proxy(
    app: FastAPI, viser_port: int, token: str, origins: set[str], refused: Callable[[str], None]
) -> None:
    """``refused(text)``: a refused connection, for the (summarised) audit trail."""
    upstream = f"http://127.0.0.1:{viser_port}"

    def _fetch(path: str) -> tuple[int, bytes, dict[str, str]]:
        try:
            with urllib.request.urlopen(f"{upstream}/{path}", timeout=10) as r:
                headers = {k: v for k, v in r.headers.items() if k.lower() in FORWARD_HEADERS}
                return r.status, r.read(), headers
        except urllib.error.HTTPError as err:
            return err.code, err.read(), {}
        except OSError as err:
            raise HTTPException(502, f"3-D scene unreachable: {err}") from None

    @app.get(PREFIX + "/{path:path}", include_in_schema=False)
    async def http(path: str, request: Request) -> Response:
        given = request.query_params.get("token") or request.cookies.get(COOKIE)
        if not token_ok(given, token):
            raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing or wrong access token")
        code, body, headers = await asyncio.to_thread(_fetch, path)
        response = Response(body, status_code=code, headers=headers)
        if request.query_params.get("token"):
            response.set_cookie(COOKIE, given, httponly=True, samesite="strict", path=PREFIX)
        return response

    @app.websocket(PREFIX)
    async def ws(socket: WebSocket) -> None:
        from websockets.asyncio.client import connect

        origin = socket.headers.get("origin")
        if not token_ok(socket.cookies.get(COOKIE), token) or (
            origin is not None and origin not in origins
        ):
            refused("3-D scene WebSocket: bad token or origin")
            await socket.close(code=status.WS_1008_POLICY_VIOLATION)
            return
        protocols = list(socket.scope.get("subprotocols", []))
        async with connect(
            f"ws://127.0.0.1:{viser_port}", subprotocols=protocols or None, max_size=None
        ) as up:
            await socket.accept(subprotocol=up.subprotocol)

            async def down() -> None:
                async for msg in up:
                    if isinstance(msg, bytes):
                        await socket.send_bytes(msg)
                    else:
                        await socket.send_text(msg)

            task = asyncio.create_task(down())
            try:
                while True:
                    msg = await socket.receive()
                    if msg["type"] == "websocket.disconnect":
                        break
                    await up.send(msg["bytes"] if msg.get("bytes") is not None else msg["text"])
            finally:
                task.cancel()

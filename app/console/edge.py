"""The web process's edge, before FastAPI reads anything: plain ASGI middlewares.

``HostGuard``: the ``Host`` header must name this console (loopback names, the address it
serves on, the names in ``console.toml`` ``[access] allowed_hosts``), on HTTP and on every
WebSocket: a page on another site that rebinds its DNS name to 127.0.0.1 is refused (400, or
the handshake closed 1008) before the token or the Origin is even looked at.

An ``/api`` request without the token is answered 401 from its headers alone: its body is never
read, let alone parsed. A body over ``max_body_bytes`` is refused 413 from its Content-Length,
or as soon as that many bytes have streamed in (chunked uploads). So no client without the
token, and no client with it, can make this process parse megabytes of JSON.
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any
from urllib.parse import parse_qs

from app.console.access import pick_token, token_ok

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


LOOPBACK_NAMES = frozenset({"127.0.0.1", "localhost", "[::1]"})


class BodyTooLarge(Exception):
    pass


def host_name(host_header: str) -> str:
    """'localhost:8000' -> 'localhost', '[::1]:8000' -> '[::1]' (lower case)."""
    host = host_header.strip().lower()
    if host.startswith("["):
        return host[: host.find("]") + 1] if "]" in host else host
    return host.rsplit(":", 1)[0] if ":" in host else host


class HostGuard:
    def __init__(self, app: ASGIApp, allowed: frozenset[str]) -> None:
        self.app, self.allowed = app, frozenset(h.lower() for h in allowed) | LOOPBACK_NAMES

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        host = next((v.decode("latin-1") for k, v in scope["headers"] if k == b"host"), "")
        if host_name(host) in self.allowed:
            await self.app(scope, receive, send)
        elif scope["type"] == "http":
            await _reply(send, 400, f"Host {host[:80]!r} is not this console")
        else:  # before the handshake is accepted
            await send({"type": "websocket.close", "code": 1008})


class BodyGuard:
    def __init__(self, app: ASGIApp, token: str, max_body_bytes: int) -> None:
        self.app, self.token, self.max_body_bytes = app, token, max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not scope["path"].startswith("/api"):
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}
        query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
        given = pick_token(
            query.get("token", [None])[0], headers.get("authorization"), headers.get("x-token")
        )
        if not token_ok(given, self.token):
            await _reply(send, 401, "missing or wrong access token")
            return
        length = headers.get("content-length", "")
        if length and (not length.isdigit() or int(length) > self.max_body_bytes):
            await _reply(send, 413, f"request body over {self.max_body_bytes} bytes")
            return
        seen = 0
        started = False

        async def counted() -> Message:
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > self.max_body_bytes:
                raise BodyTooLarge
            return message

        async def tracking(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counted, tracking)
        except BodyTooLarge:
            if not started:
                await _reply(send, 413, f"request body over {self.max_body_bytes} bytes")


async def _reply(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})

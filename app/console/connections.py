"""Connections that send no request are closed, and there are never more than the process can
hold: uvicorn's h11 protocol with a deadline for a request's headers and a cap on connections.

uvicorn closes an idle keep-alive connection after a response, but a connection that never
finishes its first request's headers stays open for ever: 1,000 half-sent headers were all
open after 40 s, and 20,400 idle ones exhausted the file handles (the token holder's
``/api/health`` then timed out and the log filled with "Too many open files"). Here:

* a connection whose first request has not arrived within ``header_timeout_s`` is closed
  (a request that arrived is judged by the token at once: edge.py, server.py);
* at most ``max_connections`` are open (kept well under the process's file limit, so the
  accept loop never fails): a new one over the cap closes the oldest connection that has not
  sent a request yet, so an attacker's idle connections cannot keep the token holder out;
* at most ``max_per_address`` from one address wait for their first request: a new one over
  that closes the same address's oldest waiting connection (one remote host cannot take the
  whole cap; on loopback every client is 127.0.0.1, the token holder's requests included,
  and only connections that never sent one are ever closed).
"""

from __future__ import annotations

import asyncio
import collections
import resource
from typing import Any

from uvicorn.protocols.http.h11_impl import H11Protocol

FD_RESERVE = 256  # file handles kept free for the process's own files, sockets and pipes


def connection_cap(max_connections: int) -> int:
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    limit = soft if soft != resource.RLIM_INFINITY else max_connections + FD_RESERVE
    return max(16, min(max_connections, limit - FD_RESERVE))


def guarded_protocol(
    header_timeout_s: float, max_connections: int, max_per_address: int
) -> type[H11Protocol]:
    """An ``http=`` protocol class for ``uvicorn.Config`` with these bounds."""
    cap = connection_cap(max_connections)
    waiting: collections.OrderedDict[Any, None] = collections.OrderedDict()  # no request yet
    waiting_from: dict[str, collections.OrderedDict[Any, None]] = {}  # ... by peer address
    closing: set[Any] = set()  # closed by us, not yet gone (connection_lost comes later)

    class GuardedH11Protocol(H11Protocol):
        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._deadline = self.loop.call_later(header_timeout_s, self._no_request)
            while len(self.connections) - len(closing) > cap and waiting:
                next(iter(waiting))._close()  # the oldest
            peer = transport.get_extra_info("peername")
            self._peer = str(peer[0]) if isinstance(peer, tuple) else str(peer)
            while len(same := waiting_from.get(self._peer, {})) >= max_per_address:
                next(iter(same))._close()  # this address's oldest
            waiting[self] = None  # the newest: never the one to go
            waiting_from.setdefault(self._peer, collections.OrderedDict())[self] = None

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self.cycle is not None or self.transport.get_protocol() is not self:
                self._started()  # a request (or a WebSocket handshake) has arrived

        def connection_lost(self, exc: Exception | None) -> None:
            self._started()
            closing.discard(self)
            super().connection_lost(exc)

        def _close(self) -> None:
            self._started()
            closing.add(self)
            self.transport.close()

        def _started(self) -> None:
            """No longer waiting for its first request (it came, or we closed it)."""
            waiting.pop(self, None)
            same = waiting_from.get(self._peer)
            if same is not None:
                same.pop(self, None)
                if not same:
                    del waiting_from[self._peer]  # bounded: only addresses that wait
            self._deadline.cancel()

        def _no_request(self) -> None:
            if self in waiting and self.transport.get_protocol() is self:
                self._close()

    return GuardedH11Protocol

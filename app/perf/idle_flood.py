"""``microneuro perf --serve --idle-connections N``: N token-less connections that send nothing
or half a request's headers, held open (each one the server closes is opened again) against
``microneuro serve`` on loopback, while the token holder uses the console as a page does.

Measured, for the token holder (issue #13's floor: each within 100 ms):

* ``/api/health`` every 100 ms on a kept-alive connection (a page's fetches);
* ``/api/health`` once a second on a new connection (a page reloaded, a second tab);
* the page itself (``GET /``) once a second;
* E-STOP on the page's open WebSocket, from send to ack, once a second.

And what the flood did: the connections the holders had open (established, not yet closed by
the server), how many the server closed, the web process's open file handles and serve's
log lines. The holders are separate processes (a process's own file limit, 20,000 here,
cannot hold 20,000 sockets beside its own files); each opens, watches and reopens its share
with one ``epoll``.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import http.client
import json
import math
import multiprocessing as mp
import os
import queue
import resource
import select
import socket
import tempfile
import time
from dataclasses import asdict, dataclass
from urllib.parse import urlsplit

import numpy as np
import websockets

from app.perf.serve_section import _get, loop_figures

PER_HOLDER = 9_000  # sockets per holder process (under this machine's file limit of 20,000)
HALF_HEADERS = b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n"  # never the blank line that ends them


@dataclass
class HolderReport:
    held: int = 0  # sockets open in the holder now (connecting or connected)
    opened: int = 0  # connect() calls, reopenings included
    established: int = 0  # open now: connected and not closed by the server
    closed_by_server: int = 0
    closed_unseen: int = 0  # closed (by the server's cap) before the connect was seen to finish
    connect_failed: int = 0  # refused, or no ephemeral port or file handle left


def _hold(k: int, port: int, count: int, stop: mp.synchronize.Event, reports: mp.Queue) -> None:
    """Holder ``k``: ``count`` connections to ``127.0.0.1:port``; every other one sends half a
    request's headers once connected. ``(k, report)`` every 0.5 s until ``stop``."""
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    poller = select.epoll()
    held: dict[int, _Held] = {}  # by file descriptor
    report = HolderReport()

    def open_one(half: bool) -> None:
        s = socket.socket()
        s.setblocking(False)
        report.opened += 1
        if s.connect_ex(("127.0.0.1", port)) not in (0, errno.EINPROGRESS):
            report.connect_failed += 1
            s.close()
            return
        held[s.fileno()] = _Held(s, half)
        poller.register(s.fileno(), select.EPOLLOUT | select.EPOLLRDHUP)

    for n in range(count):
        open_one(n % 2 == 1)
    next_report = time.monotonic()
    while not stop.is_set():
        for fd, events in poller.poll(0.05):
            h = held[fd]
            if not events & (select.EPOLLRDHUP | select.EPOLLHUP | select.EPOLLERR):
                if not h.connected:  # the connect completed
                    h.connected = True
                    report.established += 1
                    if h.half:
                        with contextlib.suppress(OSError):
                            h.sock.send(HALF_HEADERS)
                    poller.modify(fd, select.EPOLLRDHUP)
                continue
            if h.connected:
                report.established -= 1
                report.closed_by_server += 1
            elif h.sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) in (0, errno.ECONNRESET):
                report.closed_unseen += 1
            else:
                report.connect_failed += 1
            poller.unregister(fd)
            del held[fd]
            h.sock.close()
            open_one(h.half)  # the flood keeps its size
        if time.monotonic() >= next_report:
            report.held = len(held)
            reports.put((k, asdict(report)))
            next_report += 0.5
    for h in held.values():
        h.sock.close()


@dataclass
class _Held:
    sock: socket.socket
    half: bool  # sends half a request's headers once connected
    connected: bool = False


def _ms_figures(name: str, samples_s: list[float], failed: int) -> dict:
    a = np.asarray(samples_s) * 1e3
    empty = a.size == 0
    return {
        f"{name}_median_ms": math.nan if empty else float(np.median(a)),
        f"{name}_p99_ms": math.nan if empty else float(np.percentile(a, 99)),
        f"{name}_max_ms": math.nan if empty else float(a.max()),
        f"{name}_failed": failed,
    }


class _TokenHolder:
    """The page's traffic: a kept-alive HTTP connection, new ones, and its WebSocket."""

    def __init__(self, url: str) -> None:
        parts = urlsplit(url)
        self.port, self.token = parts.port or 80, parts.query.removeprefix("token=")
        self.ws_url = f"ws://127.0.0.1:{self.port}/ws?token={self.token}"
        self.origin = f"http://127.0.0.1:{self.port}"
        self.kept = http.client.HTTPConnection("127.0.0.1", self.port, timeout=5)
        self.samples: dict[str, list[float]] = {k: [] for k in ("health", "fresh", "page", "estop")}
        self.failed = dict.fromkeys(self.samples, 0)

    def _timed(self, name: str, conn: http.client.HTTPConnection, path: str) -> None:
        t0 = time.perf_counter()
        try:
            conn.request("GET", path, headers={"X-Token": self.token})
            r = conn.getresponse()
            r.read()
            ok = r.status == 200
        except OSError:
            ok = False
            conn.close()  # http.client reconnects on the next request
        if ok:
            self.samples[name].append(time.perf_counter() - t0)
        else:
            self.failed[name] += 1

    def fetch(self, with_new_connection: bool) -> None:
        self._timed("health", self.kept, "/api/health")
        if with_new_connection:
            fresh = http.client.HTTPConnection("127.0.0.1", self.port, timeout=5)
            self._timed("fresh", fresh, "/api/health")
            fresh.close()
            self._timed("page", self.kept, f"/?token={self.token}")

    async def run(self, seconds: float) -> None:
        async with websockets.connect(self.ws_url, origin=self.origin, max_size=2**22) as ws:
            reader = asyncio.create_task(self._acks(ws))
            until, tick = time.monotonic() + seconds, 0
            while time.monotonic() < until:
                await asyncio.to_thread(self.fetch, tick % 10 == 0)
                if tick % 10 == 0:
                    self._sent = time.perf_counter()
                    await ws.send(json.dumps({"type": "estop"}))
                tick += 1
                await asyncio.sleep(0.1)
            reader.cancel()

    async def _acks(self, ws: websockets.ClientConnection) -> None:
        async for msg in ws:
            if isinstance(msg, str) and '"ack"' in msg and '"estop"' in msg:
                self.samples["estop"].append(time.perf_counter() - self._sent)


def _latest(reports: mp.Queue, latest: dict[int, dict]) -> None:
    """The newest report of each holder, into ``latest``."""
    with contextlib.suppress(queue.Empty):
        while True:
            k, r = reports.get_nowait()
            latest[k] = r


def idle_flood_benchmark(
    connections: int = 20_000, seconds: float = 20.0, serve_args: tuple = ()
) -> dict:
    from app.console.harness import serve_process

    ctx = mp.get_context("spawn")
    stop, reports = ctx.Event(), ctx.Queue()
    shares = [min(PER_HOLDER, connections - k) for k in range(0, connections, PER_HOLDER)]
    with (
        tempfile.TemporaryDirectory() as sessions_dir,
        serve_process("--sessions-dir", sessions_dir, *serve_args) as (proc, url),
    ):
        port = urlsplit(url).port
        lines_before = len(proc.output)  # type: ignore[attr-defined]
        holders = [
            ctx.Process(target=_hold, args=(k, port, n, stop, reports), daemon=True)
            for k, n in enumerate(shares)
        ]
        for h in holders:
            h.start()
        latest: dict[int, dict] = {}
        deadline = time.monotonic() + 60.0
        while len(latest) < len(holders) and time.monotonic() < deadline:
            time.sleep(0.1)  # each holder reports once all its sockets are opened
            _latest(reports, latest)
        if len(latest) < len(holders):
            raise RuntimeError("the connection holders did not start within 60 s")
        time.sleep(2.0)  # the flood builds up (the kernel retries SYNs the backlog dropped)
        _latest(reports, latest)
        at_start = _summed(latest)
        holder = _TokenHolder(url)
        h0, t0 = _get(url, "health"), time.monotonic()
        asyncio.run(holder.run(seconds))
        elapsed = time.monotonic() - t0
        h1 = _get(url, "health")
        _latest(reports, latest)
        web_files = _web_open_files(h1.get("web_pid"))
        stop.set()
        for h in holders:
            h.join(10)
        log_lines = len(proc.output) - lines_before  # type: ignore[attr-defined]
    figures: dict = {"idle_connections": connections}
    figures |= {f"flood_at_start_{k}": v for k, v in at_start.items()}
    figures |= {f"flood_at_end_{k}": v for k, v in _summed(latest).items()}
    figures |= {"web_open_files": web_files, "serve_log_lines": log_lines}
    for name in holder.samples:
        figures |= _ms_figures(name, holder.samples[name], holder.failed[name])
    return figures | loop_figures(h0, h1, elapsed)


def _summed(latest: dict[int, dict]) -> dict:
    return {f: sum(r[f] for r in latest.values()) for f in HolderReport.__dataclass_fields__}


def _web_open_files(pid: int | None) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except (OSError, TypeError):
        return -1

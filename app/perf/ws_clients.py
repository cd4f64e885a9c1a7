"""``microneuro perf --serve --ws-clients N``: N WebSocket clients that behave like pages (they
read telemetry and camera frames and ack each frame, as the page's flow control does), no
browser, against ``microneuro serve`` on loopback, for a bounded time. What the controller
misses, what its tick costs, and what the clients received. The first client claims the
lease (the operator) and measures each frame's capture-to-receipt latency: the console's own
share of the image latency, without a browser's."""

from __future__ import annotations

import asyncio
import json
import struct
import tempfile
import time

import numpy as np
import websockets

from app.perf.serve_section import _get, loop_figures


async def _page_like(
    ws_url: str, origin: str, until: float, counts: list[int], latency: list[float] | None
) -> None:
    """``latency`` given: this client is the operator (it claims the lease) and records it."""
    try:
        async with websockets.connect(ws_url, origin=origin, max_size=2**22) as ws:
            if latency is not None:
                await ws.send(json.dumps({"type": "lease_claim"}))
            # flow control as the page does it: frames and telemetry acked as they are handled
            await ws.send(json.dumps({"type": "frames_ack", "received": 0, "telemetry": 0}))
            frames = telemetry = 0
            while (left := until - time.monotonic()) > 0:
                try:
                    msg = await asyncio.wait_for(ws.recv(), min(left, 5.0))
                except TimeoutError:
                    continue
                if isinstance(msg, bytes):
                    if latency is not None:  # byte 0: the camera; 1-8: the capture time
                        latency.append(time.time() - struct.unpack("<d", msg[1:9])[0])
                    frames += 1
                else:
                    counts[1] += 1
                    telemetry += '"type": "telemetry"' in msg[:40]
                acked = {"type": "frames_ack", "received": frames, "telemetry": telemetry}
                await ws.send(json.dumps(acked))
            counts[0] += frames
    except (OSError, websockets.WebSocketException):
        counts[2] += 1


async def _clients(url: str, n: int, seconds: float) -> tuple[list[int], list[float]]:
    base, _, query = url.partition("?")
    ws_url = base.replace("http://", "ws://") + "ws?" + query
    counts = [0, 0, 0]  # frames, text messages, clients that failed
    latency: list[float] = []
    until = time.monotonic() + seconds
    await asyncio.gather(
        *(
            _page_like(ws_url, base.rstrip("/"), until, counts, latency if k == 0 else None)
            for k in range(n)
        )
    )
    return counts, latency


def ws_clients_benchmark(clients: int = 200, seconds: float = 20.0, serve_args: tuple = ()) -> dict:
    from app.console.harness import serve_process

    with (
        tempfile.TemporaryDirectory() as sessions_dir,
        serve_process("--scenario", "biopsy", "--sessions-dir", sessions_dir, *serve_args) as (
            _,
            url,
        ),
    ):
        time.sleep(2.0)
        h0 = _get(url, "health")
        t0 = time.monotonic()
        (frames, texts, failed), latency = asyncio.run(_clients(url, clients, seconds))
        elapsed = time.monotonic() - t0
        h1 = _get(url, "health")
    return {
        "ws_clients": clients,
        **loop_figures(h0, h1, elapsed),
        "frames_per_s_per_client": frames / clients / elapsed,
        "telemetry_per_s_per_client": texts / clients / elapsed,
        "clients_failed": failed,
        "operator_latency_median_ms": _ms(latency, 50),
        "operator_latency_p99_ms": _ms(latency, 99),
    }


def _ms(latency_s: list[float], q: float) -> float:
    kept = latency_s[30:]  # after the first second
    return float(np.percentile(kept, q)) * 1e3 if kept else float("nan")

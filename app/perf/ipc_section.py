"""``microneuro perf --ipc``: the candidates for the controller -> web link, measured.

Each candidate sends ``n`` snapshots of the console's size (two JPEG frames and the telemetry
JSON) from this process to a receiver process at the loop rate, and we time what matters: the
sender's cost per snapshot (it runs in the controller) and the one-way latency (CLOCK_MONOTONIC
is one clock for both processes). The receiver stands still for a while in the middle
(``stall_s``): a link that makes the sender wait then shows it in the sender's p99/max.

- ``zmq``: pyzmq PUB/SUB over ipc://, ``copy=False`` parts, high-water mark 4 (what ipc.py uses);
- ``pipe``: ``multiprocessing.Pipe`` (the standard library), one bytes message;
- ``shm``: ``multiprocessing.shared_memory`` (one slot) with a Pipe carrying the sequence number.
"""

from __future__ import annotations

import multiprocessing as mp
import struct
import tempfile
import time
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory

import numpy as np
import zmq

from servo.config import default_servo_config

FRAME_BYTES = (60_000, 30_000)  # inner and sheath JPEGs at the console's quality
TELEMETRY_BYTES = 5_000
RATE_HZ = default_servo_config().tick.rate_hz
SLOT_BYTES = 8 + sum(FRAME_BYTES) + TELEMETRY_BYTES  # the stamp, then the payload


def _payload() -> list[bytes]:
    rng = np.random.default_rng(0)
    return [rng.bytes(n) for n in (TELEMETRY_BYTES, *FRAME_BYTES)]


def _receiver(kind: str, where: str, stall_after: int, stall_s: float, out) -> None:
    latencies = []
    if kind == "zmq":
        sock = zmq.Context().socket(zmq.SUB)
        sock.setsockopt(zmq.SUBSCRIBE, b"")
        sock.setsockopt(zmq.RCVHWM, 4)
        sock.connect(where)
        out.send("ready")
        while sock.poll(5000 if not latencies else 1000):  # until the sender has stopped
            parts = sock.recv_multipart(copy=False)
            (t,) = struct.unpack("<d", parts[0].bytes)
            latencies.append(time.monotonic() - t)
            if len(latencies) == stall_after:
                time.sleep(stall_s)
    else:
        conn: Connection = out
        shm = SharedMemory(where) if kind == "shm" else None
        conn.send("ready")
        while (msg := conn.recv_bytes()) != b"end":
            if shm is not None:  # the data sits in shared memory, the pipe says which
                data = bytes(shm.buf[:SLOT_BYTES])
                (t,) = struct.unpack("<d", data[:8])
            else:
                (t,) = struct.unpack("<d", msg[:8])
            latencies.append(time.monotonic() - t)
            if len(latencies) == stall_after:
                time.sleep(stall_s)
        if shm is not None:
            shm.close()
    out.send(latencies)


def measure(kind: str, n: int = 300, stall_s: float = 0.5) -> dict[str, float]:
    parts = _payload()
    ctx = mp.get_context("spawn")
    here, there = ctx.Pipe()
    send_ms = []
    if kind == "zmq":
        where = f"ipc://{tempfile.mkdtemp()}/bench"
        sock = zmq.Context().socket(zmq.PUB)
        sock.setsockopt(zmq.SNDHWM, 4)
        sock.bind(where)
        proc = ctx.Process(target=_receiver, args=(kind, where, n // 2, stall_s, there))
    else:
        shm = SharedMemory(create=True, size=SLOT_BYTES) if kind == "shm" else None
        where = shm.name if shm is not None else ""
        proc = ctx.Process(target=_receiver, args=(kind, where, n // 2, stall_s, there))
    proc.start()
    assert here.recv() == "ready"
    time.sleep(0.3)  # the subscription settles
    next_t = time.monotonic()
    for _ in range(n):
        stamp = struct.pack("<d", time.monotonic())
        t0 = time.perf_counter()
        if kind == "zmq":
            sock.send_multipart([stamp, *parts], copy=False)
        elif kind == "pipe":
            here.send_bytes(b"".join([stamp, *parts]))
        else:
            shm.buf[:SLOT_BYTES] = b"".join([stamp, *parts])
            here.send_bytes(stamp)
        send_ms.append((time.perf_counter() - t0) * 1e3)
        next_t += 1.0 / RATE_HZ
        time.sleep(max(0.0, next_t - time.monotonic()))
    if kind != "zmq":
        here.send_bytes(b"end")
    latencies = np.asarray(here.recv(), float) * 1e3
    proc.join(timeout=10)
    if kind == "shm":
        shm.close()
        shm.unlink()
    s = np.asarray(send_ms)
    return {
        "sender median ms": float(np.median(s)),
        "sender max ms": float(s.max()),
        "latency median ms": float(np.median(latencies)),
        "latency p99 ms": float(np.percentile(latencies, 99)),
        "received": float(len(latencies)),
    }


def ipc_benchmark(n: int = 300) -> dict[str, dict[str, float]]:
    return {kind: measure(kind, n) for kind in ("zmq", "pipe", "shm")}

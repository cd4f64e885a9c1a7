"""The controller <-> web process link: ZeroMQ over ``ipc://`` sockets in a private directory.

The controller binds three sockets; web processes (or a headless client) connect:

- ``state`` (PUB -> SUB): each tick ``[b"tick", header, telemetry, bodies, *JPEGs]`` and,
  for one page, ``[b"note", client id, message]``. The PUB socket's high-water mark is
  ``[link] publish_queue`` snapshots: a slow or frozen web process loses snapshots, it never
  slows the controller (a PUB socket drops at the mark, it never blocks). JPEGs leave without a
  copy (``copy=False``) and every page is sent the same bytes.
- ``command`` (ROUTER <- DEALER): requests ``{"id", "op", ...}`` answered ``{"id", ...}``;
  ``"noreply": true`` for the ones nobody waits for (connect, disconnect, audit).
- ``heartbeat`` (PULL <- PUSH): ``{"web": instance, "sent": time.monotonic()}`` every
  ``heartbeat_period_s``; the controller takes the web process as alive at ``sent``.

Why ZeroMQ (figures in docs/console.md, ``microneuro perf --ipc``): it never blocks the sender,
frames cross without a copy on the sending side, reconnects by itself when a web process comes
back, and its I/O runs in its own C threads, outside the GIL.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.console.snapshot import BodyFrames, Snapshot
from sessions.jsonio import finite

TICK, NOTE = b"tick", b"note"


@dataclass(frozen=True)
class Endpoints:
    """The three sockets' addresses inside ``directory`` (created 0700 by the controller)."""

    directory: Path

    def address(self, name: str) -> str:
        return f"ipc://{self.directory / name}"

    @property
    def state(self) -> str:
        return self.address("state")

    @property
    def command(self) -> str:
        return self.address("command")

    @property
    def heartbeat(self) -> str:
        return self.address("heartbeat")


def encode_tick(snap: Snapshot, extra: dict) -> list:
    """A snapshot as the parts of one ``tick`` message (``extra``: lease, recording, health)."""
    names = list(snap.jpeg)
    header: dict = {
        "seq": snap.seq,
        "jpeg_seq": snap.jpeg_seq,
        "jpeg_time": snap.jpeg_time,
        "names": names,
        **extra,
    }
    bodies = b""
    if snap.bodies is not None:
        b = snap.bodies
        frame_names = sorted(b.frames)
        header["bodies"] = {
            "sheath": len(b.sheath_frames),
            "inner": len(b.inner_frames),
            "frames": frame_names,
        }
        parts = [b.sheath_frames, b.inner_frames, *(b.frames[n] for n in frame_names)]
        flat = np.concatenate([np.asarray(p, np.float64).reshape(-1, 16) for p in parts])
        bodies = flat.tobytes()
    telemetry = snap.telemetry_json().encode()
    return [
        TICK,
        json.dumps(finite(header)).encode(),
        telemetry,
        bodies,
        *(snap.jpeg[n] for n in names),
    ]


@dataclass(frozen=True)
class Tick:
    snapshot: Snapshot
    header: dict


def decode_tick(parts: list[bytes]) -> Tick:
    """The inverse of ``encode_tick`` (parts after the topic); ``ValueError`` if malformed."""
    if len(parts) < 3:
        raise ValueError(f"tick message with {len(parts)} parts")
    header = json.loads(parts[0])
    telemetry_text = bytes(parts[1]).decode()
    message = json.loads(telemetry_text)
    message.pop("type", None)
    names = header.get("names", [])
    if len(parts) != 3 + len(names):
        raise ValueError("tick message: JPEG count does not match its header")
    bodies = None
    spec = header.get("bodies")
    if spec is not None:
        flat = np.frombuffer(parts[2], np.float64).reshape(-1, 4, 4)
        ns, ni = spec["sheath"], spec["inner"]
        named = flat[ns + ni :]
        bodies = BodyFrames(
            flat[:ns], flat[ns : ns + ni], {n: named[i] for i, n in enumerate(spec["frames"])}
        )
    snap = Snapshot(
        header["seq"],
        message,
        {n: bytes(parts[3 + i]) for i, n in enumerate(names)},
        dict(header.get("jpeg_seq", {})),
        dict(header.get("jpeg_time", {})),
        bodies,
    )
    snap._json = telemetry_text  # the controller's encoding, sent on as it is
    return Tick(snap, header)

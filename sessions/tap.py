"""What a control-loop tick hands the recorder, and how it becomes MCAP messages.

The loop only builds a ``TickRecord`` from values it already has (no encoding, no maths) and
puts it on the recorder's queue; ``tick_messages`` turns it into channel messages in the
writer's thread. Every message is time-stamped at capture: camera frames at their capture time,
everything else at the tick's time (Unix nanoseconds, so Foxglove shows the real date).
"""

from __future__ import annotations

import base64
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from robot import kinematics as K
from robot.params import RobotParams
from servo.camera.jpeg import LazyJpeg
from sessions.schemas import AuditEntry, stamp

FRAME_PARENTS = {  # child -> parent for /tf (the robot's chain, base frame "base")
    "sheath_base": "base",
    "sheath_tip": "base",
    "inner_tip": "base",
    "inner_camera": "base",
    "sheath_camera": "base",
}
LEVELS = {"accepted": 1, "lease": 2, "mode": 2, "info": 2, "refused": 3, "warning": 3, "alarm": 4}
Message = tuple[str, int, dict[str, Any]]  # topic, log_time [ns], JSON-able payload


@dataclass
class TickRecord:
    wall_ns: int  # the tick's time, Unix [ns]
    t: float  # loop time [s]
    q: np.ndarray
    setpoint: np.ndarray
    telemetry: dict[str, Any]
    truth_frames: dict[str, np.ndarray] | None = None  # the plant's true frames (simulator)
    # the new frames: capture ns, JPEG (bytes, or a LazyJpeg the writer thread encodes)
    images: dict[str, tuple[int, bytes | LazyJpeg]] = field(default_factory=dict)
    command: dict[str, Any] | None = None  # source, requested, commanded, reasons
    operator: dict[str, Any] | None = None  # the latest teleop input, when fresh
    features_px: np.ndarray | None = None
    jacobian_weight: float | None = None
    events: list[tuple[int, str, str]] = field(default_factory=list)  # ns, kind, text


def _list(a: np.ndarray | None) -> list | None:
    return None if a is None else np.asarray(a, float).tolist()


def transforms(ns: int, frames: dict[str, np.ndarray]) -> Iterator[Message]:
    names = [n for n in FRAME_PARENTS if n in frames]
    mats = np.stack([frames[n] for n in names])
    quats = Rotation.from_matrix(mats[:, :3, :3]).as_quat()  # x, y, z, w
    for name, m, qt in zip(names, mats, quats, strict=True):
        yield (
            "/tf",
            ns,
            {
                "timestamp": stamp(ns),
                "parent_frame_id": FRAME_PARENTS[name],
                "child_frame_id": name,
                "translation": dict(zip("xyz", m[:3, 3].tolist(), strict=True)),
                "rotation": dict(zip("xyzw", qt.tolist(), strict=True)),
            },
        )


def event_message(ns: int, kind: str, text: str) -> Message:
    return (
        "/events",
        ns,
        {
            "timestamp": stamp(ns),
            "level": LEVELS.get(kind, 2),
            "message": f"{kind}: {text}",
            "name": "microneuro.console",
            "file": "",
            "line": 0,
        },
    )


def audit_messages(ns: int, entry: AuditEntry) -> list[Message]:
    """An audit entry as a Log line (Foxglove's log panel) and as a structured record."""
    who = f"{entry.client}, lease {entry.lease}" if entry.lease is not None else entry.client
    log = event_message(ns, entry.kind, f"#{entry.seq} [{who}] {entry.text}")
    record = {
        "seq": entry.seq,
        "t_monotonic": entry.t,
        "client": entry.client,
        "lease": entry.lease,
        "kind": entry.kind,
        "text": entry.text,
    }
    return [log, ("/audit", ns, record)]


def tick_messages(rec: TickRecord, params: RobotParams) -> Iterator[Message]:
    ns, tel = rec.wall_ns, rec.telemetry
    for cam, (cap_ns, image) in rec.images.items():
        jpeg = image if isinstance(image, bytes) else image.bytes()  # encoded here, if not yet
        yield (
            f"/camera/{cam}/image/compressed",
            cap_ns,
            {
                "timestamp": stamp(cap_ns),
                "frame_id": f"{cam}_camera",
                "data": base64.b64encode(jpeg).decode("ascii"),
                "format": "jpeg",
            },
        )
    phi = K.configuration(rec.q, params)
    model_frames = K.frames(phi, params)
    yield from transforms(ns, rec.truth_frames or model_frames)
    truth = rec.truth_frames
    yield (
        "/robot/state",
        ns,
        {
            "t": rec.t,
            "q": _list(rec.q),
            "setpoint": _list(rec.setpoint),
            "phi": _list(phi),
            "tip_pose": _list(model_frames["inner_tip"]),
            "true_tip_pose": None if truth is None else _list(truth["inner_tip"]),
        },
    )
    if rec.command is not None:
        yield ("/robot/command", ns, {"t": rec.t, **rec.command})
    yield (
        "/vision/detections",
        ns,
        {
            "t": rec.t,
            "camera": "inner",
            "detections": tel.get("detections", []),
            "features_px": _list(rec.features_px),
        },
    )
    yield (
        "/servo/target",
        ns,
        {
            "t": rec.t,
            "roi": tel.get("target"),
            "desired_px": tel["desired"],
            "path_px": tel["path"],
        },
    )
    if tel.get("status") is not None:
        yield (
            "/servo/controller",
            ns,
            {
                "t": rec.t,
                "status": tel["status"],
                "solve_ms": tel["solve_ms"],
                "error_px": tel["error_px"],
                "predicted_px": tel["predicted"],
                "jacobian_weight": rec.jacobian_weight,
                "active": tel["active"],
            },
        )
    if rec.operator is not None:
        yield ("/operator/input", ns, {"t": rec.t, **rec.operator})
    yield ("/console/telemetry", ns, tel)
    for ev_ns, kind, text in rec.events:
        yield event_message(ev_ns, kind, text)

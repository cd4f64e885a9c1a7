"""What the web process sees of the controller: ``ControllerLink``.

The web side (server.py, dispatch.py, streams.py, scene3d.py) holds no robot state: it reads
the controller's latest ``Snapshot`` and forwards validated messages. Two links implement it:

- ``LocalLink``: the controller's parts in this same process (tests, and tools that want the
  console in one interpreter);
- ``ipc_client.RemoteLink``: the controller in its own process (``microneuro controller``),
  over the IPC of ipc.py. This is what ``microneuro serve`` runs.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Protocol

from app.console.deadlines import host_cpu
from app.console.gate import CommandGate, Reply
from app.console.loop import ControlLoop
from app.console.sessions_api import Recording
from app.console.snapshot import Snapshot
from servo.camera.model import MPE_PX  # the paper's maximum permitted image error


@dataclass(frozen=True)
class ControllerInfo:
    """What a page and the web process need to know of the controller, once."""

    image_size: tuple[int, int]  # the inner camera's [px]
    centre: tuple[float, float]  # the default desired point [px]
    mpe_px: float  # the paper's maximum permitted error, drawn on the page
    rate_hz: float  # the control loop's rate
    scenario: str  # the world the controller runs (the 3-D scene builds the same)
    sheath_press_mm: float  # the wall fixture lets the sheath touch a wall this deep
    # the servo's reach, eq. (outputconstrain)'s box: (x_lo, y_lo, x_hi, y_hi) [px]
    reach_px: tuple[float, float, float, float]

    def as_dict(self) -> dict:
        return asdict(self)


def controller_info(loop: ControlLoop, scenario: str) -> ControllerInfo:
    m = loop.model
    return ControllerInfo(
        (m.width, m.height),
        tuple(m.centre.tolist()),
        MPE_PX,
        loop.config.servo.tick.rate_hz,
        scenario,
        loop.config.servo.anatomy.sheath_press_mm,
        (*loop.servo.image_lo.tolist(), *loop.servo.image_hi.tolist()),
    )


class ControllerLink(Protocol):
    info: ControllerInfo
    on_publish: list[Callable[[], None]]  # called (from any thread) when a snapshot is new

    @property
    def up(self) -> bool: ...  # the controller answers (ticks arrive)

    def snapshot(self) -> Snapshot: ...

    def command(self, message: dict, client: str) -> Reply: ...  # a validated message

    def connect(self, client: str) -> None: ...

    def disconnect(self, client: str) -> None: ...

    def lease_status(self, client: str) -> dict: ...

    def audit(self, kind: str, text: str, client: str) -> None: ...  # the lease: the controller's

    def audit_tail(self, n: int) -> list[dict]: ...

    def health(self) -> dict: ...

    def recording(self) -> dict: ...

    def notifications(self, client: str) -> list[dict]: ...  # lease_lost etc., once each

    def beat_from_event_loop(self) -> None: ...  # the web process's event loop is alive


def health_of(loop: ControlLoop) -> dict:
    tick_median_ms, tick_p99_ms = loop.tick_times.tick_ms()  # one pass over the window
    own_median_ms, own_p99_ms = loop.tick_times.controller_tick_ms()
    cpu_median_ms, cpu_p99_ms = loop.tick_times.cpu_ms()
    return {
        "controller_pid": os.getpid(),
        "ticks": loop.ticks,
        "tick_started_at": loop.tick_started_at,  # CLOCK_MONOTONIC, comparable across processes
        "missed": loop.missed,
        "missed_host": loop.deadlines.missed_host,  # of those, the host's steal explains
        "late_max_ms": loop.deadlines.late_max_s * 1e3,  # the worst miss: one stall or many
        "late_recent": loop.deadlines.recent(),  # the newest late ticks, each split in two
        "host_cpu": None if (cpu := host_cpu()) is None else asdict(cpu),  # steal included
        "loop_hz": loop.rate_hz,
        "scheduling": loop.scheduling,
        "internal_errors": loop.internal_errors,
        "web_link": loop.link_state,
        "tick_median_ms": tick_median_ms,
        "tick_p99_ms": tick_p99_ms,
        # the same less the simulator's part (its plant's step, the wait for its frames)
        "controller_tick_median_ms": own_median_ms,
        "controller_tick_p99_ms": own_p99_ms,
        # the loop thread's CPU time per tick (the simulator's included): the rest it waited
        "tick_cpu_median_ms": cpu_median_ms,
        "tick_cpu_p99_ms": cpu_p99_ms,
        # the controller process's garbage collector so far (any thread's; it holds the GIL)
        "collector_ms": loop.collector.total_s * 1e3,
        "full_collections": loop.collector.full_collections,
    }


def audit_dicts(loop: ControlLoop, n: int) -> list[dict]:
    return [e.__dict__ for e in loop.audit.tail(n)]


def personal_lease(public: dict, client: str) -> dict:
    """The lease status as one client sees it."""
    return {**public, "you": public.get("holder") == client and not public.get("stale", False)}


class LocalLink:
    """The controller's parts in this process: every call goes straight to them."""

    def __init__(
        self, loop: ControlLoop, recording: Recording | None = None, scenario: str = ""
    ) -> None:
        self.loop = loop
        self.gate = CommandGate(loop, recording, notify=self._notify)
        self.recording_control = recording
        self.info = controller_info(loop, scenario or "static")
        self.on_publish = loop.on_publish
        self._outboxes: dict[str, list[dict]] = {}

    @property
    def up(self) -> bool:
        return True

    def snapshot(self) -> Snapshot:
        return self.loop.snapshot()

    def command(self, message: dict, client: str) -> Reply:
        return self.gate.handle(message, client)

    def connect(self, client: str) -> None:
        self.gate.connect(client)

    def disconnect(self, client: str) -> None:
        self.gate.disconnect(client)
        self._outboxes.pop(client, None)

    def lease_status(self, client: str) -> dict:
        return personal_lease(self.gate.lease_status(), client)

    def audit(self, kind: str, text: str, client: str) -> None:
        self.loop.audit.log(kind, text, client, self.gate.lease.held_by(client))

    def audit_tail(self, n: int) -> list[dict]:
        return audit_dicts(self.loop, n)

    def health(self) -> dict:
        return health_of(self.loop)

    def recording(self) -> dict:
        r = self.recording_control
        return {"recording": False} if r is None else r.status()

    def _notify(self, client: str, msg: dict) -> None:
        self._outboxes.setdefault(client, []).append(msg)

    def notifications(self, client: str) -> list[dict]:
        return self._outboxes.pop(client, [])

    def beat_from_event_loop(self) -> None:
        pass  # one process: nothing to tell

"""What the process tests share: a page-like WebSocket to the web process, a command and its
reply, a process stopped however a block ends, and the controller's mode and audit trail read
through an observer link. Used by tests/test_processes.py and tests/test_processes_load.py."""

from __future__ import annotations

import json
import os
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager

from websockets.sync.client import ClientConnection, connect

from app.console.config import load_console_config
from app.console.ipc_client import RemoteLink
from app.console.supervisor import stop_process

LINK = load_console_config().link


@contextmanager
def page_socket(url: str) -> Iterator[ClientConnection]:
    base, _, query = url.partition("?")
    with connect(base.replace("http://", "ws://") + "ws?" + query, origin=base.rstrip("/")) as ws:
        yield ws


def ask(ws: ClientConnection, msg: dict) -> dict:
    ws.send(json.dumps(msg))
    while True:
        reply = ws.recv(timeout=10)
        if isinstance(reply, str) and json.loads(reply)["type"] in ("ack", "error"):
            return json.loads(reply)


@contextmanager
def stopped_at_the_end(proc: subprocess.Popen) -> Iterator[subprocess.Popen]:
    """``proc`` stopped however the block ends (a controller that never came up included)."""
    try:
        yield proc
    finally:
        stop_process(proc)


def mode_of(observer: RemoteLink) -> str | None:
    return observer.snapshot().telemetry.get("mode")


def trail(observer: RemoteLink) -> str:
    """The audit trail's newest entries and the controller's missed deadlines (the host's
    steal among them): what a failed wait for a mode shows (a string: pytest shows it
    whole)."""
    health = observer.health()
    missed = {k: health.get(k) for k in ("ticks", "missed", "missed_host", "late_recent")}
    return f"{missed}; " + "; ".join(f"{e['t']:.2f} {e['text']}" for e in observer.audit_tail(40))


def thread_scheduling(pid: int) -> dict[int, tuple[int, int]]:
    """Each of ``pid``'s threads: (policy, priority). One that ended meanwhile (the session
    thread of a connection just closed) is left out."""
    scheduling = {}
    for tid in map(int, os.listdir(f"/proc/{pid}/task")):
        try:
            scheduling[tid] = (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority)
        except ProcessLookupError:
            pass
    return scheduling

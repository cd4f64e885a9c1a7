"""Running the console's backend in-process on a free loopback port, and launching Debian's
chromium headless: shared by the browser tests and ``microneuro perf --serve``."""

from __future__ import annotations

import shutil
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from app.console.loop import ControlLoop
from app.console.server import create_app
from app.console.sessions_api import SessionControl

# headless, as root and offline (the machine notes: background networking must be off)
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def chromium_path() -> str:
    return shutil.which("chromium") or "/usr/bin/chromium"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def serving(
    loop: ControlLoop, start_loop: bool = True, sessions: SessionControl | None = None
) -> Iterator[str]:
    """The backend for ``loop`` on 127.0.0.1:<free port>; yields the page's URL."""
    import uvicorn

    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(
            create_app(loop, sessions=sessions), host="127.0.0.1", port=port, log_level="warning"
        )
    )
    thread = threading.Thread(target=server.run, daemon=True)
    if start_loop:
        loop.start()
    thread.start()
    for _ in range(200):
        if server.started:
            break
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}/"
    finally:
        server.should_exit = True
        thread.join(timeout=5)
        if start_loop:
            loop.stop()

"""Small helpers shared by tests."""

from __future__ import annotations

import os
import secrets
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path


def wait_for(pred: Callable[[], bool], timeout: float = 3.0, poll: float = 0.01) -> bool:
    """Poll ``pred`` until it holds or ``timeout`` [s] passes; its last answer."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(poll)
    return bool(pred())


@contextmanager
def serve_process(*extra: str) -> Iterator[tuple[subprocess.Popen, str]]:
    """``microneuro serve`` as its own process on free loopback ports; yields (process, the
    page's URL with the token) once the backend answers, and kills it afterwards if the test
    did not stop it."""
    from app.console.harness import free_port

    port, viser_port = free_port(), free_port()
    token = secrets.token_urlsafe(16)
    root = Path(__file__).resolve().parent.parent
    cmd = [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--token", token]
    cmd += ["--viser-port", str(viser_port), *extra]
    proc = subprocess.Popen(
        cmd,
        cwd=root,
        env={**os.environ, "PYTHONPATH": str(root)},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    url = f"http://127.0.0.1:{port}/?token={token}"
    config = f"http://127.0.0.1:{port}/api/config?token={token}"
    try:
        up = wait_for(lambda: _answers(config) or proc.poll() is not None, 60, 0.25)
        if not up or proc.poll() is not None:
            raise AssertionError(f"the console did not come up: {proc.stdout.read()}")
        yield proc, url
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def _answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=1):
            return True
    except OSError:
        return False

"""Running the console's backend in-process on a free loopback port, and launching Debian's
chromium headless: shared by the browser tests and ``microneuro perf --serve``."""

from __future__ import annotations

import json
import os
import random
import secrets
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI

from app.console.access import default_origins, make_token
from app.console.dispatch import Dispatcher
from app.console.link import LocalLink
from app.console.loop import ControlLoop
from app.console.server import create_app, uvicorn_options
from app.console.sessions_api import Recording, Replays
from app.console.supervisor import CONTROLLER_WAIT_ENV, stop_process
from app.console.viser_proxy import SceneUpstream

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


# how long a Playwright action or wait on a page may take before it counts as hung: not a
# timing check (the tests wait for events) but a bound a software-rendering Chromium beside
# two CPU-bound processes needs (one click measured 30+ s there, a scene frame a minute)
PAGE_TIMEOUT_MS = 180_000

# how long a console process may take to come up before it counts as failed to start: a
# readiness bound, not a timing check (serve imports, builds the scenario and starts two
# processes: seconds idle, over a minute measured on a machine with four busy processes)
STARTUP_TIMEOUT_S = 180.0


def chromium_path() -> str:
    return shutil.which("chromium") or "/usr/bin/chromium"


def _ephemeral_low() -> int:
    """The lowest port the kernel hands out to outbound connections (Linux's range)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default


def free_ports(n: int, avoid: Sequence[int] = ()) -> list[int]:
    """``n`` distinct free loopback ports, none of ``avoid`` (ports drawn earlier that nothing
    has bound yet). Each is held until all are drawn: drawn one at a time and released, the
    kernel may hand out the same port twice (a CI run got serve's web and viser ports equal).
    They are drawn below the kernel's ephemeral range: a port the kernel gave us and we let go
    of is its to give to the next outbound connection (the other test worker's connection
    floods and polls make thousands), and one was gone between the draw and a started
    process's bind, seconds on a busy machine (a busy run: "the 3-D scene: 127.0.0.1:42359
    is in use")."""
    low, high = 20000, _ephemeral_low()
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    held: list[socket.socket] = []
    ports: list[int] = []
    try:
        while len(ports) < n:
            sock = socket.socket()
            held.append(sock)
            port = rng.randrange(low, high) if high - low > 1000 else 0
            try:
                sock.bind(("127.0.0.1", port))
            except OSError:  # taken: draw another
                continue
            port = sock.getsockname()[1]
            if port not in avoid:  # a port drawn before is still held: its bind fails
                ports.append(port)
        return ports
    finally:
        for sock in held:
            sock.close()


def free_port(avoid: Sequence[int] = ()) -> int:
    return free_ports(1, avoid)[0]


def wait_for(pred: Callable[[], bool], timeout: float = 3.0, poll: float = 0.01) -> bool:
    """Poll ``pred`` until it holds or ``timeout`` [s] passes; its last answer."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(poll)
    return bool(pred())


def _answers(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=1):
            return True
    except OSError:
        return False


@contextmanager
def serve_process(*extra: str) -> Iterator[tuple[subprocess.Popen, str]]:
    """``microneuro serve`` as its own process on free loopback ports; yields (process, the
    page's URL with the token) once the backend answers, and kills it afterwards if the
    caller did not stop it."""
    port, viser_port = free_ports(2)
    token = secrets.token_urlsafe(16)
    root = Path(__file__).resolve().parent.parent.parent
    # --token=T: a random token may start with "-"
    cmd = [sys.executable, "-m", "app.cli", "serve", "--port", str(port), f"--token={token}"]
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
    # all of serve's output, read as it comes (a pipe nobody reads fills and blocks serve):
    # ``proc.printed`` is the text up to its URL line, ``proc.output`` the list of every line
    output: list[str] = []
    url_printed = threading.Event()  # also set when serve's output ends: it exited

    def read_everything() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            output.append(line)
            if url in line:
                url_printed.set()
        url_printed.set()

    threading.Thread(target=read_everything, daemon=True).start()
    try:
        url_printed.wait(STARTUP_TIMEOUT_S)  # serve prints its URL once the web process answers
        up = any(url in line for line in output) and _answers(api_url(url, "config"))
        if not up or proc.poll() is not None:
            raise RuntimeError(f"the console did not come up: {''.join(output)}")
        proc.printed = "".join(output)  # type: ignore[attr-defined]
        proc.output = output  # type: ignore[attr-defined]
        yield proc, url
    finally:  # serve stops its web process and controller; killed, the kernel stops them
        stop_process(proc)


def _cli(*words: str, env: dict[str, str] | None = None, **popen: Any) -> subprocess.Popen:
    """``microneuro WORDS`` from this checkout, with ``env`` added to our environment."""
    root = Path(__file__).resolve().parent.parent.parent
    return subprocess.Popen(
        [sys.executable, "-m", "app.cli", *words],
        cwd=root,
        env={**os.environ, "PYTHONPATH": str(root), **(env or {})},
        **popen,
    )


@contextmanager
def controller_process(ipc_dir: Path, *extra: str) -> Iterator[subprocess.Popen]:
    """``microneuro controller`` alone (headless) on ``ipc_dir``; yields once it is ready."""
    proc = _cli("controller", "--ipc", str(ipc_dir), *extra, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.startswith("controller ready"):
                break
        else:
            raise RuntimeError(f"the controller did not come up (exit code {proc.wait()})")
        threading.Thread(target=proc.stdout.read, daemon=True).start()  # never fills the pipe
        yield proc
    finally:
        stop_process(proc)


def launch_web_process(ipc_dir: Path, port: int, token: str, *extra: str) -> subprocess.Popen:
    """``microneuro web`` attached to the controller on ``ipc_dir``, not waited for: it waits
    for the controller's answer on its IPC, so both may start at once, as ``serve`` starts
    them (the rig is up in the longer of the two start-ups, not in their sum)."""
    return _cli(
        "web",
        "--ipc",
        str(ipc_dir),
        "--port",
        str(port),
        f"--token={token}",  # a random token may start with "-"
        "--viser-port",
        str(free_port(avoid=(port,))),
        *extra,
        env={CONTROLLER_WAIT_ENV: str(STARTUP_TIMEOUT_S)},  # a controller slow to start
    )


def wait_for_web_process(proc: subprocess.Popen, port: int, token: str) -> subprocess.Popen:
    """Returns ``proc`` once it answers on ``port``; stops it if it exits or never does."""
    url = f"http://127.0.0.1:{port}/?token={token}"
    answers = lambda: _answers(api_url(url, "config")) or proc.poll() is not None  # noqa: E731
    if not wait_for(answers, STARTUP_TIMEOUT_S, 0.1) or proc.poll() is not None:
        stop_process(proc)
        raise RuntimeError("the web process did not come up")
    return proc


def start_web_process(ipc_dir: Path, port: int, token: str, *extra: str) -> subprocess.Popen:
    """``microneuro web`` attached to the controller on ``ipc_dir``; returns once it answers."""
    return wait_for_web_process(launch_web_process(ipc_dir, port, token, *extra), port, token)


def api_url(page_url: str, route: str) -> str:
    """``http://host:port/api/<route>?token=...`` from the page's URL."""
    base, _, query = page_url.partition("?")
    return f"{base}api/{route}?{query}"


def get_json(url: str, timeout_s: float = 10.0) -> Any:
    """GET ``url`` and parse its JSON body (an HTTP error status raises)."""
    with urllib.request.urlopen(url, timeout=timeout_s) as r:
        return json.loads(r.read())


def post_command(
    page_url: str, body: bytes, timeout_s: float = 10.0, **headers: str
) -> tuple[int, Any]:
    """POST ``body`` to ``/api/command`` of the page's console: the status and the parsed
    JSON reply, an error status's included (its ``detail`` says why)."""
    req = urllib.request.Request(
        api_url(page_url, "command"), body, {"content-type": "application/json", **headers}
    )
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


def local_app(
    loop: ControlLoop,
    token: str,
    recording: Recording | None = None,
    replays: Replays | None = None,
    **options: Any,
) -> FastAPI:
    """The backend over a ``LocalLink``: the controller's parts in this process (tests; it
    answers to starlette's TestClient, whose requests say ``Host: testserver``)."""
    link = LocalLink(loop, recording)
    options.setdefault("hosts", {"testserver"})
    return create_app(link, token, loop.config, replays=replays, **options)


def local_dispatcher(
    loop: ControlLoop, recording: Recording | None = None, replays: Replays | None = None
) -> Dispatcher:
    return Dispatcher(LocalLink(loop, recording), replays, loop.config)


@contextmanager
def serving(
    loop: ControlLoop,
    start_loop: bool = True,
    recording: Recording | None = None,
    replays: Replays | None = None,
    scene: SceneUpstream | None = None,
) -> Iterator[str]:
    """The backend for ``loop`` on 127.0.0.1:<free port>; yields the page's URL (with the
    access token: ``api_url(url, "state")`` builds the others). ``scene``: the 3-D scene
    the page embeds (through ``/viser/<token>/``)."""
    import uvicorn

    port = free_port()
    token = make_token(16)
    app = local_app(
        loop,
        token,
        recording,
        replays,
        scene=scene,
        origins=default_origins("127.0.0.1", port),
    )
    options = uvicorn_options(loop.config)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, **options))
    thread = threading.Thread(target=server.run, daemon=True)
    if start_loop:
        loop.start()
    thread.start()
    for _ in range(200):
        if server.started:
            break
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}/?token={token}"
    finally:
        server.should_exit = True
        thread.join(timeout=5)
        if start_loop:
            loop.stop()

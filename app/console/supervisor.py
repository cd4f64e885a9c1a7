"""``microneuro serve``'s supervisor: starts the controller and the web process, restarts a
web process that dies, reports a controller that dies, stops both on Ctrl-C / SIGTERM."""

from __future__ import annotations

import argparse
import collections
import ctypes
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path
from typing import IO, TextIO

from app.commands import console_args
from app.commands.web import WEB_ARGS
from app.console.access import check_port_free, make_token
from app.console.config import load_console_config

# the contract with the children (they import it from here; this module imports neither)
READY = "controller ready"  # the line the controller prints once its loop runs
TOKEN_ENV = "MICRONEURO_TOKEN"  # how `serve` hands the token over (not on the command line)
# how long a web process started beside its controller waits for it [s] (by hand: 30 s)
CONTROLLER_WAIT_ENV = "MICRONEURO_CONTROLLER_WAIT_S"
PR_SET_PDEATHSIG = 1  # prctl(2): the signal a child gets when its parent dies
START_TIMEOUT_S = 120.0  # the controller's start-up (meshes, renderer, first frames)
POLL_S = 0.2


def stop_process(proc: subprocess.Popen, timeout_s: float = 15.0, name: str = "") -> None:
    """SIGTERM (a controller closes its session file), then SIGKILL if it does not stop
    within ``timeout_s`` (said on stderr when ``name`` is given)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            if name:
                print(f"the {name} did not stop within {timeout_s:g} s: killed", file=sys.stderr)
            proc.kill()
            proc.wait(timeout=10)


def _die_with_parent() -> None:
    """In the child, before exec: SIGTERM when the supervisor dies, however it dies (kill -9
    included), so that no controller outlives its `serve` and keeps a robot (and the CPU)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: the child outlives a killed supervisor
        pass


class HeldOutput:
    """A child's output held back until ``release`` (then shown, the held lines first), or
    dropped with the child by ``drop``."""

    def __init__(self) -> None:
        self._decided = threading.Event()
        self._dropped = False

    def release(self) -> None:
        self._decided.set()

    def drop(self, proc: subprocess.Popen) -> None:
        self._dropped = True
        self._decided.set()
        proc.kill()
        proc.wait()

    def passes(self) -> bool:
        self._decided.wait()
        return not self._dropped


def _relay(
    stream: IO[str] | None, out: TextIO = sys.stdout, held: HeldOutput | None = None
) -> None:
    """A child's output, line by line, onto ours."""
    assert stream is not None
    for line in stream:
        if held is None or held.passes():
            print(line.rstrip(), file=out, flush=True)


class StartupFailed(Exception):
    """A child exited during start-up; it printed its own one-line reason."""

    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


class Supervisor:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.config = load_console_config(args.console_config)  # a bad file fails here, once
        console_args.cameras(args.camera)
        self._own_ipc = args.ipc is None
        self.ipc = args.ipc or tempfile.mkdtemp(prefix="microneuro-")
        self.token = args.token or make_token(self.config.access.token_bytes)
        self._stop = threading.Event()
        self._restarts: collections.deque[float] = collections.deque()
        self._web_relays: list[threading.Thread] = []  # the web process's output onto ours

    def _command(self, name: str, specs: list) -> list[str]:
        words = console_args.forward(self.args, specs)
        return [sys.executable, "-m", "app.cli", name, "--ipc", self.ipc, *words]

    def _env(self) -> dict[str, str]:
        root = str(Path(__file__).resolve().parent.parent.parent)
        path = os.environ.get("PYTHONPATH")
        return {
            **os.environ,
            TOKEN_ENV: self.token,
            CONTROLLER_WAIT_ENV: str(START_TIMEOUT_S),
            "PYTHONPATH": f"{root}:{path}" if path else root,
        }

    def _spawn(self, command: list[str], **pipes: int) -> subprocess.Popen:
        """A child in a session (so an autogroup) of its own: its raised autogroup nice then
        lifts the console alone, not everything else started from this terminal."""
        return subprocess.Popen(
            command,
            env=self._env(),
            preexec_fn=_die_with_parent,
            start_new_session=True,
            text=True,
            **pipes,
        )

    def launch_controller(self) -> subprocess.Popen:
        specs = console_args.WORLD_ARGS + console_args.CONTROLLER_ARGS
        return self._spawn(self._command("controller", specs), stdout=subprocess.PIPE)

    def wait_for_controller(self, proc: subprocess.Popen) -> None:
        """Until ``proc`` prints its ready line (its stdout relayed from then on)."""
        end = time.monotonic() + START_TIMEOUT_S
        assert proc.stdout is not None
        while time.monotonic() < end:
            line = proc.stdout.readline()
            if not line:  # it exited: its one error line went to stderr already
                raise StartupFailed(proc.wait() or 1)
            print(line.rstrip(), flush=True)
            if line.startswith(READY):
                threading.Thread(target=_relay, args=(proc.stdout,), daemon=True).start()
                return
        proc.kill()
        raise ValueError(f"the controller did not become ready within {START_TIMEOUT_S:.0f} s")

    def start_web(self, held: HeldOutput | None = None) -> subprocess.Popen:
        """The web process; its output is held back by ``held`` (None: shown at once), so
        that a start that fails on the controller's side says it once."""
        sim = all(v == "sim" for v in console_args.cameras(self.args.camera).values())
        words = ["--scene-images", "on" if sim else "off"]
        proc = self._spawn(
            self._command("web", console_args.WORLD_ARGS + WEB_ARGS[:-1]) + words,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        self._web_relays = [
            threading.Thread(target=_relay, args=(stream, out, held), daemon=True)
            for stream, out in ((proc.stdout, sys.stdout), (proc.stderr, sys.stderr))
        ]
        for relay in self._web_relays:
            relay.start()
        return proc

    def _may_restart(self) -> bool:
        now = time.monotonic()
        while self._restarts and now - self._restarts[0] > 60.0:
            self._restarts.popleft()
        if len(self._restarts) >= self.config.link.web_restarts_per_minute:
            return False
        self._restarts.append(now)
        return True

    def _wait_for_web(self, web: subprocess.Popen) -> None:
        """Until the web process answers on its port (its one error line, if it exits)."""
        a = self.args
        url = f"http://{a.host}:{a.port}/api/config?token={self.token}"
        end = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < end and not self._stop.is_set():
            if web.poll() is not None:
                raise StartupFailed(web.returncode or 1)
            try:
                with urllib.request.urlopen(url, timeout=1):
                    return
            except OSError:
                time.sleep(POLL_S / 4)
        if not self._stop.is_set():  # stopped meanwhile (Ctrl-C): an ordinary shutdown
            raise ValueError(f"the web process did not answer within {START_TIMEOUT_S:.0f} s")

    def _stop_controller(self, controller: subprocess.Popen) -> None:
        stop_process(controller, self.config.link.controller_stop_s, "controller")

    def _stop_all(self, web: subprocess.Popen, controller: subprocess.Popen) -> None:
        """The pages first, then the robot's side; each within its bound (console.toml)."""
        stop_process(web, self.config.link.web_stop_s, "web process")
        self._stop_controller(controller)

    def run(self) -> int:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self._stop.set())
        a = self.args  # taken ports fail here, before anything starts or any URL is printed
        check_port_free(a.host, a.port, "the console", "--port")
        check_port_free("127.0.0.1", a.viser_port, "the 3-D scene", "--viser-port")
        # both start at once (the web process waits for the controller's answer on its IPC):
        # the console is up in the longer of the two start-ups, not in their sum
        controller = self.launch_controller()
        held = HeldOutput()
        web = self.start_web(held)
        try:
            self.wait_for_controller(controller)
        except StartupFailed as failed:
            held.drop(web)  # the controller said what failed, once
            return failed.code
        except ValueError:
            held.drop(web)
            raise
        held.release()
        try:
            self._wait_for_web(web)
        except StartupFailed as failed:
            for relay in self._web_relays:  # its one line is said before serve exits
                relay.join(timeout=5.0)
            self._stop_controller(controller)
            return failed.code
        if self._stop.is_set():
            self._stop_all(web, controller)
            return 0
        print(
            f"MicroNeuro Console: open http://{a.host}:{a.port}/?token={self.token}  "
            f"(controller pid {controller.pid}, web pid {web.pid})",
            flush=True,
        )
        controller_reported = False
        try:
            while not self._stop.wait(POLL_S):
                if controller.poll() is not None and not controller_reported:
                    print(
                        f"controller down (exit code {controller.returncode}): nothing is "
                        "commanded; restart `microneuro serve` to control the robot again",
                        file=sys.stderr,
                        flush=True,
                    )
                    controller_reported = True
                if web.poll() is not None:
                    if not self._may_restart():
                        print("the web process keeps dying: stopping", file=sys.stderr)
                        return 1
                    print(f"web process exited ({web.returncode}): restarting", file=sys.stderr)
                    web = self.start_web()
        finally:
            self._stop_all(web, controller)
            if self._own_ipc:
                shutil.rmtree(self.ipc, ignore_errors=True)
        return 0 if controller.returncode in (0, None, -signal.SIGTERM) else 1

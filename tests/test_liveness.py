"""Whether the web process is alive, as the controller judges it: the heartbeat's send time
(app/console/ipc_server.py) and the process's state and pending signals
(app/console/liveness.py). The watchdog that acts on them: tests/test_watchdogs.py."""

from __future__ import annotations

import json
import os
import time

from app.console.config import load_console_config
from app.console.harness import wait_for
from app.console.ipc_server import ControllerServer


def test_the_web_process_is_alive_when_its_heartbeat_was_sent_not_when_it_was_read() -> None:
    """A controller thread slow to read a heartbeat (a busy machine, the GIL) must not make a
    killed web process look alive for longer: the beat carries its CLOCK_MONOTONIC send time.
    A time from the future is taken as now; a missing, foreign or non-finite one changes
    nothing."""
    link = load_console_config().link
    server = ControllerServer(None, None, None, None, link, None, web="web-a")  # type: ignore[arg-type]
    start = server.last_heartbeat
    sent = time.monotonic()
    server._heartbeat(json.dumps({"web": "web-a", "sent": sent}).encode())
    assert server.last_heartbeat == sent  # read later than sent: the send time counts
    server._heartbeat(json.dumps({"web": "web-a", "sent": sent - 5.0}).encode())
    assert server.last_heartbeat == sent  # an old beat read late never moves it back
    server._heartbeat(json.dumps({"web": "web-b", "sent": sent + 0.001}).encode())
    assert server.last_heartbeat == sent  # only the attached web process keeps it alive
    before_future = time.monotonic()
    server._heartbeat(json.dumps({"web": "web-a", "sent": sent + 1e6}).encode())
    assert before_future <= server.last_heartbeat <= time.monotonic()  # clamped to now
    alive = server.last_heartbeat
    bad = [b"{}", b'{"web": "web-a"}', b'{"web": "web-a", "sent": "soon"}', b"\xff"]
    for data in [*bad, b'{"web": "web-a", "sent": NaN}']:
        server._heartbeat(data)
    assert server.last_heartbeat == alive and server.bad_requests == len(bad)
    assert start <= alive


def test_a_process_runs_until_it_is_stopped_killed_or_gone() -> None:
    """liveness.process_running: this process runs; a child stopped (SIGSTOP) does not, nor a
    killed one before it is reaped (a zombie), nor after; an unknown pid is taken as dead.
    Each signal counts from the moment ``kill`` returns (pending), not once the child has
    acted on it, which on a busy machine took it up to 20 ms."""
    import signal
    import subprocess
    import sys

    from app.console.liveness import process_running

    assert process_running(os.getpid())
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert process_running(child.pid)
        os.kill(child.pid, signal.SIGSTOP)
        assert not process_running(child.pid)  # at once: pending, or stopped
        os.kill(child.pid, signal.SIGCONT)
        assert wait_for(lambda: process_running(child.pid), 10)
        os.kill(child.pid, signal.SIGKILL)
        assert not process_running(child.pid)  # at once: pending, dying or a zombie
    finally:
        child.kill()
        child.wait()
    assert not process_running(child.pid)  # reaped: gone
    assert not process_running(None) and not process_running(0) and not process_running(-1)

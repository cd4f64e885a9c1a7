"""The controller under load from the web side, across the process boundary: token-less
bodies of 10-20 MB while the robot, on the TCP bridge, is in TELEOP (0 deadlines missed, no
E-STOP), and `perf --serve` with page-like clients for a moment."""

from __future__ import annotations

import os
import secrets
import threading
import urllib.error
import urllib.request
from pathlib import Path

import pytest
from helpers import late_ticks_text
from process_rig import (
    LINK,
    ask,
    mode_of,
    page_socket,
    stopped_at_the_end,
    thread_scheduling,
    trail,
)

from app.console.harness import (
    controller_process,
    free_port,
    launch_web_process,
    wait_for,
    wait_for_web_process,
)
from app.console.ipc import Endpoints
from app.console.ipc_client import RemoteLink
from app.console.supervisor import stop_process

pytestmark = pytest.mark.long_file(busy_s=40)  # serve, a robot bridge and a controller per test


def _post_raw(url: str, body: bytes) -> int:
    """A token-less POST of ``body`` to /api/command; the status code (0: connection cut)."""
    base = url.partition("?")[0]
    req = urllib.request.Request(
        f"{base}api/command", body, {"Content-Type": "application/json"}, method="POST"
    )
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status
    except urllib.error.HTTPError as err:
        return err.code
    except (ConnectionError, urllib.error.URLError):
        return 0


def _real_time_allowed() -> bool:
    """Whether this process may take SCHED_FIFO (root or CAP_SYS_NICE): tried on a thread
    that ends at once, so the test's own threads keep their policy."""
    allowed: list[bool] = []

    def attempt() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            allowed.append(True)
        except OSError:
            allowed.append(False)

    trial = threading.Thread(target=attempt)
    trial.start()
    trial.join()
    return allowed[0]


def test_huge_token_less_bodies_cost_the_controller_nothing(tmp_path: Path) -> None:
    """The issue's reproduction, with the robot on the TCP bridge in TELEOP: 10 MB and 20 MB
    of JSON without a token. Refused from the headers (never read), 0 missed deadlines, no
    E-STOP, no HOLD."""
    from app.console.harness import _cli

    robot_port = free_port()
    robot = _cli("virtual-robot", "--port", str(robot_port))
    ipc = tmp_path / "ipc"
    try:
        assert wait_for(lambda: _connectable(robot_port), 30)
        # the simulated robot runs as a robot's own controller would, ahead of the machine's
        # other work: at normal priority beside two hogs its state came 115-124 ms late
        if _real_time_allowed():
            policies = {policy for policy, _ in thread_scheduling(robot.pid).values()}
            assert policies == {os.SCHED_FIFO}
        # one teleop command puts it in TELEOP; the deadman's own return to HOLD (input stale
        # for 0.75 s) is pushed past the test, which is about the attack, not the deadman
        slow_release = tmp_path / "slow_release.toml"
        slow_release.write_text("[watchdogs]\nteleop_release_hold_s = 600.0\n")
        extra = ("--scenario", "static", "--robot", f"tcp://127.0.0.1:{robot_port}")
        extra += ("--console-config", str(slow_release))
        port, token = free_port(), secrets.token_urlsafe(12)
        web = launch_web_process(ipc, port, token, "--scenario", "static")  # both at once
        with stopped_at_the_end(web), controller_process(ipc, *extra):
            observer = RemoteLink(Endpoints(ipc), LINK, observer=True)
            url = f"http://127.0.0.1:{port}/?token={token}"
            try:
                wait_for_web_process(web, port, token)
                with page_socket(url) as ws:
                    assert ask(ws, {"type": "lease_claim"})["type"] == "ack"
                    teleop = {"type": "teleop", "insertion": 0.1, "deadman": True}
                    assert ask(ws, teleop)["type"] == "ack"
                    assert wait_for(lambda: mode_of(observer) == "TELEOP", 5), trail(observer)
                    before = observer.health()
                    for n in (10, 20):  # megabytes
                        body = (
                            b'{"type":"path","points":['
                            + b",".join([b"[1.5,2.5]"] * (n * 10**5))
                            + b"]}"
                        )
                        assert _post_raw(url, body) in (401, 0)
                    ticks = observer.health()["ticks"]
                    assert wait_for(lambda: observer.health()["ticks"] > ticks + 5, 5)
                    after = observer.health()
                    assert mode_of(observer) == "TELEOP", trail(observer)
            finally:
                observer.close()
                stop_process(web)
        # a miss during which the hypervisor took the CPU (missed_host) is not the attack's
        ours = [h["missed"] - h["missed_host"] for h in (before, after)]
        if ours[1] != ours[0]:
            late = late_ticks_text(after["late_recent"], before["ticks"])
            pytest.fail(f"{ours[1] - ours[0]} deadlines missed during the attack:\n{late}")
        assert after["ticks"] > before["ticks"]
    finally:
        stop_process(robot)


def _connectable(port: int) -> bool:
    import socket

    try:
        socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
        return True
    except OSError:
        return False


def test_perf_serve_with_page_like_clients_runs_end_to_end_for_a_moment() -> None:
    """``perf --serve --ws-clients``'s plumbing: serve as deployed, clients that read and ack
    frames; its numbers are for the benchmark, not for a test."""
    from app.perf.ws_clients import ws_clients_benchmark

    res = ws_clients_benchmark(clients=3, seconds=3.0)
    assert res["loop_hz"] > 0 and res["clients_failed"] == 0 and res["internal_errors"] == 0
    assert res["frames_per_s_per_client"] > 0 and res["telemetry_per_s_per_client"] > 0

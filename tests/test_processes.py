"""The controller and the web process across their boundary: the web process killed or frozen
in TELEOP and SERVO (HOLD within 3 controller cycles, recording intact), restarted and
reattached, the controller killed ("controller down", nothing commanded). Each test starts its
own processes on free loopback ports and a private IPC directory, and stops them.

Cycles are counted in the controller's period: CLOCK_MONOTONIC is one clock for every process
on the machine, so the controller's audit time of its HOLD and the test's time of the kill
compare directly."""

from __future__ import annotations

import json
import os
import secrets
import signal
import time
from pathlib import Path

import pytest
from helpers import get_json
from process_rig import (
    LINK,
    ask,
    mode_of,
    page_socket,
    stopped_at_the_end,
    thread_scheduling,
    trail,
)
from websockets.sync.client import ClientConnection

from app.console.harness import (
    api_url,
    controller_process,
    free_port,
    launch_web_process,
    post_command,
    start_web_process,
    wait_for,
    wait_for_web_process,
)
from app.console.ipc import Endpoints
from app.console.ipc_client import RemoteLink
from sessions.reader import load, recover, verify

pytestmark = pytest.mark.long_file(busy_s=60)  # a controller and a web process per test


@pytest.fixture()
def rig(tmp_path: Path):
    """A recording controller, its web process, and an observer link (the test's own view)."""
    ipc = tmp_path / "ipc"
    port, token = free_port(), secrets.token_urlsafe(12)
    web = launch_web_process(ipc, port, token, "--scenario", "static")  # both start at once
    with (
        stopped_at_the_end(web),
        controller_process(
            ipc, "--scenario", "static", "--record", "--sessions-dir", str(tmp_path)
        ) as controller,
    ):
        wait_for_web_process(web, port, token)
        observer = RemoteLink(Endpoints(ipc), LINK, observer=True)
        rig = {
            "controller": controller,
            "web": web,
            "observer": observer,
            "ipc": ipc,
            "port": port,
            "token": token,
            "dir": tmp_path,
            "url": f"http://127.0.0.1:{port}/?token={token}",
        }
        try:
            yield rig
        finally:
            observer.close()
            web = rig["web"]  # a test may have replaced it with a restarted one
            if web.poll() is None:
                os.kill(web.pid, signal.SIGCONT)
                web.terminate()
                web.wait(timeout=15)


def _holds(observer: RemoteLink, after: float) -> list[dict]:
    """The audit trail's transitions to HOLD since ``after``, oldest first."""
    return [
        e
        for e in observer.audit_tail(200)
        if e["kind"] == "mode" and "-> HOLD" in e["text"] and e["t"] >= after
    ]


def _hold_entry(observer: RemoteLink, after: float) -> dict | None:
    holds = _holds(observer, after)
    return holds[0] if holds else None


def _paused_for_the_camera(observer: RemoteLink, after: float) -> bool:
    """The newest HOLD since ``after`` was the camera watchdog's."""
    holds = _holds(observer, after)
    return bool(holds) and "camera frame" in holds[-1]["text"]


def _servo_a_tag(ws: ClientConnection, observer: RemoteLink, clicks: int = 5) -> None:
    """Click the first tag until the controller is in SERVO. Three late camera frames in a row
    pause SERVO (servo.toml ``camera_stale_max``: the camera watchdog, by design), and the
    simulated camera's renderer, below the loop's priority, may be late that long on a busy
    machine: the surgeon clicks again, and so does this. Any other pause fails, with the
    audit trail."""
    assert wait_for(lambda: len(observer.snapshot().telemetry.get("detections") or []), 10)
    for _ in range(clicks):
        clicked = time.monotonic()
        tag = observer.snapshot().telemetry["detections"][0]
        click = {"type": "click", "x": tag["centre"][0], "y": tag["centre"][1]}
        assert ask(ws, click)["type"] == "ack"

        def servoing_or_paused(t: float = clicked) -> bool:
            return mode_of(observer) == "SERVO" or _paused_for_the_camera(observer, t)

        assert wait_for(servoing_or_paused, 5), trail(observer)
        if mode_of(observer) == "SERVO":
            return
    raise AssertionError(f"{clicks} clicks, each paused by a late camera frame: {trail(observer)}")


def _cycles_to_hold(rig: dict, sig: signal.Signals, mode: str) -> tuple[int, dict] | None:
    """The controller's own ticks that started after the fault, up to and including the one
    that went to HOLD (counted in the ticks it published, so a controller slowed by a busy
    machine is judged in its cycles, not in seconds; a tick already under way when the signal
    landed is not one of them: each snapshot carries its tick's CLOCK_MONOTONIC start).
    None, and no fault, if the controller left ``mode`` before the fault (a camera pause)."""
    observer = rig["observer"]
    seen: list[tuple[int, float, str | None]] = []  # (tick count, its start, mode) per snapshot

    def note() -> None:
        health = observer.health()
        seen.append((health["ticks"], health["tick_started_at"], mode_of(observer)))

    observer.on_publish.append(note)
    assert wait_for(lambda: len(seen) >= 2, 5)
    if seen[-1][2] != mode:
        observer.on_publish.remove(note)
        return None
    # the fault's time: when the signal was certainly pending. Read before the kill, a test
    # process preempted between the two (beside two CPU-bound processes and another test)
    # counted ticks the web process still beat through: 4 cycles once, for the controller's 3
    os.kill(rig["web"].pid, sig)
    t_fault = time.monotonic()
    assert wait_for(lambda: any(mode == "HOLD" for *_, mode in seen[-3:]), 5)
    entry = _hold_entry(observer, t_fault)
    assert entry is not None, trail(observer)
    ticks_at_fault = max(ticks for ticks, started, _ in seen if started <= t_fault)
    held = (ticks for ticks, _, mode in seen if ticks > ticks_at_fault and mode == "HOLD")
    ticks_at_hold = next(held)
    return ticks_at_hold - ticks_at_fault, entry


def test_every_controller_thread_is_real_time_and_none_above_the_loop(rig) -> None:
    """Under the GIL a normal-priority thread that an ordinary process preempts while it holds
    the GIL stalls the loop (realtime.py): every thread of the controller, ZMQ's and the
    native libraries' included, runs SCHED_FIFO, and the loop's is the highest."""
    assert wait_for(lambda: "scheduling" in rig["observer"].health(), 5)
    health = rig["observer"].health()
    if not health["scheduling"].startswith("SCHED_FIFO"):
        pytest.skip(f"real-time scheduling is not allowed here: {health['scheduling']}")
    policies = thread_scheduling(rig["controller"].pid)
    assert {policy for policy, _ in policies.values()} == {os.SCHED_FIFO}, policies
    loop_priority = int(health["scheduling"].split(",")[0].split()[-1])
    assert max(priority for _, priority in policies.values()) == loop_priority
    assert sum(priority == loop_priority for _, priority in policies.values()) == 1


def test_the_controller_s_pages_stay_in_ram(rig) -> None:
    """mlockall (realtime.py): a tick never waits on the disk for a page the kernel evicted.
    Every mapping is locked, those made after the start included (MCL_FUTURE)."""
    import resource

    if os.geteuid() != 0 and resource.getrlimit(resource.RLIMIT_MEMLOCK)[0] != -1:
        pytest.skip("locking memory needs root or an unlimited RLIMIT_MEMLOCK here")
    status = Path(f"/proc/{rig['controller'].pid}/status").read_text()
    kb = {
        k: int(v.split()[0])
        for k, v in (ln.split(":") for ln in status.splitlines())
        if k in ("VmSize", "VmLck")
    }
    assert kb["VmLck"] > 0.9 * kb["VmSize"], kb


@pytest.mark.parametrize("mode", ["TELEOP", "SERVO"])
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGSTOP], ids=["kill-9", "SIGSTOP"])
def test_a_dead_or_frozen_web_process_holds_the_robot_within_3_cycles(rig, mode, sig) -> None:
    with page_socket(rig["url"]) as ws:
        assert ask(ws, {"type": "lease_claim"})["type"] == "ack"
        faulted = None
        for _ in range(5):  # again only if a camera pause ended SERVO before the fault
            attempt = time.monotonic()
            if mode == "TELEOP":
                teleop = {"type": "teleop", "insertion": 0.2, "deadman": True}
                assert ask(ws, teleop)["type"] == "ack"
                assert wait_for(lambda: mode_of(rig["observer"]) == mode, 5), trail(rig["observer"])
            else:
                _servo_a_tag(ws, rig["observer"])  # returns in SERVO
            faulted = _cycles_to_hold(rig, sig, mode)
            if faulted is not None:
                break
            assert mode == "SERVO" and _paused_for_the_camera(rig["observer"], attempt)
        assert faulted is not None, trail(rig["observer"])
        cycles, entry = faulted
        assert cycles <= 3, entry
        assert "web process silent" in entry["text"]
        setpoint = rig["observer"].snapshot().telemetry["q"]
        if sig == signal.SIGSTOP:  # thawed, it changes nothing: the robot does not move
            os.kill(rig["web"].pid, signal.SIGCONT)
            ticks = rig["observer"].health()["ticks"]
            assert wait_for(lambda: rig["observer"].health()["ticks"] > ticks + 15, 5)
            assert mode_of(rig["observer"]) == "HOLD"
            assert rig["observer"].snapshot().telemetry["q"] == pytest.approx(setpoint, abs=2e-5)
    # the recording went on: the controller closes it on SIGTERM, with the alarm in it
    rig["controller"].terminate()
    rig["controller"].wait(timeout=20)
    (path,) = rig["dir"].glob("*.mcap")
    assert verify(path) == []
    logs = [m["message"] for _, m in load(path, "/events")]
    assert any("web process silent" in m for m in logs), logs[-5:]


def test_a_restarted_web_process_reattaches_and_the_robot_never_moves(rig) -> None:
    observer = rig["observer"]
    with page_socket(rig["url"]) as ws:
        assert ask(ws, {"type": "lease_claim"})["type"] == "ack"
        assert ask(ws, {"type": "teleop", "insertion": 0.2, "deadman": True})["type"] == "ack"
        assert wait_for(lambda: mode_of(observer) == "TELEOP", 5)
        rig["web"].kill()
        rig["web"].wait(timeout=10)
    assert wait_for(lambda: mode_of(observer) == "HOLD", 5)
    q = observer.snapshot().telemetry["q"]
    rig["web"] = start_web_process(rig["ipc"], rig["port"], rig["token"], "--scenario", "static")
    health = get_json(api_url(rig["url"], "health"))
    assert health["controller_up"] and health["web_link"] == "alive"
    assert health["controller_pid"] == rig["controller"].pid
    state = get_json(api_url(rig["url"], "state"))
    assert state["mode"] == "HOLD" and state["q"] == pytest.approx(q, abs=2e-5)
    with page_socket(rig["url"]) as ws:  # a new page: the old lease is stale, it must claim again
        reply = ask(ws, {"type": "teleop", "insertion": 0.2, "deadman": True})
        assert reply["type"] == "error" and "lease" in reply["error"]
        assert ask(ws, {"type": "lease_claim"})["type"] == "ack"
        assert ask(ws, {"type": "teleop", "insertion": 0.2, "deadman": True})["type"] == "ack"
        assert wait_for(lambda: mode_of(observer) == "TELEOP", 5)


def test_a_killed_controller_shows_on_the_page_and_nothing_is_commanded(rig) -> None:
    with page_socket(rig["url"]) as ws:
        rig["controller"].kill()
        t_kill = time.monotonic()
        while True:  # the page is told at once
            msg = ws.recv(timeout=5)
            if isinstance(msg, str) and json.loads(msg) == {"type": "controller", "up": False}:
                break
        assert time.monotonic() - t_kill < 1.0
        reply = ask(ws, {"type": "estop"})
        assert reply["type"] == "error" and "controller down" in reply["error"]
    health = get_json(api_url(rig["url"], "health"))
    assert health["controller_up"] is False
    status, reply = post_command(rig["url"], b'{"type":"hold"}', timeout_s=5)
    assert status == 409 and "controller down" in reply["detail"]
    # the session file survives a kill -9 of its recorder: recoverable, events inside
    (path,) = rig["dir"].glob("*.mcap")
    out, found = recover(path)
    assert found.messages > 0 and verify(out) == []

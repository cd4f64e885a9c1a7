"""The session file when the controller process that records it is killed (kill -9: at
most the last second lost, recoverable) or stopped (SIGTERM: closed whole)."""

from __future__ import annotations

import os
import signal
import time

from helpers import get_json, serve_process, wait_while_progressing

from app.console.harness import api_url, post_command
from sessions.reader import info, iter_messages, load, recover, verify


def _ticks(url: str) -> int:
    return get_json(api_url(url, "health"), timeout_s=5)["ticks"]


def _run_ticks(url: str, n: int) -> None:
    """Until the controller has ticked ``n`` more times (its cycles, not the test's clock: a
    busy machine takes longer, and the recording holds the same)."""
    target = _ticks(url) + n
    assert wait_while_progressing(lambda: _ticks(url), target), f"stuck at {_ticks(url)} ticks"


def test_kill_9_while_recording_loses_at_most_the_last_second(tmp_path) -> None:
    """The recorder lives in the controller process: kill -9 it."""
    with serve_process("--scenario", "static", "--record", "--sessions-dir", str(tmp_path)) as (
        _,
        url,
    ):
        _run_ticks(url, 60)
        assert post_command(url, b'{"type": "estop"}', timeout_s=5)[0] == 200  # it must survive
        _run_ticks(url, 60)
        pid = get_json(api_url(url, "health"), timeout_s=5)["controller_pid"]
        killed_ns = time.time_ns()
        os.kill(pid, signal.SIGKILL)
    (path,) = tmp_path.glob("*.mcap")
    assert (
        verify(path)[0] in ("no footer: the recording was interrupted",)
        or "damaged" in (verify(path)[0])
    )
    out, found = recover(path)
    assert found.messages > 0 and verify(out) == []
    last = max(ns for _, ns, _ in iter_messages(out, ["/camera/inner/image/compressed"]))
    assert killed_ns - last <= 1.0e9, f"lost {(killed_ns - last) * 1e-9:.2f} s of stream data"
    logs = [m["message"] for _, m in load(out, "/events")]
    assert any("-> ESTOP: E-STOP pressed" in m for m in logs), logs
    assert info(out).counts["/robot/state"] >= 60


def test_sigterm_closes_the_session_file(tmp_path) -> None:
    with serve_process("--scenario", "static", "--record", "--sessions-dir", str(tmp_path)) as (
        proc,
        url,
    ):
        _run_ticks(url, 45)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
    (path,) = tmp_path.glob("*.mcap")
    assert info(path).complete and verify(path) == []
    logs = [m["message"] for _, m in load(path, "/events")]
    assert logs[0].startswith("info: recording started") and logs[-1] == "info: recording stopped"

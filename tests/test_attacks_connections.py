"""Attacks on a running ``microneuro serve`` by connections that never send a request (the
connection cap, the per-address cap, the header deadline; issue #13's point 2), and the log
lines a flood of them would print."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import get_json, wait_while_progressing

from app.console.harness import api_url, serve_process

pytestmark = pytest.mark.long_file(busy_s=60)  # serve started per attack


# 2. connections that never send a request ------------------------------------------------------
def _open_idle(port: int, n: int, source: str | None = None) -> list:
    """``n`` connections without the token: half idle, half with headers never finished
    (from the loopback address ``source``: the whole of 127/8 is this host)."""
    import socket

    idle = []
    for k in range(n):
        bind = None if source is None else (source, 0)
        s = socket.create_connection(("127.0.0.1", port), timeout=10, source_address=bind)
        if k % 2:
            s.sendall(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n")  # never finished
        idle.append(s)
    return idle


def _closed(sockets: list) -> list[bool]:
    """Which of ``sockets`` the server has closed (readable with nothing ever sent back: end
    of file, or a reset), in one poll that does not wait."""
    import select

    poll = select.poll()
    for s in sockets:
        poll.register(s, select.POLLIN | select.POLLERR | select.POLLHUP)
    ready = {fd for fd, _ in poll.poll(0)}
    return [s.fileno() in ready for s in sockets]


# the header deadline in the cap's tests: an hour, so that nothing but the cap closes a
# connection while they wait, however slow the machine (they wait while closes go on)
NO_HEADER_DEADLINE = "header_timeout_s = 3600.0"


def _cap_closed(sockets: list) -> bool:
    """All of ``sockets`` closed by the server, waited for while closes go on."""
    return wait_while_progressing(lambda: sum(_closed(sockets)), len(sockets))


def _open_of(sockets: list) -> str:
    return f"{len(sockets) - sum(_closed(sockets))} of the {len(sockets)} oldest stay open"


def test_idle_connections_over_the_cap_cannot_keep_the_token_holder_out(tmp_path: Path) -> None:
    """The cap closes the oldest connections that sent nothing; the header deadline is an
    hour here, so every close is the cap's doing (no bound on how fast: speed is
    ``microneuro perf``'s to measure)."""
    bounds = tmp_path / "bounds.toml"
    bounds.write_text(f"[access]\n{NO_HEADER_DEADLINE}\nmax_connections = 300\n")
    with serve_process("--scenario", "static", "--console-config", str(bounds)) as (_, url):
        port = int(url.split(":")[2].split("/")[0])
        idle = _open_idle(port, 600)  # twice the cap
        health = get_json(api_url(url, "health"))  # a new connection with the token gets in
        assert health["controller_up"]
        oldest, newest = idle[:250], idle[-250:]
        assert _cap_closed(oldest), _open_of(oldest)
        assert not any(_closed(newest)), "the cap closed more than it needed"
        for s in idle:
            s.close()
        assert get_json(api_url(url, "health"))["internal_errors"] == 0


def test_one_address_cannot_take_the_whole_connection_cap(tmp_path: Path) -> None:
    """Over ``max_per_address`` waiting connections from one address, that address's oldest
    go; another address's are not touched, and the token holder still gets in."""
    bounds = tmp_path / "bounds.toml"
    bounds.write_text(f"[access]\n{NO_HEADER_DEADLINE}\nmax_per_address = 100\n")
    with serve_process("--scenario", "static", "--console-config", str(bounds)) as (_, url):
        port = int(url.split(":")[2].split("/")[0])
        other = _open_idle(port, 50, "127.0.0.3")
        flood = _open_idle(port, 200, "127.0.0.2")
        assert get_json(api_url(url, "health"))["controller_up"]
        assert _cap_closed(flood[:100]), _open_of(flood[:100])
        assert not any(_closed(flood[-100:])), "the cap closed more than it needed"
        assert not any(_closed(other)), "another address's connections were closed"
        for s in other + flood:
            s.close()
        assert get_json(api_url(url, "health"))["internal_errors"] == 0


def test_connections_that_send_no_request_are_closed_at_the_header_deadline(
    tmp_path: Path,
) -> None:
    bounds = tmp_path / "bounds.toml"
    bounds.write_text("[access]\nheader_timeout_s = 1.0\n")
    with serve_process("--scenario", "static", "--console-config", str(bounds)) as (_, url):
        port = int(url.split(":")[2].split("/")[0])
        idle = _open_idle(port, 40)
        assert wait_while_progressing(lambda: sum(_closed(idle)), len(idle)), (
            f"{len(idle) - sum(_closed(idle))} of {len(idle)} still open"
        )
        for s in idle:
            s.close()
        assert get_json(api_url(url, "health"))["internal_errors"] == 0


def test_repeated_log_lines_are_counted_not_printed_each() -> None:
    """#13.2: a flood of the same error prints once, then once per window with its count;
    the filter's memory stays bounded whatever the flood's variety."""
    import logging

    from app.console.log_summary import RepeatSummary

    now = [0.0]
    summary = RepeatSummary(window_s=10.0, max_kinds=8, clock=lambda: now[0])
    printed: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda record: printed.append(record.getMessage())  # type: ignore[method-assign]
    log = logging.getLogger("test.flood")
    log.addHandler(handler)
    log.addFilter(summary)
    log.propagate = False
    try:
        for _ in range(20_000):
            log.error("accept failed: %s", "Too many open files")
        assert printed == ["accept failed: Too many open files"]
        now[0] = 10.5
        log.error("accept failed: %s", "Too many open files")
        assert printed[-1] == (
            "accept failed: Too many open files (and 19999 more like it in the last 10 s)"
        )
        for i in range(100):  # 100 different messages: the filter remembers at most 8 kinds
            log.error(f"peer {i} reset")
        assert len(summary._seen) <= 8 and len(printed) == 102
    finally:
        log.removeHandler(handler)

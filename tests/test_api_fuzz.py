"""Fuzzing the REST API from its OpenAPI schema (schemathesis), and 20,000 random messages
over the WebSocket with the loop running at rate."""

from __future__ import annotations

import contextlib
import json
import random
import time

import pytest
import schemathesis
from helpers import get_json, late_ticks_text
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.console.factory import build_console
from app.console.harness import local_app
from robot.params import load
from servo.scenarios.schema import load_scenario

TOKEN = "fuzz-token"
CONSOLE = build_console(load(), load_scenario("static"))
APP = local_app(CONSOLE.loop, TOKEN, origins=set())
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)


# one test per operation, each with its own node id (`-k "POST /api/command"` runs one,
# `--lf` reruns the one that failed): schemathesis's own parametrize gives all seven the same
# id, and pytest-xdist ran only one of them
OPERATIONS = {op.label: op for op in (result.ok() for result in schema.get_all_operations())}


@pytest.mark.parametrize("label", sorted(OPERATIONS))
@given(data=st.data())
@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
def test_api_conforms_to_its_schema_and_never_errors(label: str, data: st.DataObject) -> None:
    case = data.draw(OPERATIONS[label].as_strategy())
    case.call_and_validate(headers={"X-Token": TOKEN})
    CONSOLE.loop.tick()  # what was accepted is applied; the loop survives it
    assert CONSOLE.loop.mode in ("HOLD", "TELEOP", "SERVO", "ESTOP")


def _random_message(rng: random.Random) -> str:
    """Valid commands, near misses and junk, in roughly equal parts."""
    kind = rng.random()
    types = [
        "estop",
        "reset",
        "hold",
        "click",
        "desired",
        "path",
        "teleop",
        "aux",
        "lease_claim",
        "lease_release",
        "replay_open",
        "record_note",
        "fly",
        "",
    ]
    if kind < 0.35:
        msg = {"type": rng.choice(types[:9])}
        for key in ("x", "y", "insertion", "extension", "speed", "illumination"):
            if rng.random() < 0.4:
                msg[key] = rng.choice([rng.uniform(-2, 2), rng.uniform(-1e4, 1e4), 0, 1])
        if rng.random() < 0.3:
            msg["deadman"] = rng.choice([True, False, 0, "yes"])
        return json.dumps(msg)
    if kind < 0.7:
        junk = rng.choice([float("nan"), float("inf"), None, [], {}, "x" * rng.randint(0, 300)])
        msg = {"type": rng.choice(types), rng.choice(["x", "points", "zz", "type"]): junk}
        return json.dumps(msg)
    raw = bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 200)))
    return raw.decode("latin-1")


MESSAGES = 20_000  # 1,000 a second (33 per loop tick) for 20 s: 600 ticks
# at most this many unanswered at once (a second's worth): the client waits for replies
# rather than queue more than the server has caught up on. Unbounded, a web process slowed
# by two CPU-bound processes beside the suite fell 20 s behind, read the client's pong only
# after the messages queued before it, and closed the link on its own 20 s keepalive timeout
# (1011 "keepalive ping timeout", 2026-12-24): the flood outran the server, which is not what
# this test measures
IN_FLIGHT = 1_000


def test_twenty_thousand_random_messages_with_the_loop_at_rate() -> None:
    """Against ``microneuro serve`` as deployed: the controller in its own process misses
    nothing while the web process validates 1,000 random messages a second. The floor is a
    rate (0.5 % of deadlines), so it is taken over 600 ticks: over 300, a single stall of two
    periods, whatever caused it, already broke it. A miss is named with its parts."""
    from websockets.sync.client import connect

    from app.console.harness import api_url, serve_process

    rng = random.Random(7)
    with serve_process("--scenario", "static") as (_, url):
        base, _, query = url.partition("?")
        ws_url = base.replace("http://", "ws://") + "ws?" + query
        health0 = get_json(api_url(url, "health"))
        replies = 0

        def answered(msg: str | bytes) -> int:
            return int(isinstance(msg, str) and json.loads(msg)["type"] in ("ack", "error"))

        # max_queue=None: the client's reader keeps reading (and answering the server's
        # keepalive pings) while this thread sends, as a page does; with its default 16-frame
        # queue it stopped reading once the replies filled it, and an idle run was closed
        # with 1011 "keepalive ping timeout" before the replies were read. ping_interval=None:
        # the client sends no pings of its own; with a second test run beside it, its 20 s ping
        # timed out behind 20,000 queued replies and the client closed the link ("sent 1011")
        with connect(
            ws_url, origin=base.rstrip("/"), max_size=2**22, max_queue=None, ping_interval=None
        ) as ws:
            t0 = time.monotonic()
            deadline = t0 + 120
            for k in range(MESSAGES):
                while k - replies >= IN_FLIGHT and time.monotonic() < deadline:
                    replies += answered(ws.recv(timeout=10))
                ws.send(_random_message(rng))
                with contextlib.suppress(TimeoutError):  # what has come back meanwhile
                    while True:
                        replies += answered(ws.recv(timeout=0))
                time.sleep(max(0.0, t0 + k * 1e-3 - time.monotonic()))
            deadline = time.monotonic() + 60
            while replies < MESSAGES and time.monotonic() < deadline:
                replies += answered(ws.recv(timeout=10))
        health = get_json(api_url(url, "health"))
        audit = get_json(api_url(url, "audit") + "&n=2000")
    ticks, missed = health["ticks"] - health0["ticks"], health["missed"] - health0["missed"]
    # a tick late while the hypervisor took the machine's CPU for longer than the lateness is
    # the host's (a busy CI run: ticks of 30-60 ms with 30-80 ms stolen), not the web side's
    host = health["missed_host"] - health0["missed_host"]
    assert replies == MESSAGES  # every message answered
    if missed - host > 0.005 * ticks:
        late = late_ticks_text(health["late_recent"], health0["ticks"])
        pytest.fail(
            f"{missed} deadlines missed in {ticks} ticks ({host} while the host stole):\n{late}"
        )
    assert health["internal_errors"] == 0
    assert not [e for e in audit if "internal error" in e["text"]]

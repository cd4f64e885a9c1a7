"""Access: the token, the WebSocket handshake's Origin check, the control lease, rate limits,
the audit trail; a hypothesis state machine over the protocol; schemathesis over the API."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule
from starlette.websockets import WebSocketDisconnect

from app.console.factory import build_console
from app.console.harness import local_app, local_dispatcher
from robot.params import RobotParams, load
from servo.scenarios.schema import load_scenario

TOKEN = "s3cret-token"
ORIGIN = "http://127.0.0.1:8000"


@pytest.fixture()
def console(params: RobotParams):
    return build_console(params, load_scenario("static"))


@pytest.fixture()
def client(console) -> TestClient:
    return TestClient(local_app(console.loop, TOKEN, origins={ORIGIN}))


def _until(ws, kind: str, n: int = 400) -> dict:
    for _ in range(n):
        msg = ws.receive()
        if msg.get("text"):
            data = json.loads(msg["text"])
            if data.get("type") == kind:
                return data
    raise AssertionError(f"no {kind} message")


def test_rest_needs_the_token_but_the_page_shell_does_not(client) -> None:
    assert client.get("/").status_code == 200
    assert client.get("/static/console.js").status_code == 200
    assert client.get("/api/state").status_code == 401
    assert client.get("/api/state?token=wrong").status_code == 401
    assert client.get("/api/state", headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert client.post("/api/command", json={"type": "estop"}).status_code == 401
    assert client.get(f"/api/state?token={TOKEN}").status_code == 200
    assert (
        client.get("/api/config", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200
    )
    assert client.get("/api/sessions", headers={"X-Token": TOKEN}).status_code == 200


@pytest.mark.parametrize(
    ("path", "headers"),
    [
        ("/ws", {"origin": ORIGIN}),  # no token
        ("/ws?token=wrong", {"origin": ORIGIN}),  # wrong token
        (f"/ws?token={TOKEN}", {"origin": "http://evil.example"}),  # cross-site hijacking
    ],
)
def test_websocket_handshake_is_refused_with_1008(client, console, path, headers) -> None:
    with pytest.raises(WebSocketDisconnect) as err:
        with client.websocket_connect(path, headers=headers) as ws:
            ws.receive()
    assert err.value.code == 1008
    assert any("handshake" in e.text for e in console.loop.audit.entries())


def test_websocket_with_token_and_allowed_origin(client, console) -> None:
    with client.websocket_connect(f"/ws?token={TOKEN}", headers={"origin": ORIGIN}) as ws:
        console.loop.tick()
        tel = _until(ws, "telemetry")
        assert tel["lease"] == {"holder": None, "lease": 0, "stale": False, "you": False}


def test_observer_cannot_command_takeover_is_announced(client, console) -> None:
    loop = console.loop
    url, hdr = f"/ws?token={TOKEN}", {"origin": ORIGIN}
    with (
        client.websocket_connect(url, headers=hdr) as a,
        client.websocket_connect(url, headers=hdr) as b,
    ):
        a.send_text('{"type": "lease_claim"}')
        assert _until(a, "ack")["lease"] == 1
        b.send_text('{"type": "teleop", "x": 1, "deadman": true}')
        err = _until(b, "error")
        assert "observer" in err["error"]
        b.send_text('{"type": "lease_claim"}')  # held: not without an explicit takeover
        assert "take over explicitly" in _until(b, "error")["error"]
        b.send_text('{"type": "estop"}')  # E-STOP from anyone
        _until(b, "ack")
        loop.tick()
        assert loop.mode == "ESTOP"
        b.send_text('{"type": "reset"}')  # reset only from the holder
        assert "observer" in _until(b, "error")["error"]
        a.send_text('{"type": "reset"}')
        _until(a, "ack")
        loop.tick()
        assert loop.mode == "HOLD"
        b.send_text('{"type": "lease_claim", "takeover": true}')
        assert _until(b, "ack")["lease"] == 2
        lost = _until(a, "lease_lost")
        assert lost["lease"] == 2 and lost["by"].startswith("client-")
        a.send_text('{"type": "hold"}')
        assert "observer" in _until(a, "error")["error"]
    # b (the holder) disconnected: the lease is stale, the robot holds until re-armed
    lease = client.app.state.dispatcher.link.gate.lease
    assert lease.stale
    loop.tick()
    texts = [e.text for e in loop.audit.entries()]
    assert any("disconnected: the lease is stale" in t for t in texts)
    assert any("took the lease over from client-" in t for t in texts)


def test_rest_observer_is_refused_with_409(client, console) -> None:
    h = {"X-Token": TOKEN}
    assert client.post("/api/command", json={"type": "lease_claim"}, headers=h).status_code == 200
    other = {**h, "X-Client-Id": "someone-else"}
    r = client.post("/api/command", json={"type": "hold"}, headers=other)
    assert r.status_code == 409 and "observer" in r.json()["detail"]
    assert client.post("/api/command", json={"type": "hold"}, headers=h).status_code == 200
    # a REST caller cannot pass itself off as a WebSocket client
    assert client.get("/api/lease", headers={**h, "X-Client-Id": "client-1"}).json()["you"] is False


def test_rate_limit_spares_estop(console) -> None:
    d = local_dispatcher(console.loop)
    c = d.connect()
    d.handle({"type": "lease_claim"}, c)
    replies = [d.handle({"type": "desired", "x": 10, "y": 10}, c) for _ in range(400)]
    limited = [r for r in replies if r["type"] == "error" and "rate limit" in r["error"]]
    assert 200 < len(limited) < 300  # burst 120, then the sustained rate
    assert all(d.handle({"type": "estop"}, c)["type"] == "ack" for _ in range(50))


def test_audit_entries_are_ordered_and_attributed(console) -> None:
    d = local_dispatcher(console.loop)
    c = d.connect()
    d.handle({"type": "hold"}, c)  # refused: no lease
    d.handle({"type": "lease_claim"}, c)
    d.handle({"type": "estop"}, c)
    console.loop.tick()
    d.handle({"type": "bogus"}, c)
    entries = console.loop.audit.entries()
    assert [e.seq for e in entries] == sorted(e.seq for e in entries)
    kinds = [(e.kind, e.client, e.lease) for e in entries]
    assert ("refused", c.id, 0) in kinds and ("lease", c.id, 1) in kinds
    assert ("accepted", c.id, 1) in kinds and ("mode", c.id, 1) in kinds
    assert any(e.kind == "refused" and "invalid message" in e.text for e in entries)


def test_a_page_without_the_lease_holding_a_key_is_audited_once_a_window(params) -> None:
    """An observer's operator holds an arrow key: its page sends teleop 25 times a second and
    each is refused. The audit trail gets the first, then one a window with the count, so a
    second of it cannot push the safety events off the page (seen: a screen of "refused:
    teleop: the lease is stale" lines)."""
    from app.console.clock import SimClock

    loop = build_console(params, load_scenario("static"), clock=SimClock()).loop
    d = local_dispatcher(loop)
    holder, observer = d.connect(), d.connect()
    d.handle({"type": "lease_claim"}, holder)
    teleop = {"type": "teleop", "x": 1.0, "deadman": True}

    def refused() -> list[str]:
        return [
            e.text for e in loop.audit.entries() if e.kind == "refused" and e.client == observer.id
        ]

    replies = [d.handle(teleop, observer) for _ in range(25)]
    assert all(r["type"] == "error" and r["kind"] == "refused" for r in replies)
    why = f"observer: {holder.id} holds the lease"
    assert refused() == [f"teleop: {why}"]
    loop.clock.advance(loop.config.access.refusal_summary_s)
    d.handle(teleop, observer)
    assert refused()[-1] == f"teleop: {why} (and 24 more like it)"
    d.handle({"type": "hold"}, observer)  # another refusal: audited at once
    assert refused()[-1] == f"hold: {why}"


class LeaseProtocol(RuleBasedStateMachine):
    """Clients connect, claim, take over, release, command, E-STOP, reset and disconnect in
    any order; the loop ticks after every step."""

    def __init__(self) -> None:
        super().__init__()
        self.console = build_console(PARAMS, load_scenario("static"))
        self.loop = self.console.loop
        self.d = local_dispatcher(self.loop)
        self.clients = []
        self.estopped = False
        self.sent = 0  # setpoints sent to the driver
        driver, command = self.loop.driver, self.loop.driver.command

        def counted(q: np.ndarray) -> None:
            self.sent += 1
            command(q)

        driver.command = counted

    def _tick(self) -> None:
        lease = self.d.link.gate.lease
        unleased = lease.holder is None or lease.stale
        sent = self.sent
        self.loop.tick()
        if unleased:  # no motion without a lease: no setpoint went to the robot this tick
            assert self.sent == sent
        if self.estopped:
            assert self.loop.mode == "ESTOP"  # latched until a reset by the holder

    @rule()
    def connect(self) -> None:
        if len(self.clients) < 4:
            self.clients.append(self.d.connect())
        self._tick()

    @precondition(lambda self: self.clients)
    @rule(k=st.integers(0, 3), takeover=st.booleans())
    def claim(self, k: int, takeover: bool) -> None:
        self.d.handle(
            {"type": "lease_claim", "takeover": takeover}, self.clients[k % len(self.clients)]
        )
        self._tick()

    @precondition(lambda self: self.clients)
    @rule(k=st.integers(0, 3))
    def release(self, k: int) -> None:
        self.d.handle({"type": "lease_release"}, self.clients[k % len(self.clients)])
        self._tick()

    @precondition(lambda self: self.clients)
    @rule(
        k=st.integers(0, 3),
        cmd=st.sampled_from(
            [
                {"type": "teleop", "x": 1.0, "y": -0.5, "deadman": True, "speed": 1.0},
                {"type": "teleop", "insertion": 1.0, "deadman": True},
                {"type": "click", "x": 300.0, "y": 300.0},
                {"type": "hold"},
                {"type": "desired", "x": 100.0, "y": 500.0},
                {"type": "aux", "illumination": 0.5},
                {"type": "teleop", "x": 7},  # invalid
            ]
        ),
    )
    def command(self, k: int, cmd: dict) -> None:
        self.d.handle(cmd, self.clients[k % len(self.clients)])
        self._tick()

    @precondition(lambda self: self.clients)
    @rule(k=st.integers(0, 3))
    def estop(self, k: int) -> None:
        assert (
            self.d.handle({"type": "estop"}, self.clients[k % len(self.clients)])["type"] == "ack"
        )
        self.estopped = True
        self._tick()

    @precondition(lambda self: self.clients)
    @rule(k=st.integers(0, 3))
    def reset(self, k: int) -> None:
        c = self.clients[k % len(self.clients)]
        ok = self.d.handle({"type": "reset"}, c)["type"] == "ack"
        holder = self.d.link.gate.lease.holder == c.id and not self.d.link.gate.lease.stale
        assert ok == holder  # reset only from the lease holder
        if ok:
            self.estopped = False
        self._tick()

    @precondition(lambda self: self.clients)
    @rule(k=st.integers(0, 3))
    def disconnect(self, k: int) -> None:
        self.d.disconnect(self.clients.pop(k % len(self.clients)))
        self._tick()

    @invariant()
    def at_most_one_controller(self) -> None:
        status = [self.d.link.gate.lease.status(c.id)["you"] for c in self.clients]
        assert sum(status) <= 1


PARAMS = load()
TestLeaseProtocol = LeaseProtocol.TestCase
TestLeaseProtocol.settings = settings(
    max_examples=25,
    stateful_step_count=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)


def test_viser_through_the_authenticated_proxy(console) -> None:
    """The 3-D scene reached through the backend (a real server on loopback): the token in
    the path and the Origin checked; viser's messages relayed; viser's own port admits only
    the proxy (its key), and closes anyone else before sending anything."""
    import threading
    import urllib.error
    import urllib.request

    import uvicorn
    import viser
    from helpers import wait_for
    from websockets.exceptions import ConnectionClosed, InvalidStatus
    from websockets.sync.client import connect

    from app.console.harness import free_port
    from app.console.link import LocalLink
    from app.console.scene3d import Scene3D
    from app.console.viser_proxy import KEY_HEADER, SceneUpstream

    loop = console.loop
    scene = Scene3D(
        LocalLink(loop), loop.params, console.world, loop.config.scene, port=free_port()
    )
    port = free_port()
    origin = f"http://127.0.0.1:{port}"
    upstream = SceneUpstream(scene.port, scene.proxy_key)
    app = local_app(loop, TOKEN, origins={origin}, scene=upstream, hosts={"127.0.0.1"})
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    proto = [f"viser-v{viser.__version__}"]  # what viser's own client asks for
    try:
        assert wait_for(lambda: server.started, 10)
        for path in ("/viser/", "/viser/wrong/"):
            with pytest.raises(urllib.error.HTTPError) as err:
                urllib.request.urlopen(f"{origin}{path}", timeout=5)
            assert err.value.code in (401, 404)
        with urllib.request.urlopen(f"{origin}/viser/{TOKEN}/", timeout=5) as r:
            assert r.status == 200 and "<html" in r.read().decode().lower()
        kw = {"origin": origin, "open_timeout": 5, "subprotocols": proto}
        with connect(f"ws://127.0.0.1:{port}/viser/{TOKEN}", **kw) as ws:
            assert len(ws.recv(timeout=10)) > 0  # viser's scene, relayed
        for path, org in ((f"/viser/{TOKEN}x", origin), (f"/viser/{TOKEN}", "http://evil.example")):
            with pytest.raises(InvalidStatus):  # refused before accept()
                connect(f"ws://127.0.0.1:{port}{path}", origin=org, open_timeout=5)
        # viser's own port: without the key, closed before its first message
        with connect(f"ws://127.0.0.1:{scene.port}", subprotocols=proto, open_timeout=5) as ws:
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008
        headers = {KEY_HEADER: scene.proxy_key}
        with connect(
            f"ws://127.0.0.1:{scene.port}", subprotocols=proto, additional_headers=headers
        ) as ws:
            assert len(ws.recv(timeout=10)) > 0
    finally:
        server.should_exit = True
        thread.join(timeout=5)
        scene.server.stop()


def test_scene_images_toggle_needs_the_lease(console) -> None:
    d = local_dispatcher(console.loop)
    a, b = d.connect(), d.connect()
    d.handle({"type": "lease_claim"}, a)
    assert d.handle({"type": "scene_images", "on": False}, b)["type"] == "error"
    assert d.handle({"type": "scene_images", "on": False}, a)["type"] == "ack"
    assert d.scene_images["on"] is False

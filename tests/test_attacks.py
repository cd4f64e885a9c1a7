"""Attacks on a running ``microneuro serve`` (free loopback ports, bounded in count and time),
one test per promise of docs/safety.md's edge table (issue #13's numbered points)."""

from __future__ import annotations

import http.client
import json
import os
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest
import viser
from helpers import get_json
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.sync.client import connect

from app.console.harness import api_url, post_command, serve_process

pytestmark = pytest.mark.long_file(busy_s=130)  # serve started per attack


@pytest.fixture(scope="module")
def serving(tmp_path_factory) -> Iterator[tuple[str, Path, object]]:
    sessions = tmp_path_factory.mktemp("sessions")
    with serve_process("--scenario", "static", "--sessions-dir", str(sessions)) as (proc, url):
        yield url, sessions, proc


@pytest.fixture
def served(serving) -> tuple[str, Path, int]:
    """(the page's URL with the token, the sessions directory, serve's pid)."""
    url, sessions, proc = serving
    return url, sessions, proc.pid


def ws_url(url: str) -> str:
    base, _, query = url.partition("?")
    return base.replace("http://", "ws://") + "ws?" + query


def origin(url: str) -> str:
    return url.partition("?")[0].rstrip("/")


def reply(ws, message: str | bytes) -> dict:
    """Send one message; the next JSON reply (telemetry and frames skipped)."""
    ws.send(message)
    return next_reply(ws)


def next_reply(ws) -> dict:
    while True:
        got = ws.recv(timeout=10)
        if isinstance(got, str) and (msg := json.loads(got))["type"] in ("ack", "error"):
            return msg


def next_telemetry(ws) -> dict:
    while True:
        got = ws.recv(timeout=10)
        if isinstance(got, str) and (msg := json.loads(got))["type"] == "telemetry":
            return msg


# 6. strict messages ----------------------------------------------------------------------------
def test_booleans_numbers_and_duplicate_keys_are_errors(served) -> None:
    url, _, _ = served
    mode = get_json(api_url(url, "state"))["mode"]
    with connect(ws_url(url), origin=origin(url), max_size=2**22) as ws:
        for bad, named in [
            ('{"type": "teleop", "steering_mode": true}', "steering_mode"),
            ('{"type": "teleop", "steering_mode": 1.0}', "steering_mode"),
            ('{"type": "teleop", "deadman": 1}', "deadman"),
            ('{"type": "teleop", "x": NaN}', "NaN"),
            ('{"type": "estop", "type": "reset"}', "duplicate key 'type'"),
        ]:
            msg = reply(ws, bad)
            assert msg["type"] == "error" and named in msg["error"], (bad, msg)
        msg = reply(ws, b"\x00\x01binary")  # a binary frame: a clear reply, the socket lives
        assert msg["type"] == "error" and "binary" in msg["error"]
        assert reply(ws, '{"type": "lease_claim"}')["type"] == "ack"
    code, body = post_command(url, b'{"type": "estop", "type": "reset"}')
    assert code == 422 and "duplicate key" in body["detail"]
    assert get_json(api_url(url, "state"))["mode"] == mode  # neither an estop nor a reset ran


def test_invalid_utf8_closes_1007_without_a_traceback(served) -> None:
    url, _, _ = served
    with connect(ws_url(url), origin=origin(url)) as ws:
        ws.send(b"\xff\xfe", text=True)  # a text frame that is not UTF-8
        with pytest.raises(ConnectionClosed):
            while True:
                ws.recv(timeout=10)
        assert ws.protocol.close_rcvd is not None and ws.protocol.close_rcvd.code == 1007
    assert get_json(api_url(url, "health"))["internal_errors"] == 0


# 7. every accepted command on record -----------------------------------------------------------
def test_every_accepted_command_is_audited_with_client_lease_and_sequence(served) -> None:
    """Recording and replay commands included: each accepted one has its own entry."""
    url, _, _ = served
    sent = [
        {"type": "lease_claim"},
        {"type": "hold"},
        {"type": "record_start", "note": "audit"},
        {"type": "record_note", "text": "a note"},
        {"type": "record_stop"},
    ]
    with connect(ws_url(url), origin=origin(url)) as ws:
        for body in sent:
            msg = reply(ws, json.dumps(body))
            assert msg["type"] == "ack", (body, msg)
            if body["type"] == "lease_claim":
                lease = msg["lease"]
            for _ in range(5 if body["type"] == "record_start" else 0):
                next_telemetry(ws)  # some ticks recorded: a session a replay can open
        recorded = msg["file"]
        for body in (
            {"type": "replay_open", "file": recorded},
            {"type": "replay_control", "play": True, "speed": 2.0},
            {"type": "replay_close"},
        ):
            msg = reply(ws, json.dumps(body))
            assert msg["type"] == "ack", (body, msg)
            sent.append(body)
    entries = get_json(api_url(url, "audit") + "&n=2000")
    mine = [
        e for e in entries if e["kind"] == "accepted" and e["text"] in {b["type"] for b in sent}
    ]
    client = next(e["client"] for e in entries if e["kind"] == "lease" and e["lease"] == lease)
    mine = [e for e in mine if e["client"] == client]  # the module's other tests' are not
    for body in sent[1:]:  # the claim is its own "lease" entry
        entry = next((e for e in mine if e["text"] == body["type"]), None)
        assert entry is not None, f"{body['type']} is not in the audit"
        assert entry["lease"] == lease, entry
    seqs = [e["seq"] for e in mine]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


# 8. the Host header ------------------------------------------------------------------------------
def test_a_foreign_host_header_is_refused_on_http_and_websocket(served) -> None:
    url, _, _ = served
    port = int(url.split(":")[2].split("/")[0])
    token = url.partition("token=")[2]
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    conn.request("GET", f"/api/health?token={token}", headers={"Host": f"evil.example:{port}"})
    answer = conn.getresponse()
    assert answer.status == 400 and b"not this console" in answer.read()
    conn.close()
    with pytest.raises(InvalidStatus):
        connect(ws_url(url), additional_headers={"Host": "evil.example"}).close()
    assert get_json(api_url(url, "health"))["controller_up"]  # the right Host still answers


# 3. the audit trail keeps what matters -----------------------------------------------------------
def listening_ports(pid: int) -> set[int]:
    """Every TCP port a process and its children listen on (``ss -ltnp``)."""
    root = psutil.Process(pid)
    return {
        c.laddr.port
        for p in (root, *root.children(recursive=True))
        for c in p.net_connections("tcp")
        if c.status == psutil.CONN_LISTEN
    }


def admitted_data(ws_address: str, **options: object) -> bool:
    """A raw WebSocket client (viser's subprotocol): whether anything came before the close."""
    proto = [f"viser-v{viser.__version__}"]
    try:
        with connect(ws_address, subprotocols=proto, open_timeout=5, **options) as ws:
            ws.recv(timeout=10)
            return True
    except (InvalidHandshake, ConnectionClosed, OSError):
        return False


def test_no_port_gives_the_scene_or_an_image_without_the_token(served) -> None:
    """#13.4: on every port the process tree listens on, a client without the token gets no
    scene message and no image; with the token, through /viser/<token>, it gets the scene."""
    url, _, pid = served
    token, web = url.split("token=")[1], urllib.parse.urlsplit(url).port
    ports = listening_ports(pid)
    assert web in ports and len(ports) >= 2, ports  # the backend and viser's own port
    bundle = (Path(viser.__file__).parent / "client" / "build" / "index.html").read_bytes()
    for port in ports:
        for path in ("/", "/ws", "/viser", f"/viser/{token}x", "/viser/"):
            assert not admitted_data(f"ws://127.0.0.1:{port}{path}"), (port, path)
        for path in ("/", "/api/state", f"/viser/{token}x/", "/index.html"):
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10) as r:
                    body = r.read()
            except urllib.error.HTTPError as err:
                assert err.code in (401, 403, 404), (port, path, err.code)
                continue
            assert b"\xff\xd8\xff" not in body, (port, path)  # no JPEG
            assert b"telemetry" not in body and b"detections" not in body, (port, path)
            if port != web:  # viser's port: only its generic client, the same for any install
                assert body == bundle, (port, path)
    # the positive control: with the token, the scene does come through the backend
    assert admitted_data(f"ws://127.0.0.1:{web}/viser/{token}", origin=origin(url))


def test_floods_are_summarised_and_cannot_push_an_estop_out(served) -> None:
    url, _, _ = served
    with connect(ws_url(url), origin=origin(url), max_size=2**22) as ws:
        assert reply(ws, '{"type": "estop"}')["type"] == "ack"
        for _ in range(300):  # a token holder's invalid messages
            ws.send('{"type": "teleop", "x": "fast"}')
        bad = ws_url(url).replace("token=", "token=wrong")
        for _ in range(200):  # token-less handshakes
            with pytest.raises(InvalidStatus):
                connect(bad).close()
        for _ in range(200):
            post_command(url.replace("token=", "token=wrong"), b"{}")
        time.sleep(1.2)  # past the summary window: the next refusal reports the count
        ws.send('{"type": "teleop", "x": "faster"}')  # its error names it: wait for that one
        while "faster" not in next_reply(ws).get("error", ""):
            pass
        telemetry = next_telemetry(ws)
    assert any("ESTOP" in e["text"] for e in telemetry["events"]), telemetry["events"]
    audit = get_json(api_url(url, "audit") + "&n=100")
    assert any("-> ESTOP" in e["text"] for e in audit)
    refused = [e for e in audit if e["kind"] == "refused"]
    assert len(refused) < 20, [e["text"] for e in refused]  # summarised, not 700 entries
    assert any("more like it" in e["text"] for e in refused), [e["text"] for e in refused]
    # reset for the other tests
    with connect(ws_url(url), origin=origin(url)) as ws:
        reply(ws, '{"type": "reset"}')


# 5. the REST rate limit is not the caller's to pick -------------------------------------------
def test_a_new_client_id_per_request_does_not_escape_the_rate_limit(served) -> None:
    from app.console.config import load_console_config

    url, _, _ = served
    access = load_console_config().access
    t0 = time.monotonic()
    codes = [
        post_command(url, b'{"type": "hold"}', **{"X-Client-Id": f"id-{k}"})[0] for k in range(300)
    ]
    elapsed = time.monotonic() - t0
    # one bucket for all of them: no more than its burst and its refill got through (with a
    # bucket per id, all 300 would)
    through = sum(code != 429 for code in codes)
    assert through <= access.rate_burst + access.rate_limit_per_s * elapsed + 1, (through, elapsed)
    health = get_json(api_url(url, "health"))
    assert health["clients"] <= 16 + 4, health["clients"]  # the REST ids kept are bounded


# 9. the sessions directory ------------------------------------------------------------------------
def test_symlinks_and_control_characters_in_session_names_are_refused(served) -> None:
    url, sessions, _ = served
    secret = sessions.parent / "outside.mcap"
    secret.write_bytes(b"\x89MCAP0\r\nnot yours")
    os.symlink(secret, sessions / "link.mcap")
    with connect(ws_url(url), origin=origin(url)) as ws:
        msg = reply(ws, json.dumps({"type": "replay_open", "file": "link.mcap"}))
        assert msg["type"] == "error" and "symbolic link" in msg["error"]
        msg = reply(ws, json.dumps({"type": "replay_open", "file": "a.mcap\n"}))
        assert msg["type"] == "error" and "not a session file name" in msg["error"]
    listed = get_json(api_url(url, "sessions"))["sessions"]
    assert any("symbolic link" in (row.get("error") or "") for row in listed)


# all of the above ------------------------------------------------------------------------------
def test_no_attack_on_the_shared_server_printed_a_traceback(serving) -> None:
    """After the attacks above (binary frames, invalid UTF-8, duplicate keys, a foreign
    Host, ...): serve's whole output holds no Python traceback."""
    _, _, proc = serving
    printed = "".join(proc.output)
    assert "Traceback" not in printed, printed[-3000:]


# 10. the robot bridge -------------------------------------------------------------------------
class FakeRobot:
    """A robot server that says hello with the real limits, then sends states: normal (at
    100 Hz, the setpoint it holds), ``wild`` (q far outside its limits) or ``flood``."""

    def __init__(self, params) -> None:
        import socket
        import threading

        self.params, self.mode = params, "normal"
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = self.server.getsockname()[1]
        self.stop = threading.Event()
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        p = self.params
        conn, _ = self.server.accept()
        hello = {
            "type": "hello",
            "version": 1,
            "q_min": p.q_min.tolist(),
            "q_max": p.q_max.tolist(),
            "qdot_max": p.qdot_max.tolist(),
            "rate_hz": 100.0,
        }
        conn.sendall((json.dumps(hello) + "\n").encode())
        q = ((p.q_min + p.q_max) / 2).tolist()
        line = (json.dumps({"type": "state", "t": 0.0, "q": q, "setpoint": q}) + "\n").encode()
        wild = json.dumps({"type": "state", "t": 0.0, "q": [1e300, *q[1:]], "setpoint": q})
        burst = line * 200
        try:
            while not self.stop.is_set():
                if self.mode == "flood":
                    conn.sendall(burst)
                else:
                    conn.sendall(line if self.mode == "normal" else (wild + "\n").encode())
                    time.sleep(0.01)
        except OSError:
            pass
        finally:
            conn.close()


def test_a_wild_or_flooding_robot_is_a_fault_and_cannot_starve_the_loop(params) -> None:
    robot = FakeRobot(params)
    try:
        with serve_process("--scenario", "static", "--robot", f"tcp://127.0.0.1:{robot.port}") as (
            _,
            url,
        ):
            health0 = get_json(api_url(url, "health"))
            robot.mode = "flood"
            time.sleep(3.0)  # bounded: 3 s of as many state lines as TCP takes
            health = get_json(api_url(url, "health"))
            state = get_json(api_url(url, "state"))
            ticks = health["ticks"] - health0["ticks"]
            missed = health["missed"] - health0["missed"]
            assert missed <= 0.005 * ticks + 1, f"{missed} missed of {ticks}"
            assert state["mode"] == "ESTOP"
            events = [e["text"] for e in get_json(api_url(url, "audit") + "&n=200")]
            # the flood is named; on a machine too busy to read even the paced lines in time
            # the bridge's silence is what faults first: either way the robot is stopped
            assert any("floods the link" in t or "bridge silent" in t for t in events), events[-10:]
    finally:
        robot.stop.set()


def test_a_state_outside_the_limits_is_a_fault_within_a_cycle(params) -> None:
    from robot.bridge import TcpRobotDriver

    robot = FakeRobot(params)
    drv = TcpRobotDriver("127.0.0.1", robot.port)
    try:
        from helpers import wait_for

        assert wait_for(lambda: drv.health().ok, 3.0)
        robot.mode = "wild"
        assert wait_for(lambda: not drv.health().ok, 10.0)
        # judged on the next state line: the reason is the limits, not the silence timeout
        assert "out of its limits" in drv.health().reason and "q[0]" in drv.health().reason
    finally:
        robot.stop.set()
        drv.close()

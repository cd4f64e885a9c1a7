"""The console's control loop, command validation and backend (in-process, and one real
server on a free loopback port)."""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient
from helpers import get_json, serve_process, tick, wait_for

from app.console.clock import SimClock
from app.console.config import load_console_config
from app.console.factory import build_console
from app.console.harness import api_url, local_app, local_dispatcher, serving
from app.console.messages import CommandError, parse_command
from robot.params import RobotParams
from servo.scenarios.schema import load_scenario


@pytest.fixture()
def console(params: RobotParams):
    """Ticked by hand in simulated time: a frame's age is counted in ticks, so a busy machine
    (a tick taking 70 ms of wall time) changes nothing."""
    return build_console(params, load_scenario("static"), clock=SimClock())


def test_commands_are_validated() -> None:
    assert parse_command({"type": "click", "x": 10, "y": 20}).type == "click"
    for bad, named in [
        ({"type": "click", "x": 10}, "click.y: missing"),
        ({"type": "teleop", "x": 3.0}, "teleop.x"),
        ({"type": "estop", "please": 1}, "estop.please: unknown field"),
        ({"type": "fly"}, "does not match"),
        ('{"type": "teleop", "x": NaN}', "NaN is not JSON"),
        ('{"type": "estop", "type": "reset"}', "duplicate key 'type'"),
        ('{"type": "teleop", "steering_mode": true}', "teleop.steering_mode"),
        ("not json", "invalid JSON"),
        ("x" * 70_000, "too large"),
    ]:
        with pytest.raises(CommandError, match=named):
            parse_command(bad)


def test_modes_click_to_servo_estop_and_reset(console) -> None:
    loop = console.loop
    tick(loop, 3)
    assert loop.mode == "HOLD"  # start-up: never moving until armed
    tags = loop.snapshot().telemetry["detections"]
    assert len(tags) == 6
    first = tags[0]
    loop.submit(
        parse_command({"type": "click", "x": first["centre"][0] + 4, "y": first["centre"][1] - 3})
    )
    tick(loop, 45)
    tel = loop.snapshot().telemetry
    assert loop.mode == "SERVO" and tel["target"] == first["id"]
    assert tel["error_px"] < 30.0  # under the MPE in simulation
    loop.submit(parse_command({"type": "estop"}))
    tick(loop)
    q = loop.driver.read_state().setpoint.copy()
    loop.submit(parse_command({"type": "click", "x": 355, "y": 355}))
    tick(loop, 10)
    assert loop.mode == "ESTOP"  # latched
    assert np.array_equal(loop.driver.read_state().setpoint, q)  # nothing moves
    texts = [e["text"] for e in loop.snapshot().telemetry["events"]]
    assert any("E-STOP latched" in t for t in texts)
    loop.submit(parse_command({"type": "reset"}))
    tick(loop)
    assert loop.mode == "HOLD"


def test_click_away_from_tags_is_refused(console) -> None:
    loop = console.loop
    tick(loop, 3)
    loop.submit(parse_command({"type": "click", "x": 355, "y": 355}))  # between the tags
    tick(loop)
    assert loop.mode == "HOLD"
    events = [e["text"] for e in loop.snapshot().telemetry["events"]]
    assert any("no target in view" in e for e in events)
    # blank paper under the light: not "too bright" (dimming would give it no texture)
    assert any(e.endswith("no texture, only the sensor's noise") for e in events), events


def test_click_on_tissue_servos_the_patch(params: RobotParams) -> None:
    loop = build_console(params, load_scenario("biopsy"), clock=SimClock()).loop
    tick(loop, 3)
    tag = loop.snapshot().telemetry["detections"][0]["centre"]
    # tissue, away from the tag, reachable without nearing the wall (to the right the servo
    # would swing the tip into it: test_anatomy.py)
    click = {"type": "click", "x": 355.0, "y": 355.0 - 110.0}
    assert np.hypot(click["x"] - tag[0], click["y"] - tag[1]) > 80
    loop.submit(parse_command(click))
    tick(loop, 60)
    tel = loop.snapshot().telemetry
    assert loop.mode == "SERVO", [e["text"] for e in tel["events"]]
    assert tel["error_px"] < 30.0


def test_teleop_needs_the_deadman(console) -> None:
    loop = console.loop
    tick(loop)
    q0 = loop.driver.read_state().setpoint.copy()
    for _ in range(10):
        loop.submit(parse_command({"type": "teleop", "x": 1.0, "deadman": False}))
        tick(loop)
    assert np.array_equal(loop.driver.read_state().setpoint, q0) and loop.mode == "HOLD"
    for _ in range(10):
        loop.submit(
            parse_command({"type": "teleop", "x": 1.0, "y": 0.5, "deadman": True, "speed": 1.0})
        )
        tick(loop)
    assert loop.mode == "TELEOP"
    assert np.abs(loop.driver.read_state().setpoint - q0).max() > 1e-5
    # stale input (no fresh message for more than 250 ms): no motion
    q1 = loop.driver.read_state().setpoint.copy()
    loop.clock.advance(0.3)  # 300 ms of the loop's time without a message
    tick(loop, 3)
    assert np.array_equal(loop.driver.read_state().setpoint, q1)


def test_rest_and_websocket(console) -> None:
    client = TestClient(local_app(console.loop, "secret"), headers={"X-Token": "secret"})
    tick(console.loop)
    assert client.get("/").status_code == 200
    assert "MicroNeuro" in client.get("/").text
    assert client.get("/api/state").json()["mode"] == "HOLD"
    bad = client.post("/api/command", json={"type": "teleop", "x": 9})
    assert bad.status_code == 422 and "teleop.x" in bad.json()["detail"]
    assert client.post("/api/command", json={"type": "estop"}).json()["accepted"]
    tick(console.loop)
    assert client.get("/api/state").json()["mode"] == "ESTOP"
    assert "/api/command" in client.get("/openapi.json").json()["paths"]
    with client.websocket_connect("/ws?token=secret") as ws:
        ws.send_text('{"type": "click"}')
        while True:
            msg = ws.receive()
            if msg.get("text") and json.loads(msg["text"]).get("type") == "error":
                assert "click.x: missing" in json.loads(msg["text"])["error"]
                break
        ws.send_text('{"type": "lease_claim"}')
        ws.send_text('{"type": "reset"}')
        got_frame = False
        for _ in range(50):
            tick(console.loop)
            msg = ws.receive()
            if msg.get("bytes"):
                assert msg["bytes"][0] in (0, 1) and msg["bytes"][9:11] == b"\xff\xd8"  # JPEG
                got_frame = True
                break
        assert got_frame


def test_real_server_on_loopback(console) -> None:
    with serving(console.loop, start_loop=False) as url:
        tick(console.loop)
        assert get_json(api_url(url, "state"), timeout_s=5)["mode"] == "HOLD"


def test_serve_prints_the_url_and_stops_on_ctrl_c() -> None:
    import signal

    with serve_process("--scenario", "static") as (proc, url):
        cfg = get_json(api_url(url, "config"), timeout_s=5)
        assert cfg["image_size"] == [710, 710] and cfg["viser_url"] == "/viser/"
        # the servo's reach across the IPC to the page (drawn there as a dashed square)
        assert cfg["reach_px"] == pytest.approx([153.43, 153.43, 555.57, 555.57], abs=0.01)
        proc.send_signal(signal.SIGINT)
        # serve's bound: each child gets its time to stop, then is killed (a killed controller
        # makes the exit code 1); 10 s more for serve's own kills and exit on a busy machine
        link = load_console_config().link
        try:
            code = proc.wait(timeout=link.web_stop_s + link.controller_stop_s + 10.0)
        except subprocess.TimeoutExpired:
            code = None
        assert code == 0, "".join(proc.output)  # what it printed: who hung, and where
        assert url in proc.printed  # printed once the web process answered


def test_aux_commands_reach_the_driver_and_the_image(console) -> None:
    from robot.driver import AuxState

    loop = console.loop
    tick(loop, 2)
    bright = loop.cameras["inner"].latest().image.mean()
    loop.submit(parse_command({"type": "aux", "illumination": 0.3, "suction": True}))
    tick(loop, 2)
    assert console.robot.aux == AuxState(0.3, False, True)
    assert loop.cameras["inner"].latest().image.mean() < 0.6 * bright
    assert loop.snapshot().telemetry["aux"]["suction"] is True


def _until_marker(ws) -> list[dict]:
    """The messages received until the reply to a marker (messages are handled in order)."""
    ws.send_text('{"type": "no such message"}')  # answered with an error: a marker
    got = []
    while True:
        msg = ws.receive()
        if msg.get("text") and json.loads(msg["text"]).get("type") == "error":
            return got
        got.append(msg)


def test_a_page_that_acks_frames_has_at_most_the_window_in_flight(console) -> None:
    from app.console.dispatch import FRAME_WINDOW

    client = TestClient(local_app(console.loop, "secret"))
    with client.websocket_connect("/ws?token=secret") as ws:

        def frames_until_reply() -> list[bytes]:
            return [m["bytes"] for m in _until_marker(ws) if m.get("bytes")]

        def frames(n: int) -> list[bytes]:
            """Wait for ``n`` frames, then for whatever else comes before a marker's reply."""
            got = []
            while len(got) < n:
                msg = ws.receive()
                if msg.get("bytes"):
                    got.append(msg["bytes"])
            time.sleep(0.3)  # a sender that broke the window would have sent more by now
            return got + frames_until_reply()

        ws.send_text('{"type": "frames_ack", "received": 0}')  # no reply: flow control on
        assert frames_until_reply() == []  # the ack is handled; nothing published yet
        tick(console.loop, 8)  # 8 new inner frames (and sheath ones) published
        first = frames(FRAME_WINDOW)
        assert len(first) == FRAME_WINDOW  # the rest skipped, not queued
        ws.send_text(json.dumps({"type": "frames_ack", "received": len(first)}))
        second = frames(1)
        # the next frames are the newest ones, not the ones that were skipped
        assert 1 <= len(second) <= FRAME_WINDOW
        assert second[0] != first[-1]
    kinds = [e.text for e in console.loop.audit.entries()]
    assert not any("frames_ack" in k for k in kinds)  # not a command: not in the audit trail


def test_a_page_that_acks_telemetry_skips_to_the_newest(console) -> None:
    """A page that acks telemetry (a starved browser reading slowly) has at most the window
    of it in flight: eight ticks it has not acked give it two messages, not eight queued
    ones, and its ack brings the newest tick's, not the next of the skipped ones."""
    from app.console.dispatch import TELEMETRY_WINDOW

    client = TestClient(local_app(console.loop, "secret"))
    with client.websocket_connect("/ws?token=secret") as ws:

        def telemetry_until_reply() -> list[float]:
            """The times of the telemetry received until a marker's reply."""
            texts = [json.loads(m["text"]) for m in _until_marker(ws) if m.get("text")]
            # no time before the first tick
            return [body.get("t") for body in texts if body.get("type") == "telemetry"]

        ws.send_text('{"type": "frames_ack", "received": 0, "telemetry": 0}')
        telemetry_until_reply()
        tick(console.loop, 8)
        time.sleep(0.3)  # a sender that broke the window would have sent more by now
        first = telemetry_until_reply()
        assert len(first) <= TELEMETRY_WINDOW, first
        tick(console.loop, 8)
        time.sleep(0.3)
        assert telemetry_until_reply() == []  # nothing acked: nothing more sent
        ws.send_text(json.dumps({"type": "frames_ack", "received": 0, "telemetry": len(first)}))
        time.sleep(0.3)
        second = telemetry_until_reply()
        assert second and second[0] == pytest.approx(console.loop.snapshot().telemetry["t"])


def test_the_scene_yields_when_pages_fall_behind_the_camera_stream(console) -> None:
    """StreamMonitor: the slowest page that acks frames must get 90 % of the new ones."""
    from app.console.streams import StreamMonitor

    loop = console.loop
    dispatcher = local_dispatcher(loop)
    monitor = StreamMonitor(dispatcher.link, dispatcher)
    fast, slow = dispatcher.connect(), dispatcher.connect()
    dispatcher.connect()  # a page without flow control (it gets every frame): not counted
    fast.frames_acked = slow.frames_acked = 0
    assert monitor.keeping_up()  # first poll: nothing to compare yet
    tick(loop, 12)
    new = sum(loop.snapshot().jpeg_seq.values()) - monitor._published
    fast.frames_sent, slow.frames_sent = new, new // 2
    assert not monitor.keeping_up() and monitor.delivered_share == pytest.approx(0.5, abs=0.1)
    tick(loop, 12)
    new = sum(loop.snapshot().jpeg_seq.values()) - monitor._published
    fast.frames_sent += new
    slow.frames_sent += new
    assert monitor.keeping_up()


def test_health_reports_the_loop(console) -> None:
    client = TestClient(
        local_app(console.loop, "secret", scene_rate=lambda: 30.0), headers={"X-Token": "s"}
    )
    assert client.get("/api/health").status_code == 401
    tick(console.loop, 3)
    h = client.get("/api/health", headers={"X-Token": "secret"}).json()
    assert h["ticks"] == 3 and h["missed"] == 0 and h["scene_hz"] == 30.0


def test_overlay_tags_are_found_off_the_loop_thread(console) -> None:
    from app.console.overlay import TagOverlay

    image = console.loop.cameras["inner"].grab().image
    overlay = TagOverlay(console.loop.model)
    overlay.offer(image)  # not started: inline, as when the loop is ticked by hand
    inline = overlay.take()
    assert inline and overlay.take() is None  # each result is taken once
    overlay.start()
    try:
        overlay.offer(np.zeros_like(image))  # superseded before it is searched, or found empty
        overlay.offer(image)
        found: list = []
        assert wait_for(lambda: bool(found.extend(overlay.take() or []) or found), 5)
    finally:
        overlay.stop()
    assert {d.tag_id for d in found} == {d.tag_id for d in inline}


def test_observers_are_throttled_before_the_operator(console) -> None:
    """A page without the lease gets at most ``observer_frame_rate_hz`` frames per camera;
    the lease holder gets every one."""
    loop = console.loop
    client = TestClient(local_app(loop, "secret"))
    cap_hz = loop.config.streams.observer_frame_rate_hz
    with (
        client.websocket_connect("/ws?token=secret") as operator,
        client.websocket_connect("/ws?token=secret") as observer,
    ):
        operator.send_text('{"type": "lease_claim"}')
        while (m := operator.receive()).get("bytes") or json.loads(m["text"])["type"] != "ack":
            pass
        t0 = time.monotonic()
        tick(loop, 30)  # 30 inner frames published as fast as the machine ticks
        time.sleep(0.3)
        elapsed = time.monotonic() - t0
        seen_by_operator = _until_reply(operator)
        seen_by_observer = _until_reply(observer)
    assert seen_by_observer <= elapsed * cap_hz + 1
    assert seen_by_operator > seen_by_observer


def _until_reply(ws) -> int:
    """Inner frames received until the reply to a marker message."""
    ws.send_text('{"type": "no such message"}')  # answered with an error: a marker
    inner = 0
    while True:
        msg = ws.receive()
        if msg.get("bytes"):
            inner += msg["bytes"][0] == 0
        elif json.loads(msg["text"]).get("type") == "error":
            return inner


def test_a_goal_outside_the_servo_s_reach_is_refused(console) -> None:
    """The output box (eq. outputconstrain) keeps a feature 60 px off the field's rim: a
    desired point or a path past it is refused with a line that says where the reach ends,
    and the goal stays as it was (a goal there would hold the target at the box's edge, or
    lose the tag at the rim)."""
    loop = console.loop
    tick(loop)
    before = loop.state.desired_px.copy()
    loop.submit(parse_command({"type": "desired", "x": 600.0, "y": 300.0}))
    loop.submit(parse_command({"type": "path", "points": [[300, 300], [400, 300], [300, 650]]}))
    tick(loop)
    refused = [e.text for e in loop.audit.entries() if e.kind == "refused"]
    assert refused[-2:] == [
        "desired point (600, 300) px is outside the servo's reach: x and y within 154-555 px "
        "(60 px in from the field's rim)",
        "path: (300, 650) px is outside the servo's reach: x and y within 154-555 px "
        "(60 px in from the field's rim)",
    ]
    assert np.array_equal(loop.state.desired_px, before) and loop.state.path is None
    loop.submit(parse_command({"type": "desired", "x": 555.0, "y": 154.0}))  # the box's corner
    tick(loop)
    assert np.array_equal(loop.state.desired_px, [555.0, 154.0])

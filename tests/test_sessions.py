"""Sessions: recording the loop to MCAP, reading it back, damage, recovery, replay, the CLI."""

from __future__ import annotations

import hashlib
import io
import json
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from app.cli import main as cli
from app.console.clock import SimClock
from app.console.factory import build_console
from app.console.harness import local_dispatcher
from app.console.messages import parse_command
from app.console.sessions_api import Recording, Replays
from robot.params import RobotParams
from servo.scenarios.schema import load_scenario
from sessions.library import SessionLibrary, session_metadata
from sessions.reader import SessionError, info, iter_messages, load, recover, verify
from sessions.replay import Replay
from sessions.schemas import CHANNELS
from sessions.tap import TickRecord
from sessions.writer import SessionWriter


class Spy:
    """Passes everything to the real writer and keeps what the loop handed over."""

    def __init__(self, writer: SessionWriter) -> None:
        self.writer, self.ticks, self.events = writer, [], []

    def tap(self, record: TickRecord) -> None:
        self.ticks.append(record)
        self.writer.tap(record)

    def audit(self, entry) -> None:
        self.events.append(entry)
        self.writer.audit(entry)


PAD_INPUT = {
    "type": "teleop",
    "x": 0.0,
    "y": 0.0,
    "deadman": False,
    "source": "gamepad",
    "axes": [0.05, -0.02, 0.0, 1.0],  # raw: before the deadzone (and a throttle at full)
    "buttons": [False, True],
}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, params: RobotParams) -> tuple[Path, Spy]:
    """A short simulated run: HOLD, a click on a tag (SERVO), an E-STOP; ticked by hand."""
    scenario = load_scenario("static")
    console = build_console(params, scenario, clock=SimClock())  # a frame's age in ticks
    loop = console.loop
    cams = {n: c.model for n, c in loop.cameras.items()}

    def tick() -> None:
        loop.clock.advance(loop.dt)
        loop.tick()

    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    spy = Spy(SessionWriter(path, params, session_metadata(params, scenario, cams, "test")))
    loop.recorder = spy
    loop.submit(parse_command(PAD_INPUT))  # a gamepad at rest, deadman released: no motion
    for _ in range(3):
        tick()
    tag = loop.snapshot().telemetry["detections"][0]
    loop.submit(parse_command({"type": "click", "x": tag["centre"][0], "y": tag["centre"][1]}))
    for _ in range(40):
        tick()
    loop.submit(parse_command({"type": "estop"}))
    for _ in range(5):
        tick()
    loop.recorder = None
    spy.writer.close()
    return path, spy


def test_recording_holds_what_the_loop_produced(recorded) -> None:
    path, spy = recorded
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics.chunk_count >= 1
    assert {s.name for s in summary.schemas.values()} >= {
        "foxglove.CompressedImage",
        "foxglove.FrameTransform",
        "foxglove.Log",
    }
    n = len(spy.ticks)
    counts = info(path).counts
    assert counts["/console/telemetry"] == counts["/robot/state"] == n == 48
    images = sum(len(t.images) for t in spy.ticks)
    assert counts["/camera/inner/image/compressed"] + counts["/camera/sheath/image/compressed"] == (
        images
    )
    assert counts["/tf"] == 5 * n
    assert counts["/robot/command"] == sum(t.command is not None for t in spy.ticks) > 20
    states = load(path, "/robot/state")
    for (ns, msg), rec in zip(states, spy.ticks, strict=True):
        assert ns == rec.wall_ns
        np.testing.assert_allclose(msg["q"], rec.q, atol=0)
        np.testing.assert_allclose(
            np.array(msg["true_tip_pose"]), rec.truth_frames["inner_tip"], atol=1e-12
        )
    jpeg = next(iter_messages(path, ["/camera/inner/image/compressed"]))
    first = next(t for t in spy.ticks if "inner" in t.images)
    assert jpeg[1] == first.images["inner"][0]  # stamped at capture
    assert json.loads(jpeg[2])["format"] == "jpeg"
    logs = [m["message"] for _, m in load(path, "/events")]
    assert any("HOLD -> SERVO" in m for m in logs) and any("SERVO -> ESTOP" in m for m in logs)
    assert len(logs) == len(spy.events)
    meta = info(path).metadata
    assert meta["scenario"] == "static" and json.loads(meta["cameras_json"])["inner"]
    assert verify(path) == []
    ((_, pad),) = load(path, "/operator/input")  # the raw gamepad, as the page read it
    assert pad["source"] == "gamepad" and pad["axes"] == PAD_INPUT["axes"]
    assert pad["buttons"] == [False, True] and pad["deadman"] is False


def _raw_session(
    path: Path, schema: str, topic: str, messages: list[bytes], times_ns: list[int]
) -> Path:
    """A file of ``messages`` on one channel, written through the plain mcap writer (no
    schema checked: what a foreign or hostile file may hold)."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        cid = w.register_channel(topic, "json", w.register_schema(schema, "jsonschema", b"{}"))
        for seq, (data, t_ns) in enumerate(zip(messages, times_ns, strict=True)):
            w.add_message(cid, t_ns, data, t_ns, seq)
        w.finish()
    return path


def test_every_message_matches_its_schema_and_verify_says_what_is_wrong(recorded, tmp_path) -> None:
    path, _ = recorded
    for topic, _, data in iter_messages(path):
        CHANNELS[topic][1].model_validate_json(data)
    # a message that breaks its schema, written through the plain mcap writer
    bad = _raw_session(
        tmp_path / "bad.mcap",
        "microneuro.RobotState",
        "/robot/state",
        [
            b'{"t": 0, "q": "eight"}',
            b'{"t": 0, "q": [], "setpoint": [], "phi": [], "tip_pose": []}',
        ],
        times_ns=[2, 1],  # the second logged before the first
    )
    problems = verify(bad)
    assert any("q: Input should be a valid" in p for p in problems), problems
    assert any("log time goes backwards" in p for p in problems), problems


def test_damaged_files_get_clear_errors_and_harm_nothing_else(recorded, tmp_path) -> None:
    path, _ = recorded
    lib = SessionLibrary(tmp_path)
    good = tmp_path / "good.mcap"
    good.write_bytes(path.read_bytes())
    data = path.read_bytes()
    (tmp_path / "truncated.mcap").write_bytes(data[: len(data) // 2])
    flipped = bytearray(data)
    summary = make_reader(io.BytesIO(data)).get_summary()  # the bytes read above, once
    # the largest chunk, found by the file's own chunk index
    chunk = max(summary.chunk_indexes, key=lambda c: c.chunk_length)
    mid = chunk.chunk_start_offset + chunk.chunk_length // 2  # (a third into the file, as
    # before, could land between chunks: the recorder flushes a chunk twice a second)
    flipped[mid : mid + 64] = bytes(64)  # zeros inside a chunk: its CRC no longer matches
    (tmp_path / "corrupt.mcap").write_bytes(bytes(flipped))
    (tmp_path / "foreign.mcap").write_text("just some text, not MCAP\n")
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in tmp_path.iterdir()}

    rows = {r["file"]: r for r in lib.list()}
    assert rows["good.mcap"]["complete"] and rows["good.mcap"]["error"] is None
    assert not rows["truncated.mcap"]["complete"]
    assert "not an MCAP" in rows["foreign.mcap"]["error"]
    assert verify(tmp_path / "truncated.mcap")[0].startswith("damaged or truncated")
    assert any("CRC" in p or "rror" in p for p in verify(tmp_path / "corrupt.mcap"))
    with pytest.raises(SessionError, match="not an MCAP"):
        info(tmp_path / "foreign.mcap")
    with pytest.raises(SessionError, match="recover"):
        Replay(tmp_path / "truncated.mcap")
    with pytest.raises(SessionError, match="not a session file name"):
        lib.resolve("../good.mcap")
    out, found = recover(tmp_path / "truncated.mcap")
    assert found.messages > 0 and verify(out) == []
    counts = info(out).counts  # whole chunks up to the cut: the first ticks and the first event
    assert counts["/robot/state"] >= 3 and counts["/events"] >= 1
    with pytest.raises(SessionError, match="not overwriting"):
        recover(tmp_path / "truncated.mcap")
    after = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in tmp_path.iterdir()}
    assert {k: after[k] for k in before} == before  # the originals are untouched


def test_a_writer_that_falls_behind_counts_what_it_dropped(
    recorded, tmp_path, params, monkeypatch
) -> None:
    import sessions.writer as writer_module

    _, spy = recorded
    real = writer_module.tick_messages

    def slow(rec, p):  # a disk that takes 20 ms per tick
        time.sleep(0.02)
        return real(rec, p)

    monkeypatch.setattr(writer_module, "tick_messages", slow)
    w = SessionWriter(tmp_path / "slow.mcap", params, {"scenario": "x"}, queue_size=2)
    for rec in spy.ticks[:30]:
        w.tap(rec)
    w.close()
    assert w.stats.dropped > 0
    stats = load(tmp_path / "slow.mcap", "/recorder/stats")
    assert stats[-1][1]["dropped"] == w.stats.dropped
    written = info(tmp_path / "slow.mcap").counts["/console/telemetry"]
    assert written + w.stats.dropped == 30


def test_replay_seeks_plays_and_is_read_only(recorded, params) -> None:
    path, _ = recorded
    replay = Replay(path)
    assert replay.duration_s > 0
    a = replay.snapshot()
    replay.control(seek_s=replay.duration_s)
    b = replay.snapshot()
    assert a.jpeg["inner"] != b.jpeg["inner"] and a.telemetry["q"] != b.telemetry["q"]
    assert b.telemetry["mode"] == "ESTOP" and b.telemetry["replay"]["position_s"] > 0
    assert b.telemetry["errors"] and any("ESTOP" in e["text"] for e in b.telemetry["events"])
    replay.control(play=True, speed=4.0)  # play at the end starts over
    assert replay.position_s() < replay.duration_s
    with pytest.raises(ValueError, match="speed"):
        replay.control(speed=10.0)
    # the console: a client watching a replay cannot command the robot (E-STOP still works)
    console = build_console(params, load_scenario("static"))
    d = local_dispatcher(console.loop, replays=Replays(SessionLibrary(path.parent)))
    view = d.connect()
    assert d.handle({"type": "replay_open", "file": path.name}, view)["type"] == "ack"
    reply = d.handle({"type": "hold"}, view)
    assert reply["type"] == "error" and "read-only" in reply["error"]
    assert d.handle({"type": "replay_control", "seek_s": 0.5}, view)["replay"]["position_s"] >= 0
    assert d.handle({"type": "estop"}, view)["type"] == "ack"
    assert d.handle({"type": "replay_open", "file": "../x.mcap"}, view)["type"] == "error"
    assert d.handle({"type": "replay_close"}, view)["type"] == "ack" and view.replay is None


def test_record_start_stop_note_through_the_dispatcher(tmp_path, params) -> None:
    console = build_console(params, load_scenario("static"))
    loop = console.loop
    control = Recording(
        loop, SessionLibrary(tmp_path), lambda note: {"scenario": "static", "note": note}
    )
    d = local_dispatcher(loop, control)
    view = d.connect()
    assert d.handle({"type": "lease_claim"}, view)["type"] == "ack"
    started = d.handle({"type": "record_start", "note": "case 12"}, view)
    assert started["type"] == "ack" and loop.recorder is not None
    assert d.handle({"type": "record_start"}, view)["type"] == "error"  # already recording
    for _ in range(5):
        loop.tick()
    assert d.handle({"type": "record_note", "text": "bleeding at 3 o'clock"}, view)["type"] == "ack"
    stopped = d.handle({"type": "record_stop"}, view)
    assert stopped["file"] == started["file"] and loop.recorder is None
    i = info(tmp_path / stopped["file"])
    assert i.complete and i.note == "bleeding at 3 o'clock" and i.counts["/robot/state"] == 5


def test_sessions_cli(recorded, tmp_path, capsys) -> None:
    path, _ = recorded
    assert cli(["sessions", "list", "--sessions-dir", str(path.parent)]) == 0
    assert path.name in capsys.readouterr().out
    assert cli(["sessions", "info", str(path)]) == 0
    assert "/camera/inner/image/compressed" in capsys.readouterr().out
    assert cli(["sessions", "verify", str(path)]) == 0
    out = tmp_path / "csv"
    assert cli(["sessions", "export-csv", str(path), "-o", str(out)]) == 0
    rows = (out / "robot_state.csv").read_text().splitlines()
    assert rows[0].startswith("log_time_ns,t,q.0") and len(rows) == 49
    assert len(list((out / "camera_inner_image_compressed").glob("*.jpg"))) > 10
    (tmp_path / "junk.mcap").write_text("junk")
    assert cli(["sessions", "verify", str(tmp_path / "junk.mcap")]) == 2
    assert "not an MCAP" in capsys.readouterr().err


def test_rerun_with_another_controller_side_by_side(recorded, tmp_path, params, capsys) -> None:
    from sessions.rerun import rerun

    path, _ = recorded
    same = rerun(path, params, "mpc", tmp_path)  # the same controller: the same outcome
    assert same.segment.t[-1] > 1.0  # the SERVO stretch before the E-STOP
    assert same.rerun["final_error_px"] < 30 and same.recorded["final_error_px"] < 30
    assert abs(same.rerun["time_to_mpe_s"] - same.recorded["time_to_mpe_s"]) < 0.35
    assert verify(same.output) == [] and "rerun of" in info(same.output).metadata["source"]
    plot = tmp_path / "both.png"
    args = ["sessions", "rerun", str(path), "--controller", "ibvs", "-o", str(tmp_path)]
    assert cli([*args, "--plot", str(plot)]) == 0
    out = capsys.readouterr().out
    assert "recorded (mpc)" in out and "re-run (ibvs)" in out and plot.stat().st_size > 1000


def test_a_rerun_compensates_the_play_the_session_did(recorded, params) -> None:
    """The segment carries the play the console compensated (telemetry ``play_mm``), and a
    trial given it over time compensates it as the console did: a play calibrated in the
    session (0.1 -> 0.3 mm at 0.5 s here) is what the re-run's drives lead by from then on."""
    from servo.scenarios.runner import Trial
    from sessions.rerun import servo_segment

    path, _ = recorded
    seg = servo_segment(path)
    assert seg.play_mm is not None and np.allclose(seg.play_mm, 0.1)  # the device file's
    leads: list[tuple[float, float]] = []

    def observe(t, state, image, outcome, goal, target) -> None:
        leads.append((t, float(np.max(np.abs(state.drives_q - state.q)[1:4]))))

    def play(t: float) -> np.ndarray:
        return np.array([0.1 if t < 0.5 else 0.3, 0.1])

    trial = Trial(load_scenario("static"), params, seg.target, play_mm_fn=play, observer=observe)
    trial.run(1.5)
    before = max(lead for t, lead in leads if t < 0.5)
    after = max(lead for t, lead in leads if t > 0.7)
    assert before == pytest.approx(0.05e-3, abs=1e-9) and after == pytest.approx(0.15e-3, abs=1e-9)


@pytest.mark.parametrize("play_mm", [[0.1, 7.0], [0.1, float("nan")], [0.1], ["a", "b"]])
def test_a_session_with_a_damaged_play_is_not_rerun(
    recorded, monkeypatch: pytest.MonkeyPatch, play_mm: list
) -> None:
    """The re-run would compensate the recorded play: one out of 0-5 mm, not a number or not
    a pair is named in one line, and nothing runs."""
    import sessions.rerun as rerun_module

    path, _ = recorded
    tel = [m for _, m in load(path, "/console/telemetry")]
    servoing = next(i for i, m in enumerate(tel) if m["mode"] == "SERVO")
    tel[servoing + 3] = {**tel[servoing + 3], "play_mm": play_mm}
    monkeypatch.setattr(rerun_module, "load_checked", lambda *_: [(0, m) for m in tel])
    with pytest.raises(SessionError, match="play_mm is not two plays of 0-5 mm"):
        rerun_module.servo_segment(path)


def test_the_play_a_session_calibrated_goes_into_a_new_device_file(
    recorded, tmp_path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """``sessions play``: the play compensated at the start and at each change; with
    ``--write-params`` a new device file, the shipped one's layout and comments kept, with
    the session's last play, which then loads. An existing file is not overwritten."""
    import sessions.play_history as history_module
    from robot.params import DEFAULT_PATH
    from robot.params import load as load_params

    path, _ = recorded
    tel = [m for _, m in load(path, "/console/telemetry")]
    changes = history_module.play_history(path)
    assert [(c.sheath_mm, c.endoscope_mm) for c in changes] == [(0.1, 0.1)]  # never calibrated
    later = len(tel) // 2  # a calibration found 0.3 mm there
    tel = tel[:later] + [{**m, "play_mm": [0.3, 0.1]} for m in tel[later:]]
    monkeypatch.setattr(history_module, "load_checked", lambda *_: [(0, m) for m in tel])
    out = tmp_path / "device.toml"
    assert cli(["sessions", "play", str(path), "--write-params", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"from {tel[later]['t']:8.1f} s: sheath 0.300 mm, endoscope 0.100 mm" in printed
    written = load_params(out)
    assert written.sheath.play_compensation == pytest.approx(0.3e-3)
    assert written.endoscope.play_compensation == pytest.approx(0.1e-3)
    shipped = DEFAULT_PATH.read_text().splitlines()
    changed = [a for a, b in zip(shipped, out.read_text().splitlines(), strict=True) if a != b]
    assert len(changed) == 1 and changed[0].startswith("play_compensation_mm = 0.1 ")
    assert cli(["sessions", "play", str(path), "--write-params", str(out)]) == 2
    assert "exists; not overwritten" in capsys.readouterr().err


def test_what_a_rerun_or_a_device_file_is_computed_from_is_checked_first(tmp_path) -> None:
    """A telemetry message that breaks its schema (a hostile or foreign file): ``sessions
    play`` and ``rerun`` name the message and the field in one line, and compute nothing."""
    from sessions.play_history import play_history
    from sessions.rerun import servo_segment

    bad = _raw_session(
        tmp_path / "bad.mcap",
        "microneuro.Telemetry",
        "/console/telemetry",
        [b'{"mode": "SERVO", "play_mm": [0.3, 0.1]}'],
        times_ns=[1],
    )
    for read in (play_history, servo_segment):
        with pytest.raises(SessionError, match=r"/console/telemetry message 0: t: Field required"):
            read(bad)

"""Teleoperation's and the servo's virtual fixture at the ventricle walls (servo/safety.py
WallFixture) in the biopsy scenario's phantom (the distances themselves: test_clearance.py;
retract to safe: test_retract.py)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from phantom_console import biopsy_loop, run_ticks, tip_in_cavities

from app.console.clock import SimClock
from app.console.factory import build_console
from app.console.messages import parse_command
from robot.params import MM, RobotParams
from servo.safety import SHEATH_STOP, WALL_STOP
from servo.scenarios.schema import load_scenario
from servo.scenarios.world import cavities_of


def test_holding_insertion_stops_the_tip_before_the_wall_and_backing_out_is_free(
    params: RobotParams,
) -> None:
    """Ten seconds of full-speed insertion in TELEOP: the tip slows near the wall and stops
    the margin (2 mm) short of it, the page is told why, the inner image never goes dark;
    the sheath, bent as the biopsy starts, touches the foramen's rim on the way (0.07 mm)
    and never deeper than the fixture lets it; withdrawing to where it started is free and
    gives the clearance back."""
    loop = build_console(params, load_scenario("biopsy"), clock=SimClock()).loop
    margin_m = loop.config.servo.anatomy.wall_margin_mm * MM

    def tick(**move: float) -> dict:
        loop.submit(parse_command({"type": "teleop", "deadman": True, "speed": 1.0, **move}))
        loop.clock.advance(loop.dt)
        loop.tick()
        return loop.snapshot().telemetry

    press_m = loop.config.servo.anatomy.sheath_press_mm * MM
    q0 = loop.driver.read_state().q
    start = loop.clearance.at(q0).tip_m
    lows, brightness, stopped, sheaths = [], [], False, []
    for _ in range(round(10.0 / loop.dt)):
        tel = tick(insertion=1.0)
        lows.append(tel["wall_mm"][0] * MM)
        sheaths.append(loop.clearance.at(loop.driver.read_state().setpoint).sheath_m)
        stopped |= WALL_STOP in tel["active"]
        image = cv2.imdecode(np.frombuffer(loop.snapshot().jpeg["inner"], np.uint8), 0)
        brightness.append(float(image.mean()))
    assert loop.mode == "TELEOP" and stopped
    assert min(lows) >= margin_m - 0.05 * MM, (start, min(lows))  # the model's tip
    assert -press_m - 1e-9 <= min(sheaths) < 0.0, min(sheaths)
    assert tip_in_cavities(loop) > 0  # the true tip too: still in the fluid
    assert min(brightness) > 0.5 * brightness[0], (brightness[0], min(brightness))
    assert loop.driver.read_state().q[0] > q0[0] + 1 * MM  # it did go in before it stopped
    for _ in range(round(3.0 / loop.dt)):  # back out along the insertion axis
        tel = tick(insertion=-1.0)
        if loop.driver.read_state().setpoint[0] <= q0[0]:
            break
    for _ in range(round(0.5 / loop.dt)):  # the plant settles (its actuators lag)
        tel = tick()
    assert WALL_STOP not in tel["active"]
    assert tel["wall_mm"][0] * MM >= start - 0.1 * MM, (start, tel["wall_mm"])


def _servo_the_marker_to(
    loop, desired_px: tuple[float, float], seconds: float = 5.0
) -> tuple[float, set[str]]:
    """The pineal marker servoed to ``desired_px`` for ``seconds``: the sheath's smallest
    clearance at the setpoints [m], and the constraints and fixture reasons shown."""
    run_ticks(loop, 3)
    loop.submit(parse_command({"type": "desired", "x": desired_px[0], "y": desired_px[1]}))
    loop.submit(parse_command({"type": "click", "x": 349.0, "y": 438.0}))  # the marker
    deepest, active = np.inf, set()
    for _ in range(round(seconds / loop.dt)):
        tel = run_ticks(loop, 1)
        setpoint = loop.driver.read_state().setpoint
        deepest = min(deepest, loop.clearance.at(setpoint).sheath_m)
        active.update(tel["active"])
    return deepest, active


def test_the_mpc_plans_the_sheath_clear_of_the_rim_and_reaches_what_pressing_did(
    params: RobotParams,
) -> None:
    """The pineal marker servoed to (400, 200) px. With the tip's wall row alone, the MPC got
    there by bending the sheath 0.56 mm into the foramen's rim, and with the fixture's stop
    it was held at the press and SERVO paused. With a row for each of the sheath's rings
    (kept at sheath_plan_mm, touching), it gets there without pressing: the sheath stays
    short of the fixture's stop, which never cuts a step, and the marker converges (within
    4 s: the scenario's forceps push it 5 s after the click)."""
    loop = biopsy_loop(params)
    deepest, active = _servo_the_marker_to(loop, (400.0, 200.0), seconds=4.0)
    plan_m = loop.config.servo.anatomy.sheath_plan_mm * MM
    press_m = loop.config.servo.anatomy.sheath_press_mm * MM
    assert deepest >= plan_m - 0.02 * MM > -press_m, deepest
    assert SHEATH_STOP not in active and "sheath wall" in active  # the plan's, not the stop
    tel = loop.snapshot().telemetry
    assert loop.mode == "SERVO" and tel["error_px"] < 1.0
    assert not [e.text for e in loop.audit.entries() if e.kind == "alarm"]


def test_the_marker_servoed_near_the_field_s_edge_is_held_not_lost(params: RobotParams) -> None:
    """At (480, 200) px the pineal marker is seen obliquely near the field's edge, where the
    lens bends its sides past the detector's quad fit: before the straightened search
    (``TagDetector.detect_undistorted``) it was lost 3-5 px from the goal from one frame to
    the next, in plain view, and SERVO paused ("target lost"). Now it converges."""
    loop = biopsy_loop(params)
    _servo_the_marker_to(loop, (480.0, 200.0), seconds=4.0)
    tel = loop.snapshot().telemetry
    lost = [e.text for e in loop.audit.entries() if "lost" in e.text]
    assert loop.mode == "SERVO" and not lost, lost
    assert tel["error_px"] < 1.0


def test_behind_the_plan_the_fixture_holds_a_sheath_pressed_into_the_rim(
    params: RobotParams, tmp_path, monkeypatch
) -> None:
    """The fixture is the guard behind the plan: with the plan's sheath rows taken away (the
    MPC before 2026-12-23), servoing to (400, 200) px bent the sheath more than 0.3 mm into
    the rim (the fixture's stop taken away too: a 1 mm press allowed). With the shipped stop
    the sheath presses no deeper than sheath_press_mm, the page is told why, and held short
    of the target SERVO pauses with an alarm. The MPC here is also without its image-speed
    bound (2026-12-25): paced, it reaches (400, 200) px with the sheath 3 um into the rim and
    no rows for it, so the plan this guard is for is the unpaced one's wider swing."""
    import servo.visual_servo
    from servo.visual_servo import VisualServo

    monkeypatch.setattr(servo.visual_servo, "_tag_step_px", lambda scenario: None)
    walls_at = VisualServo._walls_at
    monkeypatch.setattr(
        VisualServo, "_walls_at", lambda self, q, jp: {**walls_at(self, q, jp), "sheath_walls": ()}
    )
    unguarded, _ = _servo_the_marker_to(
        biopsy_loop(params, "[servo.anatomy]\nsheath_press_mm = 1.0\n", tmp_path), (400.0, 200.0)
    )
    assert unguarded < -0.3 * MM
    loop = biopsy_loop(params)
    deepest, active = _servo_the_marker_to(loop, (400.0, 200.0))
    press_m = loop.config.servo.anatomy.sheath_press_mm * MM
    assert deepest >= -press_m - 1e-9 and SHEATH_STOP in active
    assert loop.mode == "HOLD"
    assert [e.text for e in loop.audit.entries() if e.kind == "alarm"]


def test_the_fixture_leaves_a_step_that_does_not_move_the_sheath_to_the_tip(params) -> None:
    """Insertion moves the sheath and is cut where it meets its stop (here: contact); the
    endoscope's cables do not move it, so such a step is never cut for it (the sheath is
    measured only when it would move); a sheath already past its stop is held where it is."""
    from dataclasses import replace

    loop = biopsy_loop(params)
    fixture = replace(loop.safety.wall, sheath_keep_m=0.0)  # a stop at contact
    q = loop.driver.read_state().setpoint.copy()
    sheath_only = q.copy()
    sheath_only[0] += 1.0 * MM
    fraction, why = fixture.scale(q, sheath_only)
    assert why == SHEATH_STOP and 0 < fraction < 1
    endoscope_only = q.copy()
    endoscope_only[[5, 6, 7]] += np.array([0.05, -0.1, 0.05]) * MM
    assert fixture.scale(q, endoscope_only) == (1.0, None)
    # a sheath already past its stop (only a start pose puts it there) goes no deeper
    past = replace(fixture, sheath_keep_m=loop.clearance.at(q).sheath_m + 0.01 * MM)
    fraction, why = past.scale(q, sheath_only)
    assert why == SHEATH_STOP and fraction < 0.05  # a creep's worth (1 um) of a 1 mm step
    assert past.scale(q, endoscope_only) == (1.0, None)


def test_a_sheath_that_starts_in_the_wall_may_come_out_but_not_go_deeper() -> None:
    """The sheath 0.3 mm into the wall at the start, past its 0.1 mm stop (clearance made up,
    linear in q[0]): a step that brings it out is free, one that takes it deeper is cut at
    the creep (1 um, what a plan's linearisation misses in a step), as the tip inside its
    margin is held. Until 2026-12-25 it was not held: from biopsy starts 0.23-0.29 mm in the
    wall both controllers took it to 0.34-0.36 mm, with no alarm."""
    from types import SimpleNamespace

    from servo.safety import WallFixture

    fake = SimpleNamespace(
        tip=lambda q: SimpleNamespace(tip_m=5.0 * MM),  # the tip far from any wall
        at=lambda q: SimpleNamespace(sheath_m=-0.3 * MM + 0.1 * q[0]),
    )
    creep_m = 0.001 * MM
    fixture = WallFixture(fake, 3.0 * MM, 2.0 * MM, -0.1 * MM, 0.0, creep_m)  # type: ignore[arg-type]
    out, deeper = np.r_[1.0 * MM, np.zeros(7)], np.r_[-1.0 * MM, np.zeros(7)]
    assert fixture.scale(np.zeros(8), out) == (1.0, None)
    fraction, why = fixture.scale(np.zeros(8), deeper)  # 0.1 mm deeper: a creep's worth of it
    assert why == SHEATH_STOP and fraction == pytest.approx(creep_m / (0.1 * MM))
    half_a_creep = np.r_[-0.5 * creep_m / 0.1, np.zeros(7)]  # the slope: 0.1 m per m of q[0]
    assert fixture.scale(np.zeros(8), half_a_creep) == (1.0, None)


def test_withdrawing_the_bent_sheath_from_the_biopsy_start_is_stopped_at_its_press(
    params: RobotParams,
) -> None:
    """From the biopsy's start the sheath is bent 70 deg through the foramen: withdrawn as it
    is, its bending section sweeps back into the rim. A pure withdrawal was free of the
    fixture until 2026-12-23: 1.5 s of full-speed teleop withdrawal took the sheath 3.3 mm
    into the fornix and the tip into the wall (the tracking check E-STOPped). Now the sheath
    stops at its press, the page is told why, the tip stays in the fluid, no E-STOP."""
    loop = biopsy_loop(params)
    press_m = loop.config.servo.anatomy.sheath_press_mm * MM
    run_ticks(loop, 3)
    z0 = loop.driver.read_state().setpoint[0]
    deepest, tip, active = np.inf, np.inf, set()
    for _ in range(45):
        tel = run_ticks(loop, 1, insertion=-1.0)
        reading = loop.clearance.at(loop.driver.read_state().setpoint)
        deepest, tip = min(deepest, reading.sheath_m), min(tip, reading.tip_m)
        active.update(tel["active"])
    assert loop.mode == "TELEOP" and SHEATH_STOP in active
    assert deepest >= -press_m - 1e-9 and tip > 0.0 and tip_in_cavities(loop) > 0
    # at the press, not short of it: the linear cut overshot the curved sweep and the step
    # was refused whole, 0.03 mm clear (bisected since)
    assert deepest <= -press_m + 0.01 * MM, deepest
    assert z0 - loop.driver.read_state().setpoint[0] < 2.0 * MM  # stopped on the way out


def test_the_sheath_is_measured_on_the_step_the_tip_s_band_allows() -> None:
    """A step the tip's slowing band halves, along which a ring of the sheath dips past its
    stop and comes back (clearances made up, as simple functions of q[0]): measured on the
    whole step, whose end is clear, the sheath's stop let the halved step end 0.2 mm into
    the wall (a servo crept 0.127 mm past it this way, 2026-12-23). On the halved step it
    is cut: nowhere along what is taken is the sheath past its stop."""
    from types import SimpleNamespace

    from servo.safety import WallFixture

    def x(q: np.ndarray) -> float:
        return float(q[0] / MM)  # 0 .. 1 along the step

    fake = SimpleNamespace(
        tip=lambda q: SimpleNamespace(tip_m=2.5 * MM - 0.1 * MM * x(q)),  # into the band
        at=lambda q: SimpleNamespace(sheath_m=-0.8 * MM * x(q) * (1 - x(q))),  # dips, recovers
    )
    fixture = WallFixture(fake, 3.0 * MM, 2.0 * MM, -0.1 * MM, 0.0)  # type: ignore[arg-type]
    q_now, q_next = np.zeros(8), np.r_[1.0 * MM, np.zeros(7)]
    fraction, why = fixture.scale(q_now, q_next)
    assert why == SHEATH_STOP and fraction < 0.5  # the tip's band alone: 0.5
    for along in np.linspace(0.0, fraction, 9):
        assert fake.at(along * q_next).sheath_m >= -0.1 * MM - 1e-12


@pytest.mark.parametrize(
    ("desired_px", "limit_hold_s"), [((550.0, 550.0), None), ((555.0, 300.0), 4.0)]
)
def test_servoing_to_a_point_behind_the_wall_stops_the_tip_and_pauses(
    params: RobotParams, desired_px: tuple[float, float], limit_hold_s: float | None, tmp_path
) -> None:
    """The pineal marker clicked with the desired point moved to (550, 550) px: the marker can
    only be brought there by swinging the tip into the third ventricle's wall. The MPC's own
    wall constraint holds its plan at the margin (the fixture behind it), it slides along
    the wall as far as it can, and held there short of the target for limit_hold_s, SERVO
    pauses with an alarm that says why (the wall, or the bend limit the slide ends at).
    (This test clicked tissue patches far to the left until 2026-12-21, last (70, 420) px.
    Run on the bench, which knows where the clicked point really is, that patch's features
    carried the point 117 px away within ten frames while the click's own template did not
    match where they went; since the tracker loses a patch on which the two disagree
    (servo/vision/patch_anchor.py), every patch out there is lost before the wall is
    reached. The marker is tracked for sure, so the test is about the wall.)
    At (640, 250) px the pause came in a tick whose step reversed a sheath cable; that step
    was sent before the hold, and the held tip's clearance read 1.78 mm (0.27 mm nearer than
    it stood) until 2026-12-21: held, the reading must not move (servo/tick.py). Since
    2026-12-22 the fixture also stops the sheath at the foramen's rim: at (640, 250) px it is
    the sheath the servo is held by, short of the tip's margin. Since 2026-12-23 a desired
    point outside the servo's output box is refused (docs/servoing.md, "Reach"): the points
    moved in from (560, 550) and (640, 250) px to the box's edge. Toward (555, 300) px the
    endoscope's bend limit is pushed from the first step; since the MPC keeps the tag's image
    step within what its detector reads through the motion blur (2026-12-25), that limit's
    1 s pause came before the wall (0.3 mm short of the margin, the error still closing), so
    there the limit is given 4 s, and the servo slides to the wall first."""
    hold = f"[servo.watchdogs]\nlimit_hold_s = {limit_hold_s}\n"
    overrides = None if limit_hold_s is None else hold
    loop = biopsy_loop(params, overrides, tmp_path)
    margin_m = loop.config.servo.anatomy.wall_margin_mm * MM

    held_by: set[str] = set()  # the controller's wall constraint, the fixture's sheath stop
    sheaths: list[float] = []

    def ticks(n: int) -> list[float]:
        tips = []
        for _ in range(n):
            loop.clock.advance(loop.dt)
            loop.tick()
            tel = loop.snapshot().telemetry
            tips.append(tel["wall_mm"][0] * MM)
            sheaths.append(loop.clearance.at(loop.driver.read_state().setpoint).sheath_m)
            held_by.update({"wall", SHEATH_STOP} & set(tel.get("active") or []))
        return tips

    ticks(3)
    loop.submit(parse_command({"type": "desired", "x": desired_px[0], "y": desired_px[1]}))
    loop.submit(parse_command({"type": "click", "x": 349.0, "y": 438.0}))  # the marker
    tips, modes = [], []
    for _ in range(round(5.0 / loop.dt)):
        tips += ticks(1)
        modes.append(loop.mode)
    assert min(tips) >= margin_m - 0.05 * MM and tip_in_cavities(loop) > 0
    press_m = loop.config.servo.anatomy.sheath_press_mm * MM
    assert min(sheaths) >= -press_m - 1e-9, min(sheaths)
    assert loop.mode == "HOLD" and held_by
    paused = modes.index("HOLD")
    assert max(tips[paused:]) - min(tips[paused:]) < 0.01 * MM  # held: the reading stays
    alarms = [e.text for e in loop.audit.entries() if e.kind == "alarm"]
    assert alarms and ("ventricle wall" in alarms[-1] or "against its limit" in alarms[-1])


def test_no_anatomy_no_fixture(params: RobotParams) -> None:
    loop = build_console(params, load_scenario("static"), clock=SimClock()).loop
    assert cavities_of(load_scenario("static")) == [] and loop.clearance is None
    assert loop.safety.wall is None


def test_each_part_turns_yellow_where_it_is_slowed_and_red_at_the_margin() -> None:
    """The scene's proximity colours: the tip housing and the endoscope's exposed segment by
    their own clearances (yellow inside the slowing band, red within 0.05 mm of the margin),
    the sheath (it lies on its tract by design) yellow touching a wall, red where the fixture
    stops it (pressed 0.1 mm here) or past that; a session recorded before the segments were
    measured ([tip, body]) colours the tip alone."""
    from app.console.proximity import AT_WALL, NEAR_WALL, ROBOT_COLOURS, robot_colours

    white, orange, blue = (ROBOT_COLOURS[b] for b in ("tip_housing", "endoscope", "sheath"))
    tips = [
        robot_colours([d, 0.0, 9.0, 0.0], 2.0, 3.0, 0.1)["tip_housing"]
        for d in (4, 3, 2.5, 2.04, 2, -1)
    ]
    assert tips == [white, white, NEAR_WALL, AT_WALL, AT_WALL, AT_WALL]
    shown = robot_colours([4.0, -0.3, 2.5, -0.3], 2.0, 3.0, 0.1)
    assert shown == {"tip_housing": white, "endoscope": NEAR_WALL, "sheath": AT_WALL}
    shown = robot_colours([4.0, 0.0, 1.0, -0.04], 2.0, 3.0, 0.1)
    assert shown == {"tip_housing": white, "endoscope": AT_WALL, "sheath": NEAR_WALL}
    sheaths = [
        robot_colours([4.0, d, 9.0, d], 2.0, 3.0, 0.1, stop)["sheath"]
        for d, stop in ((0.1, False), (-0.09, False), (-0.1, True), (-0.11, False))
    ]
    assert sheaths == [blue, NEAR_WALL, AT_WALL, AT_WALL]
    old = robot_colours([2.5, -3.0], 2.0, 3.0, 0.1)
    assert old == {"tip_housing": NEAR_WALL, "endoscope": orange, "sheath": blue}
    assert robot_colours(None, 2.0, 3.0, 0.1) == {
        "tip_housing": white,
        "endoscope": orange,
        "sheath": blue,
    }


def test_the_segment_reading_follows_the_endoscope_and_the_sheath_its_tract(
    params: RobotParams,
) -> None:
    """At the biopsy start the endoscope's exposed segment is as clear as the tip and the
    sheath on its tract's wall; bending the endoscope toward a wall brings the segment's
    reading down with the tip's, never above it (the tip housing is part of the segment),
    and the telemetry carries [tip, body, segment, sheath]."""
    from servo.scenarios.runner import start_q
    from servo.scenarios.world import robot_clearance
    from sessions.telemetry import wall_mm

    scenario = load_scenario("biopsy")
    clearance = robot_clearance(scenario, params)
    q0 = start_q(scenario, params)
    start = clearance.at(q0)
    assert start.segment_m > 3.0 * MM and abs(start.sheath_m) < 0.5 * MM
    assert start.body_m == min(start.segment_m, start.sheath_m)
    assert wall_mm(start) == [
        r / MM for r in (start.tip_m, start.body_m, start.segment_m, start.sheath_m)
    ]
    bent = clearance.at(q0 + np.r_[np.zeros(6), 2.0e-3, 0.0])  # an inner cable pulled 2 mm
    assert bent.segment_m < start.segment_m - 0.2 * MM and bent.segment_m <= bent.tip_m
    assert abs(bent.sheath_m - start.sheath_m) < 1e-9  # the sheath did not move


def test_without_the_fixture_the_plant_keeps_the_tip_out_and_the_drives_stall(params) -> None:
    """The virtual fixture taken away, ten seconds of insertion: the plant's own contact keeps
    the true tip within max_indentation_mm of the wall, the image stays an image, and the
    stalled drive's tracking error is what stops the robot (E-STOP, the dVRK's check)."""
    loop = biopsy_loop(params)
    loop.safety.wall = None
    limit = loop.simulator.plant.config.contact.max_indentation_mm * MM
    deepest, brightness = 0.0, []
    for _ in range(round(10.0 / loop.dt)):
        run_ticks(loop, 1, insertion=1.0)
        deepest = max(deepest, loop.simulator.plant.state.indentation_m)
        image = cv2.imdecode(np.frombuffer(loop.snapshot().jpeg["inner"], np.uint8), 0)
        brightness.append(float(image.mean()))
    assert 0 < deepest <= limit + 1e-9
    assert min(brightness) > 0.5 * brightness[0]
    assert loop.mode == "ESTOP"
    alarms = [e.text for e in loop.audit.entries() if e.kind == "alarm"]
    assert alarms and alarms[0].startswith("tracking error")

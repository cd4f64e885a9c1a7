"""Fault injection: one test per watchdog, each asserting the safe state within its bound,
counted in loop cycles. The loop is ticked by hand on a simulated clock (one period a tick,
however long the machine takes), so a busy machine changes nothing; the bridge's test runs in
real time, as its virtual robot does."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from app.console.clock import SimClock
from app.console.factory import build_console
from app.console.messages import parse_command
from robot.driver import RobotState
from robot.params import RobotParams
from robot.plant import PlantConfig
from robot.virtual_robot import VirtualRobot
from servo.controllers.base import ServoOutput
from servo.scenarios.schema import load_scenario


class Counter:
    """Counts the setpoints the loop sends to its driver."""

    def __init__(self, driver) -> None:
        self.sent = 0
        self._command = driver.command
        driver.command = self

    def __call__(self, q) -> None:
        self.sent += 1
        self._command(q)


@pytest.fixture()
def console(params: RobotParams):
    return build_console(params, load_scenario("static"), clock=SimClock())


def paced(loop, n: int) -> None:
    """n ticks, each one loop period after the last (simulated, or real for a real clock)."""
    for _ in range(n):
        if isinstance(loop.clock, SimClock):
            loop.clock.advance(loop.dt)
            loop.tick()
            continue
        t0 = time.monotonic()
        loop.tick()
        time.sleep(max(0.0, loop.dt - (time.monotonic() - t0)))


def ticks_until(loop, cond, limit: int) -> int:
    """Ticks (paced) until ``cond()`` holds; ``limit + 1`` if it never did."""
    for k in range(1, limit + 1):
        paced(loop, 1)
        if cond():
            return k
    return limit + 1


def within(bound_s: float, dt: float) -> int:
    """The last tick allowed: the k-th tick after a fault runs (k - 1) dt after it, and the
    safe state is due in the first tick after the bound has passed."""
    return math.floor(bound_s / dt) + 2


def servo_a_tag(loop) -> None:
    """SERVO on the first tag, converged: a fault injected next meets a robot that moves
    slowly and sees its tag in every frame (at full speed, right after the click, a frame
    blurred by the motion may lose it, which would change what the next tick does)."""
    paced(loop, 3)
    tag = loop.snapshot().telemetry["detections"][0]
    loop.submit(parse_command({"type": "click", "x": tag["centre"][0], "y": tag["centre"][1]}))
    capture_px = loop.servo.scenario.capture_px

    def converged() -> bool:
        tel = loop.snapshot().telemetry
        return tel["error_px"] is not None and tel["error_px"] < capture_px

    assert ticks_until(loop, converged, round(3.0 / loop.dt)) <= round(3.0 / loop.dt)
    assert loop.mode == "SERVO"


def alarms(loop) -> list[str]:
    return [e.text for e in loop.audit.entries() if e.kind == "alarm"]


def test_startup_holds_and_never_moves_until_armed(console) -> None:
    count = Counter(console.loop.driver)
    paced(console.loop, 10)
    assert console.loop.mode == "HOLD" and count.sent == 0


def test_teleop_deadman_released_or_stale_input_zero_velocity_within_one_cycle(console) -> None:
    loop = console.loop
    count = Counter(loop.driver)
    move = {"type": "teleop", "x": 1.0, "deadman": True, "speed": 1.0}
    loop.submit(parse_command(move))
    paced(loop, 1)
    assert loop.mode == "TELEOP" and count.sent == 1
    loop.submit(parse_command({**move, "deadman": False}))  # released
    sent = count.sent
    paced(loop, 1)
    assert count.sent == sent  # the very next cycle sends nothing
    loop.submit(parse_command(move))
    paced(loop, 1)
    sent = count.sent
    bound = loop.watchdogs.teleop_timeout_s
    n = math.ceil(bound / loop.dt)  # no fresh input from here on
    paced(loop, n - 1)
    moving = count.sent
    paced(loop, 2)  # the cycle after the bound passed, and one more
    assert moving > sent and count.sent <= moving + 1  # at most one cycle late
    paced(loop, 3)
    assert count.sent <= moving + 1


@pytest.mark.parametrize("release", ["deadman", "silence"])
def test_teleop_returns_to_hold_after_the_release_delay(console, release: str) -> None:
    loop = console.loop
    move = {"type": "teleop", "x": 1.0, "deadman": True}
    loop.submit(parse_command(move))
    paced(loop, 2)
    assert loop.mode == "TELEOP"
    if release == "deadman":
        loop.submit(parse_command({**move, "deadman": False}))
        delay = loop.config.watchdogs.teleop_release_hold_s
    else:  # no input at all: stale after the timeout, then the delay
        w = loop.config.watchdogs
        delay = w.teleop_timeout_s + w.teleop_release_hold_s
    k = ticks_until(loop, lambda: loop.mode == "HOLD", 60)
    assert math.floor(delay / loop.dt) <= k <= within(delay, loop.dt) + 1, k
    assert any("TELEOP -> HOLD" in e.text for e in loop.audit.entries())


def test_stale_camera_frames_send_nothing_and_three_in_a_row_hold(console) -> None:
    loop = console.loop
    servo_a_tag(loop)
    cam = loop.cameras["inner"]
    grab = cam.grab
    old = grab()
    cam.grab = lambda **_: dataclasses.replace(old, t_capture=loop.clock() - 0.2)  # frozen
    count = Counter(loop.driver)
    bound = loop.servo_tick.watchdogs.camera.max_in_a_row
    # the next tick reads the frame exposed before the freeze (exposure.py); each one after
    # gets a stale frame, sends nothing, and the third of them in a row holds
    assert ticks_until(loop, lambda: loop.mode == "HOLD", bound + 3) == 1 + bound == 4
    assert count.sent == 1  # on the fresh frame; nothing on the stale ones
    assert "camera frame 233 ms old" in alarms(loop)[-1]  # 0.2 s before the grab, a tick ago
    assert f"{bound} stale frames in a row" in alarms(loop)[-1]
    cam.grab = grab  # fresh frames again: still HOLD until the operator acts
    paced(loop, 5)
    assert loop.mode == "HOLD" and count.sent == 1


def test_one_late_camera_frame_is_skipped_and_servo_goes_on(console) -> None:
    """A renderer or a capture thread late once on a busy machine is no reason to end SERVO:
    that tick sends nothing, the next fresh frame is servoed on."""
    loop = console.loop
    servo_a_tag(loop)
    cam = loop.cameras["inner"]
    grab = cam.grab
    late = iter([True])

    def once_late(**kw):
        frame = grab(**kw)
        if next(late, False):
            return dataclasses.replace(frame, t_capture=frame.t_capture - 0.1)
        return frame

    cam.grab = once_late
    count = Counter(loop.driver)
    shown = []  # what the page is told each tick
    for _ in range(6):  # the late frame is exposed now and read by the second of these ticks
        paced(loop, 1)
        shown.append(loop.snapshot().telemetry["status"])
    assert loop.mode == "SERVO" and count.sent == 5
    assert shown[1] == "stale" and shown.count("stale") == 1, shown
    assert not any("camera frame" in a for a in alarms(loop))
    assert loop.servo_tick.watchdogs.camera.in_a_row == 0


def test_target_lost_for_more_than_5_frames_holds_with_an_alarm(console) -> None:
    loop = console.loop
    servo_a_tag(loop)
    loop.servo.detect = lambda image: []  # the tag leaves the view
    count = Counter(loop.driver)
    bound = loop.servo_tick.watchdogs.target_lost.max_frames
    lost_before = (
        loop.servo_tick.watchdogs.target_lost.in_a_row
    )  # frames already lost in a row (0 while the tag was seen)
    k = ticks_until(loop, lambda: loop.mode == "HOLD", bound + 3)
    assert lost_before + k == bound + 1  # held (no motion) meanwhile; HOLD on the sixth
    assert count.sent == 0 and "target lost for more than 5 frames" in alarms(loop)[-1]


@pytest.mark.parametrize("fault", ["failed", "late", "nan"])
def test_bad_solves_send_nothing_and_three_in_a_row_hold(console, fault) -> None:
    loop = console.loop
    servo_a_tag(loop)
    ctrl = loop.servo.controller

    def broken(inp):
        if fault == "nan":
            return ServoOutput(np.full(8, np.nan), "ok", 1e-3)
        return ServoOutput(np.zeros(8), fault, 0.03 if fault == "late" else 1e-3)

    ctrl.step = broken
    count = Counter(loop.driver)
    k = ticks_until(loop, lambda: loop.mode == "HOLD", 6)
    assert k == loop.servo_tick.watchdogs.solver.max_in_a_row == 3
    assert count.sent == 0 and "bad solves in a row" in alarms(loop)[-1]


def test_tracking_error_over_the_bound_for_200_ms_estops(console) -> None:
    loop = console.loop
    paced(loop, 2)
    real = loop.driver.read_state
    stuck = real().q.copy()  # a motor that no longer follows (stalled, encoder frozen)

    def read_state() -> RobotState:
        st = real()
        q = stuck.copy()
        q[0] -= 3e-3  # 3 mm behind its setpoint
        return dataclasses.replace(st, q=q)

    loop.driver.read_state = read_state
    bound = loop.config.watchdogs.tracking_error_time_s
    k = ticks_until(loop, lambda: loop.mode == "ESTOP", 20)
    assert math.floor(bound / loop.dt) <= k <= within(bound, loop.dt)
    assert "tracking error" in alarms(loop)[-1]


def test_normal_motion_stays_within_the_tracking_bound(console) -> None:
    loop = console.loop
    servo_a_tag(loop)
    paced(loop, 30)
    loop.submit(parse_command({"type": "teleop", "x": 1, "insertion": 1, "deadman": True}))
    paced(loop, 5)
    assert loop.mode in ("SERVO", "TELEOP") and not alarms(loop)


def pin_at_a_limit(loop, error_px: float) -> None:
    """Every step from now has its request cut by 1 mm, with the target ``error_px`` away."""
    step = loop.servo.step

    def pinned(*args, **kwargs):
        return dataclasses.replace(
            step(*args, **kwargs), reasons=("actuator limit",), limit_clip_m=1e-3, error_px=error_px
        )

    loop.servo.step = pinned
    loop.servo_tick.watchdogs.limit.persistence.reset()  # pinned from now (the real start may push)


def test_actuator_held_at_its_limit_for_1_s_pauses_servo(console) -> None:
    loop = console.loop
    servo_a_tag(loop)
    pin_at_a_limit(loop, error_px=50.0)  # short of the goal
    bound = loop.config.servo.watchdogs.limit_hold_s
    k = ticks_until(loop, lambda: loop.mode == "HOLD", 60)
    assert math.floor(bound / loop.dt) <= k <= within(bound, loop.dt)
    assert "pushed against its limit" in alarms(loop)[-1]
    assert "short of the target" in alarms(loop)[-1]


def test_the_tick_that_pauses_sends_nothing(console) -> None:
    """A pause holds the drives in the tick that decides it, so that tick's step is not sent:
    sent, it would only have moved the play's lead on the drives, and the held cables would
    read a play away from where they stand (servo/tick.py)."""
    loop = console.loop
    servo_a_tag(loop)
    pin_at_a_limit(loop, error_px=50.0)
    count = Counter(loop.driver)
    sent_per_tick = []
    while loop.mode == "SERVO" and len(sent_per_tick) < 60:
        before = count.sent
        paced(loop, 1)
        sent_per_tick.append(count.sent - before)
    assert loop.mode == "HOLD" and "pushed against its limit" in alarms(loop)[-1]
    assert sent_per_tick[-1] == 0  # the pausing tick
    assert sum(sent_per_tick[:-1]) >= len(sent_per_tick) - 3  # the ticks before it did send
    held = loop.driver.read_state()
    paced(loop, 3)
    assert np.array_equal(loop.driver.read_state().q, held.q)  # the hold reads still


def test_a_servo_resting_at_a_limit_within_its_tolerance_keeps_tracking(console) -> None:
    loop = console.loop
    servo_a_tag(loop)
    pin_at_a_limit(loop, error_px=0.5 * loop.servo.scenario.capture_px)
    bound = loop.config.servo.watchdogs.limit_hold_s
    paced(loop, 2 * round(bound / loop.dt))
    assert loop.mode == "SERVO" and not alarms(loop)


def test_silent_bridge_estops_within_100_ms(params: RobotParams, plant_config: PlantConfig):
    vr = VirtualRobot(params, plant_config, port=0, rate_hz=100.0).start()
    console = build_console(params, load_scenario("static"), robot_url=f"tcp://127.0.0.1:{vr.port}")
    loop = console.loop
    try:
        paced(loop, 5)
        assert loop.mode == "HOLD"
        vr.silent.set()
        bound = loop.config.watchdogs.bridge_silence_s
        # Silence is counted from the last state the console received, not from set(): on a
        # busy machine the robot's thread may send one more state after the flag is raised,
        # or the console's reader may take a state off the socket tens of ms late. A state
        # seen before a tick arrived before it, so that tick is the first after the arrival.
        last_t, k = loop.driver.read_state().t, 0
        for _ in range(20):
            t = loop.driver.read_state().t
            last_t, k = t, (1 if t != last_t else k + 1)
            paced(loop, 1)
            if loop.mode == "ESTOP":
                break
        assert loop.mode == "ESTOP"
        assert k <= within(bound, loop.dt)
        assert "bridge silent" in alarms(loop)[-1]
    finally:
        loop.driver.close()
        vr.stop()


def test_a_short_soak_survives_the_rotating_faults(params: RobotParams) -> None:
    from app.perf.soak import soak_benchmark

    res = soak_benchmark(params, minutes=0.3)
    assert res["unhandled_exceptions"] == 0, res["exceptions"]
    assert res["operator_cycles"] >= 1 and res["frames_to_observers"] > 100
    assert res["loop_hz"] > 25


@pytest.mark.parametrize("running", [False, True], ids=["killed-or-frozen", "busy"])
def test_a_late_heartbeat_holds_at_once_if_the_web_process_is_not_running(console, running):
    """SERVO, the web process's heartbeat late: one that is not running (killed, frozen)
    holds the robot in the first cycle past web_silence_s; one that runs (starved for the
    interpreter on a busy machine) keeps servoing until web_busy_silence_s."""
    loop = console.loop
    cfg = loop.config.watchdogs
    servo_a_tag(loop)
    last_beat = loop.clock()  # on the loop's simulated clock: the silence counts its cycles
    loop.web_heartbeat = lambda: time.monotonic() - (loop.clock() - last_beat)
    loop.web_running = lambda: running
    k = ticks_until(loop, lambda: loop.mode == "HOLD", 100)
    bound_s = cfg.web_busy_silence_s if running else cfg.web_silence_s
    assert bound_s < k * loop.dt <= bound_s + loop.dt, (k, alarms(loop))
    assert ("though running" if running else "and not running") in alarms(loop)[-1]

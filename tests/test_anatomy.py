"""The robot's distance to the ventricle walls (robot/meshes/clearance.py) and teleoperation's
virtual fixture at them (servo/safety.py WallFixture), in the biopsy scenario's phantom."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from app.console.clock import SimClock
from app.console.factory import build_console
from app.console.messages import parse_command
from robot.meshes.clearance import ellipsoid_distance, union_distance
from robot.meshes.phantom import Ellipsoid
from robot.params import MM, RobotParams
from servo.safety import WALL_STOP
from servo.scenarios.schema import load_scenario
from servo.scenarios.world import cavities_of


def test_distances_to_a_sphere_and_an_ellipsoid_are_exact() -> None:
    ball = Ellipsoid(np.array([0.01, 0.02, 0.03]), np.full(3, 0.01))
    pts = ball.centre + np.array([[0, 0, 0.004], [0, 0.03, 0], [0, 0, 0]])
    assert ellipsoid_distance(ball, pts) == pytest.approx([0.006, -0.02, 0.01], abs=1e-8)  # 10 nm
    # an elongated, rotated ellipsoid against the nearest vertex of a fine mesh of it
    rot = cv2.Rodrigues(np.array([0.3, -0.5, 0.2]))[0]
    e = Ellipsoid(np.array([0.0, 0.01, 0.05]), np.array([0.0075, 0.0255, 0.0095]), rot)
    pts = e.centre + np.random.default_rng(1).normal(scale=0.012, size=(40, 3))
    nearest = np.linalg.norm(e.mesh(7).vertices[None] - pts[:, None], axis=-1).min(axis=1)
    signed = ellipsoid_distance(e, pts)
    assert np.abs(np.abs(signed) - nearest).max() < 0.02 * MM  # the mesh's own coarseness
    assert np.array_equal(signed > 0, e.contains(pts))


def test_the_union_is_never_farther_than_the_truth() -> None:
    """Inside two overlapping spheres the reported distance is a lower bound (the safe side);
    outside both it is the nearest one's."""
    a = Ellipsoid(np.zeros(3), np.full(3, 0.01))
    b = Ellipsoid(np.array([0.015, 0.0, 0.0]), np.full(3, 0.01))
    pts = np.array([[0.0075, 0.0, 0.0], [-0.005, 0.0, 0.0], [0.04, 0.0, 0.0]])
    d = union_distance([a, b], pts)
    true_mid = np.sqrt(0.01**2 - 0.0075**2)  # the waist where the spheres meet
    assert d[0] <= true_mid + 1e-12 and d[1] == pytest.approx(0.005)
    assert d[2] == pytest.approx(-0.015)


def _tip_in_cavities(loop) -> float:
    """The plant's true tip (not the model's) against the walls [m] (negative: in tissue)."""
    tip = loop.driver.plant.state.frames["inner_tip"][:3, 3]
    return float(union_distance(loop.clearance.cavities, tip[None])[0])


def test_holding_insertion_stops_the_tip_before_the_wall_and_backing_out_is_free(
    params: RobotParams,
) -> None:
    """Ten seconds of full-speed insertion in TELEOP: the tip slows inside the margin and stops
    before the wall, the page is told why, the inner image never goes dark; withdrawing to
    where it started is free and gives the clearance back."""
    loop = build_console(params, load_scenario("biopsy"), clock=SimClock()).loop
    stop_m = loop.config.servo.anatomy.wall_stop_mm * MM

    def tick(**move: float) -> dict:
        loop.submit(parse_command({"type": "teleop", "deadman": True, "speed": 1.0, **move}))
        loop.clock.advance(loop.dt)
        loop.tick()
        return loop.snapshot().telemetry

    q0 = loop.driver.read_state().q
    start = loop.clearance.at(q0).tip_m
    lows, brightness, stopped = [], [], False
    for _ in range(round(10.0 / loop.dt)):
        tel = tick(insertion=1.0)
        lows.append(tel["wall_mm"][0] * MM)
        stopped |= WALL_STOP in tel["active"]
        image = cv2.imdecode(np.frombuffer(loop.snapshot().jpeg["inner"], np.uint8), 0)
        brightness.append(float(image.mean()))
    assert loop.mode == "TELEOP" and stopped
    assert min(lows) >= stop_m - 0.05 * MM, (start, min(lows))  # the model's tip
    assert _tip_in_cavities(loop) > 0  # the true tip too: still in the fluid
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


def test_servoing_to_a_patch_behind_the_wall_stops_the_tip_and_pauses(params: RobotParams) -> None:
    """A tissue patch to the right can only be centred by swinging the tip into the third
    ventricle's wall: the servo's steps are cut at the stop distance and, held there short of
    the target for limit_hold_s, SERVO pauses with an alarm that says why."""
    loop = build_console(params, load_scenario("biopsy"), clock=SimClock()).loop
    stop_m = loop.config.servo.anatomy.wall_stop_mm * MM

    def ticks(n: int) -> list[float]:
        tips = []
        for _ in range(n):
            loop.clock.advance(loop.dt)
            loop.tick()
            tips.append(loop.snapshot().telemetry["wall_mm"][0] * MM)
        return tips

    ticks(3)
    loop.submit(parse_command({"type": "click", "x": 465.0, "y": 295.0}))
    tips = ticks(round(3.0 / loop.dt))
    assert min(tips) >= stop_m - 0.05 * MM and _tip_in_cavities(loop) > 0
    assert loop.mode == "HOLD"
    alarms = [e.text for e in loop.audit.entries() if e.kind == "alarm"]
    assert alarms and "ventricle wall" in alarms[-1]


def test_no_anatomy_no_fixture(params: RobotParams) -> None:
    loop = build_console(params, load_scenario("static"), clock=SimClock()).loop
    assert cavities_of(load_scenario("static")) == [] and loop.clearance is None
    assert loop.safety.wall is None


def test_the_tip_turns_amber_inside_the_margin_and_red_at_the_stop() -> None:
    from app.console.scene3d import AT_WALL, CLEAR, NEAR_WALL, proximity_colour

    shown = [proximity_colour(d, 0.5, 2.0) for d in (3.0, 2.0, 1.0, 0.5, -1.0)]
    assert shown == [CLEAR, CLEAR, NEAR_WALL, AT_WALL, AT_WALL]

"""One closed visual-servoing loop in simulation, frame by frame, like the console's loop:

    plant advances -> camera renders -> tags detected -> Jacobian estimated ->
    controller step -> safety layer -> driver command

It runs as fast as the machine allows (simulated time), and records a ``Trace``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from robot import kinematics as K
from robot.params import MM, RobotParams
from robot.plant import ForcepsDisturbance, load_plant_config
from robot.simulated_driver import SimulatedRobot
from servo.camera.model import FRAME_RATE_HZ, CameraModel, default_camera
from servo.camera.sources import SimulatedCamera
from servo.render.renderer import EndoscopeRenderer, RenderSettings
from servo.scenarios.schema import Scenario
from servo.scenarios.world import World
from servo.visual_servo import VisualServo

FRAME_S = 1 / FRAME_RATE_HZ  # one simulated frame: one tick
DEG = np.pi / 180


@dataclass
class Trace:
    """What one trial did, one row per frame."""

    t: list[float] = field(default_factory=list)
    error_px: list[float] = field(default_factory=list)  # NaN when the target was not seen
    feature: list[np.ndarray] = field(default_factory=list)
    goal: list[np.ndarray] = field(default_factory=list)
    q: list[np.ndarray] = field(default_factory=list)  # plant motor positions
    status: list[str] = field(default_factory=list)
    solve_s: list[float] = field(default_factory=list)
    active: list[tuple[str, ...]] = field(default_factory=list)
    following: list[bool] = field(default_factory=list)
    disturbed: list[bool] = field(default_factory=list)
    out_of_bounds: int = 0  # frames with the feature outside the output bounds
    limit_violation_m: float = 0.0  # worst excursion of the plant beyond its actuator limits
    wall_s: float = 0.0
    frame_s: list[float] = field(default_factory=list)  # wall time of each loop iteration

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(getattr(self, k)) for k in ("t", "error_px", "solve_s")}


def start_q(scenario: Scenario, params: RobotParams) -> np.ndarray:
    st = scenario.start
    phi = np.array(
        [
            st.insertion_mm * MM,
            st.sheath_bend_deg * DEG,
            st.sheath_direction_deg * DEG,
            st.extension_mm * MM,
            st.endoscope_bend_deg * DEG,
            st.endoscope_direction_deg * DEG,
        ]
    )
    return K.actuators(phi, params)


@dataclass
class Trial:
    """One trial of a scenario: one target (and, for CAIR, one letter)."""

    scenario: Scenario
    params: RobotParams
    target: int
    letter: str | None = None
    controller_kind: str | None = None
    seed: int = 0
    jacobian_update: str | None = None
    camera_model: CameraModel = field(default_factory=default_camera)
    # called each frame with (t, state, image, step, goal, target): e.g. a session recorder
    observer: Callable[..., None] | None = None
    # a re-run of a recorded session: its start configuration, its goal over time, and the
    # session time at which this trial starts (moving boards are where they were then)
    q0: np.ndarray | None = None
    goal_fn: Callable[[float], np.ndarray] | None = None
    t_offset_s: float = 0.0
    # False (the default): a solve is "late" by a simulated compute time, so a run gives the
    # same numbers on a busy machine; True: by the measured time, as on the robot
    wall_clock: bool = False

    def run(self, duration_s: float | None = None) -> Trace:
        sc, p = self.scenario, self.params
        cfg = load_plant_config().with_overrides(sc.plant).with_overrides({"seed": self.seed})
        robot = SimulatedRobot(p, cfg, start_q(sc, p) if self.q0 is None else self.q0)
        for d in sc.disturbances:
            robot.plant.disturbances.append(
                ForcepsDisturbance(
                    d.start_s, d.duration_s, d.push_N, d.shake_N, d.shake_hz, seed=self.seed
                )
            )
        world = World.build(sc, p, self.letter)
        cam_key = f"{sc.camera}_camera"
        # headless: render grey (what the detector reads); the console renders colour
        renderer = EndoscopeRenderer(self.camera_model, RenderSettings(seed=self.seed, grey=True))
        camera = SimulatedCamera(
            self.camera_model, world.scene, lambda: robot.plant.state.frames[cam_key], renderer
        )
        tag_sizes = {m.tag_id: m.size for m in world.board.markers}
        servo = VisualServo(
            p,
            self.camera_model,
            sc,
            self.controller_kind,
            self.jacobian_update,
            self.target,
            tag_sizes,
        )
        if not self.wall_clock:
            servo.controller.budget = servo.controller.budget.simulated()
        trace = Trace()
        wall0 = time.perf_counter()
        n = round((duration_s or sc.duration_s) / FRAME_S)
        for k in range(n):
            tf = time.perf_counter()
            t = k * FRAME_S
            world.update(t + self.t_offset_s)
            state = robot.read_state()
            frame = camera.grab()
            goal = world.goal(t) if self.goal_fn is None else self.goal_fn(t)
            step = servo.step(frame.image, state.q, state.setpoint, goal, FRAME_S)
            if self.observer is not None:
                self.observer(t, state, frame.image, step, goal, self.target)
            if step.centre_px is None:
                robot.stop()
            else:
                robot.command(step.command)
                if not servo.in_output_box(step.features_px):
                    trace.out_of_bounds += 1
            status, solve, active, err = step.status, step.solve_time_s, step.active, step.error_px
            s = step.centre_px if step.centre_px is not None else np.full(2, np.nan)
            robot.advance(FRAME_S)
            motor = robot.plant.state.motor_q
            trace.limit_violation_m = max(
                trace.limit_violation_m, float(np.max(np.maximum(motor - p.q_max, p.q_min - motor)))
            )
            trace.t.append(t)
            trace.error_px.append(err)
            trace.feature.append(s)
            trace.goal.append(goal)
            trace.q.append(motor.copy())
            trace.status.append(status)
            trace.solve_s.append(solve)
            trace.active.append(active)
            trace.following.append(world.following(t))
            trace.disturbed.append(
                any(d.start_s <= t <= d.start_s + d.duration_s for d in sc.disturbances)
            )
            trace.frame_s.append(time.perf_counter() - tf)
        trace.wall_s = time.perf_counter() - wall0
        return trace

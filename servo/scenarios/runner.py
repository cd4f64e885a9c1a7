"""One closed visual-servoing loop in simulation, frame by frame, running the console's own
servo tick (servo/tick.py: the same order, the same watchdogs, the same period):

    world moves -> read the robot -> camera renders -> servo tick (detect, estimate, control,
    safety, watchdogs) -> write the command -> the plant advances one period

It runs as fast as the machine allows (simulated time), and records a ``Trace``. A watchdog
that would have paused the console pauses the trial too: the alarm is in the trace, and the
robot holds from then on (the bench does not click again for the surgeon).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from robot import kinematics as K
from robot.params import MM, RobotParams
from robot.plant import EMTracker, ForcepsDisturbance, load_plant_config
from robot.simulated_driver import SimulatedRobot
from robot.transmission import SEGMENT_CABLES, compensated, play_compensation_of
from servo.camera.model import CameraModel, default_camera
from servo.camera.sources import Frame, SimulatedCamera
from servo.config import ServoConfig, default_servo_config
from servo.jacobian import initialise_jacobian
from servo.render.renderer import EndoscopeRenderer, RenderSettings, Scene, surface_point
from servo.scenarios.schema import Scenario
from servo.scenarios.world import World, walls_of
from servo.tick import ServoOutcome, ServoTick
from servo.visual_servo import VisualServo

FRAME_S = default_servo_config().period_s  # one simulated frame: one tick (servo.toml)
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
    period_s: float = FRAME_S  # one row: one tick
    alarms: list[tuple[float, str]] = field(default_factory=list)  # (t, why SERVO paused)
    held_short_frames: int = 0  # frames the servo was held short of its target (servo/shortfall.py)
    # a markerless trial's truth: where the clicked point really is in each frame (NaN in tag
    # trials), and its distance to the goal, beside what the patch tracker measured
    true_feature: list[np.ndarray] = field(default_factory=list)
    true_error_px: list[float] = field(default_factory=list)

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


def simulated_robot(
    scenario: Scenario, params: RobotParams, seed: int, q0: np.ndarray | None = None
) -> SimulatedRobot:
    """The scenario's plant (its overrides, its disturbances, its anatomy's walls) at its start
    or at ``q0``: the bench's and the simulated console's."""
    cfg = load_plant_config().with_overrides(scenario.plant).with_overrides({"seed": seed})
    q = start_q(scenario, params) if q0 is None else q0
    robot = SimulatedRobot(params, cfg, q, walls_of(scenario, params))
    for d in scenario.disturbances:
        robot.plant.disturbances.append(
            ForcepsDisturbance(d.start_s, d.duration_s, d.push_N, d.shake_N, d.shake_hz, seed=seed)
        )
    return robot


def tracker_jacobian(
    scenario: Scenario, params: RobotParams, seed: int, q0: np.ndarray | None = None
) -> np.ndarray:
    """Eq. (j+)/(jhat0) before the trial, as the paper measures it before an experiment: the
    EM tracker on the inner tip of the trial's plant (the same seed: the same manufacturing
    errors), +-steps of each actuator at the start. A robot of its own, without the forceps, so
    the trial's plant starts untouched at its own t = 0."""
    jc = scenario.jacobian
    robot = simulated_robot(scenario, params, seed, q0)
    robot.plant.disturbances.clear()
    tracker = EMTracker(robot.plant, seed=seed)

    def wait(seconds: float) -> None:
        for _ in range(round(seconds / FRAME_S)):
            robot.advance(FRAME_S)

    def read() -> np.ndarray:
        return tracker.read(jc.tracker_samples)

    steps = np.asarray(jc.tracker_steps_mm) * MM
    # in cable positions, as the trial's
    driver = compensated(robot, params, FRAME_S, scenario.controller.lag_time_constant_s)
    return initialise_jacobian(driver, read, wait, steps, jc.tracker_settle_s)


def simulated_camera(
    scenario: Scenario,
    model: CameraModel,
    scene: Scene,
    pose_fn: Callable[[], np.ndarray],
    seed: int,
    grey: bool = False,
    clock: Callable[[], float] = time.monotonic,
) -> SimulatedCamera:
    """A simulated camera with the scenario's camera effects (latency, lost frames, noise,
    blur, gain): the bench's and the simulated console's."""
    fx = scenario.camera_effects
    settings = fx.render_settings(RenderSettings(seed=seed, grey=grey))
    renderer = EndoscopeRenderer(model, settings)
    return SimulatedCamera(
        model, scene, pose_fn, renderer, fx.latency_frames, clock, fx.dropped_fraction, seed
    )


@dataclass
class Trial:
    """One trial of a scenario: one target (and, for CAIR, one letter)."""

    scenario: Scenario
    params: RobotParams
    target: int | None  # a tag id (None: a markerless trial, ``patch_px``)
    letter: str | None = None
    controller_kind: str | None = None
    seed: int = 0
    jacobian_update: str | None = None
    camera_model: CameraModel = field(default_factory=default_camera)
    # called each SERVO frame with (t, state, image, ServoOutcome, goal, target): e.g. a
    # session recorder
    observer: Callable[..., None] | None = None
    # a re-run of a recorded session: its start configuration, its goal over time, and the
    # session time at which this trial starts (moving boards are where they were then)
    q0: np.ndarray | None = None
    goal_fn: Callable[[float | np.ndarray], np.ndarray] | None = None  # s_G at t (or times t)
    t_offset_s: float = 0.0
    # a re-run: the play the session compensated at t, [sheath, endoscope] [mm] (a play
    # calibrated in the console changes it); applied where the device compensates one
    play_mm_fn: Callable[[float], np.ndarray] | None = None
    # False (the default): a solve is "late" by a simulated compute time, so a run gives the
    # same numbers on a busy machine; True: by the measured time, as on the robot
    wall_clock: bool = False
    config: ServoConfig = field(default_factory=default_servo_config)  # period, watchdogs
    colour: bool = False  # render colour, as the console does (slower; grey is what's read)
    click_s: float = 0.0  # the robot holds this long before the servo starts (the click)
    patch_px: tuple[float, float] | None = None  # a markerless trial: the point clicked

    def _click_patch(
        self, servo: VisualServo, frame: Frame, scene: Scene
    ) -> tuple[np.ndarray | None, str | None]:
        """Start tracking the clicked point, as the console does: where it is in the scene
        (the truth the trial is judged by), or None and why nothing there can be tracked."""
        px = np.asarray(self.patch_px, float)
        refused = "no camera pose" if frame.pose is None else servo.start_patch(frame.image, px)
        if refused is not None:
            return None, refused
        ray = np.append(self.camera_model.normalise(px[None])[0], 1.0)
        return surface_point(scene, frame.pose, ray), None

    def _true_image(self, point: np.ndarray | None, frame: Frame) -> np.ndarray:
        if point is None or frame.pose is None:
            return np.full(2, np.nan)
        inv = np.linalg.inv(frame.pose)
        p_cam = inv[:3, :3] @ point + inv[:3, 3]
        return self.camera_model.project(p_cam[None])[0] if p_cam[2] > 0 else np.full(2, np.nan)

    def run(self, duration_s: float | None = None) -> Trace:
        sc, p, dt = self.scenario, self.params, self.config.period_s
        robot = simulated_robot(sc, p, self.seed, self.q0)
        # the servo works in cable positions, as the console's loop (app/console/factory.py)
        driver = compensated(robot, p, dt, sc.controller.lag_time_constant_s)
        world = World.build(sc, p, self.letter)
        cam_key = f"{sc.camera}_camera"
        # headless, the bench renders grey (what the detector reads); the console renders
        # colour, and so does the bench with ``colour`` (a run then matches the console's)
        camera = simulated_camera(
            sc,
            self.camera_model,
            world.scene,
            lambda: robot.plant.state.frames[cam_key],
            self.seed,
            grey=not self.colour,
        )
        tag_sizes = {m.tag_id: m.size for m in world.board.markers}
        jhat0 = None
        if sc.jacobian.initial == "tracker":
            jhat0 = tracker_jacobian(sc, p, self.seed, self.q0)
        servo = VisualServo(
            p,
            self.camera_model,
            sc,
            self.controller_kind,
            self.jacobian_update,
            self.target,
            tag_sizes,
            period_s=dt,
            initial_tip_jacobian=jhat0,
        )
        if not self.wall_clock:
            servo.controller.budget = servo.controller.budget.simulated()
        tick = ServoTick(servo, self.config)
        tick.start()
        play_fn = self.play_mm_fn
        compensation = None if play_fn is None else play_compensation_of(driver)
        trace = Trace(period_s=dt)
        servoing = True
        wall0 = time.perf_counter()
        n_hold = round(self.click_s / dt)
        n = n_hold + round((duration_s or sc.duration_s) / dt)
        clicked: np.ndarray | None = None  # a markerless trial's point in the scene
        for k in range(n):
            tf = time.perf_counter()
            t = k * dt
            world.update(t + self.t_offset_s)
            if compensation is not None and play_fn is not None:  # as the session's console
                play_m = np.asarray(play_fn(t), float) * MM
                now = compensation.play_m()
                for cables, value in zip(SEGMENT_CABLES.values(), play_m, strict=True):
                    if now[cables[0]] != value:
                        compensation.set_play(cables, float(value))
            state = driver.read_state()
            frame = camera.grab(at=t)  # the newest frame that has arrived, stamped when shot
            if k < n_hold:  # before the click: the robot holds, the world goes on
                robot.advance(dt)
                continue
            goal_of = world.goal if self.goal_fn is None else self.goal_fn
            goal = goal_of(t)
            if k == n_hold and self.patch_px is not None:
                clicked, refused = self._click_patch(servo, frame, world.scene)
                if clicked is None:
                    where = f"({self.patch_px[0]:.0f}, {self.patch_px[1]:.0f}) px"
                    trace.alarms.append((t, f"nothing to track at {where}: {refused}"))
                    servoing = False
            ahead = goal_of(servo.ahead_times(t, dt))  # the path ahead (a held goal: repeated)
            age = t - frame.t_capture
            out = tick.run(t, frame, age, state, goal, ahead) if servoing else None
            step = None if out is None else out.step
            if self.observer is not None and out is not None and step is not None:
                self.observer(t, state, frame.image, out, goal, self.target)
            if out is not None:
                if out.stop:
                    driver.stop()
                if out.send is not None:
                    driver.command(out.send.commanded)
                if out.pause is not None:
                    trace.alarms.append((t, out.pause))
                    driver.stop()
                    servoing = False
            if step is not None and step.held_short is not None:
                trace.held_short_frames += 1
            if step is not None and step.centre_px is not None:
                if not servo.in_output_box(step.features_px):
                    trace.out_of_bounds += 1
            robot.advance(dt)
            motor = robot.plant.state.motor_q
            trace.limit_violation_m = max(
                trace.limit_violation_m, float(np.max(np.maximum(motor - p.q_max, p.q_min - motor)))
            )
            seen = step is not None and step.centre_px is not None
            trace.t.append(t)
            error_px = step.error_px if step is not None else float("nan")
            if seen and age > 0:  # a late frame is judged against the goal when it was shot:
                # the camera's delay on a moving goal is not the servo's tracking error
                error_px = float(np.linalg.norm(step.centre_px - goal_of(frame.t_capture)))
            trace.error_px.append(error_px)
            trace.feature.append(step.centre_px if seen else np.full(2, np.nan))
            trace.goal.append(goal)
            trace.q.append(motor.copy())
            trace.status.append(_status(out))
            trace.solve_s.append(step.solve_time_s if step is not None else 0.0)
            trace.active.append(step.active if step is not None else ())
            trace.following.append(world.following(t))
            trace.disturbed.append(
                any(d.start_s <= t <= d.start_s + d.duration_s for d in sc.disturbances)
            )
            truth = self._true_image(clicked, frame)
            trace.true_feature.append(truth)
            trace.true_error_px.append(float(np.linalg.norm(truth - goal)))
            trace.frame_s.append(time.perf_counter() - tf)
        trace.wall_s = time.perf_counter() - wall0
        return trace


def _status(out: ServoOutcome | None) -> str:
    """A frame's status in the trace: its step's, else why no step ran on it."""
    if out is None:
        return "paused"
    if out.step is not None:
        return str(out.step.status)
    if out.repeat is not None:
        return "repeat"  # the frame was stepped on already (lost on its way): nothing sent
    return "stale" if out.stale is not None else "paused"

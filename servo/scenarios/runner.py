"""One closed visual-servoing loop in simulation, frame by frame, like the console's loop:

    plant advances -> camera renders -> tags detected -> Jacobian estimated ->
    controller step -> safety layer -> driver command

It runs as fast as the machine allows (simulated time), and records a ``Trace``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from robot import kinematics as K
from robot.driver import SimulatedRobot
from robot.params import RobotParams
from robot.plant import ForcepsDisturbance, load_plant_config
from servo.camera.model import CameraModel, default_camera
from servo.camera.sources import SimulatedCamera
from servo.controllers.base import ServoInput
from servo.controllers.ibvs import AdaptiveGain, IBVSController
from servo.controllers.mpc import MPCSettings, VisualMPC
from servo.estimator import JacobianEstimator
from servo.features import feature_vector, goal_vector
from servo.render.renderer import EndoscopeRenderer, RenderSettings
from servo.safety import SafetyLayer
from servo.scenarios.schema import Scenario
from servo.scenarios.world import World
from servo.vision.apriltag import TagDetector

FRAME_S = 1 / 30
ROI_HALF_PX = 90
DEG, MM = np.pi / 180, 1e-3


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


def make_controller(scenario: Scenario, kind: str | None = None):
    c = scenario.controller
    kind = kind or c.kind
    if kind == "ibvs":
        gain = (
            AdaptiveGain(c.gain_at_zero_per_s, c.gain_per_s, 0.05)
            if c.adaptive_gain
            else c.gain_per_s
        )
        return IBVSController(gain=gain)
    if kind == "mpc":
        settings = MPCSettings(
            horizon=c.horizon,
            q_weight=tuple(c.q_weight),
            r_weight=c.r_weight,
            rate_weight=c.rate_weight,
            insertion_weight=c.insertion_weight,
        )
        n_features = 2 if scenario.features == "centre" else 8
        return VisualMPC(n_features, settings, camera_box=c.camera_box)
    raise ValueError(f"unknown controller {kind!r} (mpc or ibvs)")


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

    def run(self, duration_s: float | None = None) -> Trace:
        sc, p = self.scenario, self.params
        cfg = load_plant_config().with_overrides(sc.plant).with_overrides({"seed": self.seed})
        robot = SimulatedRobot(p, cfg, start_q(sc, p))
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
        detector = TagDetector(self.camera_model)
        estimator = JacobianEstimator(
            p, self.camera_model, self.jacobian_update or sc.jacobian.update, sc.camera
        )
        controller = make_controller(sc, self.controller_kind)
        tag_size = next(m.size for m in world.board.markers if m.tag_id == self.target)
        c = sc.controller
        box = None if sc.camera_box_mm is None else np.asarray(sc.camera_box_mm) * MM
        safety = SafetyLayer(p)
        cm = self.camera_model
        reach = (cm.field_radius_px or cm.width / 2) - c.output_margin_px
        image_lo, image_hi = cm.centre - reach / np.sqrt(2), cm.centre + reach / np.sqrt(2)
        trace = Trace()
        last: np.ndarray | None = None
        prev_feature = prev_q = None
        started = False
        wall0 = time.perf_counter()
        n = round((duration_s or sc.duration_s) / FRAME_S)
        for k in range(n):
            tf = time.perf_counter()
            t = k * FRAME_S
            world.update(t)
            state = robot.read_state()
            frame = camera.grab()
            roi = None if last is None else (*(last - ROI_HALF_PX), *(last + ROI_HALF_PX))
            found = [d for d in detector.detect(frame.image, roi) if d.tag_id == self.target]
            if not found and roi is not None:
                found = [d for d in detector.detect(frame.image) if d.tag_id == self.target]
            goal = world.goal(t)
            status, solve, active = "lost", 0.0, ()
            setpoint = state.setpoint
            if found:
                det = found[0]
                last = det.centre_px
                depth = (
                    sc.jacobian.desired_depth_mm * MM
                    if sc.jacobian.depth == "desired"
                    else det.depth
                )
                s = feature_vector(det, sc.features)
                goal_s = goal_vector(
                    goal, det, sc.features, tag_size, cm.fx, sc.jacobian.desired_depth_mm * MM
                )
                if prev_feature is not None and len(prev_feature) == len(s):
                    estimator.observe(state.q - prev_q, s - prev_feature)
                prev_feature, prev_q = s, state.q
                # the model's configuration is the setpoint (the IMC model state); the camera
                # constraint is linearised there too, from the same pose evaluation
                jac = estimator.estimate(setpoint, s, goal_s, depth)
                if not started:
                    controller.reset(s)
                    started = True
                lo, hi = safety.limits_at(setpoint)
                motion = estimator.motion
                out = controller.step(
                    ServoInput(
                        q=setpoint,
                        features=s,
                        goal=goal_s,
                        jacobian=jac,
                        dt=FRAME_S,
                        q_lo=lo,
                        q_hi=hi,
                        qdot_max=p.qdot_max,
                        image_lo=image_lo,
                        image_hi=image_hi,
                        camera_position=motion.pose[:3, 3],
                        camera_jacobian=motion.position_jacobian,
                        camera_lo=None if box is None else box[:3],
                        camera_hi=None if box is None else box[3:],
                    )
                )
                status, solve, active = out.status, out.solve_time_s, out.active
                safe = safety.filter(setpoint, setpoint + out.dq, FRAME_S)
                robot.command(safe.q)
                if isinstance(controller, VisualMPC):
                    controller.applied(safe.q - setpoint, jac)
                err = float(np.linalg.norm(det.centre_px - goal))
                pts = s.reshape(-1, 2)
                if np.any(pts < image_lo) or np.any(pts > image_hi):
                    trace.out_of_bounds += 1
                s = det.centre_px
            else:
                robot.stop()
                err, s = float("nan"), np.full(2, np.nan)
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

"""One visual-servoing step, as the bench and the console both run it:

    detect the target (in a window around its last position) -> features and goal ->
    Jacobian at the setpoint -> controller -> safety layer -> the command to send

``VisualServo.step`` never blocks and never returns an unsafe command: without the target, or
on a failed solve, the command is the current setpoint (hold).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from robot.params import (
    MM,  # metres per millimetre
    RobotParams,
)
from servo.camera.model import CameraModel
from servo.config import default_servo_config
from servo.controllers.base import (
    PAST_PERIODS,
    ServoController,
    ServoInput,
    SolveStatus,
    WallRow,
)
from servo.controllers.ibvs import AdaptiveGain, IBVSController
from servo.controllers.mpc import MPCSettings, VisualMPC
from servo.controllers.trend import TrendSettings
from servo.estimator import JacobianEstimator
from servo.features import feature_vector, goal_vector
from servo.goal_watch import follows_path
from servo.render.renderer import RenderSettings
from servo.safety import SafetyLayer
from servo.scenarios.schema import Scenario
from servo.settle import SettleLatch
from servo.vision.apriltag import Detection, TagDetector
from servo.vision.patch_tracker import PatchTracker

ROI_HALF_PX = 90  # the tracked tag's search window, half its side, at most [px]
# ... and as wide as the tag needs: its own size (the corners' reach from the centre) with
# the quiet zone around it, and twice its last motion between detections (the same step
# again, and as much more for an accelerating one). A 17 px tag at rest is searched in a
# 51 px half-width, a third of the ROI_HALF_PX window's cost (0.2 ms, not 0.7); one that
# left the window is found by the whole-frame search after it, as before
WINDOW_TAG_SCALE = 2.5
WINDOW_MOTION_SCALE = 2.0
WINDOW_MARGIN_PX = 8.0
WINDOW_MIN_HALF_PX = 32.0
# the straightened search (``TagDetector.detect_undistorted``) is for the lens's bending of a
# tag's sides, which matters in the field's outer half only: nearer the centre a tag lost
# by the plain searches (the LED's glare, blur) is not helped by straightening, and there a
# second look at another scale found one now and then, which changed a settled servo's path
# by micrometres and met the play's leak (docs/cameras.md: a farther board's tag 3 then
# took 3.8 s, not 0.63 s, to stay within capture)
STRAIGHTEN_BEYOND_FIELD_FRACTION = 0.5


def _ibvs(scenario: Scenario, period_s: float) -> ServoController:
    c = scenario.controller
    gain = (
        AdaptiveGain(c.gain_at_zero_per_s, c.gain_per_s, 0.05) if c.adaptive_gain else c.gain_per_s
    )
    return IBVSController(gain=gain)


def _tag_step_px(scenario: Scenario) -> float | None:
    """A tag's largest image step in a period whose motion blur the tag detector still
    reads: the streak it takes over the shutter's share of the period (None: no bound). A
    markerless patch is not bounded: its tracker follows blur, and a paced patch was held off
    its point with no alarm more often (docs/servoing.md, "Unseen cases")."""
    exposure = scenario.camera_effects.render_settings(RenderSettings()).exposure
    blur_px = scenario.controller.blur_px
    return blur_px / exposure if blur_px > 0 and exposure > 0 else None


def _mpc(scenario: Scenario, period_s: float) -> ServoController:
    c = scenario.controller
    settings = MPCSettings(
        horizon=c.horizon,
        q_weight=tuple(c.q_weight),
        r_weight=c.r_weight,
        rate_weight=c.rate_weight,
        insertion_weight=c.insertion_weight,
        reference_time_s=c.reference_time_s,
        frame_s=period_s,
        preview=c.preview,
        lag_time_constant_s=c.lag_time_constant_s,
        trend=TrendSettings(c.trend_decay, c.trend_smoothing, c.trend_noise_px),
    )
    return VisualMPC(2 if scenario.features == "centre" else 8, settings, camera_box=c.camera_box)


# name -> factory from the scenario's [controller] table and the tick's period: a new
# controller is one entry
CONTROLLERS: dict[str, Callable[[Scenario, float], ServoController]] = {
    "ibvs": _ibvs,
    "mpc": _mpc,
}


def make_controller(
    scenario: Scenario, period_s: float, kind: str | None = None
) -> ServoController:
    kind = kind or scenario.controller.kind
    if kind not in CONTROLLERS:
        raise ValueError(f"unknown controller {kind!r} ({' or '.join(CONTROLLERS)})")
    return CONTROLLERS[kind](scenario, period_s)


@dataclass(frozen=True)
class ServoStep:
    command: np.ndarray  # (8,) setpoint to send (the current one when holding)
    status: SolveStatus | str  # controller status, or "lost" / "idle"
    detections: list[Detection] = field(default_factory=list)
    centre_px: np.ndarray | None = None  # the target's centre, if seen
    features_px: np.ndarray | None = None  # s(k): the centre, or the four corners
    error_px: float = float("nan")
    solve_time_s: float = 0.0
    active: tuple[str, ...] = ()
    predicted_px: np.ndarray | None = None  # (Np, 2) predicted centre path
    reasons: tuple[str, ...] = ()  # what the safety layer changed
    predicted_q: np.ndarray | None = None  # (Np, 8) the controller's planned setpoints
    requested: np.ndarray | None = None  # (8,) the controller's setpoint before the safety layer
    jacobian_weight: float | None = None  # w of eq. (jhat) when blending, else None
    limit_clip_m: float = 0.0  # how far the position and bend limits pulled it back [m]
    settled: bool = False  # the servo had arrived: the setpoint held (servo/settle.py)
    held_short: str | None = None  # the limits holding it short of the target (servo/shortfall.py)


@dataclass
class VisualServo:
    params: RobotParams
    camera_model: CameraModel
    scenario: Scenario  # controller, Jacobian, features and the camera box come from here
    controller_kind: str | None = None
    jacobian_update: str | None = None
    target: int | None = None
    tag_sizes: dict[int, float] = field(default_factory=dict)  # [m]; default 3 mm
    period_s: float = field(default_factory=lambda: default_servo_config().period_s)
    # the tracker's J_hat(0) of the inner tip (eq. jhat0), measured where every run starts
    # (the bench's trials): each run's first Jacobian estimate takes its translation
    initial_tip_jacobian: np.ndarray | None = None
    # holds the setpoint once the servo has settled (servo/settle.py); ServoTick installs
    # servo.toml's; None: never
    settle: SettleLatch | None = None

    def __post_init__(self) -> None:
        sc, cm = self.scenario, self.camera_model
        self.detector = TagDetector(cm)
        self.safety = SafetyLayer(self.params)
        self.controller = make_controller(sc, self.period_s, self.controller_kind)
        field_px = cm.field_radius_px or cm.width / 2
        self.image_lo, self.image_hi = cm.output_box(sc.controller.output_margin_px)
        box = None if sc.camera_box_mm is None else np.asarray(sc.camera_box_mm) * MM
        self.box = box
        self._straighten_from_px = STRAIGHTEN_BEYOND_FIELD_FRACTION * field_px
        self.reset()

    def reset(self, target: int | None = None) -> None:
        """Forget the target's history (a new target or a new servo run)."""
        if target is not None:
            self.target = target
        sc = self.scenario  # what the Broyden update learnt belongs to the last run
        self.estimator = JacobianEstimator(
            self.params,
            self.camera_model,
            self.jacobian_update or sc.jacobian.update,
            sc.camera,
            initial_tip_jacobian=self.initial_tip_jacobian,
        )
        self.patch: PatchTracker | None = None
        self.tag_step_px = _tag_step_px(sc)  # a tag's largest image step in a period
        self._last: np.ndarray | None = None
        self._window_half_px = float(ROI_HALF_PX)
        self._prev: tuple[np.ndarray, np.ndarray] | None = None
        # the encoders at each period's start, newest last: a late frame's Broyden pair is
        # the motion between the instants its frames were shot
        self._q_past: deque[np.ndarray] = deque(maxlen=PAST_PERIODS)
        self._started = False
        if self.settle is not None:
            self.settle.reset()

    def start_patch(self, image: np.ndarray, point_px: np.ndarray) -> str | None:
        """Servo a markerless point: track the textured patch under it (Lucas-Kanade).
        None: tracking; else why the patch cannot be tracked (``TrackResult.refused``)."""
        if self.scenario.features != "centre":
            raise ValueError("markerless servoing tracks one point: use features = 'centre'")
        self.reset()
        tracker = PatchTracker(self.camera_model)
        started = tracker.start(image, point_px)
        if started.state != "tracking":
            return started.refused or "no patch"
        self.patch, self.target = tracker, None
        return None

    def detect(self, image: np.ndarray) -> list[Detection]:
        half = self._window_half_px
        roi = None if self._last is None else (*(self._last - half), *(self._last + half))
        found = self.detector.detect(image, roi)
        if roi is None or self._has_target(found):
            return found
        found = self.detector.detect(image)
        if self._has_target(found):
            return found
        # near the field's edge the lens bends the tag's sides past the quad fit: look
        # again, straightened, where it was (only when both searches above missed it)
        if np.hypot(*(self._last - self.camera_model.centre)) < self._straighten_from_px:
            return found
        straightened = self.detector.detect_undistorted(image, self._last, ROI_HALF_PX)
        return straightened if self._has_target(straightened) else found

    @property
    def search_half_px(self) -> float:
        """Half the side of the window the tracked tag is searched in first [px]."""
        return self._window_half_px

    def _track(self, det: Detection) -> None:
        """The target found: the next frame's search window is around it, sized for it."""
        reach_px = float(np.max(np.abs(det.corners_px - det.centre_px)))
        moved_px = 0.0 if self._last is None else float(np.hypot(*(det.centre_px - self._last)))
        half = WINDOW_TAG_SCALE * reach_px + WINDOW_MOTION_SCALE * moved_px + WINDOW_MARGIN_PX
        self._window_half_px = float(np.clip(half, WINDOW_MIN_HALF_PX, ROI_HALF_PX))
        self._last = det.centre_px

    def _has_target(self, found: list[Detection]) -> bool:
        return any(d.tag_id == self.target for d in found)

    def step(
        self,
        image: np.ndarray,
        q_measured: np.ndarray,
        setpoint: np.ndarray,
        goal_px: np.ndarray,
        dt: float,
        goal_ahead_px: np.ndarray | None = None,
        drive_lag_s: float | None = None,
        frame_delay: int = 0,
    ) -> ServoStep:
        """``goal_ahead_px`` (Np, 2): where the goal will be at each step of the horizon, when
        its path is known (``ahead_times``); None: it holds. ``drive_lag_s``: the drives' lag
        as the driver identified it (``RobotState.drive_lag_s``), for the controller's model.
        ``frame_delay``: the periods since ``image`` was shot (the camera's latency)."""
        sc = self.scenario
        self._q_past.append(np.asarray(q_measured, float).copy())
        q_shot = self._q_past[max(-1 - frame_delay, -len(self._q_past))]  # q when shot
        if drive_lag_s is not None:
            self.controller.drives_lag(drive_lag_s)
        hold = np.asarray(setpoint, float).copy()
        z_star = sc.desired_depth_m()
        if self.patch is not None:  # a markerless point clicked on the image
            detections: list[Detection] = []
            track = self.patch.update(image)
            if track.point_px is None:
                return self._unseen(hold, "lost", detections)
            centre, s, goal_s, depth = track.point_px, track.point_px, np.asarray(goal_px), z_star
        else:
            detections = self.detect(image)
            det = next((d for d in detections if d.tag_id == self.target), None)
            if det is None:
                status = "lost" if self.target is not None else "idle"
                return self._unseen(hold, status, detections)
            self._track(det)
            centre = det.centre_px
            depth = z_star if sc.jacobian.depth == "desired" or det.depth is None else det.depth
            s = feature_vector(det, sc.features)
            goal_s = goal_vector(
                goal_px,
                det,
                sc.features,
                self.tag_sizes.get(det.tag_id, 3e-3),
                self.camera_model.fx,
                z_star,
            )
        if self._prev is not None and len(self._prev[0]) == len(s):
            self.estimator.observe(q_shot - self._prev[1], s - self._prev[0])
        self._prev = (s, q_shot)
        # the model's configuration is the setpoint (the IMC model state); the camera
        # constraint is linearised there too, from the same pose evaluation
        jac = self.estimator.estimate(hold, s, goal_s, depth)
        if not self._started:
            self.controller.reset(s)
            self._started = True
        lo, hi = self.safety.limits_at(hold)
        motion = self.estimator.motion
        wall = self._walls_at(hold, motion.position_jacobian)
        ahead = None
        if goal_ahead_px is not None:  # the features' goals move with the centre's
            centre_goal = np.tile(np.asarray(goal_px, float), len(goal_s) // 2)
            ahead = np.tile(goal_ahead_px, (1, len(goal_s) // 2)) + (goal_s - centre_goal)
        out = self.controller.step(
            ServoInput(
                q=hold,
                features=s,
                goal=goal_s,
                goal_ahead=ahead,
                jacobian=jac,
                dt=dt,
                q_lo=lo,
                q_hi=hi,
                qdot_max=self.params.qdot_max,
                image_lo=self.image_lo,
                image_hi=self.image_hi,
                camera_position=motion.pose[:3, 3],
                camera_jacobian=motion.position_jacobian,
                camera_lo=None if self.box is None else self.box[:3],
                camera_hi=None if self.box is None else self.box[3:],
                frame_delay=frame_delay,
                image_step_px=None if self.patch is not None else self.tag_step_px,
                **wall,
            )
        )
        error_px = float(np.linalg.norm(centre - np.asarray(goal_px, float)))
        moving = follows_path(goal_px, goal_ahead_px)
        settled = self.settle is not None and self.settle.hold(error_px, hold, goal_px, moving)
        # settled, the controller still ran (its trend and internal model see every frame)
        # and is told that nothing was applied
        safe = self.safety.filter(hold, hold if settled else hold + out.dq, dt)
        self.controller.applied(safe.q - hold, jac)
        predicted = None
        if out.predicted is not None:
            predicted = out.predicted.reshape(len(out.predicted), -1, 2).mean(axis=1)
        return ServoStep(
            safe.q,
            out.status,
            detections,
            centre,
            s,
            error_px,
            out.solve_time_s,
            out.active,
            predicted,
            safe.reasons,
            None if out.predicted_dq is None else hold + out.predicted_dq,
            hold + out.dq,
            self.estimator.weight if self.estimator.mode == "blend" else None,
            safe.limit_clip_m,
            settled,
        )

    def _unseen(self, hold: np.ndarray, status: str, detections: list[Detection]) -> ServoStep:
        """No target in the frame: the loop holds the drives, the controller's past gains
        the period."""
        self.controller.coast(drives_moving=False)
        return ServoStep(hold, status, detections)

    def coast(self, q_measured: np.ndarray) -> None:
        """A period with no new frame: nothing is sent, the drives finish the last step."""
        self._q_past.append(np.asarray(q_measured, float).copy())
        self.controller.coast(drives_moving=True)

    def ahead_times(self, t: float, dt: float) -> np.ndarray:
        """The times of the horizon's steps after ``t``: where a caller samples the goal's
        path for ``step``'s ``goal_ahead_px``."""
        return t + dt * np.arange(1, self.scenario.controller.horizon + 1)

    def _walls_at(self, q: np.ndarray, camera_jacobian: np.ndarray) -> dict[str, object]:
        """The walls for the controller's constraints (ServoInput's wall fields), linearised
        at q: the tip's clearance, its gradient the wall's normal there through the camera's
        position Jacobian (standing for the tip's), kept at the fixture's margin; and each of
        the sheath's rings', kept at ``sheath_plan_m``."""
        fixture = self.safety.wall
        if fixture is None:
            return {}
        tip = fixture.clearance.tip(q)
        normal = fixture.clearance.walls.normal(tip.tip_point)
        sheath = fixture.clearance.sheath(q)
        return {
            "tip_wall": WallRow(tip.tip_m, normal @ camera_jacobian, fixture.keep_m),
            "sheath_walls": tuple(
                WallRow(float(d), g, fixture.sheath_plan_m)
                for d, g in zip(sheath.clearance_m, sheath.gradient, strict=True)
            ),
        }

    def unreachable(self, goals_px: np.ndarray) -> str | None:
        """Why the servo may not take its target to these goals (N, 2) [px]; None: it may."""
        return self.camera_model.unreachable(goals_px, self.scenario.controller.output_margin_px)

    def in_output_box(self, image_points: np.ndarray) -> bool:
        pts = np.asarray(image_points, float).reshape(-1, 2)
        return bool(np.all(pts >= self.image_lo) and np.all(pts <= self.image_hi))

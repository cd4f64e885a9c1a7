"""The one SERVO tick: what the console's control loop and the bench's trials both run.

    camera watchdog (the frame's age: a stale one is skipped)
    -> VisualServo.step (detect, estimate, control, safety)
    -> target-lost, solver and limit watchdogs -> what to do

``ServoTick.run`` decides and the caller acts, on its driver (the console) or its simulated
robot (the bench): ``send`` a setpoint, or ``stop`` (hold where it is), and ``pause`` (leave
SERVO for HOLD with an alarm: the operator must click again). A stale frame, a lost target, a
bad solve or an actuator pinned at its limit never turns into motion. A stale frame, a lost
target and a bad solve are waited out for a few ticks in a row, nothing new sent meanwhile
(their bounds in servo.toml), before SERVO pauses: one late frame or one bad solve ends
nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from robot.driver import RobotState
from robot.meshes.clearance import RobotClearance
from servo.camera.sources import Frame
from servo.config import ServoConfig
from servo.goal_watch import follows_path
from servo.safety import SHEATH_STOP, WALL_STOP, CommandRecord
from servo.scenarios.world import robot_clearance, wall_fixture
from servo.settle import SettleLatch
from servo.shortfall import ShortfallLatch
from servo.visual_servo import ServoStep, VisualServo
from servo.watchdogs import ServoWatchdogs


@dataclass(frozen=True)
class ServoOutcome:
    step: ServoStep | None  # None: no step ran (no usable frame)
    send: CommandRecord | None = None  # the setpoint to command (``send.commanded``)
    stop: bool = False  # hold where it is (the target is out of sight)
    pause: str | None = None  # a watchdog's reason to leave SERVO
    stale: str | None = None  # why the frame was not servoed on (no step ran, nothing sent)
    # the frame was stepped on already (no step ran, nothing sent): the step that ran on it
    repeat: ServoStep | None = None
    notice: str | None = None  # the servo became held short of its target (for the audit trail)


class ServoTick:
    def __init__(
        self, servo: VisualServo, config: ServoConfig, clearance: RobotClearance | None = None
    ) -> None:
        """``clearance``: the robot's distance to the walls, shared with the caller (the
        console's loop measures it too); built from the scenario when not given."""
        self.servo = servo
        self.period_s = config.period_s
        # the servo's commands meet the same virtual fixture at the walls as the operator's
        if clearance is None:
            clearance = robot_clearance(servo.scenario, servo.params)
        servo.safety.wall = wall_fixture(clearance, config.anatomy)
        # and a servo that has arrived holds still, in the console and on the bench alike
        servo.settle = SettleLatch.from_config(config.settle)
        self.watchdogs = ServoWatchdogs.from_config(config.watchdogs, self.period_s)
        self.shortfall = ShortfallLatch.from_config(config.shortfall)
        self._servoed: tuple[int, ServoStep] | None = None  # the last step, and its frame

    def start(self) -> None:
        """A new SERVO run (the target is chosen on ``servo``): clean watchdog counters."""
        self.watchdogs.reset()
        self.shortfall.reset()
        self._servoed = None

    def run(
        self,
        t: float,
        frame: Frame | None,
        frame_age_s: float | None,
        state: RobotState,
        goal_px: np.ndarray,
        goal_ahead_px: np.ndarray | None = None,  # (Np, 2) the goal's path ahead, if known
    ) -> ServoOutcome:
        wd = self.watchdogs
        stale = wd.camera.stale(None if frame is None else frame_age_s)
        if stale is not None or frame is None:  # nothing to servo on: nothing is sent
            # (as on a bad solve: the drives finish the last step, planned on a fresh frame)
            self.servo.coast(state.q)
            return ServoOutcome(None, pause=wd.camera.update(stale), stale=stale)
        wd.camera.update(None)
        if self._servoed is not None and frame.seq == self._servoed[0]:
            # stepped on already (a lost or a late frame): the image has not changed, so a
            # step would plan again from what it planned on, and the Jacobian's update would
            # read the motion since as no motion in the image
            self.servo.coast(state.q)
            return ServoOutcome(None, repeat=self._servoed[1])
        step = self.servo.step(
            frame.image,
            state.q,
            state.setpoint,
            goal_px,
            self.period_s,
            goal_ahead_px,
            state.drive_lag_s,
            # the periods since the frame was shot: its features show the plant as it was then
            round(max(frame_age_s, 0.0) / self.period_s),
        )
        step, notice = self._shortfall(t, step, goal_px, goal_ahead_px)
        self._servoed = (frame.seq, step)
        if step.centre_px is None:  # hold while the target is out of sight
            return ServoOutcome(step, stop=True, pause=wd.target_lost.update(False))
        wd.target_lost.update(True)
        asked = step.command if step.requested is None else step.requested  # NaN shows here
        problem = wd.solver.update(str(step.status), asked)
        if wd.solver.bad(str(step.status), asked):
            return ServoOutcome(step, pause=problem)  # nothing is sent
        send = CommandRecord("servo", step.requested, step.command, step.reasons)
        short = not step.error_px < self.servo.scenario.capture_px  # "done" tolerance
        at_wall = wd.wall.update(_held_at_wall(step), short, t)
        pause = wd.limit.update(step.limit_clip_m, short, t) or at_wall
        if pause is not None:
            # a pause holds the drives in this same tick, so the step would never be carried
            # out; sent, all it left was the play's lead flipped on the drives (robot/
            # transmission.py), and the held cables read a play away from where they stood
            # (a tip 2.05 mm from a wall read 1.78 mm, inside the 2 mm margin)
            return ServoOutcome(step, pause=pause)
        return ServoOutcome(step, send, notice=notice)

    def _shortfall(
        self, t: float, step: ServoStep, goal_px: np.ndarray, goal_ahead_px: np.ndarray | None
    ) -> tuple[ServoStep, str | None]:
        """The step with what holds it short of the target, if anything, and the audit
        trail's line when it first is for this goal (a new goal may be reported again)."""
        moving = follows_path(goal_px, goal_ahead_px)
        constraints = (*step.active, *step.reasons)
        held = self.shortfall.update(t, step.error_px, constraints, goal_px, moving)
        if held is None:
            return step, None
        notice = None
        if self.shortfall.take_notice():
            notice = f"SERVO held {step.error_px:.1f} px short of the target by: {held}"
        return replace(step, held_short=held), notice


def _held_at_wall(step: ServoStep) -> str | None:
    """The part held at the wall this step, by the fixture's cut or by the controller's own
    wall constraints; None: neither."""
    if SHEATH_STOP in step.reasons or "sheath wall" in step.active:
        return "sheath"
    if WALL_STOP in step.reasons or "wall" in step.active:
        return "tip"
    return None

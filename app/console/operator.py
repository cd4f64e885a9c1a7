"""What each operator command does to the loop (called by the loop, in its own thread, at the
start of a tick). Mode transitions and refusals carry their reason into the audit trail."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from app.console.messages import (
    Aux,
    CalibratePlay,
    Click,
    Command,
    Desired,
    EStop,
    Hold,
    Path,
    Reset,
    Retract,
    Teleop,
)
from app.console.modes import Actor, Mode
from app.console.state import DrawnPath, OperatorInput
from app.console.teleop import teleop_increment
from robot.params import MM
from servo.retract import Retract as Retraction
from servo.safety import CommandRecord

if TYPE_CHECKING:
    from app.console.loop import ControlLoop

CLICK_RADIUS_PX = 60.0  # a tag within this distance of the click is "the tag under it"


class CommandHandler:
    def __init__(self, loop: ControlLoop) -> None:
        self.loop = loop

    def apply(self, c: Command, t: float) -> None:
        lp = self.loop
        if isinstance(c, EStop):
            lp.enter(Mode.ESTOP, "E-STOP pressed")
            lp.driver.stop()
            return
        if isinstance(c, Reset):
            if lp.mode != "ESTOP":
                lp.event("refused", "reset: not in ESTOP")
                return
            lp.enter(Mode.HOLD, "reset after E-STOP (the robot holds until armed)")
            return
        if isinstance(c, Aux):
            given = {k: v for k, v in c.model_dump(exclude={"type"}).items() if v is not None}
            lp.state.aux = replace(lp.state.aux, **given)
            lp.driver.set_aux(lp.state.aux)
            return
        if isinstance(c, Desired):
            desired = np.array([c.x, c.y])
            if (problem := lp.servo.unreachable(desired)) is not None:
                lp.event("refused", f"desired point {problem}")  # (where it was, it stays)
                return
            lp.state.desired_px = desired
            lp.state.path = None
            return
        if lp.mode == "ESTOP":
            lp.event("refused", f"{c.type}: E-STOP latched (reset first)")
            return
        if isinstance(c, Hold):
            lp.enter(Mode.HOLD, f"operator HOLD{': ' + c.reason if c.reason else ''}")
            lp.driver.stop()
        elif isinstance(c, Retract):
            self._retract()
        elif isinstance(c, Click):
            self._click(c)
        elif isinstance(c, CalibratePlay):
            refused = lp.calibration.start(t)
            if refused is not None:
                lp.event("refused", f"play calibration: {refused}")
        elif isinstance(c, Path):
            points = np.asarray(c.points, float)
            if (problem := lp.servo.unreachable(points)) is not None:
                lp.event("refused", f"path: {problem}")
                return
            lp.state.path = DrawnPath(points, c.speed_px_s, t)
            if lp.mode != "SERVO":
                lp.event("info", "path set: click a target to follow it")
        elif isinstance(c, Teleop):
            lp.state.operator = OperatorInput(c, t)
            lp.operator_log = c.model_dump(exclude={"type"})
            moving = c.deadman and (abs(c.x) + abs(c.y) + abs(c.insertion) + abs(c.extension) > 0)
            if moving and lp.mode in ("HOLD", "SERVO", "RETRACT"):
                aborted = f" aborted {lp.mode}" if lp.mode != "HOLD" else ""
                lp.enter(Mode.TELEOP, "operator input" + aborted)
                lp.state.teleop_idle_since_s = None

    def _retract(self) -> None:
        lp = self.loop
        if lp.clearance is None or lp.trail is None:
            lp.event("refused", "retract to safe: this scenario has no anatomy to be clear of")
            return
        clear_m = lp.config.servo.anatomy.retract_clear_mm * MM
        lp.state.retraction = Retraction(lp.trail, lp.clearance, clear_m)
        if not lp.enter(
            Mode.RETRACT, f"retract to safe (until the tip is {clear_m / MM:.1f} mm clear)"
        ):
            lp.state.retraction = None

    def retract_step(self, setpoint: np.ndarray) -> None:
        """One tick of RETRACT: one tick's travel back along the trail, through the safety
        layer at the retraction's speed; the wall fixture is not applied (every trail point
        is a pose the robot held). Done: HOLD at the point reached (not ``stop()``, which
        would hold the lagging measured pose), with an alarm if the tip is still not clear."""
        lp = self.loop
        retraction = lp.state.retraction
        assert retraction is not None  # set with the mode, cleared when it is left
        step_max = lp.params.qdot_max * lp.retract_safety.rate_scale * lp.dt
        step = retraction.step(setpoint, step_max)
        if step.q_target is None:
            lp.enter(Mode.HOLD, f"retract to safe done: {step.done}", Actor.WATCHDOG)
            if not step.clear:
                lp.event("alarm", f"retract to safe could not clear the wall: {step.done}")
            return
        safe = lp.retract_safety.filter(setpoint, step.q_target, lp.dt)
        lp.driver.command(safe.q)
        lp.command_log = lp.state.last_command = CommandRecord(
            "retract", step.q_target, safe.q, safe.reasons
        )

    def _fresh_frame(self):
        """The inner camera's latest frame if fresh enough to servo on, else None (refused)."""
        lp = self.loop
        frame = lp.cameras["inner"].latest() if "inner" in lp.cameras else None
        # the latest frame was grabbed in the previous tick: one period older than in SERVO
        age = None if frame is None else lp.clock() - frame.t_capture - lp.dt
        problem = lp.servo_tick.watchdogs.camera.stale(age)
        if problem is not None:
            lp.event("refused", f"cannot servo: {problem}")
            return None
        return frame

    def _click(self, c: Click) -> None:
        lp = self.loop
        if c.camera != "inner":
            lp.event("refused", "servoing uses the inner camera: click its image")
            return
        frame = self._fresh_frame()
        if frame is None:
            return
        tags = lp.snapshot().telemetry.get("detections", [])
        click = np.array([c.x, c.y])
        best = min(tags, key=lambda d: np.hypot(*(np.array(d["centre"]) - click))) if tags else None
        if best is None or np.hypot(*(np.array(best["centre"]) - click)) > CLICK_RADIUS_PX:
            self._servo_patch(frame, click)
            return
        lp.servo.reset(int(best["id"]))
        x, y = lp.state.desired_px
        lp.start_servo(f"servo tag {best['id']} to ({x:.0f}, {y:.0f}) px")

    def _servo_patch(self, frame, click: np.ndarray) -> None:
        """No tag near the click: servo the textured patch under it, if it can be tracked."""
        lp = self.loop
        if not lp.model.in_field(click[None], 20.0)[0]:
            lp.event("refused", "click outside the camera's field")
            return
        refused = lp.servo.start_patch(frame.image, click)
        if refused is not None:
            why = f"no tag near the click, and the patch there cannot be tracked: {refused}"
            lp.event("refused", f"no target in view: {why}")
            return
        lp.start_servo(f"servo the patch at ({click[0]:.0f}, {click[1]:.0f}) px")

    def teleop_step(self, t: float, setpoint: np.ndarray) -> None:
        """One tick of TELEOP: motion only with the deadman held and input fresher than the
        timeout; otherwise nothing is sent and the driver holds (zero velocity), and after
        ``teleop_release_hold_s`` of that the loop returns to HOLD."""
        lp, st = self.loop, self.loop.state
        cmd = None if st.operator is None else st.operator.command
        stale = st.operator is None or t - st.operator.t_s > lp.watchdogs.teleop_timeout_s
        if cmd is None or not cmd.deadman or stale:
            st.teleop_idle_since_s = t if st.teleop_idle_since_s is None else st.teleop_idle_since_s
            if t - st.teleop_idle_since_s > lp.watchdogs.teleop_release_hold_s:
                why = "no operator input" if stale else "deadman released"
                lp.enter(
                    Mode.HOLD,
                    f"{why} for {lp.watchdogs.teleop_release_hold_s:.1f} s",
                    Actor.WATCHDOG,
                )
            return
        st.teleop_idle_since_s = None
        depth = lp.servo.scenario.desired_depth_m()
        dq = teleop_increment(cmd, setpoint, lp.params, lp.model, depth, lp.dt)
        safe = lp.safety.filter(setpoint, setpoint + dq, lp.dt)
        lp.driver.command(safe.q)
        lp.command_log = lp.state.last_command = CommandRecord(
            "teleop", setpoint + dq, safe.q, safe.reasons
        )

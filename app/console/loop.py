"""The console's control loop: its own thread at the camera rate, never waiting on I/O.

Operator commands arrive through ``submit`` (the one place every command enters: a thread-safe
queue drained at the start of each tick); what the loop produced leaves through ``snapshot``
(the latest telemetry and camera frames, replaced each tick; readers never block the loop).

Modes: HOLD (start-up), TELEOP, SERVO, ESTOP (latched until an explicit reset). Every command
to the driver passes the safety layer, whatever the mode.
"""

from __future__ import annotations

import os
import queue
import threading
import time
from collections.abc import Callable

import numpy as np

from app.console.messages import Aux, Click, Command, Desired, EStop, Hold, Path, Reset, Teleop
from app.console.snapshot import Event, Mode, Recorder, Snapshot
from app.console.telemetry import (
    MM_PER_PX,
    detection_dicts,
    encode_new_frames,
    predicted_camera_path,
)
from app.console.teleop import teleop_increment
from robot.driver import AuxState, RobotDriver, SimulatedRobot
from robot.params import RobotParams
from servo.camera.model import CameraModel, default_camera
from servo.camera.sources import CameraSource
from servo.safety import SafetyLayer
from servo.scenarios.schema import Scenario
from servo.scenarios.world import sample_path
from servo.visual_servo import VisualServo
from sessions.tap import TickRecord

CLICK_RADIUS_PX = 60.0  # a tag within this distance of the click is "the tag under it"
TELEOP_TIMEOUT_S = 0.25  # stale operator input: zero velocity
LOST_FRAMES_MAX = 5  # frames without the target before SERVO drops to HOLD


class ControlLoop:
    def __init__(
        self,
        params: RobotParams,
        driver: RobotDriver,
        cameras: dict[str, CameraSource],
        scenario: Scenario,
        camera_model: CameraModel | None = None,
        rate_hz: float = 30.0,
        tag_sizes: dict[int, float] | None = None,
        on_tick: Callable[[float], None] | None = None,
    ) -> None:
        self.params = params
        self.driver = driver
        self.cameras = cameras
        self.model = camera_model or default_camera()
        self.dt = 1.0 / rate_hz
        self.on_tick = on_tick  # e.g. the simulated world's moving targets
        self.servo = VisualServo(params, self.model, scenario, tag_sizes=tag_sizes or {})
        self.safety = SafetyLayer(params)
        self.mode: Mode = "HOLD"
        self.desired = self.model.centre.copy()
        self.path: tuple[np.ndarray, float, float] | None = None  # points, speed, start time
        self.illumination, self.irrigation, self.suction = 1.0, False, False
        self.events: list[Event] = []
        self._inbox: queue.Queue[Command] = queue.Queue(maxsize=256)
        self._teleop: tuple[Teleop, float] | None = None
        self._snapshot = Snapshot()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self._ticks = 0
        self._missed = 0
        self._last_step = None
        self._errors: list[float] = []
        self._rate = 0.0
        self._lost = 0
        self.recorder: Recorder | None = None  # set by the server; read once per tick
        self._command_log: dict | None = None  # this tick's command, for the recorder
        self._operator: dict | None = None  # this tick's fresh operator input

    # ---- the one way in ------------------------------------------------------------------
    def submit(self, command: Command) -> None:
        """Queue a validated command for the next tick; E-STOP jumps the queue's effect
        (it is handled first in the tick that drains it)."""
        try:
            self._inbox.put_nowait(command)
        except queue.Full:
            self._event("refused", "command queue full: command dropped")

    @property
    def ticks(self) -> int:
        return self._ticks

    @property
    def missed(self) -> int:
        """Ticks that started later than their 30 Hz deadline."""
        return self._missed

    def snapshot(self) -> Snapshot:
        with self._lock:
            return self._snapshot

    # ---- thread ---------------------------------------------------------------------------
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="control-loop", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.driver.stop()

    def _run(self) -> None:
        try:  # the control loop should win the CPU over browsers and the 3-D scene
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), -10)
        except (OSError, AttributeError):
            self._event("info", "could not raise the control loop's priority (not root)")
        next_t = time.monotonic()
        last = next_t
        while not self._stop.is_set():
            now = time.monotonic()
            self._rate = 0.9 * self._rate + 0.1 / max(now - last, 1e-6)
            last = now
            try:
                self.tick()
            except Exception as err:  # the loop must survive to hold the robot
                self._enter("ESTOP", f"internal error in the control loop: {err!r}")
                self.driver.stop()
            next_t += self.dt
            delay = next_t - time.monotonic()
            if delay < 0:
                self._missed += 1
                next_t = time.monotonic()
            else:
                time.sleep(delay)

    # ---- one tick -------------------------------------------------------------------------
    def tick(self) -> None:
        t = time.monotonic() - self._t0
        self._handle_commands(t)
        if self.on_tick is not None:
            self.on_tick(t)
        if isinstance(self.driver, SimulatedRobot):
            self.driver.advance(self.dt)
        health = self.driver.health()
        if not health.ok and self.mode != "ESTOP":
            self._enter("ESTOP", f"robot fault: {health.reason}")
            self._event("alarm", health.reason)
            self.driver.stop()
        state = self.driver.read_state()
        frames = {}
        for name, cam in self.cameras.items():
            if hasattr(cam, "illumination"):
                cam.illumination = self.illumination
            grab = getattr(cam, "grab", None)
            frame = (
                grab()
                if grab is not None and (name == "inner" or self._ticks % 3 == 0)
                else cam.latest()
            )
            if frame is not None:
                frames[name] = frame
        inner = frames.get("inner")
        step = None
        if self.mode == "SERVO" and inner is not None:
            step = self.servo.step(inner.image, state.q, state.setpoint, self._goal(t), self.dt)
            if step.centre_px is None:
                self._lost += 1
                self.driver.stop()  # hold while the target is out of sight
                if self._lost > LOST_FRAMES_MAX:
                    self._enter("HOLD", f"target lost for more than {LOST_FRAMES_MAX} frames")
                    self._event("alarm", "target lost")
            else:
                self._lost = 0
                self.driver.command(step.command)
                self._command_log = {
                    "source": "servo",
                    "requested": None if step.requested is None else step.requested.tolist(),
                    "commanded": step.command.tolist(),
                    "reasons": list(step.reasons),
                }
        elif self.mode == "TELEOP":
            self._teleop_step(t, state.setpoint)
        # HOLD and ESTOP: the driver holds its last setpoint (ESTOP stopped it on entry)
        self._publish(t, state, frames, step)
        self._command_log = self._operator = None
        self._ticks += 1

    def _goal(self, t: float) -> np.ndarray:
        if self.path is None:
            return self.desired
        pts, speed, t_start = self.path
        return sample_path(pts, speed, t - t_start)

    def _handle_commands(self, t: float) -> None:
        cmds = []
        while True:
            try:
                cmds.append(self._inbox.get_nowait())
            except queue.Empty:
                break
        cmds.sort(key=lambda c: not isinstance(c, EStop))  # E-STOP first
        for c in cmds:
            self._apply(c, t)

    def _apply(self, c: Command, t: float) -> None:
        if isinstance(c, EStop):
            self._enter("ESTOP", "E-STOP pressed")
            self.driver.stop()
            return
        if isinstance(c, Reset):
            if self.mode != "ESTOP":
                self._event("refused", "reset: not in ESTOP")
                return
            self._enter("HOLD", "reset after E-STOP (the robot holds until armed)")
            return
        if isinstance(c, Aux):
            if c.illumination is not None:
                self.illumination = c.illumination
            if c.irrigation is not None:
                self.irrigation = c.irrigation
            if c.suction is not None:
                self.suction = c.suction
            self.driver.set_aux(AuxState(self.illumination, self.irrigation, self.suction))
            return
        if isinstance(c, Desired):
            self.desired = np.array([c.x, c.y])
            self.path = None
            return
        if self.mode == "ESTOP":
            self._event("refused", f"{c.type}: E-STOP latched (reset first)")
            return
        if isinstance(c, Hold):
            self._enter("HOLD", "operator HOLD")
            self.driver.stop()
        elif isinstance(c, Click):
            self._click(c)
        elif isinstance(c, Path):
            self.path = (np.asarray(c.points, float), c.speed_px_s, t)
            if self.mode != "SERVO":
                self._event("info", "path set: click a target to follow it")
        elif isinstance(c, Teleop):
            self._teleop = (c, t)
            self._operator = c.model_dump(exclude={"type"})
            moving = c.deadman and (abs(c.x) + abs(c.y) + abs(c.insertion) + abs(c.extension) > 0)
            if moving and self.mode in ("HOLD", "SERVO"):
                self._enter(
                    "TELEOP", "operator input" + (" aborted SERVO" if self.mode == "SERVO" else "")
                )

    def _click(self, c: Click) -> None:
        if c.camera != "inner":
            self._event("refused", "servoing uses the inner camera: click its image")
            return
        snap = self.snapshot()
        tags = snap.telemetry.get("detections", [])
        click = np.array([c.x, c.y])
        best = min(tags, key=lambda d: np.hypot(*(np.array(d["centre"]) - click))) if tags else None
        if best is None or np.hypot(*(np.array(best["centre"]) - click)) > CLICK_RADIUS_PX:
            self._servo_patch(click)
            return
        self.servo.reset(int(best["id"]))
        self._errors.clear()
        self._lost = 0
        self._enter(
            "SERVO", f"servo tag {best['id']} to ({self.desired[0]:.0f}, {self.desired[1]:.0f}) px"
        )

    def _servo_patch(self, click: np.ndarray) -> None:
        """No tag near the click: servo the textured patch under it, if it can be tracked."""
        frame = self.cameras["inner"].latest() if "inner" in self.cameras else None
        if frame is None:
            self._event("refused", "no camera image")
            return
        if not self.model.in_field(click[None], 20.0)[0]:
            self._event("refused", "click outside the camera's field")
            return
        if not self.servo.start_patch(frame.image, click):
            self._event(
                "refused", "no target in view: no tag near the click and no texture to track there"
            )
            return
        self._errors.clear()
        self._lost = 0
        self._enter("SERVO", f"servo the patch at ({click[0]:.0f}, {click[1]:.0f}) px")

    def _teleop_step(self, t: float, setpoint: np.ndarray) -> None:
        if self._teleop is None:
            return
        cmd, t_in = self._teleop
        if not cmd.deadman or t - t_in > TELEOP_TIMEOUT_S:
            return  # deadman released or stale input: no motion
        depth = self.servo.scenario.jacobian.desired_depth_mm * 1e-3
        dq = teleop_increment(cmd, setpoint, self.params, self.model, depth, self.dt)
        safe = self.safety.filter(setpoint, setpoint + dq, self.dt)
        self.driver.command(safe.q)
        self._command_log = {
            "source": "teleop",
            "requested": (setpoint + dq).tolist(),
            "commanded": safe.q.tolist(),
            "reasons": list(safe.reasons),
        }

    # ---- events and telemetry ---------------------------------------------------------------
    def _event(self, kind: str, text: str) -> None:
        self.events.append(Event(time.monotonic() - self._t0, kind, text))
        del self.events[:-200]
        recorder = self.recorder
        if recorder is not None:
            recorder.event(kind, text)

    def _enter(self, mode: Mode, reason: str) -> None:
        if mode != self.mode:
            self._event("mode", f"{self.mode} -> {mode}: {reason}")
        self.mode = mode

    def _publish(self, t: float, state, frames: dict, step) -> None:
        prev = self._snapshot
        jpeg, jseq, jtime = dict(prev.jpeg), dict(prev.jpeg_seq), dict(prev.jpeg_time)
        new = encode_new_frames(frames, jseq)
        for name, (seq, data, t_wall) in new.items():
            jpeg[name], jseq[name], jtime[name] = data, seq, t_wall
        if step is not None:
            detections = detection_dicts(step.detections)
        elif "inner" in frames and self._ticks % 6 == 0:  # outside SERVO: tags at 5 Hz
            detections = detection_dicts(self.servo.detector.detect(frames["inner"].image))
        else:
            detections = prev.telemetry.get("detections", [])
        err = float("nan") if step is None else step.error_px
        if np.isfinite(err):
            self._errors.append(err)
            del self._errors[:-300]
        frame_t = frames["inner"].t_capture if "inner" in frames else None
        ok = np.isfinite(err)
        telemetry = {
            "t": t,
            "mode": self.mode,
            "q": state.q.tolist(),
            "desired": self.desired.tolist(),
            "path": None if self.path is None else self.path[0].tolist(),
            "target": self.servo.target if self.mode == "SERVO" else None,
            "error_px": err if ok else None,
            "error_mm": err * MM_PER_PX if ok else None,
            "predicted": None
            if step is None or step.predicted_px is None
            else step.predicted_px.tolist(),
            "predicted_tip": None
            if step is None
            else predicted_camera_path(step.predicted_q, self.params),
            "solve_ms": None if step is None else step.solve_time_s * 1e3,
            "status": None if step is None else step.status,
            "active": [] if step is None else list(step.active),
            "loop_hz": self._rate,
            "missed": self._missed,
            "image_age_ms": None if frame_t is None else (time.monotonic() - frame_t) * 1e3,
            "detections": detections,
            "aux": {
                "illumination": self.illumination,
                "irrigation": self.irrigation,
                "suction": self.suction,
            },
        }
        self._record(t, state, new, step, telemetry)
        telemetry["errors"] = self._errors[-150:]
        telemetry["events"] = [e.__dict__ for e in self.events[-12:]]
        with self._lock:
            self._snapshot = Snapshot(prev.seq + 1, telemetry, jpeg, jseq, jtime)

    def _record(self, t: float, state, new: dict, step, telemetry: dict) -> None:
        """Hand this tick to the session recorder, if one is attached (a non-blocking put)."""
        recorder = self.recorder
        if recorder is None:
            return
        truth = state.truth.frames if state.truth is not None else None
        recorder.tap(
            TickRecord(
                wall_ns=time.time_ns(),
                t=t,
                q=state.q,
                setpoint=state.setpoint,
                telemetry=telemetry,
                truth_frames=None if truth is None else dict(truth),
                images={n: (int(tw * 1e9), data) for n, (_, data, tw) in new.items()},
                command=self._command_log,
                operator=self._operator,
                features_px=None if step is None else step.features_px,
                jacobian_weight=None if step is None else step.jacobian_weight,
            )
        )

"""The console's control loop: its own thread at the camera rate, never waiting on I/O.

Operator commands arrive through ``submit`` (the one place every command enters: a thread-safe
queue drained at the start of each tick); what the loop produced leaves through ``snapshot``
(the latest telemetry and camera frames, replaced each tick; readers never block the loop) and,
when a session is recorded, through the recorder's non-blocking ``tap``.

Modes: HOLD (start-up), TELEOP, SERVO, ESTOP (latched until an explicit reset). Every command
to the driver passes the safety layer, whatever the mode; the watchdogs (watchdogs.py, bounds
in console.toml) move the loop to its safe state.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from app.console.access import AuditLog
from app.console.clock import Clock, SimClock
from app.console.config import ConsoleConfig, load_console_config
from app.console.deadlines import Deadlines, TickTimes
from app.console.exposure import Exposure
from app.console.messages import Command, EStop
from app.console.modes import Actor, Mode, transition
from app.console.operator import CommandHandler
from app.console.overlay import TagOverlay
from app.console.play_calibration import PlayCalibration
from app.console.publish import Publisher
from app.console.realtime import (
    prioritise_this_process,
    prioritise_this_thread,
    shorten_gil_switch,
    single_threaded_native_libraries,
)
from app.console.snapshot import Recorder, Snapshot
from app.console.state import LoopState
from app.console.tick_usage import CollectorClock, ThreadUsage
from app.console.watchdogs import Watchdogs
from robot.driver import RobotDriver
from robot.params import MM, RobotParams
from robot.simulated_driver import SimulatedRobot
from servo.camera.model import CameraModel, default_camera
from servo.camera.sources import CameraSource
from servo.retract import RetractTrail
from servo.safety import CommandRecord, SafetyLayer
from servo.scenarios.schema import Scenario
from servo.scenarios.world import robot_clearance, sample_path, wall_fixture
from servo.tick import ServoOutcome, ServoTick
from servo.visual_servo import VisualServo
from sessions.tap import AuditEntry

Requester = tuple[str, int | None]  # who sent a command: client id, lease id


class ControlLoop:
    def __init__(
        self,
        params: RobotParams,
        driver: RobotDriver,
        cameras: dict[str, CameraSource],
        scenario: Scenario,
        camera_model: CameraModel | None = None,
        tag_sizes: dict[int, float] | None = None,
        on_tick: Callable[[float], None] | None = None,
        config: ConsoleConfig | None = None,
        clock: Clock = time.monotonic,
        simulator: SimulatedRobot | None = None,
    ) -> None:
        """``clock``: the loop's time (clock.py); the thread paces itself on the real clock,
        so a ``SimClock`` goes with ticking by hand (``tick``), never with ``start``.
        ``simulator``: the simulated robot behind ``driver`` (advanced one period a tick;
        None: ``driver`` itself if it is one, or a real robot, whose time passes by itself)."""
        self.config = config or load_console_config()
        self.clock = clock
        self.params = params
        self.driver = driver
        if simulator is None and isinstance(driver, SimulatedRobot):
            simulator = driver
        self.simulator = simulator
        self.cameras = cameras
        self.model = camera_model or default_camera()
        self.dt = self.config.servo.period_s
        self.exposure = Exposure(cameras, on_tick)  # on_tick: e.g. the world's moving targets
        self._next_tick_at: float | None = None  # when the loop's thread schedules the next
        self.servo = VisualServo(
            params, self.model, scenario, tag_sizes=tag_sizes or {}, period_s=self.dt
        )
        if isinstance(clock, SimClock):  # simulated time: solves are charged simulated time
            self.servo.controller.budget = self.servo.controller.budget.simulated()
        self.overlay = TagOverlay(self.model)  # the tags shown outside SERVO
        # the robot's distance to the ventricle walls (None: no anatomy in this scenario)
        self.clearance = robot_clearance(scenario, params)
        self.servo_tick = ServoTick(self.servo, self.config.servo, self.clearance)
        # teleoperation's virtual fixture at the walls (the servo tick sets the servo's own)
        anatomy = self.config.servo.anatomy
        self.safety = SafetyLayer(params, wall=wall_fixture(self.clearance, anatomy))
        # "retract to safe" retraces the setpoints' trail, slower and without the fixture
        self.retract_safety = replace(self.safety, wall=None, rate_scale=anatomy.retract_speed)
        self.trail = None
        if self.clearance is not None:
            self.trail = RetractTrail(anatomy.trail_spacing_mm * MM, anatomy.trail_points)
        self.watchdogs = Watchdogs.from_config(self.config.watchdogs)
        self.handler = CommandHandler(self)
        self.calibration = PlayCalibration(self)  # "Calibrate play" (play_calibration.py)
        self.audit = AuditLog(sink=self._to_recorder)
        self.publisher = Publisher(self)  # telemetry, frames, the recorder (publish.py)
        self.state = LoopState(Mode.HOLD, np.asarray(scenario.desired_px, float))
        self.recorder: Recorder | None = None  # set by the server; read once per tick
        self.command_log: CommandRecord | None = None  # this tick's command, for the recorder
        self.operator_log: dict | None = None  # this tick's fresh operator input
        self._inbox: queue.Queue[tuple[Command, Requester]] = queue.Queue(maxsize=256)
        self._actor: Requester = ("loop", None)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.t0 = clock()  # the loop's time at its start: telemetry's t is measured from it
        self._ticks = 0
        self.tick_started_at = float("nan")  # time.monotonic() at the newest tick's start
        self.deadlines = Deadlines(self.dt)
        self.collector = CollectorClock()  # the garbage collector's time, for late ticks
        self._rate = 0.0
        self.tick_times = TickTimes()
        self._tick_simulator_s = 0.0  # this tick's simulator part, so far
        self.internal_errors = 0  # exceptions the loop caught (each one ESTOPs)
        self.scheduling = "not started"  # the loop thread's priority, in words
        # called after each new snapshot (e.g. to wake the WebSocket senders); must not block
        self.on_publish: list[Callable[[], None]] = []
        # () -> time.monotonic() of the web process's last heartbeat, when one is watched
        # (the controller process; see watchdogs.WebLinkWatchdog)
        self.web_heartbeat: Callable[[], float] | None = None
        self.web_running: Callable[[], bool] = lambda: False  # is it scheduled (liveness.py)
        self.link_state = "not watched"

    # ---- the one way in ------------------------------------------------------------------
    def submit(self, command: Command, client: str = "local", lease: int | None = None) -> None:
        """Queue a validated command for the next tick; E-STOP is handled first in the tick
        that drains it. ``client`` and ``lease`` go into the audit trail."""
        try:
            self._inbox.put_nowait((command, (client, lease)))
        except queue.Full:
            self.audit.log("refused", f"{command.type}: command queue full", client, lease)

    @property
    def mode(self) -> Mode:
        """The current mode (changed only through ``enter``)."""
        return self.state.mode

    @property
    def ticks(self) -> int:
        return self._ticks

    @property
    def rate_hz(self) -> float:
        """The measured loop rate (smoothed)."""
        return self._rate

    @property
    def missed(self) -> int:
        """Deadlines missed: a tick that ends k periods late misses k of them."""
        return self.deadlines.missed

    def snapshot(self) -> Snapshot:
        return self.publisher.snapshot()

    # ---- thread ---------------------------------------------------------------------------
    def start(self) -> None:
        # the loop shares the interpreter with other threads (the link, the recorder): a
        # shorter GIL switch interval lets it take the GIL back within a fraction of its period
        shorten_gil_switch()
        single_threaded_native_libraries()  # no normal-priority pool a loop thread waits on
        self.collector.attach()
        self.start_workers()
        self._thread = threading.Thread(target=self._run, name="control-loop", daemon=True)
        self._thread.start()

    def start_workers(self) -> None:
        """The overlay's tag search and the cameras' exposure, each on its thread (also for
        a loop ticked by hand that should tick as the console's does: ``microneuro perf``)."""
        self.overlay.start()
        self.exposure.start(self.config.loop.realtime_priority, self.config.loop.fallback_nice)

    def stop_workers(self) -> None:
        self.exposure.stop()
        self.overlay.stop()
        self.calibration.stop()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self.stop_workers()
        self.collector.detach()
        self.driver.stop()

    def _run(self) -> None:
        cfg = self.config.loop  # the loop should win the CPU over browsers and the 3-D scene
        self.scheduling = ", ".join(
            [
                prioritise_this_thread(cfg.realtime_priority, cfg.fallback_nice),
                prioritise_this_process(cfg.process_nice),
            ]
        )
        self.event("info", f"control loop scheduling: {self.scheduling}")
        next_t = last = time.monotonic()
        while not self._stop.is_set():
            now, used0 = time.monotonic(), ThreadUsage.now(self.collector)
            woke_late = max(0.0, now - next_t)
            self._rate = 0.9 * self._rate + 0.1 / max(now - last, 1e-6)
            last = now
            self._next_tick_at = next_t + self.dt
            ticked = True
            try:
                self.tick()
            except Exception as err:  # the loop must survive to hold the robot
                ticked = False
                self.internal_errors += 1
                self.enter(Mode.ESTOP, f"internal error in the control loop: {err!r}", Actor.FAULT)
                self.driver.stop()
            ran_s = time.monotonic() - now  # each read once, for both records
            used = ThreadUsage.now(self.collector).since(used0)
            sim_s = self._tick_simulator_s
            if ticked:
                self.tick_times.add(ran_s, sim_s, used.cpu_s)
            next_t += self.dt
            delay = next_t - time.monotonic()
            self.deadlines.ended(self._ticks, -delay, woke_late, ran_s, used, sim_s)
            if delay < 0:
                next_t = time.monotonic() + cfg.overrun_sleep_s
                time.sleep(cfg.overrun_sleep_s)  # never a busy loop at real-time priority
            else:
                time.sleep(delay)

    # ---- one tick -------------------------------------------------------------------------
    def tick(self) -> None:
        self.tick_started_at = time.monotonic()  # CLOCK_MONOTONIC: one clock machine-wide
        now = self.clock()
        t = now - self.t0
        self._handle_commands(t)
        state = self._check_robot(t)
        self._check_web_link()
        waited = time.monotonic()
        frames = self.exposure.frames(t, now, self._ticks, self.state.aux.illumination)
        self._tick_simulator_s = time.monotonic() - waited if self.exposure.simulated else 0.0
        inner = frames.get("inner")
        servoed: ServoOutcome | None = None
        if self.mode == "SERVO":
            servoed = self._servo_step(t, state, inner)
        elif self.mode == "TELEOP":
            self.handler.teleop_step(t, state.setpoint)
        elif self.mode == "RETRACT":
            self.handler.retract_step(state.setpoint)
        if self.trail is not None and self.mode != "RETRACT":
            self.trail.offer(state.setpoint)
        self.calibration.tick(t, state, servoed)
        # HOLD and ESTOP: the driver holds its last setpoint (ESTOP stopped it on entry)
        self.publisher.publish(t, state, frames, servoed)
        self.command_log = self.operator_log = None
        self._ticks += 1
        if self.simulator is not None:  # its time passes while the loop sleeps
            stepped = time.monotonic()
            self.simulator.advance(self.dt)
            self._tick_simulator_s += time.monotonic() - stepped
        at = now + self.dt if self._next_tick_at is None else self._next_tick_at
        self.exposure.schedule(at - self.t0, at, self._ticks, self.state.aux.illumination)

    def _check_robot(self, t: float):
        """The driver's health (a silent or babbling bridge) and the dVRK's tracking check."""
        health = self.driver.health()
        if not health.ok and self.mode != "ESTOP":
            self._fault(f"robot fault: {health.reason}")
        state = self.driver.read_state()
        problem = self.watchdogs.tracking.update(state.setpoint, state.q, t)
        if problem is not None and self.mode != "ESTOP":
            self._fault(problem)
        return state

    def _check_web_link(self) -> None:
        """The web process went silent (killed, frozen): whatever it was driving stops."""
        if self.web_heartbeat is None:
            return
        silence_s = time.monotonic() - self.web_heartbeat()
        problem = self.watchdogs.web_link.update(silence_s, self.web_running)
        self.link_state = "silent" if problem else "alive"
        if problem is not None and self.mode in ("TELEOP", "SERVO", "RETRACT"):
            self._pause(problem)

    def _fault(self, reason: str) -> None:
        self.enter(Mode.ESTOP, reason, Actor.FAULT)
        self.event("alarm", reason)
        self.driver.stop()

    def _servo_step(self, t: float, state, inner) -> ServoOutcome:
        """One SERVO tick (servo/tick.py, the bench's too), acted on here."""
        age = None if inner is None else self.clock() - inner.t_capture
        ahead = self._goal(self.servo.ahead_times(t, self.dt))  # a path's: known ahead
        out = self.servo_tick.run(t, inner, age, state, self._goal(t), ahead)
        if out.stop:
            self.driver.stop()
        if out.send is not None:
            self.driver.command(out.send.commanded)
            self.command_log = self.state.last_command = out.send
        if out.notice is not None:
            self.event("warning", out.notice)  # SERVO goes on
        if out.pause is not None:
            self._pause(out.pause)
        return out

    def _pause(self, reason: str) -> None:
        """SERVO or TELEOP -> HOLD with an alarm; it resumes only on an operator action."""
        self.driver.stop()
        self.enter(Mode.HOLD, reason, Actor.WATCHDOG)
        self.event("alarm", reason)

    def start_servo(self, reason: str) -> None:
        self.publisher.errors_px.clear()
        self.servo_tick.start()
        self.enter(Mode.SERVO, reason, Actor.OPERATOR)

    def _goal(self, t: float | np.ndarray) -> np.ndarray:
        """The goal at t [px] (2,), or at each of the times t (n, 2)."""
        path = self.state.path
        if path is None:
            held = self.state.desired_px
            return held if np.ndim(t) == 0 else np.tile(held, (len(t), 1))
        return sample_path(path.points_px, path.speed_px_s, t - path.t_start_s)

    def _handle_commands(self, t: float) -> None:
        cmds = []
        while True:
            try:
                cmds.append(self._inbox.get_nowait())
            except queue.Empty:
                break
        cmds.sort(key=lambda c: not isinstance(c[0], EStop))  # E-STOP first
        for c, actor in cmds:
            self._actor = actor
            try:
                self.handler.apply(c, t)
            finally:
                self._actor = ("loop", None)

    # ---- events and telemetry ---------------------------------------------------------------
    def event(self, kind: str, text: str) -> None:
        """Into the audit trail, attributed to the client whose command is being applied (or to
        the loop itself, for its watchdogs)."""
        self.audit.log(kind, text, *self._actor)

    def enter(self, mode: Mode, reason: str, by: Actor = Actor.OPERATOR) -> bool:
        """Change mode if the transition table (modes.py) allows ``by`` to; audited."""
        if mode == self.mode:
            return True
        if transition(self.mode, mode, by) is None:
            self.event("refused", f"{self.mode} -> {mode} by the {by}: not an allowed transition")
            return False
        self.event("mode", f"{self.mode} -> {mode}: {reason}")
        if self.mode == Mode.RETRACT:
            self.state.retraction = None  # a retraction ends with its mode
        self.state.mode = Mode(mode)
        return True

    def _to_recorder(self, entry: AuditEntry) -> None:
        recorder = self.recorder
        if recorder is not None:
            recorder.audit(entry)

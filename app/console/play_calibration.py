"""The cables' play calibrated in the console: the bench's calibration (servo/scenarios/
calibration.py) run on the robot in front of the surgeon.

With a tag servoed on a board that stands still, "Calibrate play" takes it around the play
calibration's diamond (servo/scenarios/play_calibration.toml, the bench's: its size, speed and
settle time) as a path in SERVO, every watchdog on, and back to the desired point. Each tick
the drives' encoders and the tag's centre are recorded; when the diamond ends the play is
identified off the loop (servo/play_identification.py, settings servo.toml
[play_identification]; about 60 ms, longer than a tick) and the drives compensate it from the
next command on. Leaving SERVO before the end (a watchdog, the operator) abandons it, and the
play stays what it was. Only the sheath's play is told (its cables are the ones the diamond
reverses), and only where a play is compensated at all (the device file's
``play_compensation_mm`` above 0).
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from app.console.modes import Mode
from app.console.state import DrawnPath
from robot.driver import RobotState
from robot.params import MM
from robot.transmission import (
    SEGMENT_CABLES,
    SHEATH_CABLES,
    PlayCompensatedDriver,
    play_compensation_of,
)
from servo.play_identification import PlayEstimate, identify_play
from servo.scenarios.calibration import PLAY_CALIBRATION
from servo.scenarios.schema import load_scenario
from servo.scenarios.world import letter_path, path_duration

if TYPE_CHECKING:
    from app.console.loop import ControlLoop
    from servo.tick import ServoOutcome

FIELD_MARGIN_PX = 20.0  # the diamond's corners stay this far inside the image's field


@dataclass
class CalibrationRecord:
    """What a calibration run records, one row a tick."""

    t_end_s: float  # loop time the path (and the record) ends
    drives_m: list[np.ndarray] = field(default_factory=list)  # the drives' encoders (8,)
    centre_px: list[np.ndarray] = field(default_factory=list)  # the tag's centre, NaN unseen

    def add(self, drives_m: np.ndarray, centre_px: np.ndarray | None) -> None:
        self.drives_m.append(np.asarray(drives_m, float).copy())
        self.centre_px.append(np.full(2, np.nan) if centre_px is None else np.array(centre_px))

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(encoders (T, 8), centres (T, 2)): a tick reads the encoders as its frame is
        shot, so row k of both is one instant (lag 0: a camera without latency; the fit
        tries the camera's, never an image ahead of the encoders)."""
        return np.asarray(self.drives_m), np.asarray(self.centre_px)


class PlayCalibration:
    def __init__(self, loop: ControlLoop) -> None:
        self.loop = loop
        self.compensation: PlayCompensatedDriver | None = play_compensation_of(loop.driver)
        self.calibration = load_scenario(PLAY_CALIBRATION)  # its diamond, size, speed, settle
        self.source = "device file"  # where the compensated play came from
        self.record: CalibrationRecord | None = None
        self._path: DrawnPath | None = None  # the run's own path (another ends the run)
        self._path_end_s = float("nan")  # loop time it is back at the desired point
        self._pending: Future[PlayEstimate] | None = None
        self._prior_mm = float("nan")
        self._executor: ThreadPoolExecutor | None = None
        self._cycling_told: set[str] = set()  # segments whose suspended lead was announced

    # ---- what the page shows ------------------------------------------------------------------
    def play_mm(self) -> list[float] | None:
        """The play compensated now, [sheath, endoscope] [mm] (None: none compensated)."""
        if self.compensation is None:
            return None
        play = self.compensation.play_m() / MM
        return [float(play[cables[0]]) for cables in SEGMENT_CABLES.values()]

    def status(self, t: float) -> str:
        if self.record is not None:
            return f"calibrating: {max(self.record.t_end_s - t, 0.0):.0f} s left"
        if self._pending is not None:
            return "identifying"
        cycling = self._cycling_segments()
        if cycling:
            return f"{self.source}; suspended on the {' and '.join(cycling)} (reversing)"
        return self.source

    def _cycling_segments(self) -> list[str]:
        """The segments whose lead the transmission suspended (robot/transmission.py
        ``cycling``: a limit cycle, cables reversing on every command)."""
        if self.compensation is None:
            return []
        cycling = self.compensation.cycling()
        return [name for name, cables in SEGMENT_CABLES.items() if cycling[cables].any()]

    # ---- the command ------------------------------------------------------------------------
    def start(self, t: float) -> str | None:
        """Start a calibration run; the reason it cannot, if it cannot (nothing changes)."""
        lp = self.loop
        if self.compensation is None:
            return "this device compensates no play (its file's play_compensation_mm is 0)"
        if self.record is not None or self._pending is not None:
            return "a play calibration is already under way"
        if lp.mode != Mode.SERVO or lp.servo.target is None:
            return "servo a tag on a board that stands still first (click it)"
        world = lp.servo.scenario
        if lp.exposure.simulated and (world.motion is not None or world.disturbances):
            return "the simulated board moves in this scenario: calibrate on one that stands still"
        cal = self.calibration
        assert cal.trajectory is not None
        tr = cal.trajectory.model_copy(update={"origin_px": list(lp.state.desired_px)})
        points = letter_path(cal.model_copy(update={"trajectory": tr}), tr.paths[0])
        if not lp.model.in_field(points, FIELD_MARGIN_PX).all():
            return "the calibration's diamond around the desired point leaves the image"
        t_path = t + tr.settle_s
        back = np.vstack([points, lp.state.desired_px])  # then back to the desired point
        lp.state.path = self._path = DrawnPath(back, tr.speed_px_s, t_path)
        self._path_end_s = t_path + path_duration(back, tr.speed_px_s)
        self.record = CalibrationRecord(t_path + path_duration(points, tr.speed_px_s))
        lp.event(
            "info",
            f"play calibration: tag {lp.servo.target} taken around a diamond for "
            f"{self.record.t_end_s - t:.1f} s; keep the board still",
        )
        return None

    # ---- each tick ------------------------------------------------------------------------
    def tick(self, t: float, state: RobotState, servoed: ServoOutcome | None) -> None:
        """Record this tick (SERVO), end the run when its path ends, apply a finished fit."""
        if self.record is not None:
            if self.loop.mode != Mode.SERVO:
                self._abandon(f"SERVO ended ({self.loop.mode})")
            elif self.loop.state.path is not self._path:
                self._abandon("the desired point or the path was changed")
            else:
                step = None if servoed is None else servoed.step
                centre = None if step is None else step.centre_px
                drives = state.q if state.drives_q is None else state.drives_q
                self.record.add(drives, centre)
                if t >= self.record.t_end_s:
                    self._identify()
        elif self._path is not None and t >= self._path_end_s:  # the diamond and back: done
            if self.loop.state.path is self._path:
                self.loop.state.path = None
            self._path = None
        if self._pending is not None and self._pending.done():
            self._apply(self._pending)
        self._tell_cycling()

    def _tell_cycling(self) -> None:
        """An alarm the first time a segment's lead is suspended (until a calibration): the
        play compensated there is likely more than its cables have."""
        news = [name for name in self._cycling_segments() if name not in self._cycling_told]
        plays = self.play_mm() if news else None  # None: no compensation, nothing cycles
        if plays is None:
            return
        play_of = dict(zip(SEGMENT_CABLES, plays, strict=True))
        for segment in news:
            self._cycling_told.add(segment)
            play = play_of[segment]
            self.loop.event(
                "alarm",
                f"the {segment}'s cables reverse on every command: the play compensation "
                f"({play:.3f} mm) is suspended on them until they move a play one way; it is "
                f"likely more than they have (Calibrate cable play)",
            )

    def wait(self, timeout_s: float) -> None:
        """Block until a pending identification is done (a loop ticked by hand, in tests)."""
        if self._pending is not None:
            self._pending.exception(timeout=timeout_s)

    def stop(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)

    def _abandon(self, why: str) -> None:
        if self.loop.state.path is self._path:
            self.loop.state.path = None
        self.record = self._path = None
        self.loop.event("alarm", f"play calibration abandoned: {why}; the play stays as it was")

    def _identify(self) -> None:
        record, self.record = self.record, None
        now_mm = self.play_mm()
        assert record is not None and now_mm is not None
        self._prior_mm = now_mm[0]  # the sheath's, compensated now
        cfg = self.loop.config.servo
        motor, centres = record.arrays()
        if self._executor is None:  # the fit takes longer than a tick: off the loop
            self._executor = ThreadPoolExecutor(1, thread_name_prefix="play-identification")
        self._pending = self._executor.submit(
            identify_play,
            motor,
            centres,
            SHEATH_CABLES,
            cfg.play_identification,
            cfg.period_s,
            prior_mm=self._prior_mm,
        )

    def _apply(self, pending: Future[PlayEstimate]) -> None:
        self._pending = None
        assert self.compensation is not None
        err = pending.exception()
        if err is not None:
            self.loop.event("alarm", f"play calibration failed: {err}; the play stays as it was")
            return
        found = pending.result()
        was = self._prior_mm
        bound = self.loop.config.servo.play_identification.keep_prior_within
        if found.play_mm == was:
            why = "the record's best fit"
            if found.best_mm != was:
                best = f"{found.best_mm:.3f} mm"
                why = f"the best fit, {best}, is not clearly better: within {bound:g}x"
            self.loop.event(
                "info", f"play calibration: the sheath's play stays {was:.3f} mm ({why})"
            )
        else:
            self.compensation.set_play(SHEATH_CABLES, found.play_mm * MM)
            self.loop.event(
                "info",
                f"play calibration: the sheath's play is {found.play_mm:.3f} mm (was "
                f"{was:.3f} mm), compensated from now on",
            )
        self.source = f"calibrated ({found.frames} frames)"
        self._cycling_told.discard("sheath")  # a suspension after this one is news

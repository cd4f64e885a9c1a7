"""The safety layer every actuator command passes on its way to the driver, whatever made it
(MPC, IBVS, teleoperation): finite values only, zero-sum cables, actuator and bend limits,
rate limits, an optional workspace box for the camera, and an optional virtual fixture at the
ventricle walls for the tip (``WallFixture``).

``SafetyLayer.filter(q_now, q_cmd, dt)`` returns the command that may be sent and what was
changed, with reasons. A non-finite command is replaced by holding ``q_now``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from robot import kinematics as K
from robot.kinematics.ik import clamp_xi
from robot.meshes.clearance import RobotClearance
from robot.params import RobotParams


@dataclass(frozen=True)
class SafeCommand:
    q: np.ndarray  # (8,) the command to send [m]
    held: bool  # the input was unusable; q is the hold position
    limited: np.ndarray  # (8,) bool: the actuator was clamped (position, bend or rate)
    reasons: tuple[str, ...] = field(default=())
    # how far the position and bend limits pulled the command back, largest actuator [m]
    # (rate limits excluded): a controller winding up against a limit shows here, a request
    # that rounds onto a limit it is already at (e.g. 1e-7 rad of bend asked of an endoscope
    # with no extension, which cannot bend at all) does not
    limit_clip_m: float = 0.0


@dataclass(frozen=True)
class WallFixture:
    """A virtual fixture at the ventricle walls for the inner endoscope's tip and the sheath.

    The tip: a step that brings it closer than ``slow_m`` is scaled down in proportion to
    what is left above ``keep_m`` (the margin), and one that would cross ``keep_m`` is cut
    where it meets it, so the tip stops the margin short of the wall.

    The sheath: it lies on its access tract and passes the foramen's rim with tenths of a
    millimetre by design, so it has no slowing band; a step that would take its bending
    section's clearance below ``sheath_keep_m`` (negative: the press on a wall it may make,
    0.1 mm shipped) is cut where it meets it. Bent as the biopsy starts, the sheath touches
    the rim by up to 0.07 mm over 1 mm of insertion, a touch of the soft wall (the plant's
    tip may press one 0.3 mm); but the servo, whose wall constraint was the tip's alone,
    bent it 0.4-0.56 mm into the rim for some desired points, which the tip's fixture alone
    let through. The MPC now plans each sheath ring's clearance too, kept at
    ``sheath_plan_m`` (touching), and this stop is the guard behind that plan (a teleop
    insertion, a linearisation the plan got wrong, a controller without wall rows such as
    IBVS). Only a step that moves the sheath (insertion or its cables) is measured
    against it. A sheath already past its stop (only a start pose can put it there: the
    markerless scenario's did, 0.73 mm into the foramen's wall, until 2026-12-22; the page
    shows it in tissue) is held where it is, as the tip inside its margin is: a step that
    takes it no deeper is free, one that would is cut where it is ``sheath_creep_m`` deeper
    (what a plan's linearisation misses in a step). Until 2026-12-25 such a
    sheath was not held at all, so that from a biopsy start with the sheath 0.23 mm in the
    wall (insertion 48.23 mm, sheath bend 56.2 deg, an unseen-case sweep's) IBVS pushed it to
    0.34 mm while the MPC, whose wall rows already allow no deeper (mpc_qp.py: a row's bound is
    at most 0), was held there and paused, which made IBVS look the better controller.

    Steps away from the wall are free. A pure withdrawal (insertion and extension only
    decreasing, no cable moving) is free of the tip's margin, since the track the body came
    in by may be narrower than it (the foramen of Monro leaves the endoscope ~1.4 mm), but
    not of the wall itself, nor of the sheath's stop: a withdrawal retraces the track only
    for a body that came in as it is bent. Until 2026-12-23 it was free of both, and from
    the biopsy's start (the sheath bent 70 deg through the foramen) a full-speed teleop
    withdrawal swept the sheath's bending section 3.3 mm into the fornix and then the tip
    into the wall, unheld, until the tracking check E-STOPped 1.2 s later. There a bent
    sheath cannot be withdrawn, nor straightened where it is: it is stopped at its press,
    and the page says why (backing out means unbending it as it comes back, the way it
    went in; "Retract to safe" retraces the robot's own setpoints)."""

    clearance: RobotClearance
    slow_m: float  # slowing starts here ...
    keep_m: float  # ... and no step toward the wall ends closer than this (the margin)
    sheath_keep_m: float  # no step that moves the sheath takes it below this (< 0: a press)
    sheath_plan_m: float  # the servo's plan keeps the sheath this far (above the stop)
    # past its stop, a step may take the sheath this much deeper, no more [m]: what a plan's
    # linearisation misses in one step (servo.toml [anatomy] sheath_creep_mm)
    sheath_creep_m: float = 0.0

    def scale(self, q_now: np.ndarray, q_next: np.ndarray) -> tuple[float, str | None]:
        """(the fraction of the step to take, the reason when it is less than all). A step
        that would cross a stop is cut where it meets it (the clearance taken as linear
        along one step, then checked), or not taken if even that would cross it."""
        step = q_next - q_now
        axial, cables = step[[0, 4]], step[[1, 2, 3, 5, 6, 7]]
        if axial.max() <= 0.0 and axial.min() < 0.0 and np.abs(cables).max() <= 1e-12:
            # withdrawing: the tip may pass closer than the margin (the track may be
            # narrower), never into the wall
            tip = _cut(self._tip_m, 0.0, q_now, step, 1.0)
            tip_why = WALL_STOP if tip < 1.0 else None
        else:
            tip, tip_why = self._tip_scale(q_now, step)
        if np.abs(step[:4]).max() <= 1e-12:  # the sheath does not move
            return tip, tip_why
        # past its stop already (only a start pose puts it there), no step takes it deeper
        # than the creep; short of it, none takes it past (a creep there would carry a
        # sheath cut at its stop past it, then on, a creep a step)
        now_m = self._sheath_m(q_now)
        keep = self.sheath_keep_m if now_m >= self.sheath_keep_m else now_m - self.sheath_creep_m
        # the sheath on the step the tip allows: measured on the whole step instead, a step
        # the tip's band slowed could end past the stop where the whole one did not (a ring
        # whose clearance dips and recovers along it), and from there, past it, go on
        # unheld (0.127 mm, 2026-12-23)
        sheath = _cut(self._sheath_m, keep, q_now, tip * step, 1.0)
        if sheath < 1.0:
            return tip * sheath, SHEATH_STOP
        return tip, tip_why

    def _tip_m(self, q: np.ndarray) -> float:
        return self.clearance.tip(q).tip_m

    def _sheath_m(self, q: np.ndarray) -> float:
        return self.clearance.at(q).sheath_m

    def _tip_scale(self, q_now: np.ndarray, step: np.ndarray) -> tuple[float, str | None]:
        now, nxt = self._tip_m(q_now), self._tip_m(q_now + step)
        if nxt >= now or nxt >= self.slow_m:
            return 1.0, None
        slow = float(np.clip((now - self.keep_m) / (self.slow_m - self.keep_m), 0.0, 1.0))
        if nxt >= self.keep_m:
            return slow, WALL_SLOW
        return _cut(self._tip_m, self.keep_m, q_now, step, slow), WALL_STOP


def _cut(
    clearance_m: Callable[[np.ndarray], float],
    keep: float,
    q_now: np.ndarray,
    step: np.ndarray,
    most: float,
) -> float:
    """At most ``most`` of the step, and no more of it than keeps ``clearance_m`` (the tip's
    or the sheath's) from crossing ``keep``, when the step approaches the wall."""
    now, nxt = clearance_m(q_now), clearance_m(q_now + step)
    if nxt >= now or nxt >= keep:
        return most
    fraction = min(most, max(0.0, (now - keep) / (now - nxt)))
    if fraction > 0 and clearance_m(q_now + fraction * step) < keep:
        # the clearance is curved along the step (a bent body sweeping past a rim), so the
        # linear cut overshoots it: the largest part of it that keeps ``keep``, bisected.
        # Until 2026-12-23 such a step was not taken at all, and the bent sheath withdrawn
        # from the biopsy's start stopped 0.03 mm clear, short of its 0.1 mm press
        safe, unsafe = 0.0, fraction
        for _ in range(CUT_BISECTIONS):
            mid = 0.5 * (safe + unsafe)
            safe, unsafe = (mid, unsafe) if clearance_m(q_now + mid * step) >= keep else (safe, mid)
        fraction = safe
    return fraction


CUT_BISECTIONS = 6  # the cut found to 1/64 of the linear one (each: one clearance reading)


WALL_STOP = "tip at the ventricle wall"
WALL_SLOW = "slowed near the ventricle wall"
SHEATH_STOP = "sheath at the wall of its passage"
FIXTURE_REASONS = (WALL_STOP, WALL_SLOW, SHEATH_STOP)


@dataclass
class SafetyLayer:
    params: RobotParams
    rate_scale: float = 1.0  # fraction of the actuator speed limits allowed
    workspace_min: np.ndarray | None = None  # (3,) camera position box, base frame [m]
    workspace_max: np.ndarray | None = None
    wall: WallFixture | None = None  # the ventricle walls (scenarios with the phantom)

    def limits_at(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-actuator box at configuration q: the device limits, with the endoscope's cables
        limited to what its exposed length can bend (rho_e * max_curvature * z_e)."""
        lo, hi = self.params.q_min.copy(), self.params.q_max.copy()
        p = self.params
        stroke = min(
            p.endoscope.cable_stroke,
            p.endoscope.cable_offset * p.endoscope_max_curvature * max(q[4], 0.0),
        )
        lo[5:8], hi[5:8] = -stroke, stroke
        return lo, hi

    def filter(self, q_now: np.ndarray, q_cmd: np.ndarray, dt: float) -> SafeCommand:
        q_now = np.asarray(q_now, float)
        q_cmd = np.asarray(q_cmd, float)
        if q_cmd.shape != (8,) or not np.all(np.isfinite(q_cmd)) or not np.isfinite(dt):
            return SafeCommand(
                q_now.copy(), True, np.ones(8, bool), ("non-finite command",), float("inf")
            )
        reasons = []
        # zero-sum cables (inextensible backbone) and the bend limits, via the linear coords
        xi = K.xi_from_q(q_cmd, self.params)
        # the request made zero-sum, before any limit: what the limits cut is measured from
        # here (a controller's common-mode cable drift is not a push against a limit)
        q_zero_sum = K.q_from_xi(xi, self.params)
        xi_safe = clamp_xi(xi, self.params)
        q = K.q_from_xi(xi_safe, self.params)
        limited = np.abs(q - q_cmd) > 1e-12
        if np.any(np.abs(xi_safe - xi) > 1e-12):
            reasons.append("bend or range limit")
        lo, hi = self.limits_at(q)
        q_box = np.clip(q, lo, hi)
        if np.any(q_box != q):
            reasons.append("actuator limit")
            # keep the cable pattern zero-sum: scale each segment's cables uniformly
            for sl in (slice(1, 4), slice(5, 8)):
                peak = np.abs(q[sl]).max()
                bound = hi[sl].min()
                if peak > bound:
                    q_box[sl] = q[sl] * (bound / peak)
            limited |= q_box != q
            q = q_box
        limit_clip_m = float(np.max(np.abs(q - q_zero_sum)))
        # rate limit: scale the whole step, which keeps its direction and the zero-sum cables
        step = self.params.qdot_max * self.rate_scale * max(dt, 0.0)
        delta = q - q_now
        over = np.abs(delta) / np.maximum(step, 1e-15)
        if over.max() > 1.0 + 1e-9:  # a step of exactly the limit (rounding) is within it
            reasons.append("rate limit")
            limited |= over > 1.0
            q = q_now + delta / over.max()
        if self.workspace_min is not None and self.workspace_max is not None:
            if (
                self._box_distance(q) > self._box_distance(q_now) + 1e-9
                and self._box_distance(q) > 0
            ):
                return SafeCommand(
                    q_now.copy(),
                    True,
                    np.ones(8, bool),
                    (*reasons, "camera would leave the workspace box"),
                    limit_clip_m,
                )
        if self.wall is not None:
            fraction, why = self.wall.scale(q_now, q)
            if why is not None:
                reasons.append(why)
                limited |= np.abs(q - q_now) > 1e-12
                q = q_now + fraction * (q - q_now)
        return SafeCommand(q, False, limited, tuple(reasons), limit_clip_m)

    def _box_distance(self, q: np.ndarray) -> float:
        cam = K.camera_pose(K.configuration(q, self.params), self.params)[:3, 3]
        out = np.maximum(self.workspace_min - cam, 0) + np.maximum(cam - self.workspace_max, 0)
        return float(np.linalg.norm(out))


@dataclass(frozen=True)
class CommandRecord:
    """What a tick sent to the driver, for the session recorder (``/robot/command``): built
    once, where the command is made (the servo tick, the teleop step)."""

    source: str  # "servo" or "teleop"
    requested: np.ndarray | None  # (8,) what the controller or the operator asked for [m]
    commanded: np.ndarray  # (8,) what the safety layer let through [m]
    reasons: tuple[str, ...] = ()  # what the safety layer changed

    def message(self) -> dict[str, object]:
        return {
            "source": self.source,
            "requested": None if self.requested is None else self.requested.tolist(),
            "commanded": self.commanded.tolist(),
            "reasons": list(self.reasons),
        }

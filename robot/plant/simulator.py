"""The simulated "true" robot: actuators, transmission, tendon mechanics and loads.

Per step: motors follow their setpoints (first-order lag, speed limit, travel limits), cable
transmissions add play (backlash), the sheath's and then the endoscope's notch units find their
quasi-static equilibrium (robot/plant/mechanics.py) under cable tension, friction, gravity,
a tip load, disturbances and the walls' contact force, and the unit arcs are chained into the
true shape. Given an anatomy's walls, a step that would indent the wall deeper than
``[contact] max_indentation_mm`` is cut where it reaches it (the drives stall). Encoders read
the motor positions (quantised). Nothing here is visible to a controller but through
``measured_q`` and the sensors (camera images, the EM tracker).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from robot.kinematics.arc import arc_transform
from robot.params import MM, RobotParams
from robot.plant.config import PlantConfig
from robot.plant.disturbance import TipDisturbance
from robot.plant.mechanics import (
    SegmentModel,
    friction_direction,
    hard_stop,
    solve_segment,
    wrap_angles,
)
from robot.plant.truth import PlantTruth, draw_truth

if TYPE_CHECKING:  # robot.meshes draws the plant's state: a type only, no import cycle
    from robot.meshes.clearance import Walls

_CABLES_S = slice(1, 4)
_CABLES_E = slice(5, 8)
MAX_SUBSTEP_S = 0.034  # one step per 30 Hz frame: quasi-static mechanics, exact lag


def _rz(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    return t


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for rows a (K, 3) and one vector b (3,): np.cross's numbers without its axis
    handling, which cost more than the products here."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[2] - a[:, 2] * b[1]
    out[:, 1] = a[:, 2] * b[0] - a[:, 0] * b[2]
    out[:, 2] = a[:, 0] * b[1] - a[:, 1] * b[0]
    return out


def _chain(start: np.ndarray, arcs: np.ndarray) -> np.ndarray:
    """Frames (K+1, 4, 4): start, then start @ arcs[0] @ ... (K is 10-20 units)."""
    out = np.empty((arcs.shape[0] + 1, 4, 4))
    out[0] = start
    for k in range(arcs.shape[0]):
        out[k + 1] = out[k] @ arcs[k]
    return out


@dataclass
class PlantState:
    """Everything the plant knows at time t (the truth, for sensors and visualisation)."""

    t: float
    motor_q: np.ndarray  # (8,) true motor positions [m]
    measured_q: np.ndarray  # (8,) encoder reading
    sheath_frames: np.ndarray  # (n_s+1, 4, 4) unit boundaries, base frame
    inner_frames: np.ndarray  # (n_e+1, 4, 4) unit boundaries, base frame (rolled)
    tensions: np.ndarray  # (6,) motor-side cable tensions [N]
    slack: np.ndarray  # (6,) bool
    frames: dict[str, np.ndarray] = field(default_factory=dict)  # named true frames
    indentation_m: float = 0.0  # how deep the tip presses into a wall [m]
    contact_force: np.ndarray = field(default_factory=lambda: np.zeros(3))  # on the tip [N]
    stalled: bool = False  # the last step was cut at the wall


@dataclass(frozen=True)
class _Saved:
    """The plant's evolving state before a step (to cut a step that the wall stops)."""

    motor: np.ndarray
    eff: np.ndarray
    pull_prev: np.ndarray
    direction: np.ndarray
    bends: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # sheath, endo, their loads
    state: PlantState
    pull_per_tension: np.ndarray


class Plant:
    """The simulated robot. ``step(setpoint, dt)`` advances it; ``state`` is the truth."""

    def __init__(
        self,
        params: RobotParams,
        config: PlantConfig,
        q0: np.ndarray | None = None,
        walls: Walls | None = None,
    ) -> None:
        self.params = params
        self.config = config
        self.walls = walls if config.contact.enabled else None  # None: nothing to touch
        self._last_contact: tuple[bytes, tuple[float, np.ndarray]] | None = None
        self.truth: PlantTruth = draw_truth(params, config)
        self.disturbances: list[TipDisturbance] = []
        self.tip_force_extra = np.zeros(3)  # base frame [N], set by an external hook
        self._t = 0.0
        q0 = np.zeros(8) if q0 is None else np.asarray(q0, float)
        self._motor = np.clip(q0, params.q_min, params.q_max)
        self._eff = self._motor.copy()  # after backlash
        self._pull_prev = np.zeros(6)
        self._direction = np.ones(6)  # each cable's friction direction (mechanics.py sigma)
        # the last solve's tensions and pull per tension, for the friction's reversal length
        self._tensions = np.zeros(6)
        self._pull_per_tension = np.zeros(6)
        self._bends_s = np.zeros((params.sheath.notch_units, 2))
        self._bends_e = np.zeros((params.endoscope.notch_units, 2))
        self._ext_s = np.zeros_like(self._bends_s)
        self._ext_e = np.zeros_like(self._bends_e)
        self._setpoint = self._motor.copy()
        self._solve()
        self._solve()  # second pass: friction and loads see the settled shape

    # ---- public -------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self._t

    def step(self, setpoint: np.ndarray, dt: float) -> PlantState:
        """Advance by ``dt`` [s] toward actuator ``setpoint`` (8,) [m]."""
        setpoint = np.asarray(setpoint, float)
        if setpoint.shape != (8,) or not np.all(np.isfinite(setpoint)):
            raise ValueError(f"plant setpoint must be 8 finite numbers, got {setpoint!r}")
        if not np.isfinite(dt) or dt < 0:
            raise ValueError(f"dt must be a finite non-negative time, got {dt!r}")
        self._setpoint = np.clip(setpoint, self.params.q_min, self.params.q_max)
        n_sub = max(1, int(np.ceil(dt / MAX_SUBSTEP_S)))
        h = dt / n_sub
        for _ in range(n_sub):
            before = self._save() if self.walls is not None else None
            self._advance_actuators(h)
            self._t += h
            self._solve()
            if before is not None:
                self._stall_at_the_wall(before)
        return self.state

    @property
    def state(self) -> PlantState:
        return self._state

    def measured_q(self) -> np.ndarray:
        act = self.config.actuators
        if not act.quantisation_enabled:
            return self._motor.copy()
        res = act.encoder_resolution_um * 1e-6
        return np.round(self._motor / res) * res

    # ---- internals ----------------------------------------------------------------------
    def _save(self) -> _Saved:
        bends = (self._bends_s, self._bends_e, self._ext_s, self._ext_e)
        return _Saved(
            self._motor.copy(),
            self._eff.copy(),
            self._pull_prev.copy(),
            self._direction.copy(),
            tuple(b.copy() for b in bends),  # type: ignore[arg-type]
            self._state,
            self._pull_per_tension,
        )

    def _restore(self, s: _Saved) -> None:
        self._motor, self._eff = s.motor.copy(), s.eff.copy()
        self._pull_prev, self._direction = s.pull_prev.copy(), s.direction.copy()
        self._bends_s, self._bends_e, self._ext_s, self._ext_e = (b.copy() for b in s.bends)
        self._state = s.state
        self._tensions, self._pull_per_tension = s.state.tensions, s.pull_per_tension

    def _stall_at_the_wall(self, before: _Saved) -> None:
        """A step that pressed the tip deeper than the limit is cut where it reaches it (the
        indentation taken as linear along the step, then checked; not taken if even that is
        too deep). Steps that lift the tip off, or press no deeper, are free."""
        limit = self.config.contact.max_indentation_mm * MM
        was, now = before.state.indentation_m, self._state.indentation_m
        if now <= max(limit, was + 1e-12):
            return
        fraction = float(np.clip((limit - was) / (now - was), 0.0, 1.0))
        motor, eff = self._motor, self._eff
        self._restore(before)
        if fraction > 0.0:
            self._motor = before.motor + fraction * (motor - before.motor)
            self._eff = before.eff + fraction * (eff - before.eff)
            self._solve()
            if self._state.indentation_m <= max(limit, was + 1e-12):
                self._state = replace(self._state, stalled=True)
                return
            self._restore(before)
        self._state = replace(self._state, t=self._t, stalled=True)

    def _contact(self, tip: np.ndarray) -> tuple[float, np.ndarray]:
        """(the tip's indentation into a wall [m], the wall's force on it, base frame [N])."""
        if self.walls is None:
            return 0.0, np.zeros(3)
        key = tip.tobytes()  # a resting robot's tip does not move: measured once
        if self._last_contact is not None and self._last_contact[0] == key:
            return self._last_contact[1]
        self._last_contact = (key, self._contact_at(tip))
        return self._last_contact[1]

    def _contact_at(self, tip: np.ndarray) -> tuple[float, np.ndarray]:
        assert self.walls is not None
        depth = self.params.endoscope.outer_radius - float(self.walls.distance(tip[None])[0])
        if depth <= 0.0:
            return 0.0, np.zeros(3)
        k = self.config.contact.wall_stiffness_N_per_mm * 1e3  # [N/m]
        return depth, k * depth * self.walls.normal(tip)

    def _advance_actuators(self, h: float) -> None:
        act, p = self.config.actuators, self.params
        err = self._setpoint - self._motor
        if act.lag_enabled:
            move = err * (1.0 - np.exp(-h / (act.lag_time_constant_ms * 1e-3)))
        else:
            move = err
        move = np.clip(move, -p.qdot_max * h, p.qdot_max * h)
        self._motor = np.clip(self._motor + move, p.q_min, p.q_max)
        bl = self.config.backlash
        half = bl.play_mm * MM / 2 if bl.enabled else 0.0
        self._eff = np.clip(self._eff, self._motor - half, self._motor + half)
        self._eff[[0, 4]] = self._motor[[0, 4]]  # insertion axes: no cable play

    def _segment(
        self, seg: SegmentModel, pull: np.ndarray, length: float, idx: slice, prev, ext, wrap
    ):
        cab, mech = self.config.cables, self.config.mechanics
        # friction turns with the cable's motion over its reversal length (from the last
        # solve's tensions and compliances); a resting cable keeps its direction
        self._direction[idx] = friction_direction(
            self._dir_prev[idx],
            pull - self._pull_prev[idx],
            self._tensions[idx],
            float(wrap_angles(prev, wrap).mean()),
            cab.friction_coefficient,
            self._pull_per_tension[idx],
        )
        compliance = 1.0 / (cab.stiffness_N_per_mm * 1e3) if cab.stretch_enabled else None
        sol = solve_segment(
            seg,
            pull,
            length,
            cable_compliance=compliance,
            axial_compliance=1.0 / (mech.axial_stiffness_N_per_mm * 1e3),
            friction=cab.friction_coefficient if cab.friction_enabled else 0.0,
            direction=self._direction[idx],
            wrap_offset=wrap,
            previous_bends=prev,
            external_bends=ext,
        )
        bends = hard_stop(sol.bends, length / seg.n_units, seg.max_curvature)
        return sol, bends

    def _solve(self) -> None:
        tr = self.truth
        self._dir_prev = self._direction.copy()
        pull = -self._eff[[1, 2, 3, 5, 6, 7]]
        sol_s, self._bends_s = self._segment(
            tr.sheath, pull[:3], tr.sheath_length, slice(0, 3), self._bends_s, self._ext_s, 0.0
        )
        pull_e = pull[3:].copy()
        total_s = self._bends_s.sum(axis=0)
        if self.config.coupling.enabled:
            # endoscope cables at rho_e (bearing + roll) through the sheath's bend
            bearing = tr.endoscope.bearing + tr.inner_roll
            e_dir = np.stack([np.cos(bearing), np.sin(bearing)], -1)
            residual = self.config.coupling.uncompensated_pct / 100.0
            pull_e -= residual * tr.endoscope.rho * (e_dir @ total_s)
        z_e = max(0.0, float(self._motor[4]) + tr.extension_offset)
        wrap = float(np.linalg.norm(self._bends_s, axis=-1).sum())
        sol_e, self._bends_e = self._segment(
            tr.endoscope, pull_e, z_e, slice(3, 6), self._bends_e, self._ext_e, wrap
        )
        self._pull_prev = np.concatenate([pull[:3], pull_e])
        self._build_state(sol_s, sol_e, z_e)

    def _build_state(self, sol_s, sol_e, z_e: float) -> None:
        tr, p = self.truth, self.params
        base = np.eye(4)
        base[:3, :3] = tr.base_rotation
        base[:3, 3] = tr.base_offset
        start = base @ np.array(
            [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, self._motor[0]], [0, 0, 0, 1.0]]
        )
        ls = max(tr.sheath_length - sol_s.compression, 1e-6)
        ns, ne = tr.sheath.n_units, tr.endoscope.n_units
        le = max(z_e - sol_e.compression, 0.0)
        bends = np.concatenate([self._bends_s, self._bends_e])
        lengths = np.concatenate([np.full(ns, ls / ns), np.full(ne, le / ne)])
        arcs = arc_transform(bends[:, 0], bends[:, 1], lengths)
        sheath = _chain(start, arcs[:ns])
        inner = _chain(sheath[-1] @ _rz(tr.inner_roll), arcs[ns:])
        cam_i, cam_s = np.eye(4), np.eye(4)
        cam_i[1, 3] = -p.inner_camera_offset
        cam_s[1, 3] = -p.sheath_camera_offset
        frames = {
            "sheath_base": sheath[0],
            "sheath_tip": sheath[-1],
            "inner_tip": inner[-1],
            "inner_camera": inner[-1] @ cam_i,
            "sheath_camera": sheath[-1] @ cam_s,
        }
        indentation, contact_force = self._contact(inner[-1, :3, 3])
        self._tensions = np.concatenate([sol_s.tensions, sol_e.tensions])
        self._pull_per_tension = np.concatenate([sol_s.pull_per_tension, sol_e.pull_per_tension])
        self._state = PlantState(
            t=self._t,
            motor_q=self._motor.copy(),
            measured_q=self.measured_q(),
            sheath_frames=sheath,
            inner_frames=inner,
            tensions=self._tensions,
            slack=np.concatenate([sol_s.slack, sol_e.slack]),
            frames=frames,
            indentation_m=indentation,
            contact_force=contact_force,
        )
        self._update_loads(sheath, inner, ls / ns, le / ne)

    def _update_loads(self, sheath: np.ndarray, inner: np.ndarray, ls: float, le: float) -> None:
        """External moments for the next step from gravity, the tip load and disturbances."""
        mech, tr = self.config.mechanics, self.truth
        tip_rot = inner[-1, :3, :3]
        force = np.array(mech.tip_load_N, float) + self.tip_force_extra
        force = force + self._state.contact_force
        for d in self.disturbances:
            force = force + tip_rot @ d.force_tip_frame(self._t)
        frames = np.concatenate([sheath[:-1], inner[:-1]])  # unit base frames (K, 4, 4)
        ends = np.concatenate([sheath[1:], inner[1:]])[:, :3, 3]
        origins = frames[:, :3, 3]
        lengths = np.concatenate([np.full(len(sheath) - 1, ls), np.full(len(inner) - 1, le)])
        lin = mech.linear_density_g_per_mm  # 1 g/mm == 1 kg/m
        g = np.array(mech.gravity_m_s2, float) if mech.gravity_enabled else np.zeros(3)
        mass = lin * lengths
        centres = 0.5 * (origins + ends)
        # sum over distal units i >= j of m_i (c_i - o_j) x g, by reverse cumulative sums
        m_rev = np.cumsum(mass[::-1])[::-1]
        mc_rev = np.cumsum((mass[:, None] * centres)[::-1], axis=0)[::-1]
        moment = _cross(mc_rev - m_rev[:, None] * origins, g)
        moment += _cross(inner[-1, :3, 3][None, :] - origins, force)
        local = np.einsum("kji,kj->ki", frames[:, :3, :3], moment)  # R^T M
        ns = len(sheath) - 1
        for seg, sl, out in (
            (tr.sheath, slice(0, ns), "_ext_s"),
            (tr.endoscope, slice(ns, None), "_ext_e"),
        ):
            c = seg.unit_weight * lengths[sl] / seg.bending_stiffness
            setattr(self, out, c[:, None] * np.stack([local[sl, 1], -local[sl, 0]], -1))

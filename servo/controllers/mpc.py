"""The visual MPC with the internal-model-control scheme, paper Section IV.

Internal model, eq. (statespace): x(k+1) = x(k) + B(k) u(k), y = x, with x = s_L the model's
feature, u = dq and B = L_m_hat J_hat (here the estimated image Jacobian). Beyond the paper,
which takes a setpoint step as arriving within its period: the actuators' position loops lag
their setpoints (first order, ``lag_time_constant_s``, a = exp(-T / tau) per period), so the
model also keeps g, what its setpoints are still owed, and x(k+1) = x(k) + (1 - a) B (g + u),
g(k+1) = a (g + u). Over the horizon the response to each step is L (x) B, L_ij = 1 - a^(i-j+1),
plus the owed motion's (1 - a^(i+1)) B g (mpc_qp.py); a = 0 is the paper's model. Measured
(bench --seeds 5, MPC, median (worst seed), the paper's model -> the lag's): the biopsy's peak
under the forceps 26.7 (33.1) -> 24.2 (27.7) px, CAIR's worst letter 2.53 -> 2.25 px; static
0.17 (0.29) -> 0.18 (0.19) px, dynamic SD 1.48 (1.56) -> 1.46 (1.59) px. The predictive error
e(k) = s(k) - s_L(k) shifts the reference, eq. (referenceimage): s_R = s_G - e, so a constant
model-plant offset is rejected (the IMC property, tested). The paper holds e constant over the
horizon; here, once it changes by more than the detector's noise, its damped trend is carried
forward too, s_R(i) = s_G(k+i) - e(k+i|k) (trend.py: a drift the paper's model chases a period
late, such as the biopsy forceps' push, is partly anticipated; ``TrendSettings(decay=0)`` is
the paper's).

The paper's e(k) takes the frame as showing the plant now. A camera d periods late
(``ServoInput.frame_delay``, from the frame's age) shows it as it was then, so e(k) = s(k) -
s_L(k) would read the model's last d steps, not yet in the image, as a model-plant offset and
step for them again. Here the frame is compared with the model as it was when the frame was
shot (the Smith predictor's pairing), e(k) = s(k) - s_L(k - d): the model's own motion since
then is the features' estimate now, s(k) + s_L(k) - s_L(k - d), from which the horizon plans
as before (d = 0: the paper's). Measured with two frames of latency (an unseen-camera sweep,
2026-12-25, seeds 100-101) the MPC without it ended static boards 13-15 px off, lost the
letters' marker in 179-203 of their frames and the biopsy's peaks reached 69-112 px, where IBVS,
slow enough not to see it, held 0.13-0.24 px. A period with no step (``coast``) advances the
model with no new step where the drives finish the last one (no new frame came: nothing was
sent), and leaves it where the loop held them (the target lost).

Objective, eq. (objective), tracking a reference trajectory from s_L toward s_R with time
constant ``reference_time_s`` (0 gives the paper's step reference). When the goal's path ahead
is known (a trajectory: ``ServoInput.goal_ahead``, ``preview``), the reference follows it: with
s_R(i) = s_G(k+i) - e, y_ref(i) = s_R(i) - (s_R - s_L) a^i, a = exp(-T / T_ref), so the
present deviation decays as before while the path's own motion is planned for instead of
chased (the paper uses the current goal only; for a held goal the two are the same). Plus
what the paper leaves out: B is 2 x 8, so the sum of
||y - s_R||^2_Q alone is a singular QP (six input directions cost nothing); we add an input
weight R and a rate weight S on the change of u between steps:

    min  sum_i ||y(i) - s_R||^2_Q + ||u(i)||^2_R + ||u(i) - u(i-1)||^2_S

subject to eq. (actuatorconstraint) q_lo <= q + sum u <= q_hi, the actuator rate limits on
each u, eq. (outputconstrain) on the predicted feature y + e, and eq. (cameraconstraint)
linearised through the camera Jacobian: p_lo <= p + J_p sum u <= p_hi. Beyond the paper,
the ventricle walls (scenarios with an anatomy), linearised the same way: the tip's at its
nearest wall point, with n its normal out of the tissue and d the tip's clearance,
d + n^T J_p sum u >= d_keep; and the sheath's, one row per ring of its bending section among
the SHEATH_ROWS nearest a wall (mpc_qp.py), d_r + g_r^T sum u >= the plan's keep, g_r the
ring's clearance gradient (RobotClearance.sheath); at every step of the horizon. The safety
layer's fixture stays behind both as the guard; the plan itself no longer aims into a wall.
With the tip's row alone, servoing the pineal marker to (400, 200) px bent the sheath
0.56 mm into the foramen's rim, which the fixture then held (SERVO paused); with the
sheath's rows it gets there touching (0.015 mm clear, tests/test_anatomy.py). And, beyond
the paper, the target's image step over each period, y(i) - y(i-1), within the octagon
inside a circle of radius ``ServoInput.image_step_px`` (a tag's frames stay sharp enough to
detect through the motion blur; mpc_qp.py), widened to the step that comes without one.

The QP is condensed (U = u(0..Np-1) with Nc = Np), built by its structure
(servo/controllers/mpc_qp.py: one Kronecker product per step where a dense build multiplied
80 x 80 matrices; the step's numbers written by one compiled call, qp_kernel.py, as are the
reductions below and the rows found at a bound) and solved by DAQP, a dual active-set solver
made for MPC, called directly from numpy. Before, CasADi built it and DAQP solved it
through ``casadi.conic``: the same QP
(``mpc_qp.casadi_qp_function``, kept as the reference; the two agree to 1e-12 and their
solutions to 1e-9, tested) in about twice the time; actuators pinned for the whole horizon
(the retracted endoscope's cables) are left out of the QP before DAQP sees it (``_solve``:
2.9x the solve before, ``microneuro perf``). Inputs
are scaled to millimetres inside the QP for conditioning. A failed, infeasible or late solve
returns no motion and says so.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import asdict, dataclass, field, replace

import casadi as ca
import daqp
import numpy as np

from servo.config import default_servo_config
from servo.controllers.base import (
    BUDGET_S,
    PAST_PERIODS,
    ComputeBudget,
    ServoInput,
    ServoOutput,
    WallRow,
)
from servo.controllers.mpc_qp import (
    N_WALLS,
    OPEN,
    QP,
    SHEATH_ROWS,
    CondensedQP,
    QPArgs,
    Weights,
    casadi_qp_function,
)
from servo.controllers.qp_kernel import groups_at_bound, reduce_into
from servo.controllers.trend import DisturbanceTrend, TrendSettings

MM_PER_M = 1e3  # QP inputs in millimetres
DAQP_OPTIMAL = 1  # DAQP's exit flag for a solved QP


@dataclass(frozen=True)
class MPCSettings:
    horizon: int = 10  # Np = Nc, the paper's 10
    q_weight: tuple[float, float] = (1.0, 1.0)  # Q = diag(1, 1), the paper's
    r_weight: float = 20.0  # R [px^2 per mm^2 of actuator step]
    rate_weight: float = 50.0  # S on u(i) - u(i-1)
    insertion_weight: float = 50.0  # extra R on z_b and z_e (keep depth and mode steady)
    budget_s: float = BUDGET_S  # a solve later than this is "late"
    # time constant of the reference trajectory; 0 is the paper's step reference. A short
    # trajectory keeps the MPC from chasing every pixel at once through the actuators' lag
    # and backlash: in the biopsy scenario it cut the error RMS under the forceps by ~40 %.
    reference_time_s: float = 0.07
    # the control period the reference trajectory assumes: the servo tick's (servo.toml)
    frame_s: float = field(default_factory=lambda: default_servo_config().period_s)
    preview: bool = True  # follow the goal's path ahead over the horizon, when it is known
    # the actuators' position loops' time constant the internal model assumes (0: the paper's
    # model, a setpoint step arrives within the period it is sent)
    lag_time_constant_s: float = 0.0
    # how the predictive error e is predicted to move over the horizon (trend.py); decay 0:
    # held constant, the paper's
    trend: TrendSettings = field(default_factory=TrendSettings)


def _per_feature(bound: np.ndarray, nf: int) -> np.ndarray:
    """A bound given once for all features, or per feature, as one per feature."""
    bound = np.asarray(bound, float)
    return bound if bound.shape == (nf,) else np.resize(bound, nf)


class VisualMPC:
    name = "mpc"

    def __init__(
        self, n_features: int = 2, settings: MPCSettings | None = None, camera_box: bool = True
    ) -> None:
        self.s = settings or MPCSettings()
        self.budget = ComputeBudget(self.s.budget_s)  # the bench charges simulated time
        self.nf = n_features
        self.camera_box = camera_box
        n, nu = self.s.horizon, 8
        self.nu = nu
        self.nv = n * nu
        r_w = np.full(nu, float(self.s.r_weight))
        r_w[[0, 4]] += self.s.insertion_weight
        self.weights = Weights(
            horizon=n,
            n_features=n_features,
            q_weight=np.resize(np.asarray(self.s.q_weight, float), n_features),
            r_weight=r_w,
            rate_weight=float(self.s.rate_weight),
            decay=1.0 - self._ref_shape(),  # a^i
            camera_box=camera_box,
            lag=self._lag(),
        )
        self.condensed = CondensedQP(self.weights, nu)
        # the constraint rows' groups, as CondensedQP lays them out: cumulative actuators,
        # outputs, camera box, the walls (by stage, the tip's and the sheath's nearest rings';
        # rows that cannot bind where there is none), the image's step in each period
        act, out, cam, walls, self.na = np.cumsum(self.condensed.rows).tolist()
        self._groups = [  # the constraint groups ``active`` reports, by their rows
            ("actuator", slice(0, act)),
            ("image", slice(act, out)),
            ("camera box", slice(out, cam)),
            # a wall: only when the step about to be taken meets it (a plan that reaches it
            # at the horizon's end is still on its way, not held there)
            ("wall", slice(cam, cam + 1)),
            ("sheath wall", slice(cam + 1, cam + N_WALLS)),
            ("image speed", slice(walls, self.na)),
        ]
        self.trend = DisturbanceTrend(self.s.trend, n, n_features)
        self._reference: ca.Function | None = None  # built when first asked for
        # the bounds that cannot bind, where a step's input has none (read only)
        self._open3, self._open_y = np.full(3, OPEN), np.full(n_features, OPEN)
        self._no_jp = np.zeros((3, nu))
        self._no_wall = np.zeros(nu), -OPEN  # a wall row that cannot bind
        # ``active``'s names (a step at its rate bound last), their rows, and what held
        self._active_names = (*(name for name, _ in self._groups), "rate")
        self._starts = np.array([rows.start for _, rows in self._groups], np.int64)
        self._stops = np.array([rows.stop for _, rows in self._groups], np.int64)
        self._held = np.zeros(len(self._active_names), bool)
        # the QP as DAQP is handed it (``_solve``), flat buffers of the full QP's sizes
        nv, na = self.nv, self.na
        self._reduced = (np.empty(nv * nv), np.empty(nv), np.empty(na * nv))
        self._bounds = (np.empty(nv + na), np.empty(nv + na), np.empty(nv, np.int64))
        self.reset(np.zeros(n_features))

    def reset(self, features: np.ndarray) -> None:
        """Start the internal model at the measured features, its actuators at rest."""
        self.model = np.asarray(features, float).copy()  # s_L
        self._u_prev = np.zeros(self.nu)
        # the model's setpoint - its actuators' position [m]: the motion its lag still owes.
        # The model's own, not the encoders': an internal model runs beside the plant, and the
        # encoders' gap is not the cables' (on a reversal the drives cross the cables' play,
        # which moves no cable: taken from the encoders under the play's inverse, that gap
        # made the letters' RMSE 2.1 -> 8.0 px and the biopsy lose its marker; bench --seeds 5)
        self._gap = np.zeros(self.nu)
        self._at_step = (self.model, self._gap)  # the model before the last step
        self._past: deque[np.ndarray] = deque(maxlen=PAST_PERIODS)  # s_L(k), s_L(k-1), ..
        self._jacobian: np.ndarray | None = None  # B of the last step (``coast``'s)
        self.trend.reset()

    def _lag(self) -> float:
        """exp(-T / tau): the share of a setpoint step still to arrive one period later."""
        tau = self.s.lag_time_constant_s
        return float(np.exp(-self.s.frame_s / tau)) if tau > 0 else 0.0

    def drives_lag(self, time_constant_s: float) -> None:
        """The drives' lag as their encoders tell it (robot/lag.py): the internal model takes
        it once it is 5 % off the model's (its QP's constant blocks are rebuilt, ~0.1 ms).
        The paper's model (``lag_time_constant_s`` = 0) is left as it was chosen. With the
        plant's lag at 50 ms against the 30 ms assumed: static worst seed 0.19 -> 0.13 px
        (IBVS 0.17), the biopsy 3 steps / 46 px peak -> 1 step / 34 px (bench --seeds 5)."""
        tau = self.s.lag_time_constant_s
        if tau <= 0 or not time_constant_s > 0 or abs(time_constant_s - tau) <= 0.05 * tau:
            return
        self.s = replace(self.s, lag_time_constant_s=float(time_constant_s))
        self.weights = replace(self.weights, lag=self._lag())
        self.condensed = CondensedQP(self.weights, self.nu)
        self._reference = None

    def _ref_shape(self) -> np.ndarray:
        i = np.arange(1, self.s.horizon + 1)
        if self.s.reference_time_s <= 0:
            return np.ones(self.s.horizon)
        return 1.0 - np.exp(-i * self.s.frame_s / self.s.reference_time_s)

    def _qp_args(self, inp: ServoInput, drift: np.ndarray | None = None) -> QPArgs:
        """The step's numbers; ``drift``: the predictive error's trend (the current one's when
        None, without observing this step's)."""
        nf, big = self.nf, self._open3
        nearest = sorted(inp.sheath_walls, key=lambda r: r.clearance_m)[:SHEATH_ROWS]
        rows = [self._wall_row(inp.tip_wall), *map(self._wall_row, nearest)]
        rows += [self._no_wall] * (N_WALLS - len(rows))
        return QPArgs(
            b=np.asarray(inp.jacobian, float) / MM_PER_M,
            model=self.model,
            feat=np.asarray(inp.features, float),
            goal=np.asarray(inp.goal, float),
            goals=self._goals_ahead(inp),
            q=inp.q * MM_PER_M,
            q_lo=inp.q_lo * MM_PER_M,
            q_hi=inp.q_hi * MM_PER_M,
            rate=inp.qdot_max * inp.dt * MM_PER_M,
            y_lo=-self._open_y if inp.image_lo is None else _per_feature(inp.image_lo, nf),
            y_hi=self._open_y if inp.image_hi is None else _per_feature(inp.image_hi, nf),
            u_prev=self._u_prev * MM_PER_M,
            p=np.zeros(3) if inp.camera_position is None else inp.camera_position,
            jp=self._no_jp if inp.camera_jacobian is None else inp.camera_jacobian / MM_PER_M,
            p_lo=-big if inp.camera_lo is None else inp.camera_lo,
            p_hi=big if inp.camera_hi is None else inp.camera_hi,
            wall_g=np.array([g for g, _ in rows]),  # (N_WALLS, nu); np.stack costs 5x
            wall_lo=np.array([lo for _, lo in rows]),
            pending=self._gap * MM_PER_M,
            drift=(self.trend.predicted() if drift is None else drift).ravel(),
            image_step=np.array([OPEN if inp.image_step_px is None else inp.image_step_px]),
        )

    def _goals_ahead(self, inp: ServoInput) -> np.ndarray:
        """s_G(k+1..k+Np) stacked: the path ahead when known and used, else the goal held."""
        if inp.goal_ahead is None or not self.s.preview:
            held = np.empty((self.s.horizon, self.nf))
            held[:] = inp.goal
            return held.ravel()
        ahead = np.asarray(inp.goal_ahead, float)
        if ahead.shape != (self.s.horizon, self.nf):
            raise ValueError(f"goal_ahead {ahead.shape}: expected ({self.s.horizon}, {self.nf})")
        return ahead.ravel()

    def _wall_row(self, row: WallRow | None) -> tuple[np.ndarray, float]:
        """(the clearance's gradient [m / mm], keep - clearance [m]); no wall: a row that
        cannot bind."""
        if row is None:
            return self._no_wall
        return np.asarray(row.gradient, float) / MM_PER_M, row.keep_m - row.clearance_m

    def qp(self, inp: ServoInput) -> dict[str, np.ndarray]:
        """The condensed QP's numbers for this step (tests, the naive solve)."""
        return asdict(self.condensed.build(self._qp_args(inp)))

    def reference_qp(self, inp: ServoInput) -> dict[str, np.ndarray]:
        """The same QP from the CasADi function the MPC used before (the reference)."""
        if self._reference is None:
            self._reference = casadi_qp_function(self.weights, self.nu)
        out = self._reference(*self._qp_args(inp).as_list())
        keys = ("h", "g", "a", "lba", "uba", "lbx", "ubx")
        return {
            k: np.asarray(v) if k in ("h", "a") else np.asarray(v).ravel()
            for k, v in zip(keys, out, strict=True)
        }

    def step(self, inp: ServoInput) -> ServoOutput:
        t0 = time.perf_counter()
        self._at_step = (self.model, self._gap)  # ``applied`` advances from here
        self._past.append(self.model)
        then = self._past[max(-1 - inp.frame_delay, -len(self._past))]  # s_L(k - d)
        # the features now: s(k) + s_L(k) - s_L(k - d)
        features = np.asarray(inp.features, float) + (self.model - then)
        drift = self.trend.observe(features - self.model)  # e(k) = s(k) - s_L(k - d)
        if inp.frame_delay:
            inp = replace(inp, features=features)
        args = self._qp_args(inp, drift)
        qp = self.condensed.build(args)
        u, ok = self._solve(qp)
        elapsed = time.perf_counter() - t0
        if not ok or not np.isfinite(u).all():
            return ServoOutput(np.zeros(8), "failed", elapsed)
        if self.budget.late(elapsed):
            return ServoOutput(np.zeros(8), "late", elapsed)
        dq = u[: self.nu] / MM_PER_M
        # predictions and active constraints: the rows' values are a U (the setpoints'
        # cumulative sum, and the actuators' own motion through the lag's response L)
        steps = u.reshape(self.s.horizon, self.nu)
        cum = self.condensed.tril @ steps  # [mm]
        arrived = self.condensed.resp @ steps  # [mm], the pending motion's part apart
        arrived += self.condensed.pend_resp[:, None] * args.pending[None, :]
        predicted = inp.features + arrived @ args.b.T + drift  # s_L + motion + e(k+i|k)
        held, tol = self._held, 1e-6  # does any of a group's rows hold at a bound
        groups_at_bound(qp.a, u, qp.lba, qp.uba, qp.ubx, self._starts, self._stops, tol, held)
        active = [name for name, h in zip(self._active_names, held, strict=True) if h]
        self._advance(dq, inp.jacobian)
        return ServoOutput(
            dq, "ok", elapsed, predicted, predicted_dq=cum / MM_PER_M, active=tuple(active)
        )

    def _solve(self, qp: QP) -> tuple[np.ndarray, bool]:
        """U for the QP, by DAQP, and whether it solved; two reductions first (one compiled
        call, ``qp_kernel.reduce_into``), neither of which changes the QP's solution:
        - an actuator whose cumulative box is [0, 0] (to within ``PINNED_WIDTH_MM``) for the
          whole horizon (pinned: the endoscope's cables while it is retracted, whose bend the
          exposed length limits to zero; or a zero rate) takes no step at any stage, so its
          Np columns are left out and its steps are 0. With the endoscope retracted this
          makes 80 variables 50, and DAQP's setup (a Cholesky factor and its inverse, then
          A R^-1 row by row) shrinks with the square to the cube of that;
        - rows the bounds on U already imply (no U in lbx..ubx can violate them: far from a
          limit, an actuator cannot reach it within the horizon) are left out, so the
          feasible set is the same and DAQP's setup (~2 us a row) is shorter."""
        (h, f, a), (upper, lower, free) = self._reduced, self._bounds
        bufs = (*self._reduced, *self._bounds)
        cols, rows = reduce_into(qp.h, qp.g, qp.a, qp.lba, qp.uba, qp.ubx, self.nu, *bufs)
        x, _, exitflag, _ = daqp.solve(
            h[: cols * cols].reshape(cols, cols),
            f[:cols],
            a[: rows * cols].reshape(rows, cols),
            upper[: cols + rows],
            lower[: cols + rows],
        )
        if cols == self.nv:
            return x, exitflag == DAQP_OPTIMAL
        u = np.zeros(self.nv)  # the pinned actuators' steps are 0
        u[free[:cols]] = x
        return u, exitflag == DAQP_OPTIMAL

    def applied(self, dq: np.ndarray, jacobian: np.ndarray) -> None:
        """Tell the internal model what was actually applied when the safety layer changed
        the step (so s_L follows the command the plant received)."""
        self._advance(np.asarray(dq, float), jacobian)

    def coast(self, drives_moving: bool) -> None:
        """A period without a step: the model follows the drives finishing the last one, or,
        with the drives held, stays (its past gains the period either way). Held, the drives'
        setpoint is where they stand (``driver.stop``), so the motion the lag still owed
        never arrives: the model owes none, and its last step is none (before, the owed
        share was added to the first plan after the target came back, and the step-change
        weight pulled that plan toward the step made before the loss)."""
        self._past.append(self.model)
        if not drives_moving:
            self._gap = np.zeros(self.nu)
            self._u_prev = np.zeros(self.nu)
        self._at_step = (self.model, self._gap)
        if drives_moving and self._jacobian is not None:
            self._advance(np.zeros(self.nu), self._jacobian)

    def _advance(self, dq: np.ndarray, jacobian: np.ndarray) -> None:
        """The internal model over one period from where it was before the last step,
        eq. (statespace) with the lag: of the owed motion and the new step, (1 - a) arrives
        and a is still owed (a = 0: the paper's s_L + B u(0))."""
        model, gap = self._at_step
        owed = gap + dq
        self.model = model + jacobian @ ((1.0 - self.weights.lag) * owed)
        self._gap = self.weights.lag * owed
        self._u_prev = dq
        self._jacobian = jacobian

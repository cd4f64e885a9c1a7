"""The visual MPC with the internal-model-control scheme, paper Section IV.

Internal model, eq. (statespace): x(k+1) = x(k) + B(k) u(k), y = x, with x = s_L the model's
feature, u = dq and B = L_m_hat J_hat (here the estimated image Jacobian). The predictive error
e(k) = s(k) - s_L(k) shifts the reference, eq. (referenceimage): s_R = s_G - e, so a constant
model-plant offset is rejected (the IMC property, tested).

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
the ventricle wall (scenarios with an anatomy), linearised the same way at the tip's nearest
wall point, with n its normal out of the tissue and d the tip's clearance:
d + n^T J_p sum u >= d_keep at every step of the horizon (the safety layer's fixture stays
behind it as the guard; the plan itself no longer aims into the wall).

The QP is condensed (U = u(0..Np-1) with Nc = Np) and solved with DAQP through
``casadi.conic``: the solver is built once for the problem's fixed sparsity, each step only
passes new numbers, warm-started from the shifted previous solution. Inputs are scaled to
millimetres inside the QP for conditioning. A failed, infeasible or late solve returns no
motion and says so.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from servo.config import default_servo_config
from servo.controllers.base import BUDGET_S, ComputeBudget, ServoInput, ServoOutput

MM_PER_M = 1e3  # QP inputs in millimetres
QP_KEYS = ("h", "g", "a", "lba", "uba", "lbx", "ubx")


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


class VisualMPC:
    name = "mpc"

    def __init__(
        self,
        n_features: int = 2,
        settings: MPCSettings | None = None,
        camera_box: bool = True,
        solver: str = "daqp",
        solver_options: dict | None = None,
    ) -> None:
        self.s = settings or MPCSettings()
        self.budget = ComputeBudget(self.s.budget_s)  # the bench charges simulated time
        self.nf = n_features
        self.camera_box = camera_box
        n, nu = self.s.horizon, 8
        self.nu = nu
        self.nv = n * nu
        # constraint rows: cumulative actuators (8n), outputs (nf n), camera box (3n), the
        # wall (n; inactive, -inf, where there is none)
        self.rows_q = nu * n
        self.rows_y = n_features * n
        self.rows_p = 3 * n if camera_box else 0
        self.rows_w = n
        self.na = self.rows_q + self.rows_y + self.rows_p + self.rows_w
        self._lower = np.kron(np.tril(np.ones((n, n))), np.eye(nu))  # (8n, 8n) cumulative sum
        # DAQP (a dual active-set solver made for MPC) solved these dense QPs fastest among
        # CasADi's plugins here (qpOASES about 1.3x, proxqp 2x, HiGHS 3.5x, OSQP 30x slower)
        self._solver = ca.conic(
            "visual_mpc",
            solver,
            {"h": ca.Sparsity.dense(self.nv, self.nv), "a": ca.Sparsity.dense(self.na, self.nv)},
            {"error_on_fail": False, **(solver_options or {})},
        )
        d = np.eye(self.nv) - np.eye(self.nv, k=-nu)  # u(i) - u(i-1)
        self._rate = d
        self._rate_h = d.T @ d
        self._qp_fn = self._build_qp_function()
        self.reset(np.zeros(n_features))

    def reset(self, features: np.ndarray) -> None:
        """Start the internal model at the measured features."""
        self.model = np.asarray(features, float).copy()  # s_L
        self._warm = np.zeros(self.nv)
        self._lam_x = np.zeros(self.nv)
        self._lam_a = np.zeros(self.na)
        self._u_prev = np.zeros(self.nu)

    def _build_qp_function(self) -> ca.Function:
        """The condensed QP's matrices as one CasADi function of the step's few numbers, so
        only small vectors cross from numpy each step (converting an 80 x 80 numpy array to
        a CasADi matrix alone costs ~1 ms)."""
        n, nu, nf = self.s.horizon, self.nu, self.nf
        sym = ca.MX.sym  # matrix-valued nodes: dense products evaluate as such
        b = sym("B", nf, nu)  # px per mm
        model, feat, goal = sym("s_L", nf), sym("s", nf), sym("s_G", nf)
        goals = sym("s_G_ahead", nf * n)  # s_G(k+1..k+Np), stacked
        q, q_lo, q_hi, rate = sym("q", nu), sym("q_lo", nu), sym("q_hi", nu), sym("rate", nu)
        y_lo, y_hi, u_prev = sym("y_lo", nf), sym("y_hi", nf), sym("u_prev", nu)
        p, jp, p_lo, p_hi = sym("p", 3), sym("Jp", 3, nu), sym("p_lo", 3), sym("p_hi", 3)
        wall_n, wall_lo = sym("wall_n", 3), sym("wall_lo", 1)  # normal; keep - clearance [m]
        tril = ca.DM(np.tril(np.ones((n, n))))
        ones = ca.DM.ones(n, 1)
        e = feat - model  # predictive error
        # eq. (referenceimage): s_R = s_G - e, in the reference trajectory below
        gamma = ca.kron(tril, b)  # y = x0 + Gamma U
        q_w = np.tile(np.resize(np.asarray(self.s.q_weight, float), nf), n)
        r_w = np.full(nu, float(self.s.r_weight))
        r_w[[0, 4]] += self.s.insertion_weight
        s_w = self.s.rate_weight
        d = ca.DM(self._rate)
        u0 = ca.vertcat(u_prev, ca.DM.zeros(self.nv - nu))
        # with Q_bar = I (x) Q: Gamma^T Q_bar Gamma = (T^T T) (x) (B^T Q B), and
        # Gamma^T Q_bar (1 (x) c) = (T^T 1) (x) (B^T Q c): small products, then kron
        q_blk = ca.diag(q_w[:nf])
        h = 2 * (
            ca.kron(tril.T @ tril, ca.mtimes([b.T, q_blk, b]))
            + ca.diag(np.tile(r_w, n))
            + s_w * ca.DM(self._rate_h)
        )
        # reference trajectory: y_ref(i) = s_R(i) - (s_R - s_L) a^i, a = exp(-T / T_ref), so
        # x0 - y_ref(i) = s - s_G(k+i) + (1 - a^i)(s_G - s); T_ref = 0 is the paper's step
        # (every predicted step aims at s_R(i)). Gamma^T Q_bar dev = vec(B^T Q V T) with V the
        # deviations side by side (nf, Np): (T^T (x) M) vec(V) = vec(M V T)
        decay = ca.DM(1.0 - self._ref_shape())  # a^i
        dev = ca.kron(ones, feat) - goals + ca.kron(decay, goal - feat)
        g = 2 * ca.vec(ca.mtimes([b.T, q_blk, ca.reshape(dev, nf, n), tril]))
        g = g - 2 * s_w * ca.mtimes(d.T, u0)
        rows = [ca.DM(self._lower), gamma]
        lba = [ca.kron(ones, q_lo - q), ca.kron(ones, ca.fmin(y_lo, feat) - e - model)]
        uba = [ca.kron(ones, q_hi - q), ca.kron(ones, ca.fmax(y_hi, feat) - e - model)]
        if self.camera_box:
            rows.append(ca.kron(tril, jp))
            lba.append(ca.kron(ones, ca.fmin(p_lo, p) - p))
            uba.append(ca.kron(ones, ca.fmax(p_hi, p) - p))
        rows.append(ca.kron(tril, wall_n.T @ jp))  # n^T J_p sum u >= keep - d
        lba.append(ca.kron(ones, wall_lo))
        uba.append(ca.DM.ones(n, 1) * 1e9)
        outs = [
            h,
            g,
            ca.vertcat(*rows),
            ca.fmin(ca.vertcat(*lba), 0),
            ca.fmax(ca.vertcat(*uba), 0),  # u = 0 is feasible
            -ca.kron(ones, rate),
            ca.kron(ones, rate),
        ]
        ins = [b, model, feat, goal, goals, q, q_lo, q_hi, rate, y_lo, y_hi, u_prev, p, jp]
        ins += [p_lo, p_hi]
        ins += [wall_n, wall_lo]
        return ca.Function(
            "visual_mpc_qp",
            ins,
            outs,
            [
                "B",
                "s_L",
                "s",
                "s_G",
                "s_G_ahead",
                "q",
                "q_lo",
                "q_hi",
                "rate",
                "y_lo",
                "y_hi",
                "u_prev",
                "p",
                "Jp",
                "p_lo",
                "p_hi",
                "wall_n",
                "wall_lo",
            ],
            list(QP_KEYS),
        )

    def _ref_shape(self) -> np.ndarray:
        i = np.arange(1, self.s.horizon + 1)
        if self.s.reference_time_s <= 0:
            return np.ones(self.s.horizon)
        return 1.0 - np.exp(-i * self.s.frame_s / self.s.reference_time_s)

    def _qp_args(self, inp: ServoInput) -> list:
        nf = self.nf
        big = np.full(3, 1e9)
        return [
            np.asarray(inp.jacobian, float) / MM_PER_M,
            self.model,
            inp.features,
            inp.goal,
            self._goals_ahead(inp),
            inp.q * MM_PER_M,
            inp.q_lo * MM_PER_M,
            inp.q_hi * MM_PER_M,
            inp.qdot_max * inp.dt * MM_PER_M,
            np.full(nf, -1e9) if inp.image_lo is None else np.resize(inp.image_lo, nf),
            np.full(nf, 1e9) if inp.image_hi is None else np.resize(inp.image_hi, nf),
            self._u_prev * MM_PER_M,
            np.zeros(3) if inp.camera_position is None else inp.camera_position,
            np.zeros((3, 8)) if inp.camera_jacobian is None else inp.camera_jacobian / MM_PER_M,
            -big if inp.camera_lo is None else inp.camera_lo,
            big if inp.camera_hi is None else inp.camera_hi,
            *self._wall_args(inp),
        ]

    def _goals_ahead(self, inp: ServoInput) -> np.ndarray:
        """s_G(k+1..k+Np) stacked: the path ahead when known and used, else the goal held."""
        if inp.goal_ahead is None or not self.s.preview:
            return np.tile(np.asarray(inp.goal, float), self.s.horizon)
        ahead = np.asarray(inp.goal_ahead, float)
        if ahead.shape != (self.s.horizon, self.nf):
            raise ValueError(f"goal_ahead {ahead.shape}: expected ({self.s.horizon}, {self.nf})")
        return ahead.ravel()

    @staticmethod
    def _wall_args(inp: ServoInput) -> tuple[np.ndarray, float]:
        """(the wall's normal, keep - clearance [m]); no wall: a row that cannot bind."""
        if inp.wall_normal is None or inp.wall_clearance_m is None or inp.wall_keep_m is None:
            return np.zeros(3), -1e9
        return np.asarray(inp.wall_normal, float), inp.wall_keep_m - inp.wall_clearance_m

    def qp(self, inp: ServoInput) -> dict[str, np.ndarray]:
        """The condensed QP's numbers for this step, as numpy (tests, the naive solve)."""
        out = self._qp_fn(*self._qp_args(inp))
        return {
            k: np.asarray(v).squeeze() if k != "a" and k != "h" else np.asarray(v)
            for k, v in zip(QP_KEYS, out, strict=True)
        }

    def step(self, inp: ServoInput) -> ServoOutput:
        t0 = time.perf_counter()
        args = self._qp_args(inp)
        try:
            h, g, a, lba, uba, lbx, ubx = self._qp_fn(*args)
            sol = self._solver(
                h=h,
                g=g,
                a=a,
                lba=lba,
                uba=uba,
                lbx=lbx,
                ubx=ubx,
                x0=self._warm,
                lam_x0=self._lam_x,
                lam_a0=self._lam_a,
            )
            ok = bool(self._solver.stats()["success"])
            u = np.asarray(sol["x"]).ravel()
        except RuntimeError:
            ok, u = False, np.full(self.nv, np.nan)
        elapsed = time.perf_counter() - t0
        if not ok or not np.all(np.isfinite(u)):
            self._warm[:] = 0.0
            return ServoOutput(np.zeros(8), "failed", elapsed)
        if self.budget.late(elapsed):
            return ServoOutput(np.zeros(8), "late", elapsed)
        self._lam_x = np.asarray(sol["lam_x"]).ravel()
        self._lam_a = np.asarray(sol["lam_a"]).ravel()
        self._warm = np.concatenate([u[self.nu :], u[-self.nu :]])  # shifted warm start
        dq = u[: self.nu] / MM_PER_M
        # predictions and active constraints from the cumulative inputs (cheap in numpy)
        cum = np.cumsum(u.reshape(self.s.horizon, self.nu), axis=0)  # [mm]
        b_mm = args[0]
        e = inp.features - self.model
        predicted = self.model + cum @ b_mm.T + e
        rows = [cum.ravel(), (cum @ b_mm.T).ravel()]
        jp_mm, wall_n = args[self._qp_fn.index_in("Jp")], args[self._qp_fn.index_in("wall_n")]
        if self.camera_box:
            rows.append((cum @ jp_mm.T).ravel())
        rows.append(cum @ jp_mm.T @ wall_n)  # the wall rows
        act = np.concatenate(rows)
        lo, hi = np.asarray(lba).ravel(), np.asarray(uba).ravel()
        tol = 1e-6
        active = []
        groups = (
            ("actuator", 0, self.rows_q),
            ("image", self.rows_q, self.rows_q + self.rows_y),
            ("camera box", self.rows_q + self.rows_y, self.na - self.rows_w),
            # the wall: only when the step about to be taken meets it (a plan that reaches it
            # at the horizon's end is still on its way, not held there)
            ("wall", self.na - self.rows_w, self.na - self.rows_w + 1),
        )
        for name, a0, a1 in groups:
            if a1 > a0 and np.any(
                (act[a0:a1] <= lo[a0:a1] + tol) | (act[a0:a1] >= hi[a0:a1] - tol)
            ):
                active.append(name)
        if np.any(np.abs(u) >= np.asarray(ubx).ravel() - tol):
            active.append("rate")
        self.model = self.model + inp.jacobian @ dq  # the internal model advances
        self._u_prev = dq
        return ServoOutput(
            dq, "ok", elapsed, predicted, predicted_dq=cum / MM_PER_M, active=tuple(active)
        )

    def applied(self, dq: np.ndarray, jacobian: np.ndarray) -> None:
        """Tell the internal model what was actually applied when the safety layer changed
        the step (so s_L follows the command the plant received)."""
        self.model = self.model - jacobian @ self._u_prev + jacobian @ dq
        self._u_prev = np.asarray(dq, float)

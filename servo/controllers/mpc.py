"""The visual MPC with the internal-model-control scheme, paper Section IV.

Internal model, eq. (statespace): x(k+1) = x(k) + B(k) u(k), y = x, with x = s_L the model's
feature, u = dq and B = L_m_hat J_hat (here the estimated image Jacobian). The predictive error
e(k) = s(k) - s_L(k) shifts the reference, eq. (referenceimage): s_R = s_G - e, so a constant
model-plant offset is rejected (the IMC property, tested).

Objective, eq. (objective), plus what the paper leaves out: B is 2 x 8, so the sum of
||y - s_R||^2_Q alone is a singular QP (six input directions cost nothing); we add an input
weight R and a rate weight S on the change of u between steps:

    min  sum_i ||y(i) - s_R||^2_Q + ||u(i)||^2_R + ||u(i) - u(i-1)||^2_S

subject to eq. (actuatorconstraint) q_lo <= q + sum u <= q_hi, the actuator rate limits on
each u, eq. (outputconstrain) on the predicted feature y + e, and eq. (cameraconstraint)
linearised through the camera Jacobian: p_lo <= p + J_p sum u <= p_hi.

The QP is condensed (U = u(0..Np-1) with Nc = Np) and solved with DAQP through
``casadi.conic``: the solver is built once for the problem's fixed sparsity, each step only
passes new numbers, warm-started from the shifted previous solution. Inputs are scaled to
millimetres inside the QP for conditioning. A failed, infeasible or late solve returns no
motion and says so.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from servo.controllers.base import ServoInput, ServoOutput

MM = 1e3  # QP inputs in millimetres


@dataclass(frozen=True)
class MPCSettings:
    horizon: int = 10  # Np = Nc, the paper's 10
    q_weight: tuple[float, float] = (1.0, 1.0)  # Q = diag(1, 1), the paper's
    r_weight: float = 20.0  # R [px^2 per mm^2 of actuator step]
    rate_weight: float = 50.0  # S on u(i) - u(i-1)
    insertion_weight: float = 50.0  # extra R on z_b and z_e (keep depth and mode steady)
    budget_s: float = 0.02  # a solve later than this is "late"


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
        self.nf = n_features
        self.camera_box = camera_box
        n, nu = self.s.horizon, 8
        self.nu = nu
        self.nv = n * nu
        # constraint rows: cumulative actuators (8n), outputs (nf n), camera box (3n)
        self.rows_q = nu * n
        self.rows_y = n_features * n
        self.rows_p = 3 * n if camera_box else 0
        self.na = self.rows_q + self.rows_y + self.rows_p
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
        self.reset(np.zeros(n_features))

    def reset(self, features: np.ndarray) -> None:
        """Start the internal model at the measured features."""
        self.model = np.asarray(features, float).copy()  # s_L
        self._warm = np.zeros(self.nv)
        self._lam_x = np.zeros(self.nv)
        self._lam_a = np.zeros(self.na)
        self._u_prev = np.zeros(self.nu)

    def qp(self, inp: ServoInput) -> dict[str, np.ndarray]:
        """The condensed QP's numbers for this step (also used by tests and the naive solve)."""
        n, nu, nf = self.s.horizon, self.nu, self.nf
        b = np.asarray(inp.jacobian, float) / MM  # px per mm
        e = np.asarray(inp.features, float) - self.model  # predictive error
        s_ref = np.asarray(inp.goal, float) - e  # eq. (referenceimage)
        gamma = np.kron(np.tril(np.ones((n, n))), b)  # (nf n, nu n): y = x0 + Gamma U
        q_w = np.tile(np.resize(np.asarray(self.s.q_weight, float), nf), n)
        r_w = np.full(nu, self.s.r_weight)
        r_w[[0, 4]] += self.s.insertion_weight
        r_bar = np.tile(r_w, n)
        x0 = np.tile(self.model, n)
        sr = np.tile(s_ref, n)
        d = self._rate
        s_w = self.s.rate_weight
        u_prev = np.zeros(self.nv)
        u_prev[:nu] = self._u_prev * MM
        h = 2 * (gamma.T @ (q_w[:, None] * gamma) + np.diag(r_bar) + s_w * self._rate_h)
        g = 2 * gamma.T @ (q_w * (x0 - sr)) - 2 * s_w * d.T @ u_prev
        rate = np.tile(inp.qdot_max * inp.dt * MM, n)
        a_rows = [self._lower, gamma]
        q_now = np.tile(inp.q * MM, n)
        lba = [np.tile(inp.q_lo * MM, n) - q_now, None]
        uba = [np.tile(inp.q_hi * MM, n) - q_now, None]
        lo_y = np.full(nf, -1e9) if inp.image_lo is None else np.resize(inp.image_lo, nf)
        hi_y = np.full(nf, 1e9) if inp.image_hi is None else np.resize(inp.image_hi, nf)
        # the predicted *measured* feature y + e stays inside; never demand more than now
        lo_y = np.minimum(lo_y, inp.features) - e - self.model
        hi_y = np.maximum(hi_y, inp.features) - e - self.model
        lba[1], uba[1] = np.tile(lo_y, n), np.tile(hi_y, n)
        if self.camera_box:
            jp = np.asarray(inp.camera_jacobian, float) / MM
            a_rows.append(np.kron(np.tril(np.ones((n, n))), jp))
            if inp.camera_lo is None:
                lba.append(np.full(3 * n, -1e9))
                uba.append(np.full(3 * n, 1e9))
            else:
                lo_p = np.minimum(inp.camera_lo, inp.camera_position) - inp.camera_position
                hi_p = np.maximum(inp.camera_hi, inp.camera_position) - inp.camera_position
                lba.append(np.tile(lo_p, n))
                uba.append(np.tile(hi_p, n))
        lba_v = np.minimum(np.concatenate(lba), 0.0)  # u = 0 is always feasible
        uba_v = np.maximum(np.concatenate(uba), 0.0)
        return {
            "h": h,
            "g": g,
            "a": np.vstack(a_rows),
            "lba": lba_v,
            "uba": uba_v,
            "lbx": -rate,
            "ubx": rate,
            "x0_model": x0,
            "gamma": gamma,
            "e": e,
        }

    def step(self, inp: ServoInput) -> ServoOutput:
        t0 = time.perf_counter()
        qp = self.qp(inp)
        try:
            sol = self._solver(
                h=qp["h"],
                g=qp["g"],
                a=qp["a"],
                lba=qp["lba"],
                uba=qp["uba"],
                lbx=qp["lbx"],
                ubx=qp["ubx"],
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
        if elapsed > self.s.budget_s:
            return ServoOutput(np.zeros(8), "late", elapsed)
        self._lam_x = np.asarray(sol["lam_x"]).ravel()
        self._lam_a = np.asarray(sol["lam_a"]).ravel()
        self._warm = np.concatenate([u[self.nu :], u[-self.nu :]])  # shifted warm start
        dq = u[: self.nu] / MM
        predicted = (qp["x0_model"] + qp["gamma"] @ u).reshape(self.s.horizon, self.nf) + qp["e"]
        self.model = self.model + inp.jacobian @ dq  # the internal model advances
        self._u_prev = dq
        act = qp["a"] @ u
        tol = 1e-6
        active = []
        groups = (
            ("actuator", 0, self.rows_q),
            ("image", self.rows_q, self.rows_q + self.rows_y),
            ("camera box", self.rows_q + self.rows_y, self.na),
        )
        for name, a0, a1 in groups:
            if a1 > a0 and np.any(
                (act[a0:a1] <= qp["lba"][a0:a1] + tol) | (act[a0:a1] >= qp["uba"][a0:a1] - tol)
            ):
                active.append(name)
        if np.any(np.abs(u) >= qp["ubx"] - tol):
            active.append("rate")
        return ServoOutput(dq, "ok", elapsed, predicted, tuple(active))

    def applied(self, dq: np.ndarray, jacobian: np.ndarray) -> None:
        """Tell the internal model what was actually applied when the safety layer changed
        the step (so s_L follows the command the plant received)."""
        self.model = self.model - jacobian @ self._u_prev + jacobian @ dq
        self._u_prev = np.asarray(dq, float)

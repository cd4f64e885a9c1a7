"""The visual MPC's condensed QP (servo/controllers/mpc.py has the equations), built from one
step's numbers in numpy by its structure, and the CasADi function it replaced as the reference.

Variables U = u(0..Np-1) [mm], stacked: steps of the actuators' setpoints. The actuators
follow their setpoints with a first-order lag (their position loops), a = exp(-T / tau) per
period: of a setpoint step taken at stage j, 1 - a^(i-j+1) has arrived by the end of stage i,
and of the motion still pending now (g0: the internal model's setpoints less its actuators,
not the encoders', mpc.py) 1 - a^(i+1). So with L the (Np, Np) lower-triangular response
(L_ij = 1 - a^(i-j+1); a = 0, no lag: the cumulative sum T of the paper's model), the
predicted features are y = x0 + f + Gamma U with Gamma = L (x) B and f(i) = (1 - a^(i+1)) B g0
+ d(i), d the predictive error's trend (trend.py; zero in the paper's model), and

    H = 2 [ (L^T L) (x) (B^T Q B) + I (x) R + S D^T D ]          (D: u(i) - u(i-1))
    g = 2 vec(B^T Q V L) - 2 S D^T u0                               (V: deviations, (nf, Np))

so each step forms one (nu, nu) product and one Kronecker product instead of an (80, 80)
matrix product; every other block is constant and built once. The rows: the cumulative
setpoint box (T (x) I: the setpoints are what is limited), the outputs (L (x) B), the camera
box (L (x) J_p) and the walls (L (x) G, G's rows the tip's clearance gradient n^T J_p and
the sheath's), the last three shifted by their part of the pending motion, and the image's
step over each period, y(i) - y(i-1) = (L_i - L_(i-1)) (x) B U + f(i) - f(i-1), in four
directions (x, y and the diagonals: an octagon inside the circle of radius the step bound),
each row widened to where U = 0 takes it (the owed motion, the trend: a drift faster than
the bound is not held against). Built this way
(the step's part by one compiled call, qp_kernel.py) the QP is the CasADi function's to
1e-12 (``tests/test_servo.py``), at a fraction of its cost (``microneuro perf``).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from servo.controllers.qp_kernel import fill_step

OPEN = 1e9  # a bound that cannot bind (the walls' upper side, a box without limits)
# wall rows per stage: the inner tip's clearance, then the sheath's rings nearest a wall (a
# ring further than the fourth nearest, in the phantom 1.8 mm or more, cannot reach a wall
# within a step; the plan is made again each step)
SHEATH_ROWS = 4
N_WALLS = 1 + SHEATH_ROWS
# the image's step is bounded in an octagon: along x, y and the two diagonals
STEP_DIRECTIONS = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, -1.0]]) / np.array(
    [[1.0], [1.0], [np.sqrt(2.0)], [np.sqrt(2.0)]]
)
STEP_FACE = np.cos(np.pi / 8)  # its faces' distance from the centre, over its corners'


@dataclass(frozen=True)
class QPArgs:
    """One step's numbers, in the QP's units (mm for actuators, px for features, m for the
    camera's position)."""

    b: np.ndarray  # (nf, nu) the image Jacobian [px / mm]
    model: np.ndarray  # (nf,) s_L, the internal model's feature
    feat: np.ndarray  # (nf,) s, the measured feature
    goal: np.ndarray  # (nf,) s_G
    goals: np.ndarray  # (Np nf,) s_G(k+1..k+Np), stacked
    q: np.ndarray  # (nu,)
    q_lo: np.ndarray
    q_hi: np.ndarray
    rate: np.ndarray  # (nu,) the largest step of each actuator
    y_lo: np.ndarray  # (nf,) the output box
    y_hi: np.ndarray
    u_prev: np.ndarray  # (nu,) the step taken last
    p: np.ndarray  # (3,) the camera's position
    jp: np.ndarray  # (3, nu) its Jacobian [m / mm]
    p_lo: np.ndarray
    p_hi: np.ndarray
    wall_g: np.ndarray  # (N_WALLS, nu) the tip's and the sheath's clearance gradients [m / mm]
    wall_lo: np.ndarray  # (N_WALLS,) keep - clearance [m]: wall_g sum u >= wall_lo
    pending: np.ndarray  # (nu,) the motion the lag still owes, the internal model's [mm]
    drift: np.ndarray  # (Np nf,) the predictive error's change ahead, stacked [px] (trend.py)
    image_step: np.ndarray  # (1,) the target's largest image step in a period [px] (OPEN: none)

    def as_list(self) -> list:
        return [getattr(self, k) for k in self.__dataclass_fields__]


@dataclass(frozen=True)
class QP:
    """min 0.5 U^T h U + g^T U  s.t.  lba <= a U <= uba,  lbx <= U <= ubx."""

    h: np.ndarray
    g: np.ndarray
    a: np.ndarray
    lba: np.ndarray
    uba: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray


@dataclass(frozen=True)
class Weights:
    horizon: int
    n_features: int
    q_weight: np.ndarray  # (nf,) Q's diagonal
    r_weight: np.ndarray  # (nu,) R's diagonal
    rate_weight: float  # S
    decay: np.ndarray  # (Np,) a^i of the reference trajectory
    camera_box: bool
    lag: float = 0.0  # exp(-T / tau) of the actuators' position loops (0: no lag)

    def response(self) -> tuple[np.ndarray, np.ndarray]:
        """(L, r): L_ij = 1 - lag^(i-j+1) below the diagonal, r_i = 1 - lag^(i+1)."""
        i = np.arange(self.horizon)
        k = i[:, None] - i[None, :] + 1
        resp = np.where(k > 0, 1.0 - self.lag ** np.maximum(k, 1), 0.0)
        return resp, 1.0 - self.lag ** (i + 1)

    def step_response(self) -> np.ndarray:
        """L_ij - L_(i-1)j: each stage's share of a setpoint step taken at stage j."""
        return np.diff(self.response()[0], axis=0, prepend=0.0)

    def step_gain(self) -> np.ndarray:
        """(4, nf): the features' centre (their mean) along the octagon's four directions."""
        nf = self.n_features
        return STEP_DIRECTIONS @ np.kron(np.full((1, nf // 2), 2.0 / nf), np.eye(2))


class CondensedQP:
    """The QP's constant blocks, built once; ``build`` writes one step's numbers into them
    (the Kronecker products L (x) M row by row, no temporary) and returns views of these
    buffers: valid until the next call."""

    def __init__(self, w: Weights, nu: int = 8) -> None:
        n, nf = w.horizon, w.n_features
        self.w, self.nu, self.nf = w, nu, nf
        self.tril = np.tril(np.ones((n, n)))
        self.resp, self.pend_resp = w.response()
        rate_d = np.eye(n * nu) - np.eye(n * nu, k=-nu)  # u(i) - u(i-1)
        self.h_const = 2 * (np.diag(np.tile(w.r_weight, n)) + w.rate_weight * rate_d.T @ rate_d)
        self.rate_u0 = 2 * w.rate_weight * rate_d.T[:, :nu]  # times u_prev: the D^T u0 term
        # actuators, outputs, camera box, walls (the tip's and the sheath's at each stage),
        # the image's step in each period
        steps = len(STEP_DIRECTIONS) * n
        self.rows = [nu * n, nf * n, 3 * n if w.camera_box else 0, N_WALLS * n, steps]
        self._h, self._g = np.empty((n * nu, n * nu)), np.empty(n * nu)
        self._a = np.zeros((sum(self.rows), n * nu))
        self._a[: nu * n] = np.kron(self.tril, np.eye(nu))  # the cumulative sum: constant
        self._lba, self._uba = np.empty(len(self._a)), np.empty(len(self._a))
        walls = sum(self.rows[:3])
        self._uba[walls : walls + N_WALLS * n] = OPEN  # the walls' upper side
        self.step_rows = slice(walls + N_WALLS * n, len(self._a))
        self.step_gain, self.step_resp = w.step_gain(), w.step_response()
        self._ubx = np.empty(n * nu)
        ltl = self.resp.T @ self.resp
        blocks = (self.resp, self.pend_resp, ltl, self.h_const, self.rate_u0, w.decay, w.q_weight)
        self._const = tuple(map(_contiguous, blocks))

    def build(self, x: QPArgs) -> QP:
        """This step's QP (eq. (objective) and the rows above), written into the buffers by
        one compiled call (qp_kernel.py: the sums of the module docstring, in loops)."""
        c = _contiguous
        fill_step(
            *self._const,
            c(x.b),
            c(x.jp),
            c(x.wall_g),
            *map(c, (x.feat, x.goal, x.goals, x.q, x.q_lo, x.q_hi, x.rate, x.y_lo, x.y_hi)),
            *map(c, (x.u_prev, x.p, x.p_lo, x.p_hi, x.wall_lo, x.pending, x.drift)),
            self.w.camera_box,
            self._h,
            self._g,
            self._a,
            self._lba,
            self._uba,
            self._ubx,
        )
        self._image_steps(x)
        return QP(self._h, self._g, self._a, self._lba, self._uba, -self._ubx, self._ubx)

    def _image_steps(self, x: QPArgs) -> None:
        """The image's step over each period within the octagon, widened to the step that
        comes without any (the owed motion, the trend: u = 0 stays feasible)."""
        n, nf, rows = self.w.horizon, self.nf, self.step_rows
        gain = self.step_gain @ x.b
        self._a[rows] = np.kron(self.step_resp, gain)
        free = np.outer(self.pend_resp, x.b @ x.pending) + x.drift.reshape(n, nf)
        free_step = (np.diff(free, axis=0, prepend=0.0) @ self.step_gain.T).ravel()
        face = x.image_step[0] * STEP_FACE  # the octagon inside the circle of that radius
        self._lba[rows] = np.minimum(-face - free_step, 0.0)
        self._uba[rows] = np.maximum(face - free_step, 0.0)


def _contiguous(v: np.ndarray) -> np.ndarray:
    """``v`` as the compiled kernel takes it: C-contiguous float64 (no copy when it is)."""
    return np.ascontiguousarray(v, np.float64)


def casadi_qp_function(w: Weights, nu: int = 8) -> ca.Function:
    """The same QP as one CasADi function of the step's numbers (``QPArgs.as_list`` order):
    what the MPC built its QP with before ``CondensedQP``, kept as the reference."""
    n, nf = w.horizon, w.n_features
    sym = ca.MX.sym
    names = list(QPArgs.__dataclass_fields__)
    shapes = {"b": (nf, nu), "jp": (3, nu), "goals": (nf * n, 1), "wall_g": (N_WALLS, nu)}
    shapes["drift"] = (nf * n, 1)
    sizes = {"model": nf, "feat": nf, "goal": nf, "y_lo": nf, "y_hi": nf, "p": 3, "p_lo": 3}
    sizes |= {"p_hi": 3, "wall_lo": N_WALLS, "image_step": 1}
    ins = {k: sym(k, *shapes.get(k, (sizes.get(k, nu), 1))) for k in names}
    x = ins
    resp_np, pend_np = w.response()
    resp, ones, pend_r = ca.DM(resp_np), ca.DM.ones(n, 1), ca.DM(pend_np)
    q_blk = ca.diag(w.q_weight)
    d = np.eye(n * nu) - np.eye(n * nu, k=-nu)
    h = 2 * (
        ca.kron(resp.T @ resp, ca.mtimes([x["b"].T, q_blk, x["b"]]))
        + ca.diag(np.tile(w.r_weight, n))
        + w.rate_weight * ca.DM(d.T @ d)
    )
    # the pending motion's part and the predictive error's trend, stacked
    free_y = ca.kron(pend_r, x["b"] @ x["pending"]) + x["drift"]
    free_p = ca.kron(pend_r, x["jp"] @ x["pending"])
    dev = ca.kron(ones, x["feat"]) - x["goals"] + ca.kron(ca.DM(w.decay), x["goal"] - x["feat"])
    dev = dev + free_y
    g = 2 * ca.vec(ca.mtimes([x["b"].T, q_blk, ca.reshape(dev, nf, n), resp]))
    u0 = ca.vertcat(x["u_prev"], ca.DM.zeros(n * nu - nu))
    g = g - 2 * w.rate_weight * ca.mtimes(ca.DM(d.T), u0)
    e = x["feat"] - x["model"]
    rows = [ca.DM(np.kron(np.tril(np.ones((n, n))), np.eye(nu))), ca.kron(resp, x["b"])]
    lba = [
        ca.kron(ones, x["q_lo"] - x["q"]),
        ca.kron(ones, ca.fmin(x["y_lo"], x["feat"]) - e - x["model"]) - free_y,
    ]
    uba = [
        ca.kron(ones, x["q_hi"] - x["q"]),
        ca.kron(ones, ca.fmax(x["y_hi"], x["feat"]) - e - x["model"]) - free_y,
    ]
    if w.camera_box:
        rows.append(ca.kron(resp, x["jp"]))
        lba.append(ca.kron(ones, ca.fmin(x["p_lo"], x["p"]) - x["p"]) - free_p)
        uba.append(ca.kron(ones, ca.fmax(x["p_hi"], x["p"]) - x["p"]) - free_p)
    rows.append(ca.kron(resp, x["wall_g"]))
    free_w = ca.kron(pend_r, x["wall_g"] @ x["pending"])
    lba.append(ca.kron(ones, x["wall_lo"]) - free_w)
    uba.append(ca.DM.ones(N_WALLS * n, 1) * OPEN)
    # the image's step in each period (y(i) - y(i-1)) in the octagon, less the free part's
    step_gain = ca.DM(w.step_gain())
    rows.append(ca.kron(ca.DM(w.step_response()), step_gain @ x["b"]))
    free_prev = ca.vertcat(ca.DM.zeros(nf, 1), free_y[: nf * (n - 1)])
    free_step = ca.mtimes(ca.kron(ca.DM.eye(n), step_gain), free_y - free_prev)
    face = ca.kron(ca.DM.ones(len(STEP_DIRECTIONS) * n, 1), x["image_step"] * STEP_FACE)
    lba.append(-face - free_step)
    uba.append(face - free_step)
    outs = [
        h,
        g,
        ca.vertcat(*rows),
        ca.fmin(ca.vertcat(*lba), 0),
        ca.fmax(ca.vertcat(*uba), 0),
        -ca.kron(ones, x["rate"]),
        ca.kron(ones, x["rate"]),
    ]
    return ca.Function(
        "visual_mpc_qp", [ins[k] for k in names], outs, names, list(QP.__dataclass_fields__)
    )

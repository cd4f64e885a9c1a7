"""The MPC step's arithmetic on small arrays, compiled (numba): one step's numbers written
into the condensed QP's buffers (``fill_step``), the reduced QP DAQP is handed
(``reduce_into``) and the constraint groups found at a bound (``groups_at_bound``).

``CondensedQP.build`` (mpc_qp.py, where the equations are) did the first in about twenty
numpy calls on matrices of at most 80 x 80, ``VisualMPC._solve`` and ``step`` the others in
about twenty more: a step's arithmetic is a few thousand multiplies, and numpy's per-call
overhead was most of their 0.4 ms (profiled). Here each is one call with the same sums, in
loops; the result is numpy's to rounding (the sums' order differs), and the CasADi reference
(``casadi_qp_function``) still checks the QP (tests/test_servo.py, ``microneuro perf``).

Index conventions, as in mpc_qp.py: U's entry (stage l, actuator k) is l nu + k; a row group
of m rows per stage has its row (stage i, row r) at its offset + i m + r. The signatures are
explicit, so the kernels are compiled (or loaded from numba's cache) when this module is
imported, never in the control loop's first step.
"""

from __future__ import annotations

import numba
import numpy as np

# [mm] a cumulative box narrower than this is a pinned actuator's: the retracted endoscope's
# cables, whose box [q_lo - q, q_hi - q] is zero up to the rounding in q (6e-18 mm was
# measured; left in, 30 such rows, dependent through the cables' zero sum, made DAQP report
# a QP that U = 0 satisfies infeasible: three failed solves paused SERVO on a biopsy start)
PINNED_WIDTH_MM = 1e-9
_VEC = "f8[::1]"
_MAT = "f8[:, ::1]"
_SIGNATURE = (
    "void("
    + ", ".join(
        # the constant blocks: resp, pend_resp, ltl, h_const, rate_u0, decay, q_weight
        [_MAT, _VEC, _MAT, _MAT, _MAT, _VEC, _VEC]
        + [_MAT, _MAT, _MAT]  # b, jp, wall_g
        + [_VEC] * 16  # feat .. drift (QPArgs' vectors)
        + ["b1"]  # camera_box
        + [_MAT, _VEC, _MAT, _VEC, _VEC, _VEC]  # h, g, a, lba, uba, ubx (written)
    )
    + ")"
)


@numba.njit(cache=True, nogil=True)
def _pending_image(pend: np.ndarray, gain: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """offset + pend gain^T (n, m): what the motion still to arrive adds to the m outputs
    of gain ``gain`` (m, nu) at each stage, the offset summed first."""
    image = offset.copy()
    for i in range(pend.shape[0]):
        for e in range(gain.shape[0]):
            for j in range(gain.shape[1]):
                image[i, e] += pend[i, j] * gain[e, j]
    return image


@numba.njit(cache=True, nogil=True)
def _response_rows(resp: np.ndarray, gain: np.ndarray, a: np.ndarray, row: int) -> None:
    """A's rows from ``row`` on for the m outputs of gain ``gain`` (m, nu) at every stage:
    output e at stage i responds to step s by resp[i, s] gain[e] (row + i m + e)."""
    n, m, nu = resp.shape[0], gain.shape[0], gain.shape[1]
    for i in range(n):
        for e in range(m):
            for s in range(n):
                c = resp[i, s]
                for k in range(nu):
                    a[row + i * m + e, s * nu + k] = c * gain[e, k]


@numba.njit(cache=True, nogil=True)
def _box_bounds(
    lo: np.ndarray,
    hi: np.ndarray,
    x: np.ndarray,
    free: np.ndarray,
    lba: np.ndarray,
    uba: np.ndarray,
    row: int,
) -> None:
    """The bounds of the rows from ``row`` on that keep outputs x + change in [lo, hi],
    widened to where x already is (a box it is outside of is approached, not jumped to),
    less the change ``free`` (n, m) that comes without any step."""
    m = x.shape[0]
    for i in range(free.shape[0]):
        for e in range(m):
            lba[row + i * m + e] = (np.fmin(lo[e], x[e]) - x[e]) - free[i, e]
            uba[row + i * m + e] = (np.fmax(hi[e], x[e]) - x[e]) - free[i, e]


@numba.njit(_SIGNATURE, cache=True, nogil=True)
def fill_step(
    resp: np.ndarray,
    pend_resp: np.ndarray,
    ltl: np.ndarray,
    h_const: np.ndarray,
    rate_u0: np.ndarray,
    decay: np.ndarray,
    q_weight: np.ndarray,
    b: np.ndarray,
    jp: np.ndarray,
    wall_g: np.ndarray,
    feat: np.ndarray,
    goal: np.ndarray,
    goals: np.ndarray,
    q: np.ndarray,
    q_lo: np.ndarray,
    q_hi: np.ndarray,
    rate: np.ndarray,
    y_lo: np.ndarray,
    y_hi: np.ndarray,
    u_prev: np.ndarray,
    p: np.ndarray,
    p_lo: np.ndarray,
    p_hi: np.ndarray,
    wall_lo: np.ndarray,
    pending: np.ndarray,
    drift: np.ndarray,
    camera_box: bool,
    h: np.ndarray,
    g: np.ndarray,
    a: np.ndarray,
    lba: np.ndarray,
    uba: np.ndarray,
    ubx: np.ndarray,
) -> None:
    """H, g, the step-dependent blocks of A and every bound, in place (see mpc_qp.py)."""
    n, nf, nu = resp.shape[0], b.shape[0], b.shape[1]
    nw = wall_g.shape[0]
    # B^T Q B (nu, nu)
    bqb = np.zeros((nu, nu))
    for f in range(nf):
        for j in range(nu):
            bj = b[f, j] * q_weight[f]
            for k in range(nu):
                bqb[j, k] += bj * b[f, k]
    # H = 2 (L^T L) (x) (B^T Q B) + the constant blocks
    for i in range(n):
        for j in range(nu):
            r = i * nu + j
            for m in range(n):
                c = 2.0 * ltl[i, m]
                for k in range(nu):
                    h[r, m * nu + k] = c * bqb[j, k] + h_const[r, m * nu + k]
    # the pending motion still to arrive, (1 - a^(i+1)) g0, and its image: f(i) + d(i)
    pend = np.empty((n, nu))
    for i in range(n):
        for j in range(nu):
            pend[i, j] = pend_resp[i] * pending[j]
    free_y = _pending_image(pend, b, drift.reshape((n, nf)))
    # g = 2 vec(B^T Q V L) - 2 S D^T u0, V the deviations x0 - y_ref (nf, Np)
    bqv = np.zeros((nu, n))  # B^T Q V
    for i in range(n):
        for f in range(nf):
            dev = feat[f] - goals[i * nf + f] + decay[i] * (goal[f] - feat[f]) + free_y[i, f]
            w = q_weight[f] * dev
            for j in range(nu):
                bqv[j, i] += b[f, j] * w
    for m in range(n):
        for j in range(nu):
            s = 0.0
            for i in range(n):
                s += bqv[j, i] * resp[i, m]
            r = m * nu + j
            t = 0.0
            for k in range(nu):
                t += rate_u0[r, k] * u_prev[k]
            g[r] = 2.0 * s - t
    # rows: the cumulative actuator box (its matrix is constant), then outputs, camera, walls
    row = 0
    for _stage in range(n):
        for j in range(nu):
            lba[row] = q_lo[j] - q[j]
            uba[row] = q_hi[j] - q[j]
            row += 1
    _response_rows(resp, b, a, row)
    _box_bounds(y_lo, y_hi, feat, free_y, lba, uba, row)
    row += n * nf
    if camera_box:
        _response_rows(resp, jp, a, row)
        _box_bounds(p_lo, p_hi, p, _pending_image(pend, jp, np.zeros((n, 3))), lba, uba, row)
        row += n * 3
    _response_rows(resp, wall_g, a, row)
    free_w = _pending_image(pend, wall_g, np.zeros((n, nw)))
    for i in range(n):
        for w in range(nw):  # the upper side stays open (set once)
            lba[row + i * nw + w] = wall_lo[w] - free_w[i, w]
    for r in range(lba.shape[0]):  # u = 0 is feasible
        lba[r] = np.fmin(lba[r], 0.0)
        uba[r] = np.fmax(uba[r], 0.0)
    for i in range(n):
        for j in range(nu):
            ubx[i * nu + j] = rate[j]


@numba.njit(
    "UniTuple(i8, 2)(f8[:, ::1], f8[::1], f8[:, ::1], f8[::1], f8[::1], f8[::1], i8, "
    "f8[::1], f8[::1], f8[::1], f8[::1], f8[::1], i8[::1])",
    cache=True,
    nogil=True,
)
def reduce_into(
    h: np.ndarray,
    g: np.ndarray,
    a: np.ndarray,
    lba: np.ndarray,
    uba: np.ndarray,
    ubx: np.ndarray,
    nu: int,
    h_out: np.ndarray,
    f_out: np.ndarray,
    a_out: np.ndarray,
    upper: np.ndarray,
    lower: np.ndarray,
    free: np.ndarray,
) -> tuple[int, int]:
    """The QP as DAQP is handed it (``VisualMPC._solve`` says why neither step changes its
    solution): the columns of the actuators pinned for the whole horizon left out, then the
    rows no U within -ubx..ubx can violate. Written into flat buffers of the full QP's sizes
    (H and A row-major, the bounds U's first, then the rows', as DAQP takes them, ``free``
    the columns kept); returns (columns kept, rows kept)."""
    nv = h.shape[0]
    nfree = 0
    for c in range(nv):
        j = c % nu
        # pinned: the cumulative box lba <= 0 <= uba is [0, 0] (to rounding), or no rate
        # (NaN: not pinned)
        if not np.minimum(uba[j] - lba[j], ubx[j]) <= PINNED_WIDTH_MM:
            free[nfree] = c
            nfree += 1
    for r in range(nfree):
        f_out[r] = g[free[r]]
        upper[r], lower[r] = ubx[free[r]], -ubx[free[r]]
        for c in range(nfree):
            h_out[r * nfree + c] = h[free[r], free[c]]
    nkeep = 0
    for r in range(a.shape[0]):
        reach = 0.0  # the largest |a U| in the box
        for c in range(nfree):
            reach += abs(a[r, free[c]]) * ubx[free[c]]
        if lba[r] > -reach or uba[r] < reach:
            upper[nfree + nkeep], lower[nfree + nkeep] = uba[r], lba[r]
            for c in range(nfree):
                a_out[nkeep * nfree + c] = a[r, free[c]]
            nkeep += 1
    return nfree, nkeep


@numba.njit(
    "void(f8[:, ::1], f8[::1], f8[::1], f8[::1], f8[::1], i8[::1], i8[::1], f8, b1[::1])",
    cache=True,
    nogil=True,
)
def groups_at_bound(
    a: np.ndarray,
    u: np.ndarray,
    lba: np.ndarray,
    uba: np.ndarray,
    ubx: np.ndarray,
    starts: np.ndarray,
    stops: np.ndarray,
    tol: float,
    held: np.ndarray,
) -> None:
    """``held[i]``: a row of group i (rows starts[i]..stops[i]) is at a bound at U; the last
    entry: a step is at its rate bound."""
    for i in range(starts.shape[0]):
        held[i] = False
        for r in range(starts[i], stops[i]):
            s = 0.0
            for c in range(u.shape[0]):
                s += a[r, c] * u[c]
            if s <= lba[r] + tol or s >= uba[r] - tol:
                held[i] = True
                break
    held[-1] = False
    for c in range(u.shape[0]):
        if abs(u[c]) >= ubx[c] - tol:
            held[-1] = True
            break

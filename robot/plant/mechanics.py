"""Quasi-static tendon mechanics of one notched segment made of n discrete units.

This is the plant's model family, deliberately not the controller's single PCC arc. Each notch
unit j (length l_j, compliance c_j = l_j / EI_j) bends by a 2-vector b_j = (u_j, v_j) under the
moments of its cables and of external loads. Cable m (offset rho_m, bearing e_m) pulled by p_m
carries tension T_m >= 0 at the motor side; capstan friction attenuates it along the wrap angle
alpha_j as f_mj = exp(-mu sigma_m alpha_j), with sigma_m the direction of the cable's friction
(pulling: +1, so distal units see less tension; releasing: -1): this is the hysteresis.
sigma_m turns over as the cable moves back, not at once (``friction_direction``).

    b_j   = c_j sum_m T_m f_mj rho_m e_m + b_ext_j                     unit equilibrium
    s_m   = rho_m e_m . sum_j b_j + sum_n T_n fbar_n / k_ax              path shortening
    w_m   = s_m + T_m / k_c - p_m >= 0,  T_m >= 0,  w_m T_m = 0          taut or slack

The last line is a 3x3 linear complementarity problem (cables only pull, and go slack); we solve
it exactly by enumerating the 8 active sets in one batched solve. With rigid cables
(stretch disabled) the bend is fixed by cable kinematics alone and the LCP degenerates; then the
total bend B and the axial compression c solve rho_m e_m . B + c = p_m (the paper's
eq. angle_param with the true geometry) and B is spread over the units by their compliance.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property

import numpy as np

_SUBSETS = np.array(list(itertools.product([False, True], repeat=3)))  # (8, 3) taut masks
_EYE3 = np.eye(3)  # read only


@dataclass(frozen=True)
class SegmentModel:
    """The true (perturbed) geometry and mechanics of one segment, in SI units."""

    rho: np.ndarray  # (3,) cable offsets [m]
    bearing: np.ndarray  # (3,) cable bearings in the segment's material frame [rad]
    unit_weight: np.ndarray  # (n,) relative unit compliance (mean 1)
    bending_stiffness: float  # EI [N m^2]
    max_curvature: float  # notch closure [rad/m]; inf disables the hard stop

    @cached_property
    def directions(self) -> np.ndarray:
        """(3, 2) unit vectors e_m."""
        return np.stack([np.cos(self.bearing), np.sin(self.bearing)], -1)

    @property
    def n_units(self) -> int:
        return int(self.unit_weight.shape[0])


@dataclass(frozen=True)
class SegmentSolution:
    bends: np.ndarray  # (n, 2) unit bend vectors
    tensions: np.ndarray  # (3,) motor-side cable tensions [N]
    compression: float  # axial shortening [m]
    slack: np.ndarray  # (3,) bool
    # (3,) each cable's pull per unit of its own tension, M_mm [m/N] (0: rigid cables)
    pull_per_tension: np.ndarray


def _solve_lcp(m: np.ndarray, q: np.ndarray) -> np.ndarray:
    """w = M T + q, T >= 0, w >= 0, T.w = 0 for a 3x3 P-matrix, by active-set enumeration."""
    # per active set: a taut cable's row is its equation, a slack one's T_m = 0
    a = np.where(_SUBSETS[:, :, None], m[None], _EYE3[None])
    rhs = np.where(_SUBSETS, -q[None], 0.0)
    t = np.linalg.solve(a, rhs[..., None])[..., 0]
    w = t @ m.T + q
    # exactly one active set is feasible for a P-matrix; argmin also survives round-off
    scale = np.abs(m).max() + 1.0
    violation = np.maximum(-t, 0).sum(-1) * scale + np.maximum(-w, 0).sum(-1)
    best = int(np.argmin(violation))
    return np.maximum(t[best], 0.0)


def wrap_angles(previous_bends: np.ndarray, wrap_offset: float) -> np.ndarray:
    """The cables' wrap angle at each unit's middle (n,) [rad]: what the segments proximal
    to it bent them by (``wrap_offset``) plus this segment's bends up to there."""
    mag = np.linalg.norm(previous_bends, axis=-1)
    return wrap_offset + np.cumsum(mag) - 0.5 * mag


def friction_direction(
    sigma: np.ndarray,
    dpull: np.ndarray,
    tension: np.ndarray,
    mean_wrap: float,
    friction: float,
    pull_per_tension: np.ndarray,
) -> np.ndarray:
    """sigma (3,) in [-1, 1] after the cables moved by ``dpull`` (3,) [m].

    A cable's friction does not turn the moment its motor reverses. A tendon's output is
    continuous in its input: on a reversal the bend stays while the motor crosses the
    hysteresis loop's width (the tendon-sheath's friction dead zone), which is the pull that
    swings the motor-side tension by the friction's 2 mu alpha T (forward the tension falls
    as e^(-mu alpha) along the wrap, backward it rises as e^(+mu alpha)) at the cable's own
    compliance in the structure, M_mm = d pull_m / d T_m (solve_segment's LCP matrix:
    bending, axial, stretch). sigma follows Dahl's first-order law over that length x_c,
    integrated exactly over the step: sigma <- s - (s - sigma) exp(-|dpull| / x_c),
    s = sign(dpull). A slack cable, or a rigid one (no M), turns at once.

    (sigma used to turn at once on any motion: a bend jumped by the loop's whole height for
    a nanometre reversal, which no tendon does, and the play's inverse, which passes the
    servo's micrometre reversals through to the cables, set the image jumping by ~14 px
    each time: a limit cycle.)"""
    x_c = 2.0 * friction * mean_wrap * np.maximum(tension, 0.0) * pull_per_tension
    s = np.sign(dpull)
    decay = np.exp(-np.abs(dpull) / np.maximum(x_c, 1e-12))
    return np.where(dpull != 0.0, s - (s - sigma) * decay, sigma)


def solve_segment(
    seg: SegmentModel,
    pull: np.ndarray,
    length: float,
    *,
    cable_compliance: float | None,
    axial_compliance: float,
    friction: float,
    direction: np.ndarray,
    wrap_offset: float,
    previous_bends: np.ndarray,
    external_bends: np.ndarray,
) -> SegmentSolution:
    """Equilibrium bends of one segment for effective cable pulls ``pull`` (3,) [m].

    ``cable_compliance`` is 1/k_c [m/N], or None for rigid cables. ``previous_bends`` (n, 2)
    set the friction wrap angles (quasi-static lag of one step); ``external_bends`` (n, 2) are
    c_j times the local external moments.
    """
    n = seg.n_units
    lj = np.full(n, length / n)
    cj = seg.unit_weight * lj / seg.bending_stiffness
    e = seg.directions
    if friction > 0.0:
        alpha = wrap_angles(previous_bends, wrap_offset)
        f = np.exp(-friction * direction[:, None] * alpha[None, :])  # (3, n)
    else:
        f = np.ones((3, n))
    fbar = f.mean(axis=1)
    if cable_compliance is None:
        # rigid cables: kinematics fixes the total bend and compression
        a = np.column_stack([seg.rho[:, None] * e, np.ones(3)])
        sol = np.linalg.solve(a, pull)
        total, comp = sol[:2], float(sol[2])
        weight = seg.unit_weight * (f.mean(axis=0) if friction > 0 else 1.0)
        bends = np.outer(weight / weight.sum(), total)
        moment_dirs = (cj[None, :, None] * (f * seg.rho[:, None])[:, :, None] * e[:, None, :]).sum(
            1
        )
        tensions = np.maximum(np.linalg.lstsq(moment_dirs.T, total, rcond=None)[0], 0.0)
        return SegmentSolution(bends, tensions, comp, tensions <= 0.0, np.zeros(3))
    # per-unit bend per unit tension of cable n: (n_units, 3, 2)
    unit_gain = cj[:, None, None] * (f.T * seg.rho[None, :])[:, :, None] * e[None, :, :]
    total_gain = unit_gain.sum(axis=0)  # (3 cables n, 2)
    m = (seg.rho[:, None] * e) @ total_gain.T  # M_mn = rho_m e_m . sum_j gain_jn
    m = m + axial_compliance * fbar[None, :] + cable_compliance * _EYE3
    ext_total = external_bends.sum(axis=0)
    q = seg.rho * (e @ ext_total) - pull
    t = _solve_lcp(m, q)
    bends = np.einsum("jn,jnk->jk", np.broadcast_to(t, (n, 3)), unit_gain) + external_bends
    comp = float(axial_compliance * (t * fbar).sum())
    w = m @ t + q
    return SegmentSolution(bends, t, comp, w > 1e-12, np.diag(m).copy())


def hard_stop(bends: np.ndarray, unit_length: float, max_curvature: float) -> np.ndarray:
    """Notch closure: each unit bends at most max_curvature * unit_length."""
    if not np.isfinite(max_curvature):
        return bends
    limit = max_curvature * unit_length
    mag = np.linalg.norm(bends, axis=-1, keepdims=True)
    return np.where(mag > limit, bends * (limit / np.maximum(mag, 1e-300)), bends)

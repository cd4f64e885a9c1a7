"""Damped least-squares inverse kinematics, eq. (dls), vectorised over goals.

    dPhi = J_r^T (J_r J_r^T + sigma I)^-1 (P_G - P)

The iteration runs in the linear coordinates xi = (z_b, u_s, v_s, z_e, u_e, v_e), where the
Jacobian is exact at straight (in Phi its phi columns vanish there and the step would never
leave theta = 0). Joint limits are enforced after every step (insertion and extension ranges,
the sheath's maximum bend and the endoscope's maximum curvature times its exposed length).
The result is returned in Phi.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robot.kinematics.chain import Camera, frames_xi, position_jacobian_xi
from robot.kinematics.maps import phi_from_xi, xi_from_phi
from robot.params import RobotParams


@dataclass(frozen=True)
class IKResult:
    phi: np.ndarray  # (..., 6) configuration
    error: np.ndarray  # (...,) remaining distance to the goal [m]
    converged: np.ndarray  # (...,) bool, error <= tol
    iterations: int


def clamp_xi(xi: np.ndarray, params: RobotParams) -> np.ndarray:
    """Project linear coordinates onto the joint limits (a copy)."""
    xi = np.array(xi, float)
    xi[..., 0] = np.clip(xi[..., 0], *params.insertion_range)
    xi[..., 3] = np.clip(xi[..., 3], *params.extension_range)
    limits = np.stack(
        [
            np.full(xi.shape[:-1], params.sheath_max_bend),
            params.endoscope_max_curvature * xi[..., 3],
        ],
        -1,
    )
    for j, k in enumerate((1, 4)):
        theta = np.hypot(xi[..., k], xi[..., k + 1])
        scale = np.where(theta > limits[..., j], limits[..., j] / np.maximum(theta, 1e-300), 1.0)
        xi[..., k] *= scale
        xi[..., k + 1] *= scale
    return xi


def _restart_points(params: RobotParams) -> np.ndarray:
    """Deterministic starting configurations (xi) for goals the first start did not reach:
    mid insertion and extension, bends of a third of the range in four directions."""
    lo, hi = params.insertion_range
    ze = 0.5 * sum(params.extension_range)
    ts = params.sheath_max_bend / 3
    te = params.endoscope_max_curvature * ze / 3
    out = []
    for zb in (lo + 0.5 * (hi - lo), lo + 0.2 * (hi - lo)):
        for ang in np.arange(8) * np.pi / 4:
            c, s = np.cos(ang), np.sin(ang)
            out.append([zb, ts * c, ts * s, ze, -te * c, -te * s])
    return np.array(out)


def solve_ik_dls(
    p_goal: np.ndarray,
    phi0: np.ndarray,
    params: RobotParams,
    camera: Camera = "inner",
    sigma: float = 1e-6,
    tol: float = 1e-6,
    max_iter: int = 300,
    restarts: bool = True,
) -> IKResult:
    """Find Phi with camera position at ``p_goal`` (..., 3) [m], starting from ``phi0`` (..., 6).

    ``sigma`` [m^2] is the damping of eq. (dls); ``tol`` [m] the accepted position error.
    With joint limits the iteration can stall in a local minimum; goals not reached from
    ``phi0`` are retried from a few fixed starts (``restarts``) and the best answer is kept.
    Unreachable goals end at the damped least-squares closest point with converged False.
    """
    p_goal = np.asarray(p_goal, float)
    xi0 = xi_from_phi(np.broadcast_to(phi0, (*p_goal.shape[:-1], 6)))
    best = _iterate(p_goal, xi0, params, camera, sigma, tol, max_iter)
    if restarts:
        for start in _restart_points(params):
            if np.all(best.converged):
                break
            trial = _iterate(
                p_goal, np.broadcast_to(start, xi0.shape), params, camera, sigma, tol, max_iter
            )
            better = (trial.error < best.error)[..., None]
            best = IKResult(
                phi=np.where(better, trial.phi, best.phi),
                error=np.minimum(trial.error, best.error),
                converged=best.converged | trial.converged,
                iterations=best.iterations + trial.iterations,
            )
    return best


def _iterate(
    p_goal: np.ndarray,
    xi: np.ndarray,
    params: RobotParams,
    camera: Camera,
    sigma: float,
    tol: float,
    max_iter: int,
) -> IKResult:
    xi = clamp_xi(xi, params)
    key = f"{camera}_camera"
    eye = np.eye(3)
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 - iterations, not configurations
        err = p_goal - frames_xi(xi, params)[key][..., :3, 3]
        dist = np.linalg.norm(err, axis=-1)
        if np.all(dist <= tol):
            break
        jac = position_jacobian_xi(xi, params, camera)
        jjt = jac @ np.swapaxes(jac, -1, -2) + sigma * eye
        step = np.einsum("...ji,...j->...i", jac, np.linalg.solve(jjt, err[..., None])[..., 0])
        active = (dist > tol)[..., None]
        xi = clamp_xi(np.where(active, xi + step, xi), params)
    err = p_goal - frames_xi(xi, params)[key][..., :3, 3]
    dist = np.linalg.norm(err, axis=-1)
    return IKResult(phi=phi_from_xi(xi), error=dist, converged=dist <= tol, iterations=it)

"""Base-to-tip and base-to-camera transforms, eq. (base2tip) and (cam2tip), and Jacobians.

Convention for phi_e (a deliberate correction of the paper, tested): eq. (base2tip) chains
Rz(phi_s) tau_x Ry(theta_s) tau_x Rz(phi_e) ... without an Rz(-phi_s) after the first arc, so the
paper's phi_e is measured in a frame twisted by phi_s, and eq. (cam2tip) then undoes the total
twist with Rz(-phi_s - phi_e). But eq. (angle_param) computes phi_e from the inner cables, which
are fixed to the inner tube, i.e. in the sheath tip's *material* (untwisted, parallel-transported)
frame. We therefore write each arc as Rz(phi) tau_x(r) Ry(theta) tau_x(-r) Rz(-phi):

    T_tip = tau_z(z_b) A(theta_s, phi_s, z_s) A(theta_e, phi_e, z_e)
    T_cam = T_tip tau_y(-d)

This is the paper's chain with phi_e(paper) = phi_e(ours) - phi_s, and the same camera frame.
Camera frames follow OpenCV: z along the tip's tangent (the view direction), x and y as the tip
frame's (at straight, parallel to the base x and y).

The sheath camera sits on the sheath's tip frame: T_cam_s = tau_z(z_b) A_s tau_y(-d_s).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from robot.kinematics.arc import arc_derivatives, arc_transform, shape_functions
from robot.kinematics.maps import dphi_dxi, dxi_dphi, dxi_dq, xi_from_phi, xi_from_q
from robot.params import RobotParams

Camera = Literal["inner", "sheath"]
CAMERAS: tuple[Camera, ...] = ("inner", "sheath")


def _offset(params: RobotParams, camera: Camera) -> float:
    if camera == "inner":
        return params.inner_camera_offset
    if camera == "sheath":
        return params.sheath_camera_offset
    raise ValueError(f"camera must be 'inner' or 'sheath', got {camera!r}")


def _translate(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    x, y, z = np.broadcast_arrays(x, y, z)
    t = np.zeros((*x.shape, 4, 4))
    t[..., [0, 1, 2, 3], [0, 1, 2, 3]] = 1.0
    t[..., 0, 3], t[..., 1, 3], t[..., 2, 3] = x, y, z
    return t


def frames_xi(xi: np.ndarray, params: RobotParams) -> dict[str, np.ndarray]:
    """All named frames w.r.t. the base for linear coordinates xi (..., 6); each (..., 4, 4)."""
    xi = np.asarray(xi, float)
    zero = np.zeros(xi.shape[:-1])
    base_s = _translate(zero, zero, xi[..., 0])
    sheath_tip = base_s @ arc_transform(xi[..., 1], xi[..., 2], params.sheath_length + zero)
    inner_tip = sheath_tip @ arc_transform(xi[..., 4], xi[..., 5], xi[..., 3])
    return {
        "sheath_base": base_s,
        "sheath_tip": sheath_tip,
        "inner_tip": inner_tip,
        "inner_camera": inner_tip @ _translate(zero, zero - params.inner_camera_offset, zero),
        "sheath_camera": sheath_tip @ _translate(zero, zero - params.sheath_camera_offset, zero),
    }


def frames(phi: np.ndarray, params: RobotParams) -> dict[str, np.ndarray]:
    """All named frames for a configuration Phi (..., 6)."""
    return frames_xi(xi_from_phi(phi), params)


def tip_pose(phi: np.ndarray, params: RobotParams) -> np.ndarray:
    """Eq. (base2tip): base to inner-endoscope tip, (..., 4, 4)."""
    return frames(phi, params)["inner_tip"]


def camera_pose(phi: np.ndarray, params: RobotParams, camera: Camera = "inner") -> np.ndarray:
    """Eq. (cam2tip): base to camera ("inner" tip or "sheath"), (..., 4, 4)."""
    _offset(params, camera)
    return frames(phi, params)[f"{camera}_camera"]


def position_jacobian_xi(
    xi: np.ndarray, params: RobotParams, camera: Camera = "inner"
) -> np.ndarray:
    """d p_camera / d xi, (..., 3, 6), exact everywhere including straight."""
    xi = np.asarray(xi, float)
    d = _offset(params, camera)
    zero = np.zeros(xi.shape[:-1])
    ls = params.sheath_length + zero
    sh_s = shape_functions(xi[..., 1], xi[..., 2])
    ps_u, ps_v, _, Rs_u, Rs_v = arc_derivatives(xi[..., 1], xi[..., 2], ls, sh_s)
    rs = arc_transform(xi[..., 1], xi[..., 2], ls, sh_s)[..., :3, :3]
    c = np.stack([zero, zero - d, zero], -1)  # camera offset in its tip frame
    jac = np.zeros((*xi.shape[:-1], 3, 6))
    jac[..., 2, 0] = 1.0
    if camera == "sheath":
        jac[..., :, 1] = ps_u + np.einsum("...ij,...j->...i", Rs_u, c)
        jac[..., :, 2] = ps_v + np.einsum("...ij,...j->...i", Rs_v, c)
        return jac
    sh_e = shape_functions(xi[..., 4], xi[..., 5])
    te = arc_transform(xi[..., 4], xi[..., 5], xi[..., 3], sh_e)
    pe, re = te[..., :3, 3], te[..., :3, :3]
    pe_u, pe_v, pe_l, Re_u, Re_v = arc_derivatives(xi[..., 4], xi[..., 5], xi[..., 3], sh_e)
    tail = pe + np.einsum("...ij,...j->...i", re, c)  # inner arc + camera, in the sheath tip
    jac[..., :, 1] = ps_u + np.einsum("...ij,...j->...i", Rs_u, tail)
    jac[..., :, 2] = ps_v + np.einsum("...ij,...j->...i", Rs_v, tail)
    jac[..., :, 3] = np.einsum("...ij,...j->...i", rs, pe_l)
    jac[..., :, 4] = np.einsum(
        "...ij,...j->...i", rs, pe_u + np.einsum("...ij,...j->...i", Re_u, c)
    )
    jac[..., :, 5] = np.einsum(
        "...ij,...j->...i", rs, pe_v + np.einsum("...ij,...j->...i", Re_v, c)
    )
    return jac


def jacobian_r(phi: np.ndarray, params: RobotParams, camera: Camera = "inner") -> np.ndarray:
    """J_r (..., 3, 6): camera position w.r.t. Phi, eq. (dls). Columns for phi_i vanish at
    straight (theta_i = 0), where phi_i is undefined; use jacobian_q there."""
    phi = np.asarray(phi, float)
    return position_jacobian_xi(xi_from_phi(phi), params, camera) @ dxi_dphi(phi)


def jacobian_a(q: np.ndarray, params: RobotParams, theta_floor: float = 1e-9) -> np.ndarray:
    """J_a (..., 6, 8) = d Phi / d q. Undefined at theta_i = 0 (phi_i has no derivative there):
    theta is floored to ``theta_floor`` and the limit along phi_i = 0 is returned. Finite, but the
    phi rows are ~1/theta_floor large; controllers use jacobian_q instead."""
    xi = xi_from_q(q, params)
    return dphi_dxi(xi, theta_floor) @ dxi_dq(params)


def jacobian_q(q: np.ndarray, params: RobotParams, camera: Camera = "inner") -> np.ndarray:
    """The product J_r J_a (..., 3, 8) computed through (u, v): exact everywhere."""
    xi = xi_from_q(q, params)
    return position_jacobian_xi(xi, params, camera) @ dxi_dq(params)

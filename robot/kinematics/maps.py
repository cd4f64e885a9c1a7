"""Actuator space q <-> configuration space Phi <-> linear coordinates xi, eq. (angle_param).

    q   = (z_b, l_s1, l_s2, l_s3, z_e, l_e1, l_e2, l_e3)     actuators [m]
    Phi = (z_b, theta_s, phi_s, z_e, theta_e, phi_e)        configuration [m, rad]
    xi  = (z_b, u_s, v_s, z_e, u_e, v_e)                    linear bend coordinates

Sign convention (tested in tests/test_kinematics.py): l_{i,m} is the change of length of cable
m of segment i (negative when its motor pulls it in). Cable m sits at bearing beta_m =
(-30, 90, 210) deg in the segment's material frame, so an arc (theta, phi) changes cable m by
l_m = -rho theta cos(phi - beta_m); the three sum to zero for an inextensible backbone. Pulling
cable 2 alone bends the segment toward phi = +90 deg. The paper's eq. (angle_param) is the
least-squares inverse of this map:

    u = (l3 - l1) / (sqrt(3) rho),   v = (l1 + l3 - 2 l2) / (3 rho),
    theta = sqrt(u^2 + v^2) = 2 sqrt(l1^2 + l2^2 + l3^2 - l1 l2 - l2 l3 - l1 l3) / (3 rho),
    phi = atan2(v, u) = atan2(l1 + l3 - 2 l2, sqrt(3) (l3 - l1)).

At theta = 0 we report phi = 0.
"""

from __future__ import annotations

import numpy as np

from robot.params import CABLE_BEARINGS_RAD, RobotParams

_E = np.stack([np.cos(CABLE_BEARINGS_RAD), np.sin(CABLE_BEARINGS_RAD)])  # (2, 3) bearings


def cable_to_bend_matrix(rho: float) -> np.ndarray:
    """G (2x3) with (u, v) = G l: the pseudo-inverse of l = -rho E^T (u, v)."""
    return -(2.0 / (3.0 * rho)) * _E


def bend_to_cable_matrix(rho: float) -> np.ndarray:
    """(3x2) with l = -rho E^T (u, v); zero-sum columns."""
    return -rho * _E.T


def dxi_dq(params: RobotParams) -> np.ndarray:
    """The constant 6x8 matrix d xi / d q."""
    m = np.zeros((6, 8))
    m[0, 0] = 1.0
    m[1:3, 1:4] = cable_to_bend_matrix(params.sheath.cable_offset)
    m[3, 4] = 1.0
    m[4:6, 5:8] = cable_to_bend_matrix(params.endoscope.cable_offset)
    return m


def xi_from_q(q: np.ndarray, params: RobotParams) -> np.ndarray:
    """Linear coordinates from actuators, eq. (angle_param) in (u, v) form."""
    q = np.asarray(q, float)
    return q @ dxi_dq(params).T


def q_from_xi(xi: np.ndarray, params: RobotParams) -> np.ndarray:
    """Actuators (zero-sum cables) from linear coordinates."""
    xi = np.asarray(xi, float)
    q = np.empty((*xi.shape[:-1], 8))
    q[..., 0] = xi[..., 0]
    q[..., 1:4] = xi[..., 1:3] @ bend_to_cable_matrix(params.sheath.cable_offset).T
    q[..., 4] = xi[..., 3]
    q[..., 5:8] = xi[..., 4:6] @ bend_to_cable_matrix(params.endoscope.cable_offset).T
    return q


def phi_from_xi(xi: np.ndarray) -> np.ndarray:
    """(z_b, u_s, v_s, z_e, u_e, v_e) -> (z_b, theta_s, phi_s, z_e, theta_e, phi_e)."""
    xi = np.asarray(xi, float)
    out = np.empty_like(xi)
    out[..., 0], out[..., 3] = xi[..., 0], xi[..., 3]
    for k in (1, 4):
        u, v = xi[..., k], xi[..., k + 1]
        out[..., k] = np.hypot(u, v)
        out[..., k + 1] = np.arctan2(v, u)  # atan2(0, 0) = 0: phi = 0 at straight
    return out


def xi_from_phi(phi: np.ndarray) -> np.ndarray:
    """(z_b, theta_s, phi_s, z_e, theta_e, phi_e) -> (z_b, u_s, v_s, z_e, u_e, v_e)."""
    phi = np.asarray(phi, float)
    out = np.empty_like(phi)
    out[..., 0], out[..., 3] = phi[..., 0], phi[..., 3]
    for k in (1, 4):
        out[..., k] = phi[..., k] * np.cos(phi[..., k + 1])
        out[..., k + 1] = phi[..., k] * np.sin(phi[..., k + 1])
    return out


def configuration(q: np.ndarray, params: RobotParams) -> np.ndarray:
    """Eq. (angle_param): actuators q (..., 8) -> configuration Phi (..., 6)."""
    return phi_from_xi(xi_from_q(q, params))


def actuators(phi: np.ndarray, params: RobotParams) -> np.ndarray:
    """Inverse of eq. (angle_param): zero-sum cable displacements for a configuration."""
    return q_from_xi(xi_from_phi(phi), params)


def dphi_dxi(xi: np.ndarray, theta_floor: float = 1e-9) -> np.ndarray:
    """d Phi / d xi (..., 6, 6). Singular at theta = 0; there theta is floored (see jacobian_a)."""
    xi = np.asarray(xi, float)
    m = np.zeros((*xi.shape[:-1], 6, 6))
    m[..., 0, 0] = 1.0
    m[..., 3, 3] = 1.0
    for k in (1, 4):
        u, v = xi[..., k], xi[..., k + 1]
        t = np.hypot(u, v)
        straight = t < theta_floor
        # at straight, take the limit along phi = 0 (u = theta_floor, v = 0)
        u = np.where(straight, theta_floor, u)
        v = np.where(straight, 0.0, v)
        t = np.where(straight, theta_floor, t)
        m[..., k, k], m[..., k, k + 1] = u / t, v / t
        m[..., k + 1, k], m[..., k + 1, k + 1] = -v / t**2, u / t**2
    return m


def dxi_dphi(phi: np.ndarray) -> np.ndarray:
    """d xi / d Phi (..., 6, 6), smooth everywhere."""
    phi = np.asarray(phi, float)
    m = np.zeros((*phi.shape[:-1], 6, 6))
    m[..., 0, 0] = 1.0
    m[..., 3, 3] = 1.0
    for k in (1, 4):
        th, ph = phi[..., k], phi[..., k + 1]
        c, s = np.cos(ph), np.sin(ph)
        m[..., k, k], m[..., k, k + 1] = c, -th * s
        m[..., k + 1, k], m[..., k + 1, k + 1] = s, th * c
    return m

"""PCC kinematics of the MicroNeuro (paper Section III.A), vectorised, SI units.

Public API, in the paper's order: ``configuration``, ``actuators``, ``tip_pose``,
``camera_pose``, ``jacobian_r``, ``jacobian_a``, ``jacobian_q`` and ``solve_ik_dls``.
"""

from robot.kinematics.chain import (
    CAMERAS,
    Camera,
    camera_pose,
    frames,
    frames_xi,
    jacobian_a,
    jacobian_q,
    jacobian_r,
    position_jacobian_xi,
    tip_pose,
)
from robot.kinematics.ik import IKResult, clamp_xi, solve_ik_dls
from robot.kinematics.maps import (
    actuators,
    configuration,
    dxi_dq,
    phi_from_xi,
    q_from_xi,
    xi_from_phi,
    xi_from_q,
)

__all__ = [
    "CAMERAS",
    "Camera",
    "IKResult",
    "actuators",
    "camera_pose",
    "clamp_xi",
    "configuration",
    "dxi_dq",
    "frames",
    "frames_xi",
    "jacobian_a",
    "jacobian_q",
    "jacobian_r",
    "phi_from_xi",
    "position_jacobian_xi",
    "q_from_xi",
    "solve_ik_dls",
    "tip_pose",
    "xi_from_phi",
    "xi_from_q",
]

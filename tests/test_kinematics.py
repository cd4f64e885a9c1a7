"""PCC kinematics: conventions, singularity-free evaluation, Jacobians, IK."""

from __future__ import annotations

import numpy as np
import pytest

from robot import kinematics as K
from robot.params import RobotParams
from robot.plant.characterise import random_configurations


def _random_q(params: RobotParams, rng: np.random.Generator, n: int) -> np.ndarray:
    return K.actuators(random_configurations(params, n, int(rng.integers(1 << 30))), params)


def _central_difference(f, x: np.ndarray, h: float) -> np.ndarray:
    cols = []
    for i in range(x.shape[-1]):
        e = np.zeros(x.shape[-1])
        e[i] = h
        cols.append((f(x + e) - f(x - e)) / (2 * h))
    return np.stack(cols, -1)


def _rel_err(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a - b, axis=(-2, -1)) / np.linalg.norm(b, axis=(-2, -1))


def test_pulling_cable_2_bends_toward_plus_90_degrees(params: RobotParams) -> None:
    q = np.zeros(8)
    q[2] = -1e-3  # cable 2 of the sheath pulled in by 1 mm
    phi = K.configuration(q, params)
    assert phi[2] == pytest.approx(np.pi / 2)
    assert phi[1] > 0
    tip = K.tip_pose(phi, params)
    assert tip[1, 3] > 0 and abs(tip[0, 3]) < 1e-15  # the tip moved toward +y


def test_paper_formula_and_zero_sum(params: RobotParams, rng: np.random.Generator) -> None:
    q = rng.uniform(-3e-3, 3e-3, (100, 8))
    phi = K.configuration(q, params)
    rho = params.sheath.cable_offset
    l1, l2, l3 = q[:, 1], q[:, 2], q[:, 3]
    theta = 2 * np.sqrt(l1**2 + l2**2 + l3**2 - l1 * l2 - l2 * l3 - l1 * l3) / (3 * rho)
    phis = np.arctan2(l1 + l3 - 2 * l2, np.sqrt(3) * (l3 - l1))  # eq. (angle_param)
    np.testing.assert_allclose(phi[:, 1], theta, rtol=1e-12)
    np.testing.assert_allclose(phi[:, 2], phis, atol=1e-12)
    back = K.actuators(phi, params)
    np.testing.assert_allclose(back[:, 1:4].sum(1), 0.0, atol=1e-18)
    np.testing.assert_allclose(back[:, 5:8].sum(1), 0.0, atol=1e-18)


def test_round_trip(params: RobotParams, rng: np.random.Generator) -> None:
    q = _random_q(params, rng, 1000)
    np.testing.assert_allclose(K.actuators(K.configuration(q, params), params), q, atol=1e-15)


@pytest.mark.parametrize("theta", [0.0, 1e-9, 1e-4, 0.1999, 0.2001, 1.0, np.pi - 1e-6])
def test_finite_and_continuous_near_straight(params: RobotParams, theta: float) -> None:
    for phi_dir in (0.0, 1.0, -2.5):
        phi = np.array([0.01, theta, phi_dir, 0.02, theta, -phi_dir])
        pose = K.tip_pose(phi, params)
        assert np.all(np.isfinite(pose))
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-14)
        # continuity: a tiny change of the bend changes the pose by a tiny amount
        bumped = phi.copy()
        bumped[[1, 4]] += 1e-10
        assert np.abs(K.tip_pose(bumped, params) - pose).max() < 1e-9
        for cam in K.CAMERAS:
            assert np.all(np.isfinite(K.jacobian_q(K.actuators(phi, params), params, cam)))
    # the series and closed forms agree across the switch
    # (2e-12 of bend moves the pose by ~4e-12; a seam would show as a jump far above it)
    a = K.tip_pose(np.array([0, 0.2 - 1e-12, 0.3, 0.02, 0.2 - 1e-12, 0.3]), params)
    b = K.tip_pose(np.array([0, 0.2 + 1e-12, 0.3, 0.02, 0.2 + 1e-12, 0.3]), params)
    assert np.abs(a - b).max() < 1e-11


def test_straight_and_arc_geometry(params: RobotParams) -> None:
    tip = K.tip_pose(np.array([0.01, 0.0, 0.0, 0.02, 0.0, 0.0]), params)
    np.testing.assert_allclose(tip[:3, 3], [0, 0, 0.01 + params.sheath_length + 0.02], atol=1e-15)
    # a quarter circle toward +x: tip at (r, 0, r) with r = L / (pi/2)
    tip = K.tip_pose(np.array([0.0, np.pi / 2, 0.0, 0.0, 0.0, 0.0]), params)
    r = params.sheath_length / (np.pi / 2)
    np.testing.assert_allclose(tip[:3, 3], [r, 0, r], atol=1e-15)
    np.testing.assert_allclose(tip[:3, 2], [1, 0, 0], atol=1e-15)


def test_phi_e_is_in_the_sheath_material_frame(params: RobotParams) -> None:
    """Our chain equals the paper's eq. (base2tip)/(cam2tip) with phi_e(paper) = phi_e - phi_s."""
    from robot.kinematics.arc import arc_transform

    def rz(a: float) -> np.ndarray:
        t = np.eye(4)
        t[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
        return t

    def tx(x: float) -> np.ndarray:
        t = np.eye(4)
        t[0, 3] = x
        return t

    def ry(a: float) -> np.ndarray:
        t = np.eye(4)
        t[[0, 0, 2, 2], [0, 2, 0, 2]] = [np.cos(a), np.sin(a), -np.sin(a), np.cos(a)]
        return t

    zb, ths, phs, ze, the, phe = 0.01, 0.7, 0.4, 0.02, 0.9, -1.1
    zs, d = params.sheath_length, params.inner_camera_offset
    phe_paper = phe - phs
    paper = np.eye(4)
    paper[2, 3] = zb
    paper = paper @ rz(phs) @ tx(zs / ths) @ ry(ths) @ tx(-zs / ths)
    paper = paper @ rz(phe_paper) @ tx(ze / the) @ ry(the) @ tx(-ze / the)
    cam = paper @ rz(-phs - phe_paper)
    cam[:3, 3] += cam[:3, 1] * -d
    ours = K.camera_pose(np.array([zb, ths, phs, ze, the, phe]), params, "inner")
    np.testing.assert_allclose(ours, cam, atol=1e-14)
    np.testing.assert_allclose(arc_transform(0.0, 0.0, 1.0)[:3, 3], [0, 0, 1.0])


@pytest.mark.parametrize("camera", ["inner", "sheath"])
def test_jacobian_q_matches_finite_differences(
    params: RobotParams, rng: np.random.Generator, camera: str
) -> None:
    q = _random_q(params, rng, 1000)
    q[:5] = 0.0  # exactly straight, mode 1 included
    q[5:10, 1:4] = 0.0
    h = 1e-7

    def pos(x: np.ndarray) -> np.ndarray:
        return K.camera_pose(K.configuration(x, params), params, camera)[..., :3, 3]

    jac = K.jacobian_q(q, params, camera)
    assert jac.shape == (1000, 3, 8)
    assert _rel_err(jac, _central_difference(pos, q, h)).max() <= 1e-6


def test_factor_jacobians_away_from_straight(params: RobotParams, rng: np.random.Generator) -> None:
    q = _random_q(params, rng, 1000)
    phi = K.configuration(q, params)
    assert phi[:, [1, 4]].min() > 1e-3
    jr = K.jacobian_r(phi, params)
    fd_r = _central_difference(lambda x: K.camera_pose(x, params)[..., :3, 3], phi, 1e-7)
    assert _rel_err(jr, fd_r).max() <= 1e-6
    ja = K.jacobian_a(q, params)
    fd_a = _central_difference(lambda x: K.configuration(x, params), q, 1e-9)
    assert _rel_err(ja, fd_a).max() <= 1e-6
    # and their product is jacobian_q
    np.testing.assert_allclose(jr @ ja, K.jacobian_q(q, params), rtol=1e-9, atol=1e-12)
    # at exactly straight J_a is still finite (floored), as documented
    assert np.all(np.isfinite(K.jacobian_a(np.zeros(8), params)))


def test_vectorised_shapes(params: RobotParams) -> None:
    q = np.zeros((4, 5, 8))
    assert K.configuration(q, params).shape == (4, 5, 6)
    assert K.tip_pose(K.configuration(q, params), params).shape == (4, 5, 4, 4)
    assert K.jacobian_q(q, params).shape == (4, 5, 3, 8)


def test_ik_reaches_reachable_goals(params: RobotParams, rng: np.random.Generator) -> None:
    phi_true = random_configurations(params, 50, 7)
    goals = K.camera_pose(phi_true, params)[:, :3, 3]
    start = np.zeros(6)
    start[0], start[3] = 0.02, 0.01
    res = K.solve_ik_dls(goals, start, params)
    assert res.converged.all()
    assert res.error.max() <= 1e-5  # 0.01 mm
    np.testing.assert_allclose(K.camera_pose(res.phi, params)[:, :3, 3], goals, atol=1e-5)


def test_ik_at_singularities(params: RobotParams) -> None:
    # starting exactly straight (phi undefined) toward a lateral goal: leaves straight
    straight = np.array([0.02, 0.0, 0.0, 0.02, 0.0, 0.0])
    goal = K.camera_pose(np.array([0.02, 0.5, 1.0, 0.02, 0.3, 2.0]), params)[:3, 3]
    res = K.solve_ik_dls(goal, straight, params)
    assert res.converged and res.error <= 1e-5
    # an unreachable goal: finite, bounded answer within the joint limits, not converged
    far = np.array([0.5, 0.5, 0.5])
    res = K.solve_ik_dls(far, straight, params, max_iter=50)
    assert not res.converged and np.all(np.isfinite(res.phi))
    assert params.insertion_range[0] <= res.phi[0] <= params.insertion_range[1] + 1e-12
    assert res.phi[1] <= params.sheath_max_bend + 1e-12

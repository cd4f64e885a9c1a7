"""The robot's distance to the ventricle walls (robot/meshes/clearance.py): the distance
functions against their exact values and a bisection, the body's rings and gradients, and
the shipped scenarios' starts in the phantom's fluid."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from robot.meshes.clearance import _signed, ellipsoid_distance, union_distance
from robot.meshes.phantom import Ellipsoid
from robot.params import MM, RobotParams
from servo.scenarios.schema import load_scenario


def test_distances_to_a_sphere_and_an_ellipsoid_are_exact() -> None:
    ball = Ellipsoid(np.array([0.01, 0.02, 0.03]), np.full(3, 0.01))
    pts = ball.centre + np.array([[0, 0, 0.004], [0, 0.03, 0], [0, 0, 0]])
    assert ellipsoid_distance(ball, pts) == pytest.approx([0.006, -0.02, 0.01], abs=1e-8)  # 10 nm
    # an elongated, rotated ellipsoid against the nearest vertex of a fine mesh of it
    rot = cv2.Rodrigues(np.array([0.3, -0.5, 0.2]))[0]
    e = Ellipsoid(np.array([0.0, 0.01, 0.05]), np.array([0.0075, 0.0255, 0.0095]), rot)
    pts = e.centre + np.random.default_rng(1).normal(scale=0.012, size=(40, 3))
    nearest = np.linalg.norm(e.mesh(7).vertices[None] - pts[:, None], axis=-1).min(axis=1)
    signed = ellipsoid_distance(e, pts)
    assert np.abs(np.abs(signed) - nearest).max() < 0.02 * MM  # the mesh's own coarseness
    assert np.array_equal(signed > 0, e.contains(pts))


def _bisected(p: np.ndarray, a: np.ndarray, halvings: int = 200) -> np.ndarray:
    """The reference: the same Lagrange condition bisected to float64's last digit."""
    p = np.where(np.abs(p) < 1e-9, 1e-9, p)
    inside = ((p / a) ** 2).sum(-1) <= 1.0
    lo = np.where(inside, -(a**2).min(-1) * (1 - 1e-12), 0.0)
    hi = np.where(inside, 0.0, a.max(-1) * np.linalg.norm(p, axis=-1))
    for _ in range(halvings):
        t = 0.5 * (lo + hi)
        above = ((a * p) ** 2 / (a**2 + t[..., None]) ** 2).sum(-1) > 1.0
        lo, hi = np.where(above, t, lo), np.where(above, hi, t)
    x = a**2 * p / (a**2 + 0.5 * (lo + hi)[..., None])
    return np.where(inside, 1.0, -1.0) * np.linalg.norm(x - p, axis=-1)


def test_distances_match_a_full_bisection_everywhere_even_on_the_medial_ridge() -> None:
    """Newton's method on the secular function (clearance.py) against a 200-step bisection:
    points far out, near the surface, at the centre and on principal planes (where the root
    sits at the pole), in batches of several ellipsoids as union_distance asks: within a
    nanometre (the 36-step bisection used before was up to 5 um off far out)."""
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(200):
        k, n = rng.integers(1, 6), rng.integers(4, 40)
        a = rng.uniform(1e-3, 30e-3, (k, 1, 3))
        p = rng.normal(scale=rng.uniform(1e-3, 40e-3), size=(k, n, 3))
        p[:, : n // 4, rng.integers(0, 3)] = 0.0  # on a principal plane
        p[:, n // 4 : n // 3] *= 1e-6  # at the centre
        near = p[:, n // 3 : n // 2]  # within a micrometre of the surface
        near /= np.sqrt(((near / a) ** 2).sum(-1, keepdims=True))
        near *= 1 + rng.normal(scale=1e-6, size=(*near.shape[:-1], 1))
        worst = max(worst, float(np.abs(_signed(p, a) - _bisected(p, a)).max()))
    assert worst < 1e-9, worst


def test_the_union_is_never_farther_than_the_truth() -> None:
    """Inside two overlapping spheres the reported distance is a lower bound (the safe side);
    outside both it is the nearest one's."""
    a = Ellipsoid(np.zeros(3), np.full(3, 0.01))
    b = Ellipsoid(np.array([0.015, 0.0, 0.0]), np.full(3, 0.01))
    pts = np.array([[0.0075, 0.0, 0.0], [-0.005, 0.0, 0.0], [0.04, 0.0, 0.0]])
    d = union_distance([a, b], pts)
    true_mid = np.sqrt(0.01**2 - 0.0075**2)  # the waist where the spheres meet
    assert d[0] <= true_mid + 1e-12 and d[1] == pytest.approx(0.005)
    assert d[2] == pytest.approx(-0.015)


def test_the_clearance_s_rings_are_the_mesh_s_and_its_tip_the_chain_s(
    params: RobotParams,
) -> None:
    """The clearance's ring centres, built as points (``RobotClearance._ring_points``), are
    the robot mesh's ring frames' origins and its tip the chain's tip pose (eq. (base2tip)),
    to a picometre, anywhere in the actuators' box; ``tip`` reads the body's tip."""
    from robot import kinematics as K
    from servo.scenarios.world import robot_clearance

    clearance = robot_clearance(load_scenario("biopsy"), params)
    rng = np.random.default_rng(3)
    for _ in range(60):
        q = rng.uniform(params.q_min, params.q_max)
        q[4] = abs(q[4])  # the endoscope out of the sheath
        frames = clearance.mesh.ring_frames_phi(K.configuration(q, params))
        rings = np.vstack([frames[b][:, :3, 3] for b in ("sheath", "endoscope", "tip_housing")])
        np.testing.assert_allclose(clearance._ring_points(q), rings, rtol=0, atol=1e-12)
        tip = clearance.tip(q)
        chain_tip = K.tip_pose(K.configuration(q, params), params)[:3, 3]
        np.testing.assert_allclose(tip.tip_point, chain_tip, rtol=0, atol=1e-12)
        assert tip.tip_m == clearance.at(q).tip_m


def test_the_sheath_s_rows_are_its_rings_clearances_and_their_gradients(
    params: RobotParams,
) -> None:
    """``RobotClearance.sheath`` (the MPC's sheath rows): one clearance per ring, the body
    reading's (its smallest is ``sheath_m``), and analytic gradients that predict the
    clearance after small steps of insertion and of the sheath's cables as central
    differences do (to 2 %), and that do not see the endoscope's actuators."""
    from servo.scenarios.runner import start_q
    from servo.scenarios.world import robot_clearance

    scenario = load_scenario("biopsy")
    clearance = robot_clearance(scenario, params)
    q0 = start_q(scenario, params)
    rng = np.random.default_rng(5)
    h = 1e-6  # [m] of actuator
    for _ in range(4):
        q = q0 + np.r_[rng.uniform(-1e-3, 1e-3), rng.uniform(-0.3e-3, 0.3e-3, 3), np.zeros(4)]
        rows = clearance.sheath(q)
        assert rows.clearance_m.min() == clearance.at(q).sheath_m
        assert np.all(rows.gradient[:, 4:] == 0.0)
        for j in range(4):
            step = h * np.eye(8)[j]
            central = (
                clearance.at(q + step).sheath_rings_m - clearance.at(q - step).sheath_rings_m
            ) / (2 * h)
            scale = np.abs(central).max()
            np.testing.assert_allclose(rows.gradient[:, j], central, atol=0.02 * scale)


@pytest.mark.parametrize("name", ["biopsy", "markerless"])
def test_each_scenario_in_the_phantom_starts_with_the_body_out_of_the_tissue(
    params: RobotParams, name: str
) -> None:
    """The foramen of Monro opens into the third ventricle: along the line from it to the
    floor the fluid is never a neck (one ellipsoid for the ventricle left 0.45 mm around the
    line 8 mm below the foramen), and at the start of every shipped scenario in the phantom
    the whole body is in the fluid or on the access tract's wall (the tract is the sheath's
    own width), the tip clear. (The markerless scenario's start put the sheath 0.73 mm into
    the foramen's wall until 2026-12-22.)"""
    from robot.meshes.phantom import default_phantom
    from servo.scenarios.runner import start_q
    from servo.scenarios.world import robot_clearance

    phantom = default_phantom()
    fm = phantom.to_base(0.5 * (phantom.foramen_of_monro.p0 + phantom.foramen_of_monro.p1))
    length = 2.0 * phantom.anterior_third_ventricle.semi_axes[2]  # the foramen to the floor
    line = fm + np.linspace(0.0, 0.8, 30)[:, None] * np.array([0.0, 0.0, length])
    assert union_distance(phantom.cavities("base"), line).min() > 2.0 * MM
    scenario = load_scenario(name)
    reading = robot_clearance(scenario, params).at(start_q(scenario, params))
    assert reading.body_m > -0.02 * MM and reading.tip_m > 1.0 * MM

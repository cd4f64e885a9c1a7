"""How far the robot is from the ventricle walls: signed distances to the fluid-filled spaces
(the phantom's cavities, ellipsoids in the base frame), positive inside.

For one ellipsoid with semi-axes a (in its own frame, point p) the nearest surface point is
x_i = a_i^2 p_i / (a_i^2 + t), with t the root of S(t) = sum_i (a_i p_i / (a_i^2 + t))^2 = 1
(the Lagrange condition of min |x - p| on the surface), t > -min(a)^2. It is the trust-region
subproblem's secular equation, so Moré and Sorensen's (1983) answer applies:
psi(t) = S(t)^(-1/2) - 1 is increasing and concave there and nearly linear (one term of S
makes it exactly linear), so Newton's method on psi from a t left of the root stays left of
it and converges monotonically and quadratically (7 steps typically, 13 at most in the test;
each point's own, compiled by numba: as numpy calls a step cost more than its arithmetic).
Start: just right of the pole for a point inside, t = 0 for one outside (S(0) = sum (p/a)^2
> 1 there). Newton on S itself crawls near the pole, where a point near a principal plane
puts the root (within 1e-7 of it); the bisection used before took 36 halvings and, for a
point far outside a large ellipsoid whose bracket was wide, could be micrometres off
(tests/test_anatomy.py).

The access tract the sheath made through the brain (a capped cylinder) is free space too.
The union: a point inside several spaces is at least as far from the union's wall as the
largest of its distances (that ball lies in one space): a lower bound, which is the safe
side. A point outside all of them is in tissue, at minus its distance to the nearest one.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numba
import numpy as np

from robot import kinematics as K
from robot.kinematics.arc import arc_derivatives, arc_position, arc_rotation, shape_functions
from robot.meshes.phantom import Cylinder, Ellipsoid
from robot.meshes.robot_mesh import HOUSING_LENGTH, RobotMesh
from robot.params import RobotParams

NEWTON_TOLERANCE = 4 * np.finfo(float).eps  # a step this small relative to t's scale: done
NEWTON_MAX_STEPS = 60  # a guard only (monotone and quadratic: 13 at most in the tests)
_DEGENERATE_M = 1e-9  # a point exactly on a principal plane: nudged (the medial ridge)


def _signed(p: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Signed distances (K, N) for points p (K, N, 3) in the frames of K ellipsoids with
    semi-axes a (K, 1, 3): every root by Newton's method on psi (above), compiled."""
    p = np.require(p, float, "CW")  # the kernel's layout: C order, writeable, float64
    a = np.require(np.broadcast_to(a, (p.shape[0], 1, 3)), float, "CW")
    return _signed_kernel(p, a, NEWTON_TOLERANCE, NEWTON_MAX_STEPS, _DEGENERATE_M)


# Compiled ahead of the first call (the signature), and cached beside this file: a reading
# is a few hundred scalar Newton steps, and as numpy calls on (K, N, 3) arrays each step cost
# ~70 us of per-call overhead (8 steps: 0.55 ms for 24 points in 5 cavities, a third of the
# control loop's tick); compiled, the same steps take 0.03 ms. nogil: the link's publisher
# and the overlay's search run meanwhile.
@numba.njit("f8[:, :](f8[:, :, :], f8[:, :, :], f8, i8, f8)", cache=True, nogil=True)
def _signed_kernel(
    p: np.ndarray, a: np.ndarray, tolerance: float, max_steps: int, degenerate_m: float
) -> np.ndarray:
    k_count, n_count = p.shape[0], p.shape[1]
    out = np.empty((k_count, n_count))
    for k in range(k_count):
        a0, a1, a2 = a[k, 0, 0], a[k, 0, 1], a[k, 0, 2]
        b0, b1, b2 = a0 * a0, a1 * a1, a2 * a2  # a_i^2
        pole, scale = min(b0, b1, b2), max(b0, b1, b2)
        for n in range(n_count):
            x0, x1, x2 = p[k, n, 0], p[k, n, 1], p[k, n, 2]
            x0 = degenerate_m if abs(x0) < degenerate_m else x0  # the medial ridge: nudged
            x1 = degenerate_m if abs(x1) < degenerate_m else x1
            x2 = degenerate_m if abs(x2) < degenerate_m else x2
            inside = (x0 / a0) ** 2 + (x1 / a1) ** 2 + (x2 / a2) ** 2 <= 1.0
            c0, c1, c2 = (a0 * x0) ** 2, (a1 * x1) ** 2, (a2 * x2) ** 2  # S's numerators
            t = -pole * (1 - 1e-12) if inside else 0.0  # left of the root
            for _ in range(max_steps):
                w0, w1, w2 = 1.0 / (b0 + t), 1.0 / (b1 + t), 1.0 / (b2 + t)
                s = c0 * w0 * w0 + c1 * w1 * w1 + c2 * w2 * w2  # S(t)
                s3 = c0 * w0**3 + c1 * w1**3 + c2 * w2**3  # -S'(t) / 2
                root_s = np.sqrt(s)
                step = (1.0 / root_s - 1.0) * s * root_s / s3  # psi / psi', psi' = s3 S^(-3/2)
                t -= step
                if abs(step) <= tolerance * (scale + abs(t)):
                    break
            d0 = b0 * x0 / (b0 + t) - x0  # the nearest surface point less the point
            d1 = b1 * x1 / (b1 + t) - x1
            d2 = b2 * x2 / (b2 + t) - x2
            d = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            out[k, n] = d if inside else -d
    return out


def _stacked(cavities: Sequence[Ellipsoid]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cavities' centres (K, 1, 3), rotations (K, 3, 3) and semi-axes (K, 1, 3)."""
    centres = np.stack([np.asarray(e.centre, float) for e in cavities])[:, None, :]
    rotations = np.stack([np.asarray(e.rotation, float) for e in cavities])
    axes = np.stack([np.asarray(e.semi_axes, float) for e in cavities])[:, None, :]
    return centres, rotations, axes


def _local(
    stacked: tuple[np.ndarray, np.ndarray, np.ndarray], points: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) in each cavity's frame (K, N, 3), and the semi-axes (K, 1, 3)."""
    centres, rotations, axes = stacked
    pts = np.atleast_2d(np.asarray(points, float))
    return (pts[None] - centres) @ rotations, axes


def ellipsoid_distance(e: Ellipsoid, points: np.ndarray) -> np.ndarray:
    """Signed distance [m] from points (N, 3) to the ellipsoid's surface, positive inside."""
    return _signed(*_local(_stacked([e]), points))[0]


def cylinder_distance(c: Cylinder, points: np.ndarray) -> np.ndarray:
    """Signed distance [m] to a capped cylinder's surface, positive inside."""
    pts = np.atleast_2d(np.asarray(points, float))
    axis = c.p1 - c.p0
    length = float(np.linalg.norm(axis))
    along = (pts - c.p0) @ (axis / length)
    radial = np.linalg.norm(pts - c.p0 - along[:, None] * (axis / length), axis=-1)
    to_side, to_cap = c.radius - radial, np.minimum(along, length - along)
    inside = np.minimum(to_side, to_cap)
    outside = np.hypot(np.maximum(-to_side, 0.0), np.maximum(-to_cap, 0.0))
    return np.where(inside > 0, inside, -outside)


def union_distance(
    cavities: Sequence[Ellipsoid], points: np.ndarray, tracts: Sequence[Cylinder] = ()
) -> np.ndarray:
    """Signed distance [m] to the wall of the union of the cavities (and the access tracts),
    positive inside (a lower bound there)."""
    return Walls(tuple(cavities), tuple(tracts)).distance(points)


R = TypeVar("R")
RECENT_READINGS = 4  # configurations whose clearance RobotClearance remembers
NORMAL_STEP_M = 1e-5  # the finite-difference step of the wall normal (10 um)


@dataclass(frozen=True)
class Walls:
    """An anatomy's free space: its cavities and the access tracts between them (base frame)."""

    cavities: tuple[Ellipsoid, ...]
    tracts: tuple[Cylinder, ...] = ()

    @functools.cached_property
    def _cavities(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return _stacked(self.cavities)  # once: a tick asks several times

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance [m] of points (N, 3) to the walls, positive in the free space."""
        d = _signed(*_local(self._cavities, points)).max(axis=0)
        for c in self.tracts:
            d = np.maximum(d, cylinder_distance(c, points))
        return d

    def normal(self, point: np.ndarray) -> np.ndarray:
        """The unit direction (3,) in which the distance grows fastest at ``point``: out of
        the tissue, into the free space."""
        return self.normals(np.asarray(point, float)[None])[0]

    def normals(self, points: np.ndarray) -> np.ndarray:
        """``normal`` at each of points (N, 3), (N, 3): forward differences, one evaluation
        for all 4 N; zero where the distance does not change."""
        p = np.asarray(points, float)
        shifted = p[:, None, :] + NORMAL_STEP_M * np.eye(3)[None]  # (N, 3, 3)
        d = self.distance(np.concatenate([p, shifted.reshape(-1, 3)]))
        grad = d[len(p) :].reshape(-1, 3) - d[: len(p), None]
        norm = np.linalg.norm(grad, axis=-1, keepdims=True)
        return np.divide(grad, norm, out=np.zeros_like(grad), where=norm > 0)


@dataclass(frozen=True)
class ClearanceReading:
    """Clearances [m] from the robot's surface to the nearest wall (negative: in tissue)."""

    tip_m: float  # the inner endoscope's tip (the camera end)
    tip_point: np.ndarray  # the tip, base frame [m]
    # the inner endoscope's exposed segment (from the sheath's tip) and its tip housing, the
    # smallest: the part that moves freely in the fluid
    segment_m: float
    # the sheath's bending section's, each of its rings' (R,), base to tip, and those rings'
    # centres (R, 3), base frame [m]
    sheath_rings_m: np.ndarray
    sheath_points: np.ndarray

    @property
    def sheath_m(self) -> float:
        """The sheath's smallest: near zero by design, as it lies on its access tract and
        passes the foramen's rim with tenths of a millimetre to spare."""
        return float(self.sheath_rings_m.min())

    @property
    def body_m(self) -> float:  # every ring of the bending segments and the tip
        return min(self.segment_m, self.sheath_m)

    @property
    def smallest_m(self) -> float:
        return min(self.tip_m, self.body_m)


@dataclass(frozen=True)
class LinearClearance:
    """Clearances of a part's rings at q (R,) [m] and their gradients d clearance / d q
    (R, 8) [m per m]: near q they are clearance_m + gradient @ (q' - q)."""

    clearance_m: np.ndarray
    gradient: np.ndarray


@dataclass(frozen=True)
class TipClearance:
    """The inner tip's clearance alone [m] (negative: in tissue) and where the tip is."""

    tip_m: float
    tip_point: np.ndarray  # base frame [m]


class RobotClearance:
    """The robot's clearance from the walls at a configuration q (8,): the ring centres of
    the bending segments and the tip housing, less their outer radii, against the cavities
    and the access tract the sheath came in by."""

    def __init__(self, params: RobotParams, walls: Walls) -> None:
        if not walls.cavities:
            raise ValueError("RobotClearance needs at least one cavity")
        self.params, self.walls = params, walls
        self._recent: dict[bytes, ClearanceReading] = {}
        self.mesh = RobotMesh(params, subdivisions=1)
        rings = self.mesh.rings
        r_s, r_e = params.sheath.outer_radius, params.endoscope.outer_radius
        bodies = (("sheath", r_s), ("endoscope", r_e), ("tip_housing", r_e))
        self._radii = np.concatenate([np.full(rings[b], r) for b, r in bodies])
        # the rings' fractions along the sheath's bending section and the endoscope's arc
        self._s_sheath = np.linspace(0.0, 1.0, rings["sheath"])
        self._s_endoscope = np.linspace(0.0, 1.0, rings["endoscope"])

    def at(self, q: np.ndarray) -> ClearanceReading:
        """The clearance at q; the last few configurations are remembered (a tick asks at the
        same setpoint for the fixture and for the controller's wall constraint)."""
        q = np.asarray(q, float)
        return _remembered(self._recent, q.tobytes(), lambda: self._measure(q))

    def tip(self, q: np.ndarray) -> TipClearance:
        """The tip's clearance at q, all the fixture, the controller's wall constraint and the
        retraction ask: the whole body's reading's tip (``_ring_points`` made it cheaper than
        the tip's point alone from the chain's frames: 0.5 against 0.65 ms), remembered."""
        full = self.at(q)
        return TipClearance(full.tip_m, full.tip_point)

    def _measure(self, q: np.ndarray) -> ClearanceReading:
        points = self._ring_points(q)
        d = self.walls.distance(points) - self._radii
        n_sheath = len(self._s_sheath)  # then the endoscope's rings and the tip housing's
        return ClearanceReading(
            tip_m=float(d[-1]),
            tip_point=points[-1].copy(),
            segment_m=float(d[n_sheath:].min()),
            sheath_rings_m=d[:n_sheath].copy(),
            sheath_points=points[:n_sheath].copy(),
        )

    def _ring_points(self, q: np.ndarray) -> np.ndarray:
        """The centres (R, 3) of the sheath's rings, the endoscope's and the tip housing's two,
        base frame [m]: ``mesh.ring_frames_phi``'s origins (to 1e-15 m, tested), as points
        only. Both arcs' fractions share one shape-function call and the housing's rings sit
        on the tip's axis, so a reading builds no 4 x 4 frame per ring (the frames were 1.05
        ms of numpy on small arrays, most of a reading's cost)."""
        p = self.params
        xi = K.xi_from_phi(K.configuration(np.asarray(q, float), p))
        s_s, s_e = self._s_sheath, self._s_endoscope
        n = len(s_s)
        u = np.concatenate([s_s * xi[1], s_e * xi[4]])
        v = np.concatenate([s_s * xi[2], s_e * xi[5]])
        length = np.concatenate([s_s * p.sheath_length, s_e * xi[3]])
        f1, f2 = shape_functions(u, v, derivatives=False)
        local = arc_position(u, v, length, f1, f2)  # each ring in its own arc's base frame
        sheath = local[:n] + np.array([0.0, 0.0, xi[0]])  # the sheath's base: z_b along z
        r_sheath_tip = arc_rotation(u[n - 1], v[n - 1], f1[n - 1], f2[n - 1])
        endoscope = sheath[-1] + local[n:] @ r_sheath_tip.T
        tip = endoscope[-1]
        axis = r_sheath_tip @ arc_rotation(u[-1], v[-1], f1[-1], f2[-1])[:, 2]  # the tip's z
        housing = np.stack([tip - HOUSING_LENGTH * axis, tip])
        return np.concatenate([sheath, endoscope, housing])

    def sheath(self, q: np.ndarray) -> LinearClearance:
        """Each of the sheath's rings' clearance at q and its gradient, for the servo's plan
        (one row per ring: a withdrawal of the bent sheath brought a ring 0.34 mm into the
        foramen's rim in one step while the ring nearest the wall stayed clear). The ring a
        fraction s along the bending section is centred at p = tau_z(z_b) arc(s u, s v,
        s z_s): d p / d z_b = e_z and d p / d(u, v) = s dp_d(u, v) of the arc
        (arc_derivatives); a clearance's gradient is the wall's normal there through them,
        and d xi / d q to the actuators. Only insertion and the sheath's cables move it."""
        q = np.asarray(q, float)
        reading = self.at(q)
        p = self.params
        s = np.linspace(0.0, 1.0, len(reading.sheath_rings_m))
        xi = K.xi_from_q(q, p)
        dp_du, dp_dv, *_ = arc_derivatives(s * xi[1], s * xi[2], s * p.sheath_length)
        normals = self.walls.normals(reading.sheath_points)  # (R, 3)
        d_xi = np.stack(  # (R, 3): by z_b, u_s, v_s
            [normals[:, 2], s * (normals * dp_du).sum(-1), s * (normals * dp_dv).sum(-1)], -1
        )
        return LinearClearance(reading.sheath_rings_m, d_xi @ K.dxi_dq(p)[:3])


def _remembered(recent: dict[bytes, R], key: bytes, measure: Callable[[], R]) -> R:
    """``recent[key]``, measured if it is not there; the oldest of RECENT_READINGS goes."""
    if key not in recent:
        if len(recent) >= RECENT_READINGS:
            recent.pop(next(iter(recent)))  # the oldest
        recent[key] = measure()
    return recent[key]

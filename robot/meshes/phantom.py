"""A brain phantom built by code from analytic primitives (so a renderer can ray-cast it).

World frame of the phantom: origin near the brain's centre, x to the patient's right,
y anterior, z superior. Sizes are those of an adult brain (about 140 x 170 x 120 mm).
The ventricular system is simplified to ellipsoids: two lateral ventricles, a midline third
ventricle, the right foramen of Monro (5.7 mm across, the paper's design constraint) joining
them, and the pineal region at the posterior third ventricle, the biopsy target site.

The third ventricle is two ellipsoids: its body, and its anterior part from the foramen of
Monro down to its floor. The foramen opens straight into the third ventricle, and around
the line from the foramen to the floor (the classic endoscopic third ventriculostomy
trajectory) the fluid is wide open. One ellipsoid for the whole ventricle left only a 0.45 mm
neck around that line 8 mm below the foramen, so no pose of the 5.2 mm sheath bent toward the
pineal region kept its body out of the tissue (the biopsy start had it 2.9 mm in;
docs/console.md, "Anatomy").

The ventricles are a hydrocephalic patient's: a pineal-region tumour blocks the aqueduct,
and the third ventricle dilates. That is who this operation is for (an endoscopic biopsy of
the pineal region, usually with a third ventriculostomy through the same burr hole), and a
third ventricle of normal width (3-7 mm in adults) would not admit the 2.8 mm endoscope
with a 2 mm margin to each wall at all. The third ventricle here is 12 mm wide, within the
10-15 mm widths measured in obstructive hydrocephalus; the foramen of Monro keeps the
paper's 5.7 mm (its design constraint).

The burr hole lies where the straight line from the floor of the third ventricle through the
foramen of Monro leaves the brain (a frontal, Kocher-like entry). The robot's base frame has
its origin at the burr hole and z along that line into the brain, with y chosen so that the
pineal region lies in the base y-z plane: bending toward phi = +90 deg looks at it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from robot.params import MM  # metres per millimetre


@dataclass(frozen=True)
class Ellipsoid:
    centre: np.ndarray  # (3,) [m]
    semi_axes: np.ndarray  # (3,) [m], along the columns of ``rotation``
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))  # world <- ellipsoid

    def mesh(self, subdivisions: int = 3) -> trimesh.Trimesh:
        m = trimesh.creation.icosphere(subdivisions=subdivisions)
        m.apply_scale(self.semi_axes)
        t = np.eye(4)
        t[:3, :3], t[:3, 3] = self.rotation, self.centre
        m.apply_transform(t)
        return m

    def local(self, p: np.ndarray) -> np.ndarray:
        """Points in the unit-sphere coordinates of the ellipsoid."""
        return ((np.asarray(p) - self.centre) @ self.rotation) / self.semi_axes

    def contains(self, p: np.ndarray) -> np.ndarray:
        return (self.local(p) ** 2).sum(-1) <= 1.0

    def transformed(self, t: np.ndarray) -> Ellipsoid:
        """The same ellipsoid in another frame (t: new <- old, rigid)."""
        return Ellipsoid(
            t[:3, :3] @ self.centre + t[:3, 3], self.semi_axes, t[:3, :3] @ self.rotation
        )

    def ray_exit(self, origin: np.ndarray, direction: np.ndarray) -> float:
        """Distance along a unit ray from an inside point to the surface."""
        o = self.local(origin)
        d = (np.asarray(direction) @ self.rotation) / self.semi_axes
        a, b, c = d @ d, 2 * o @ d, o @ o - 1.0
        return float((-b + np.sqrt(b * b - 4 * a * c)) / (2 * a))


@dataclass(frozen=True)
class Cylinder:
    p0: np.ndarray
    p1: np.ndarray
    radius: float

    def mesh(self, sections: int = 32) -> trimesh.Trimesh:
        return trimesh.creation.cylinder(
            radius=self.radius, segment=np.stack([self.p0, self.p1]), sections=sections
        )


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class Phantom:
    brain: Ellipsoid
    lateral_ventricles: tuple[Ellipsoid, Ellipsoid]
    third_ventricle: Ellipsoid
    anterior_third_ventricle: Ellipsoid  # from the foramen of Monro to the floor
    foramen_of_monro: Cylinder
    pineal: np.ndarray  # (3,) centre of the pineal region [m]
    pineal_radius: float
    burr_hole: Cylinder
    world_from_base: np.ndarray = field(repr=False)  # (4, 4)

    @property
    def base_from_world(self) -> np.ndarray:
        return np.linalg.inv(self.world_from_base)

    def meshes(self, frame: str = "world") -> dict[str, trimesh.Trimesh]:
        """Named meshes in the world or the robot's base frame."""
        parts = {
            "brain": self.brain.mesh(4),
            "lateral_ventricle_right": self.lateral_ventricles[0].mesh(),
            "lateral_ventricle_left": self.lateral_ventricles[1].mesh(),
            "third_ventricle": self.third_ventricle.mesh(),
            "anterior_third_ventricle": self.anterior_third_ventricle.mesh(),
            "foramen_of_monro": self.foramen_of_monro.mesh(),
            "pineal_region": trimesh.creation.icosphere(3, radius=self.pineal_radius),
            "burr_hole": self.burr_hole.mesh(),
        }
        parts["pineal_region"].apply_translation(self.pineal)
        if frame == "base":
            for m in parts.values():
                m.apply_transform(self.base_from_world)
        elif frame != "world":
            raise ValueError(f"frame must be 'world' or 'base', got {frame!r}")
        return parts

    def cavities(self, frame: str = "base") -> list[Ellipsoid]:
        """The fluid-filled spaces a camera can look around in: both lateral ventricles, the
        third ventricle and the foramen of Monro's passage (an ellipsoid along the trajectory)."""
        fm = self.foramen_of_monro
        axis = fm.p1 - fm.p0
        z = axis / np.linalg.norm(axis)
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
        x /= np.linalg.norm(x)
        rot = np.column_stack([x, np.cross(z, x), z])
        passage = Ellipsoid(0.5 * (fm.p0 + fm.p1), np.array([fm.radius, fm.radius, 9 * MM]), rot)
        out = [*self.lateral_ventricles, self.third_ventricle, self.anterior_third_ventricle]
        out.append(passage)
        if frame == "base":
            return [e.transformed(self.base_from_world) for e in out]
        return out

    def tract(self, radius: float) -> Cylinder:
        """The access tract through the brain, base frame: from outside the burr hole along
        the trajectory to the foramen of Monro, ``radius`` wide (the sheath made it)."""
        fm = self.foramen_of_monro
        return Cylinder(
            self.to_base(self.burr_hole.p0), self.to_base(0.5 * (fm.p0 + fm.p1)), radius
        )

    def to_base(self, p_world: np.ndarray) -> np.ndarray:
        p = np.asarray(p_world, float)
        t = self.base_from_world
        return p @ t[:3, :3].T + t[:3, 3]


def default_phantom() -> Phantom:
    """The adult-sized phantom used by the console and the biopsy scenario."""
    brain = Ellipsoid(np.zeros(3), np.array([70.0, 85.0, 60.0]) * MM)
    lv_r = Ellipsoid(np.array([10.0, 2.0, 16.0]) * MM, np.array([7.0, 26.0, 9.0]) * MM)
    lv_l = Ellipsoid(np.array([-10.0, 2.0, 16.0]) * MM, np.array([7.0, 26.0, 9.0]) * MM)
    # 12 mm wide: dilated by the obstructive hydrocephalus a pineal tumour causes (above)
    third = Ellipsoid(np.array([0.0, -4.0, -2.0]) * MM, np.array([6.0, 18.0, 11.0]) * MM)
    fm = np.array([4.0, 9.0, 8.0]) * MM  # between the right lateral and the third ventricle
    floor = np.array([0.0, 6.0, -10.0]) * MM  # floor of the third ventricle
    pineal = np.array([0.0, -19.0, -4.0]) * MM
    into = _unit(floor - fm)  # trajectory direction, into the brain
    burr = fm - into * brain.ray_exit(fm, -into)
    z = into
    y = _unit((pineal - burr) - ((pineal - burr) @ z) * z)
    x = np.cross(y, z)
    world_from_base = np.eye(4)
    world_from_base[:3, :3] = np.column_stack([x, y, z])
    world_from_base[:3, 3] = burr
    fm_half = 1.5 * MM * into
    # the anterior third ventricle: along the trajectory from the foramen to the floor, as wide
    # as the ventricle's body (12 mm) across it, 18 mm from front to back with its centre 3 mm
    # behind the trajectory (toward the pineal region, where the ventricle's body lies)
    anterior = Ellipsoid(
        0.5 * (fm + floor) + 3.0 * MM * y,
        np.array([third.semi_axes[0], 9.0 * MM, 0.5 * np.linalg.norm(floor - fm)]),
        world_from_base[:3, :3],
    )
    return Phantom(
        brain=brain,
        lateral_ventricles=(lv_r, lv_l),
        third_ventricle=third,
        anterior_third_ventricle=anterior,
        foramen_of_monro=Cylinder(fm - fm_half, fm + fm_half, 5.7 * MM / 2),
        pineal=pineal,
        pineal_radius=4.0 * MM,
        burr_hole=Cylinder(burr - 3 * MM * into, burr + 3 * MM * into, 6.0 * MM),
        world_from_base=world_from_base,
    )

"""A solid tube swept along a list of ring frames, with fixed topology (skinnable).

Each ring is a regular polygon of ``sides`` vertices in the x-y plane of its frame; consecutive
rings are joined by quads, the ends are closed by fans around a centre vertex. Moving the
frames moves the vertices: the faces never change, so a 3D scene can skin the mesh with one
bone per ring and never re-send it. The polygon radius is enlarged so that its area equals
pi r^2, which keeps the volume at pi r^2 L (Pappus) for any bend.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TubeTopology:
    rings: int
    sides: int
    radius: float  # nominal radius r [m]
    faces: np.ndarray  # (F, 3) int
    ring_local: np.ndarray  # (sides, 3) polygon in a ring's frame

    @classmethod
    def build(cls, rings: int, radius: float, sides: int = 24) -> TubeTopology:
        if rings < 2:
            raise ValueError("a tube needs at least 2 rings")
        k = np.arange(sides)
        ang = 2 * np.pi * k / sides
        # equal-area polygon: (sides/2) R^2 sin(2 pi / sides) = pi r^2
        big_r = radius * np.sqrt(2 * np.pi / (sides * np.sin(2 * np.pi / sides)))
        local = np.stack([big_r * np.cos(ang), big_r * np.sin(ang), np.zeros(sides)], -1)
        i = np.arange(rings - 1)[:, None] * sides
        a = i + k[None, :]
        b = i + (k[None, :] + 1) % sides
        quads = np.concatenate(
            [np.stack([a, b, b + sides], -1), np.stack([a, b + sides, a + sides], -1)]
        ).reshape(-1, 3)
        c0, c1 = rings * sides, rings * sides + 1
        last = (rings - 1) * sides
        cap0 = np.stack([np.full(sides, c0), (k + 1) % sides, k], -1)
        cap1 = np.stack([np.full(sides, c1), last + k, last + (k + 1) % sides], -1)
        faces = np.concatenate([quads, cap0, cap1]).astype(np.int64)
        return cls(rings, sides, radius, faces, local)

    @property
    def n_vertices(self) -> int:
        return self.rings * self.sides + 2

    def vertices(self, frames: np.ndarray) -> np.ndarray:
        """Vertex positions (V, 3) for ring frames (rings, 4, 4)."""
        rot, pos = frames[:, :3, :3], frames[:, :3, 3]
        ring = np.einsum("rij,kj->rki", rot, self.ring_local) + pos[:, None, :]
        return np.concatenate([ring.reshape(-1, 3), pos[:1], pos[-1:]])

    def skin_indices(self) -> np.ndarray:
        """Bone (ring) index of every vertex (V,): the caps follow the end rings."""
        ring = np.repeat(np.arange(self.rings), self.sides)
        return np.concatenate([ring, [0, self.rings - 1]])

"""The ventricles' walls as the endoscope sees them from inside the fluid: where each ray
leaves the union of the phantom's cavities (ellipsoids), how far that is, and where on the
walls' tissue texture it lands. Vectorised over rays and cavities (the renderer casts its
coarse ray grid through these every frame)."""

from __future__ import annotations

import numpy as np

from robot.meshes.phantom import Ellipsoid


def _exits(
    cavities: list[Ellipsoid], origin: np.ndarray, d: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``wall_hits``, and where each ray leaves in its cavity's unit-sphere coordinates
    (N, 3): the cavities' frames once for both."""
    # all cavities at once: rays in each ellipsoid's unit-sphere coordinates (E, N, 3)
    cen = np.stack([e.centre for e in cavities])
    rot = np.stack([e.rotation for e in cavities])
    axes = np.stack([e.semi_axes for e in cavities])
    o = ((origin - cen)[:, None, :] @ rot)[:, 0, :] / axes  # (E, 3)
    dl = (d[None] @ rot) / axes[:, None, :]  # (E, N, 3)
    a = (dl * dl).sum(-1)
    b = 2 * (dl @ o[:, :, None])[..., 0]
    c = (o * o).sum(-1)[:, None] - 1.0
    disc = b * b - 4 * a * c
    sq = np.sqrt(np.maximum(disc, 0.0))
    t0 = np.where(disc > 0, (-b - sq) / (2 * a), np.inf)
    t1 = np.where(disc > 0, (-b + sq) / (2 * a), -np.inf)
    rays = np.arange(len(d))
    t_now = np.zeros(len(d))
    hit_e = np.full(len(d), -1)
    for _ in range(len(cavities)):  # walk on through overlapping cavities
        inside = (t0 <= t_now + 1e-9) & (t1 > t_now)  # (E, N)
        exit_t = np.where(inside, t1, -np.inf)
        best = exit_t.argmax(0)
        best_t = exit_t[best, rays]
        further = best_t > t_now
        if not further.any():  # every ray is out of the fluid
            break
        t_now = np.where(further, best_t, t_now)
        hit_e = np.where(further, best, hit_e)
    k = np.maximum(hit_e, 0)
    return t_now, hit_e, o[k] + t_now[:, None] * dl[k, rays]


def wall_hits(
    cavities: list[Ellipsoid], origin: np.ndarray, d: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Where unit rays ``d`` (N, 3) from ``origin`` leave the fluid (the union of the
    cavities): the distance along each [m] and the cavity whose wall it is (-1: none)."""
    t_now, hit_e, _ = _exits(cavities, origin, d)
    return t_now, hit_e


TISSUE_PX_PER_M = 20e3  # the wall texture's scale: 20 px per mm of wall


def wall_texture(
    cavities: list[Ellipsoid], origin: np.ndarray, d: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where rays ``d`` (N, 3) from ``origin`` meet the walls, as texture coordinates (N, 2)
    [texture px]: longitude and latitude on the cavity hit, in metres of arc (one texture
    per cavity, offset by its index); with ``wall_hits``' distances and cavity indices."""
    t_now, hit_e, p = _exits(cavities, origin, d)  # p: the hit, unit-sphere coordinates
    axes = np.stack([e.semi_axes for e in cavities])
    k = np.maximum(hit_e, 0)
    scale = axes[k].mean(-1)
    u = np.arctan2(p[:, 1], p[:, 0]) * scale + 0.05 * k
    v = np.arcsin(np.clip(p[:, 2], -1, 1)) * scale
    return np.column_stack([u, v]) * TISSUE_PX_PER_M, t_now, hit_e

"""One constant-curvature arc in linear bending coordinates (u, v), exact at straight.

A segment of arc length L bent by angle theta toward direction phi is written with
u = theta cos(phi), v = theta sin(phi) (Della Santina et al., RA-L 2020). In these
coordinates the transform is analytic everywhere, including theta = 0 where phi is undefined:

    p = L * (u f2, v f2, f1)                       f1 = sin(t)/t,   f2 = (1 - cos t)/t^2
    R = I + f1 K + f2 K^2,  K = [w]x,  w = (-v, u, 0)   (rotation by t about (-sin phi, cos phi, 0))

This R equals Rz(phi) Ry(theta) Rz(-phi): the frame at the arc's end is parallel-transported
(no twist about the backbone), which is the material frame of a notched tube. The paper's
eq. (base2tip) writes Rz(phi) tau_x Ry tau_x without the trailing Rz(-phi); see chain.py.

f1, f2 and their derivatives g1 = f1'/t, g2 = f2'/t are smooth functions of t^2; near zero we
evaluate their Taylor series, elsewhere the closed forms.
"""

from __future__ import annotations

import math

import numpy as np

# Below this bend angle the closed forms of g1 and g2 lose digits to cancellation; the series
# truncated after 6 terms is exact to ~1e-17 there.
_SERIES_BELOW = 0.2
_N_TERMS = 6


def _series(t2: np.ndarray, coeffs: list[float]) -> np.ndarray:
    out = np.zeros_like(t2)
    for c in reversed(coeffs):
        out = out * t2 + c
    return out


def _coeffs() -> dict[str, list[float]]:
    f = math.factorial
    return {
        # f1 = sum (-1)^k t^2k / (2k+1)!
        "f1": [(-1) ** k / f(2 * k + 1) for k in range(_N_TERMS)],
        # f2 = sum (-1)^k t^2k / (2k+2)!
        "f2": [(-1) ** k / f(2 * k + 2) for k in range(_N_TERMS)],
        # g1 = f1'(t)/t = sum_{k>=1} (-1)^k 2k t^(2k-2) / (2k+1)!
        "g1": [(-1) ** k * 2 * k / f(2 * k + 1) for k in range(1, _N_TERMS + 1)],
        # g2 = f2'(t)/t = sum_{k>=1} (-1)^k 2k t^(2k-2) / (2k+2)!
        "g2": [(-1) ** k * 2 * k / f(2 * k + 2) for k in range(1, _N_TERMS + 1)],
    }


_C = _coeffs()


def shape_functions(
    u: np.ndarray, v: np.ndarray, derivatives: bool = True
) -> tuple[np.ndarray, ...]:
    """Return (f1, f2, g1, g2), or (f1, f2) without derivatives, finite and smooth everywhere."""
    t2 = np.asarray(u, float) ** 2 + np.asarray(v, float) ** 2
    small = t2 < _SERIES_BELOW**2
    names = ("f1", "f2", "g1", "g2") if derivatives else ("f1", "f2")
    # one branch only where every entry takes it: the same numbers, half the work (a batch
    # of poses is bent or straight as a whole; a 0-d input keeps np.where's 0-d arrays)
    if t2.ndim and not small.any():
        return _closed_forms(t2, derivatives)
    if t2.ndim and small.all():
        return tuple(_series(t2, _C[k]) for k in names)
    t2s = np.where(small, t2, 0.0)
    t2b = np.where(small, 1.0, t2)  # keeps the closed forms away from 0/0 on masked entries
    closed = _closed_forms(t2b, derivatives)
    return tuple(
        np.where(small, _series(t2s, _C[k]), c) for k, c in zip(names, closed, strict=True)
    )


def _closed_forms(t2: np.ndarray, derivatives: bool) -> tuple[np.ndarray, ...]:
    """``shape_functions``' closed forms (f1, f2[, g1, g2]) of t^2 > 0."""
    t = np.sqrt(t2)
    s, c = np.sin(t), np.cos(t)
    f1, f2 = s / t, (1.0 - c) / t2
    if not derivatives:
        return f1, f2
    return f1, f2, (t * c - s) / (t2 * t), (t * s - 2.0 * (1.0 - c)) / (t2 * t2)


def _sym3(
    d00: np.ndarray,
    d01: np.ndarray,
    d02: np.ndarray,
    d11: np.ndarray,
    d12: np.ndarray,
    d22: np.ndarray,
) -> np.ndarray:
    """(..., 3, 3) with the arc rotation's pattern: [[a, b, c], [b, d, e], [-c, -e, f]]."""
    out = np.empty((*np.shape(d00), 3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = d00, d01, d02
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2] = d01, d11, d12
    out[..., 2, 0], out[..., 2, 1], out[..., 2, 2] = -d02, -d12, d22
    return out


def arc_rotation(u: np.ndarray, v: np.ndarray, f1: np.ndarray, f2: np.ndarray) -> np.ndarray:
    """Rotation at the end of the arc, shape (..., 3, 3)."""
    uu, vv, uv = u * u, v * v, u * v
    return _sym3(1 - f2 * uu, -f2 * uv, f1 * u, 1 - f2 * vv, f1 * v, 1 - f2 * (uu + vv))


def arc_transform(
    u: np.ndarray, v: np.ndarray, length: np.ndarray, shapes: tuple | None = None
) -> np.ndarray:
    """Homogeneous transform from the arc's base to its end, shape (..., 4, 4).

    ``shapes`` may pass precomputed ``shape_functions(u, v)`` (f1, f2 first)."""
    u, v, length = np.broadcast_arrays(
        np.asarray(u, float), np.asarray(v, float), np.asarray(length, float)
    )
    f1, f2 = shapes[:2] if shapes is not None else shape_functions(u, v, derivatives=False)
    t = np.zeros((*u.shape, 4, 4))
    t[..., :3, :3] = arc_rotation(u, v, f1, f2)
    t[..., :3, 3] = arc_position(u, v, length, f1, f2)
    t[..., 3, 3] = 1.0
    return t


def arc_position(
    u: np.ndarray, v: np.ndarray, length: np.ndarray, f1: np.ndarray, f2: np.ndarray
) -> np.ndarray:
    """The arc's end point in its base frame, (..., 3): L (u f2, v f2, f1)."""
    return np.stack([length * u * f2, length * v * f2, length * f1], axis=-1)


def arc_derivatives(
    u: np.ndarray, v: np.ndarray, length: np.ndarray, shapes: tuple | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Derivatives of the arc's end position and rotation.

    Returns (dp_du, dp_dv, dp_dL) each (..., 3) and (dR_du, dR_dv) each (..., 3, 3).
    """
    f1, f2, g1, g2 = shapes if shapes is not None else shape_functions(u, v)
    uu, vv, uv, t2 = u * u, v * v, u * v, u * u + v * v
    n = np.shape(u)
    dp_du, dp_dv, dp_dl = np.empty((*n, 3)), np.empty((*n, 3)), np.empty((*n, 3))
    dp_du[..., 0], dp_du[..., 1], dp_du[..., 2] = f2 + uu * g2, uv * g2, u * g1
    dp_dv[..., 0], dp_dv[..., 1], dp_dv[..., 2] = uv * g2, f2 + vv * g2, v * g1
    dp_du *= np.asarray(length)[..., None]
    dp_dv *= np.asarray(length)[..., None]
    dp_dl[..., 0], dp_dl[..., 1], dp_dl[..., 2] = u * f2, v * f2, f1

    def d_rot(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, ...]:
        # derivative w.r.t. a of R written with (a, b) = (u, v); the (v, u) case is its mirror.
        d00 = -(g2 * a**3 + 2 * f2 * a)  # d/da (1 - f2 a^2)
        d01 = -(g2 * a * a * b + f2 * b)  # d/da (-f2 a b)
        d02 = g1 * a * a + f1  # d/da (f1 a)
        d11 = -g2 * a * b * b  # d/da (1 - f2 b^2)
        d12 = g1 * a * b  # d/da (f1 b)
        d22 = -(g2 * a * t2 + 2 * f2 * a)  # d/da (1 - f2 t^2)
        return d00, d01, d02, d11, d12, d22

    dR_du = _sym3(*d_rot(u, v))
    # with (a, b) = (v, u): d00 is d/dv of R11, d11 of R00, d02 of R12, d12 of R02.
    b11, b01, b12, b00, b02, b22 = d_rot(v, u)
    dR_dv = _sym3(b00, b01, b02, b11, b12, b22)
    return dp_du, dp_dv, dp_dl, dR_du, dR_dv

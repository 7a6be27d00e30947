"""Points against a cylinder's axis: axial coordinate and distance to the axis, in column
arithmetic over chunks (no (N, 3) temporaries, float32 input never copied whole), and a basis
normal to the axis. Metres."""

from __future__ import annotations

import numpy as np


def axial_radial(points: np.ndarray, centre: np.ndarray, axis: np.ndarray,
                  chunk: int = 1 << 16) -> tuple[np.ndarray, np.ndarray]:
    """(N,) float64 axial coordinate from ``centre`` and (N,) distance to the line
    ``centre + t * axis`` (unit axis).

    Column arithmetic in chunks (no (N, 3) temporaries, no BLAS call; float32 input is never
    copied whole); the distance comes from the two components normal to the axis, which
    does not lose digits as ``sqrt(|v|^2 - t^2)`` does.
    """
    n = points.shape[0]
    e1, e2 = perpendicular_basis(axis)
    z = np.empty(n)
    rho = np.empty(n)
    for start in range(0, n, chunk):
        p = points[start:start + chunk]
        v = [p[:, k].astype(np.float64) - centre[k] for k in range(3)]
        z[start:start + chunk] = v[0] * axis[0] + v[1] * axis[1] + v[2] * axis[2]
        x = v[0] * e1[0] + v[1] * e1[1] + v[2] * e1[2]
        y = v[0] * e2[0] + v[1] * e2[1] + v[2] * e2[2]
        np.sqrt(x * x + y * y, out=rho[start:start + chunk])  # np.hypot is not vectorised
    return z, rho


def radial_distance(points: np.ndarray, centre: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(N,) distance of each point to the line ``centre + t * axis`` (unit axis)."""
    return axial_radial(points, centre, axis)[1]


def perpendicular_basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(axis, e1)

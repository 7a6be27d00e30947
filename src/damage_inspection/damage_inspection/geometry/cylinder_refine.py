"""Step 3 of the cylinder search (``fitting``): robust refinement of one cylinder, a few cheap
Gauss-Newton steps with soft-L1 weights (:func:`irls`) and the final robust least squares
(:func:`refine`, ``scipy.optimize.least_squares``), both on the analytic Jacobian of
:class:`CylinderModel`. Metres."""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from damage_inspection.geometry.cylinder_math import perpendicular_basis


class CylinderModel:
    """Residuals ``dist(p, axis) - r`` and their Jacobian, in units of the initial radius.

    Parameters ``x``: axis = normalise(a0 + x0 e1 + x1 e2), centre = c0 + x2 e1 + x3 e2
    (e1, e2 normal to the initial axis a0), radius = x4; ``x = (0, 0, 0, 0, 1)`` is the start.
    """

    def __init__(self, points: np.ndarray, centre: np.ndarray, axis: np.ndarray,
                 radius: float) -> None:
        self.axis0, self.centre0, self.scale = axis, centre, radius
        self.e1, self.e2 = perpendicular_basis(axis)
        # Columns, not an (N, 3) array: the residuals and the Jacobian are then plain vector
        # arithmetic (no BLAS call, no (N, 3) temporaries).
        self.cols = [(points[:, k].astype(np.float64) - centre[k]) / radius for k in range(3)]
        self._cache: tuple[bytes, tuple] | None = None

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        raw = self.axis0 + x[0] * self.e1 + x[1] * self.e2
        return raw / np.linalg.norm(raw), x[2] * self.e1 + x[3] * self.e2, float(x[4])

    def to_world(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        a, c, r = self.unpack(x)
        return self.centre0 + c * self.scale, a, r * self.scale

    def _radial(self, x: np.ndarray) -> tuple:
        """Axial coordinate t, radial vector w (3 columns) and its length at ``x`` (the last
        evaluation is kept: scipy asks for the Jacobian at the point it just evaluated)."""
        key = np.asarray(x, dtype=np.float64).tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        a, c, _ = self.unpack(x)
        v = [self.cols[k] - c[k] for k in range(3)]
        t = v[0] * a[0] + v[1] * a[1] + v[2] * a[2]
        w = [v[k] - t * a[k] for k in range(3)]
        dist = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
        self._cache = (key, (a, t, w, dist))
        return self._cache[1]

    def fun(self, x: np.ndarray) -> np.ndarray:
        return self._radial(x)[3] - float(x[4])

    def jac(self, x: np.ndarray) -> np.ndarray:
        a, t, w, dist = self._radial(x)
        inv = -1.0 / np.maximum(dist, 1e-12)
        norm = np.linalg.norm(self.axis0 + x[0] * self.e1 + x[1] * self.e2)
        out = np.empty((t.shape[0], 5))
        # d(dist)/d(centre offset along e_k) = -u . e_k, u = w / |w| the radial unit vector.
        for j, e in ((2, self.e1), (3, self.e2)):
            col = np.multiply(w[0], e[0], out=out[:, j])
            col += w[1] * e[1]
            col += w[2] * e[2]
            col *= inv
        # d(dist)/d(a) = -t u for a unit a, chained through the normalisation
        # a = normalise(a0 + x0 e1 + x1 e2): u . (e_k - (e_k . a) a) / norm = (u . e_k) / norm
        # since u is normal to a, so these columns are the two above times t / norm.
        scale = t / norm
        np.multiply(out[:, 2], scale, out=out[:, 0])
        np.multiply(out[:, 3], scale, out=out[:, 1])
        out[:, 4] = -1.0
        return out


_X0 = np.array([0.0, 0.0, 0.0, 0.0, 1.0])


def irls(points: np.ndarray, centre: np.ndarray, axis: np.ndarray, radius: float,
          f_scale: float, iterations: int = 6) -> tuple[np.ndarray, np.ndarray, float]:
    """A few Gauss-Newton steps with soft-L1 weights: cheap (5 x 5 solves) and good enough for
    the intermediate rounds; the final polish is :func:`refine`."""
    model = CylinderModel(points, centre, axis, radius)
    x = _X0.copy()
    f2 = (f_scale / radius) ** 2
    for _ in range(iterations):
        r = model.fun(x)
        j = model.jac(x)
        w = 1.0 / np.sqrt(1.0 + r * r / f2)
        jw = j * w[:, None]
        try:
            dx = np.linalg.solve(jw.T @ j, -(jw.T @ r))
        except np.linalg.LinAlgError:
            break
        x = x + dx
        # 1e-8 radii (0.1 nm on a 12.5 mm part): the steps shrink ~3x per iteration, and the
        # winner is polished by refine anyway.
        if np.abs(dx).max() < 1e-8:
            break
    return model.to_world(x)


def refine(points: np.ndarray, centre: np.ndarray, axis: np.ndarray, radius: float,
            f_scale: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Robust least squares (scipy, soft-L1 loss, analytic Jacobian) of a cylinder."""
    model = CylinderModel(points, centre, axis, radius)
    sol = least_squares(model.fun, _X0, jac=model.jac, loss="soft_l1",
                        f_scale=f_scale / radius, method="trf", x_scale="jac", max_nfev=30)
    return model.to_world(sol.x)

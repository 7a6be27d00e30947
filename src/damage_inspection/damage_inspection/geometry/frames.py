"""The part frame (docs/CONTRACT.md, Part frame): how ``z`` and the angle of a point are defined.

Every stage that speaks of "where on the part" (simulator ground truth, slicer, ranges, report)
goes through this module, so that the definition lives in one place.

- Axis direction: the cylinder axis, signed so that ``axis . (+z) >= 0``; if the axis is
  perpendicular to +z, signed so that ``axis . (+x) > 0``.
- Origin: the point on the axis at the lowest axial coordinate of the part's surface points.
- Angle 0: +x of the measurement frame projected onto the plane normal to the axis (+y instead
  when +x is within 10 degrees of the axis); angles grow right-handed about the axis, in
  ``[0, 2*pi)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Below this |cos| the axis counts as perpendicular to +z when choosing its sign.
_PERPENDICULAR_COS = 1e-9
#: +x within this angle of the axis is too close to define angle 0; +y is used instead.
_REFERENCE_MIN_ANGLE_RAD = np.deg2rad(10.0)
#: Points converted at a time by :meth:`PartFrame.to_cylindrical`.
_CHUNK = 1 << 16


def canonical_axis(direction: np.ndarray) -> np.ndarray:
    """Return the unit axis direction signed as the part frame requires.

    Parameters
    ----------
    direction : (3,) array_like
        Any non-zero vector along the axis.

    Returns
    -------
    (3,) float64 ndarray
        Unit vector with ``axis[2] >= 0`` (``axis[0] > 0`` when ``axis[2] == 0``).
    """
    axis = np.asarray(direction, dtype=np.float64).reshape(3)
    norm = float(np.linalg.norm(axis))
    if not np.isfinite(norm) or norm == 0.0:
        raise ValueError(f"axis direction must be a finite non-zero vector, got {axis}")
    axis = axis / norm
    if abs(axis[2]) > _PERPENDICULAR_COS:
        sign = np.sign(axis[2])
    elif abs(axis[0]) > _PERPENDICULAR_COS:
        sign = np.sign(axis[0])
    else:
        sign = np.sign(axis[1])
    return axis * sign


def angle_basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the orthonormal pair ``(e1, e2)`` spanning the plane normal to ``axis``.

    ``e1`` is angle 0 (+x projected, or +y when +x is within 10 degrees of the axis) and
    ``e2 = axis x e1`` is angle pi/2, so angles grow right-handed about the axis.
    """
    axis = canonical_axis(axis)
    reference = np.array([1.0, 0.0, 0.0])
    if np.arccos(min(1.0, abs(float(axis @ reference)))) < _REFERENCE_MIN_ANGLE_RAD:
        reference = np.array([0.0, 1.0, 0.0])
    e1 = reference - (reference @ axis) * axis
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    return e1, e2


@dataclass(frozen=True)
class PartFrame:
    """A cylinder's part frame in the measurement frame (metres).

    Attributes
    ----------
    origin : (3,) float64
        Point on the axis at z = 0.
    axis : (3,) float64
        Unit axis, signed per :func:`canonical_axis`.
    """

    origin: np.ndarray
    axis: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "origin", np.asarray(self.origin, dtype=np.float64).reshape(3))
        object.__setattr__(self, "axis", canonical_axis(self.axis))

    @property
    def basis(self) -> tuple[np.ndarray, np.ndarray]:
        """``(e1, e2)``: angle 0 and angle pi/2 directions."""
        return angle_basis(self.axis)

    def rotation(self) -> np.ndarray:
        """(3, 3) matrix whose rows are ``e1, e2, axis``: part = R @ (p - origin)."""
        e1, e2 = self.basis
        return np.stack([e1, e2, self.axis])

    def to_cylindrical(
        self, points: np.ndarray, dtype: type | None = np.float64, *, angle: bool = True,
    ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """Cylindrical coordinates of points in this frame.

        Parameters
        ----------
        points : (N, 3) array_like, metres, measurement frame
        dtype : float64, float32 or None
            Precision of the arithmetic and of the results; None: the points' own (float32
            stays float32, anything else is float64). A float32 cloud is only good to ~1e-8 m
            where it lies, and float32 arithmetic on coordinates relative to an origin on the
            part adds errors of the same order (a few nm for a part of a few cm; measured 5 nm
            on a 25 mm part) at less than half the time and memory of float64.
        angle : bool
            Also compute the angle (the slowest part, ``arctan2``); else ``None`` is returned
            in its place.

        Returns
        -------
        z : (N,) metres along the axis from the origin
        angle : (N,) radians in [0, 2*pi), or None
        rho : (N,) metres from the axis
        """
        pts = np.asarray(points)
        if dtype is None:
            dtype = np.float32 if pts.dtype == np.float32 else np.float64
        dt = np.dtype(dtype)
        if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise ValueError(f"dtype must be float32, float64 or None, got {dtype}")
        n = pts.shape[0]
        rot = self.rotation()
        # The origin rounded to the working precision; the rounding (a rigid shift of a few
        # nm in float32) is put back as a constant per output, so it does not bias z or rho.
        origin = self.origin.astype(dt)
        shift = rot @ (origin.astype(np.float64) - self.origin)
        coef = rot.astype(dt)
        z_out, rho_out = np.empty(n, dt), np.empty(n, dt)
        angle_out = np.empty(n, dt) if angle else None
        # In chunks, so the temporaries stay in cache; column by column instead of
        # ``(p - o) @ R.T``, whose multi-threaded BLAS call is 3-6x slower than this on a
        # loaded 2-core machine.
        for lo in range(0, n, _CHUNK):
            hi = min(n, lo + _CHUNK)
            _cylindrical_chunk(pts[lo:hi], origin, coef, shift, z_out[lo:hi], rho_out[lo:hi],
                               None if angle_out is None else angle_out[lo:hi])
        return z_out, angle_out, rho_out

    def from_cylindrical(
        self, z: np.ndarray, angle: np.ndarray, rho: np.ndarray
    ) -> np.ndarray:
        """Inverse of :meth:`to_cylindrical`: (N, 3) float64 points in the measurement frame."""
        z = np.asarray(z, dtype=np.float64)
        angle = np.asarray(angle, dtype=np.float64)
        rho = np.asarray(rho, dtype=np.float64)
        local = np.stack([rho * np.cos(angle), rho * np.sin(angle), z], axis=-1)
        return local @ self.rotation() + self.origin

    def rebased(self, points: np.ndarray) -> PartFrame:
        """The same axis with its origin moved to the lowest axial coordinate of ``points``."""
        z = (np.asarray(points, dtype=np.float64) - self.origin) @ self.axis
        if z.size == 0:
            raise ValueError("cannot place the part-frame origin: no points given")
        return PartFrame(self.origin + float(np.min(z)) * self.axis, self.axis)


def _cylindrical_chunk(pts: np.ndarray, origin: np.ndarray, coef: np.ndarray,
                       shift: np.ndarray, z: np.ndarray, rho: np.ndarray,
                       angle: np.ndarray | None) -> None:
    """One chunk of :meth:`PartFrame.to_cylindrical`, into ``z``, ``rho`` (and ``angle``).

    ``origin`` and ``coef`` (the rotation) are in the working precision (the outputs'
    dtype); ``shift`` (float64) is what rounding the origin to it moved each coordinate.
    """
    dt = z.dtype
    d = [pts[:, k].astype(dt) for k in range(3)]
    for k in range(3):
        d[k] -= origin[k]

    def combine(i: int, out: np.ndarray | None = None) -> np.ndarray:
        r = np.multiply(d[0], coef[i, 0], out=out)
        r += coef[i, 1] * d[1]
        r += coef[i, 2] * d[2]
        if shift[i] != 0.0:
            r += dt.type(shift[i])
        return r

    combine(2, z)
    x, y = combine(0), combine(1)
    # sqrt(x^2 + y^2), not np.hypot: hypot is not vectorised (half of this function's time)
    # and its overflow guard is moot at metre scale.
    np.multiply(x, x, out=rho)
    rho += y * y
    np.sqrt(rho, out=rho)
    if angle is not None:
        two_pi = dt.type(2.0 * np.pi)
        np.arctan2(y, x, out=angle)
        angle[angle < 0] += two_pi
        # arctan2 of a tiny negative y gives exactly 2*pi after the shift.
        angle[angle >= two_pi] = 0.0


def wrap_angle(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap radians into [0, 2*pi)."""
    wrapped = np.mod(angle, 2.0 * np.pi)
    return np.where(wrapped >= 2.0 * np.pi, 0.0, wrapped) if np.ndim(wrapped) else (
        0.0 if wrapped >= 2.0 * np.pi else float(wrapped)
    )

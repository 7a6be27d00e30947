"""Damage shapes as radial deviation fields ``d(z, angle)`` on a nominal cylinder.

Each shape lives on the lateral surface of a cylinder of radius ``R`` and is placed in the part
frame of :mod:`frames` (``z`` in metres from the bottom of the part, ``angle`` in radians).
``d < 0`` means material missing (a dent-kind damage), ``d > 0`` material in excess (bump kind);
the damaged surface is ``rho = R + d(z, angle)``.

Sizes are given on the unwrapped surface: an arc length ``s = R * (angle - angle_center)``
(wrapped to ``(-pi, pi]``) and an axial offset ``z - z_center``, both metres. Every shape knows its
exact support (the bounding box of the region where ``d != 0``, on the nominal surface) and its
deepest deviation; :meth:`DamageShape.truth` turns both into a :class:`report.DamageRange`.

Several shapes on one part combine by **largest magnitude**: at each point the deviation of
largest ``|d|`` wins (see :func:`combined_deviation`), so overlapping damages do not dig deeper
than the deepest of them, as when a second impact lands in an existing dent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from damage_inspection.core import report

#: Fine-grid resolution (cells per side) for the numerical area / volume of a damage.
_TRUTH_GRID = 512


def _wrap_pi(angle: np.ndarray) -> np.ndarray:
    """Wrap radians into [-pi, pi)."""
    return np.mod(angle + np.pi, 2.0 * np.pi) - np.pi


def _wrap_2pi(angle: float) -> float:
    wrapped = math.fmod(angle, 2.0 * math.pi)
    if wrapped < 0.0:
        wrapped += 2.0 * math.pi
    return 0.0 if wrapped >= 2.0 * math.pi else wrapped


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0 m, got {value}")
    return value


@dataclass(frozen=True)
class DamageShape:
    """Base class: a damage centred at ``(z_center, angle_center)`` in the part frame.

    Subclasses implement :meth:`_local_box` (the support in local unwrapped coordinates) and
    :meth:`_field` (the deviation at local coordinates). Coordinates are metres and radians.
    """

    z_center: float
    angle_center: float

    #: Shape name reported in ``DamageRange.shape``.
    name = "damage"

    # -- to override -------------------------------------------------------------------------
    def _local_box(self, radius: float) -> tuple[float, float, float, float]:
        """``(s_min, s_max, dz_min, dz_max)`` of the support, metres, local coordinates."""
        raise NotImplementedError

    def _field(self, s: np.ndarray, dz: np.ndarray, radius: float) -> np.ndarray:
        """Deviation (metres) at local arc offset ``s`` and axial offset ``dz``."""
        raise NotImplementedError

    def max_depth(self, radius: float) -> float:
        """Largest ``|d|`` of the field on a cylinder of ``radius``, metres (> 0)."""
        raise NotImplementedError

    @property
    def kind(self) -> int:
        """``report.DENT`` (material missing) or ``report.BUMP`` (material in excess)."""
        return report.DENT

    def _check_params(self, radius: float) -> None:
        """Shape-specific parameter checks (raise ValueError)."""

    # -- shared ------------------------------------------------------------------------------
    def validate(self, radius: float, length: float) -> None:
        """Refuse a shape that does not fit a cylinder of ``radius`` and ``length`` (metres).

        Raises
        ------
        ValueError
            Naming the parameter and why: support outside ``0 <= z <= length``, wider than the
            circumference, deeper than the radius, shape-specific impossibilities.
        """
        radius = _positive("radius", radius)
        length = _positive("length", length)
        for name in ("z_center", "angle_center"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"{self.name}: {name} must be finite, got {getattr(self, name)}")
        self._check_params(radius)
        if self.max_depth(radius) >= radius:
            raise ValueError(
                f"{self.name}: depth {self.max_depth(radius):.6g} m must be < the radius "
                f"{radius:.6g} m"
            )
        s_min, s_max, dz_min, dz_max = self._local_box(radius)
        z0, z1 = self.z_center + dz_min, self.z_center + dz_max
        # 1e-12 m of slack so that a damage touching an end face is accepted.
        if z0 < -1e-12 or z1 > length + 1e-12:
            raise ValueError(
                f"{self.name}: support z in [{z0:.6g}, {z1:.6g}] m lies outside the part "
                f"(0 <= z <= length = {length:.6g} m); move z_center or shrink it"
            )
        if (s_max - s_min) / radius >= 2.0 * np.pi or max(-s_min, s_max) / radius >= np.pi:
            raise ValueError(
                f"{self.name}: angular extent {(s_max - s_min) / radius:.6g} rad must stay "
                f"within half a turn either side of angle_center on radius {radius:.6g} m"
            )

    def support(self, radius: float) -> tuple[float, float, float, float]:
        """Exact support on the nominal surface.

        Returns
        -------
        z_start, z_end : float
            Metres along the axis, ``z_start < z_end``.
        angle_start, angle_end : float
            Radians in [0, 2*pi); ``angle_end < angle_start`` when the support wraps through 0.
        """
        s_min, s_max, dz_min, dz_max = self._local_box(radius)
        return (
            self.z_center + dz_min,
            self.z_center + dz_max,
            _wrap_2pi(self.angle_center + s_min / radius),
            _wrap_2pi(self.angle_center + s_max / radius),
        )

    def deviation(self, z: np.ndarray, angle: np.ndarray, radius: float) -> np.ndarray:
        """Radial deviation ``d(z, angle)`` in metres; 0 outside the support.

        Parameters
        ----------
        z : (N,) array_like, metres, part frame
        angle : (N,) array_like, radians (any range: wrapped here)
        radius : float, nominal radius, metres

        Returns
        -------
        (N,) float64 ndarray, metres, ``< 0`` where material is missing.
        """
        z = np.asarray(z, dtype=np.float64)
        angle = np.asarray(angle, dtype=np.float64)
        z, angle = np.broadcast_arrays(z, angle)
        s = _wrap_pi(angle - self.angle_center) * radius
        dz = z - self.z_center
        s_min, s_max, dz_min, dz_max = self._local_box(radius)
        inside = (s >= s_min) & (s <= s_max) & (dz >= dz_min) & (dz <= dz_max)
        out = np.zeros(z.shape, dtype=np.float64)
        if np.any(inside):
            out[inside] = self._field(s[inside], dz[inside], radius)
        return out

    def truth(
        self, radius: float, damage_id: int = 0, slice_pitch: float = 5e-5,
        slice_count: int | None = None,
    ) -> report.DamageRange:
        """Ground-truth :class:`report.DamageRange` of this shape.

        ``area`` (m^2, on the nominal surface where ``d != 0``), ``volume`` (m^3, material to
        add back or remove, annulus between ``R`` and ``R + d``) and ``mean_depth`` (mean ``|d|``
        where ``d != 0``) come from a 512 x 512 midpoint grid over the support; ``max_depth`` is
        exact. ``slice_start``/``slice_end`` are the first and last (inclusive) slices of pitch
        ``slice_pitch`` that the z support overlaps.
        """
        z0, z1, a0, a1 = self.support(radius)
        s_min, s_max, dz_min, dz_max = self._local_box(radius)
        ds = (s_max - s_min) / _TRUTH_GRID
        ddz = (dz_max - dz_min) / _TRUTH_GRID
        s = s_min + (np.arange(_TRUTH_GRID) + 0.5) * ds
        dz = dz_min + (np.arange(_TRUTH_GRID) + 0.5) * ddz
        ss, zz = np.meshgrid(s, dz, indexing="ij")
        d = self._field(ss.ravel(), zz.ravel(), radius)
        nonzero = d != 0.0
        cell = ds * ddz
        area = float(np.count_nonzero(nonzero) * cell)
        # Annulus between R and R + d per unit angle is |d| (R + d / 2); per unit arc, / R.
        volume = float(np.sum(np.abs(d) * (radius + 0.5 * d)) * cell / radius)
        mean_depth = float(np.mean(np.abs(d[nonzero]))) if np.any(nonzero) else 0.0
        slice_start = max(0, int(math.floor(z0 / slice_pitch + 1e-9)))
        slice_end = max(slice_start, int(math.ceil(z1 / slice_pitch - 1e-9)) - 1)
        if slice_count is not None:
            slice_end = min(slice_end, slice_count - 1)
            slice_start = min(slice_start, slice_end)
        return report.DamageRange(
            id=int(damage_id), kind=self.kind, z_start=z0, z_end=z1, angle_start=a0,
            angle_end=a1, max_depth=self.max_depth(radius), mean_depth=mean_depth, area=area,
            volume=volume, slice_start=slice_start, slice_end=slice_end, confidence=1.0,
            shape=self.name,
        )


# -- dents and bumps -------------------------------------------------------------------------


@dataclass(frozen=True)
class Dent(DamageShape):
    """Ellipsoidal indentation: a sphere pressed ``depth`` into the surface, stretched so that
    its footprint is an ellipse ``width`` (arc length) by ``height`` (axial), metres.

    Profile at normalised footprint radius ``q`` (0 centre, 1 rim), with ``a = width / 2`` and
    the sphere radius ``rs = (a^2 + depth^2) / (2 depth)``:
    ``d = -(sqrt(rs^2 - (a q)^2) - (rs - depth))``, zero at the rim, ``-depth`` at the centre.
    """

    width: float = 2e-3
    height: float = 2e-3
    depth: float = 2e-4

    name = "dent"
    _sign = -1.0

    def _check_params(self, radius: float) -> None:
        _positive(f"{self.name}: width", self.width)
        _positive(f"{self.name}: height", self.height)
        _positive(f"{self.name}: depth", self.depth)

    def max_depth(self, radius: float) -> float:
        return float(self.depth)

    @property
    def kind(self) -> int:
        return report.DENT if self._sign < 0 else report.BUMP

    def _local_box(self, radius: float) -> tuple[float, float, float, float]:
        a, b = 0.5 * self.width, 0.5 * self.height
        return -a, a, -b, b

    def _field(self, s: np.ndarray, dz: np.ndarray, radius: float) -> np.ndarray:
        a, b, h = 0.5 * self.width, 0.5 * self.height, self.depth
        q2 = (s / a) ** 2 + (dz / b) ** 2
        rs = (a * a + h * h) / (2.0 * h)
        cap = np.sqrt(np.maximum(rs * rs - q2 * a * a, 0.0)) - (rs - h)
        return np.where(q2 < 1.0, self._sign * np.maximum(cap, 0.0), 0.0)


@dataclass(frozen=True)
class Bump(Dent):
    """Convex cap (deposit, wart, burr): the :class:`Dent` profile with ``d > 0``;
    ``depth`` is the cap height."""

    name = "bump"
    _sign = 1.0


# -- gouges, grooves, scratches --------------------------------------------------------------


@dataclass(frozen=True)
class Gouge(DamageShape):
    """Elongated channel (gouge / groove) along a direction on the unwrapped surface.

    The channel is a capsule: every point within ``width / 2`` of a centre segment of
    ``length`` metres through ``(z_center, angle_center)``; ``direction`` is the segment's angle
    on the unwrapped surface (0 = around the circumference, pi/2 = along the axis). The cross
    section at distance ``e`` from the segment is ``"U"`` (``d = -depth sqrt(1 - (2e/w)^2)``)
    or ``"V"`` (``d = -depth (1 - 2e/w)``); the ends are rounded the same way.
    """

    length: float = 8e-3
    width: float = 1e-3
    depth: float = 2e-4
    direction: float = 0.0
    profile: str = "U"

    name = "gouge"

    def _check_params(self, radius: float) -> None:
        _positive(f"{self.name}: length", self.length)
        _positive(f"{self.name}: width", self.width)
        _positive(f"{self.name}: depth", self.depth)
        if not np.isfinite(self.direction):
            raise ValueError(f"{self.name}: direction must be finite, got {self.direction}")
        if self.profile not in ("U", "V"):
            raise ValueError(f"{self.name}: profile must be 'U' or 'V', got {self.profile!r}")

    def max_depth(self, radius: float) -> float:
        return float(self.depth)

    def _local_box(self, radius: float) -> tuple[float, float, float, float]:
        half = 0.5 * self.length
        hs = half * abs(math.cos(self.direction)) + 0.5 * self.width
        hz = half * abs(math.sin(self.direction)) + 0.5 * self.width
        return -hs, hs, -hz, hz

    def _field(self, s: np.ndarray, dz: np.ndarray, radius: float) -> np.ndarray:
        c, sn = math.cos(self.direction), math.sin(self.direction)
        along = s * c + dz * sn
        across = -s * sn + dz * c
        beyond = np.maximum(np.abs(along) - 0.5 * self.length, 0.0)
        e = np.hypot(beyond, across) / (0.5 * self.width)
        inside = e < 1.0
        if self.profile == "U":
            prof = np.sqrt(np.maximum(1.0 - e * e, 0.0))
        else:
            prof = 1.0 - e
        return np.where(inside, -self.depth * prof, 0.0)


@dataclass(frozen=True)
class Scratch(Gouge):
    """Narrow, shallow, long V-groove in any direction (defaults: 12 mm x 0.15 mm x 20 um)."""

    length: float = 12e-3
    width: float = 1.5e-4
    depth: float = 2e-5
    profile: str = "V"

    name = "scratch"


# -- flat (chord cut) ------------------------------------------------------------------------


@dataclass(frozen=True)
class Flat(DamageShape):
    """Chord cut, the thesis's ordered-data damage: material beyond a plane at ``distance``
    metres from the axis (normal at ``angle_center``) is removed for ``|z - z_center| <=
    height / 2``, so there ``rho = distance / cos(angle - angle_center)``.
    """

    height: float = 1e-3
    distance: float = 4e-3

    name = "flat"

    def _check_params(self, radius: float) -> None:
        _positive(f"{self.name}: height", self.height)
        if not np.isfinite(self.distance) or not 0.0 < self.distance < radius:
            raise ValueError(
                f"{self.name}: plane distance must be in (0, radius = {radius:.6g}) m, got "
                f"{self.distance}"
            )

    def max_depth(self, radius: float) -> float:
        return float(radius - self.distance)

    def _local_box(self, radius: float) -> tuple[float, float, float, float]:
        half = math.acos(min(self.distance / radius, 1.0)) * radius
        return -half, half, -0.5 * self.height, 0.5 * self.height

    def _field(self, s: np.ndarray, dz: np.ndarray, radius: float) -> np.ndarray:
        dtheta = s / radius
        half = math.acos(min(self.distance / radius, 1.0))
        inside = np.abs(dtheta) < half
        cut = self.distance / np.cos(np.where(inside, dtheta, 0.0)) - radius
        return np.where(inside, np.minimum(cut, 0.0), 0.0)


# -- pit cluster -----------------------------------------------------------------------------


@dataclass(frozen=True)
class PitCluster(DamageShape):
    """Several small spherical pits scattered (seeded) over a ``width`` x ``height`` patch.

    ``count`` pits with footprint diameters uniform in ``pit_diameter`` and depths uniform in
    ``pit_depth`` (metres), each footprint inside the patch; where pits overlap the deeper one
    wins. The support is the bounding box of the pits actually drawn, not of the patch.
    """

    width: float = 3e-3
    height: float = 3e-3
    count: int = 8
    pit_diameter: tuple[float, float] = (2e-4, 5e-4)
    pit_depth: tuple[float, float] = (3e-5, 1e-4)
    seed: int = 0

    name = "pit_cluster"

    def _check_params(self, radius: float) -> None:
        _positive(f"{self.name}: width", self.width)
        _positive(f"{self.name}: height", self.height)
        if int(self.count) < 1:
            raise ValueError(f"{self.name}: count must be >= 1, got {self.count}")
        lo, hi = self.pit_diameter
        if not 0.0 < lo <= hi or hi > min(self.width, self.height):
            raise ValueError(
                f"{self.name}: pit_diameter must satisfy 0 < lo <= hi <= min(width, height), "
                f"got {self.pit_diameter}"
            )
        lo, hi = self.pit_depth
        if not 0.0 < lo <= hi:
            raise ValueError(f"{self.name}: pit_depth must satisfy 0 < lo <= hi, got "
                             f"{self.pit_depth}")

    def pits(self) -> np.ndarray:
        """(count, 4) float64: local ``s``, ``dz``, footprint radius, depth of each pit."""
        rng = np.random.default_rng(self.seed)
        n = int(self.count)
        radius = 0.5 * rng.uniform(*self.pit_diameter, size=n)
        depth = rng.uniform(*self.pit_depth, size=n)
        s = rng.uniform(-0.5 * self.width + radius, 0.5 * self.width - radius)
        dz = rng.uniform(-0.5 * self.height + radius, 0.5 * self.height - radius)
        return np.stack([s, dz, radius, depth], axis=1)

    def max_depth(self, radius: float) -> float:
        return float(np.max(self.pits()[:, 3]))

    def _local_box(self, radius: float) -> tuple[float, float, float, float]:
        p = self.pits()
        return (float(np.min(p[:, 0] - p[:, 2])), float(np.max(p[:, 0] + p[:, 2])),
                float(np.min(p[:, 1] - p[:, 2])), float(np.max(p[:, 1] + p[:, 2])))

    def _field(self, s: np.ndarray, dz: np.ndarray, radius: float) -> np.ndarray:
        out = np.zeros(s.shape, dtype=np.float64)
        # A loop over the few pits, each vectorised over all points.
        for ps, pz, pr, ph in self.pits():
            d = Dent(0.0, 0.0, 2.0 * pr, 2.0 * pr, ph)._field(s - ps, dz - pz, radius)
            out = np.minimum(out, d)
        return out


# -- factory and combination -----------------------------------------------------------------

SHAPES: dict[str, type[DamageShape]] = {
    "dent": Dent, "bump": Bump, "gouge": Gouge, "groove": Gouge, "scratch": Scratch,
    "flat": Flat, "pit_cluster": PitCluster, "pits": PitCluster,
}


def make_damage(kind: str, **params: object) -> DamageShape:
    """Build a damage shape by name: ``dent``, ``bump``, ``gouge``/``groove``, ``scratch``,
    ``flat``, ``pit_cluster``/``pits``; ``params`` are the dataclass fields (metres, radians)."""
    try:
        cls = SHAPES[kind]
    except KeyError:
        raise ValueError(f"kind must be one of {sorted(SHAPES)}, got {kind!r}") from None
    return cls(**params)  # type: ignore[arg-type]


def combined_deviation(
    shapes: list[DamageShape] | tuple[DamageShape, ...], z: np.ndarray, angle: np.ndarray,
    radius: float,
) -> np.ndarray:
    """Deviation of several shapes together: the one of largest ``|d|`` wins at each point.

    Returns (N,) float64 metres (zeros when ``shapes`` is empty).
    """
    z = np.asarray(z, dtype=np.float64)
    out = np.zeros(np.broadcast_shapes(z.shape, np.shape(angle)), dtype=np.float64)
    for shape in shapes:
        d = shape.deviation(z, angle, radius)
        out = np.where(np.abs(d) > np.abs(out), d, out)
    return out

"""The thesis's own two data sets: the random cylinder (6.2.1 / 6.2.3) and the ordered grid
(Appendix G), as :class:`specs.SimulatedScan`."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from damage_inspection.geometry.frames import PartFrame
from damage_inspection.sim.damage_shapes import DamageShape, Flat
from damage_inspection.sim.specs import (
    CAP,
    SURFACE,
    PartSpec,
    SimulatedScan,
    check_positive,
    check_range,
    make_rng,
    truth_report,
)

# -- the thesis's two data sets --------------------------------------------------------------


def _placed(frame_pose: tuple[np.ndarray, np.ndarray] | None) -> PartFrame:
    if frame_pose is None:
        return PartFrame(np.zeros(3), np.array([0.0, 0.0, 1.0]))
    rot, trans = frame_pose
    rot = np.asarray(rot, dtype=np.float64)
    if rot.shape != (3, 3) or rot[2, 2] <= 1e-9:
        raise ValueError("pose rotation must be (3, 3) with its axis column's z component > 0")
    return PartFrame(np.asarray(trans, dtype=np.float64), rot[:, 2])


def _rings(frame: PartFrame, z: np.ndarray, angle: np.ndarray, rho: np.ndarray,
           ring: np.ndarray, labels: np.ndarray, part: PartSpec, source: str,
           warnings: list[str] | None = None) -> SimulatedScan:
    """Group points into pseudo-lines by ``ring`` (points already in order within a ring)."""
    pts = frame.from_cylindrical(z, angle, rho)
    order = np.argsort(ring, kind="stable")
    pts, labels, ring = pts[order], labels[order], ring[order]
    uniq, starts = np.unique(ring, return_index=True)
    lines = np.split(pts.astype(np.float32), starts[1:])
    labs = np.split(labels.astype(np.uint8), starts[1:])
    n_lines = len(lines)
    truth = truth_report(part, frame, "thesis", source, int(np.count_nonzero(labels == SURFACE)),
                   pts.shape[0], warnings)
    return SimulatedScan(
        lines=lines, line_stamps_ns=np.arange(n_lines, dtype=np.int64) * 10_000_000,
        labels=labs, line_pass=np.zeros(n_lines, dtype=np.int32),
        scanner_origins=np.full((n_lines, 3), np.nan), frame=frame, table_plane=None,
        truth=truth, part=part,
    )


@dataclass(frozen=True)
class ThesisRandomDent(DamageShape):
    """The damage of the thesis's ``damaged_cylinder_pc`` (Appendix G), as a field.

    Over ``angle_start..angle_end`` (radians) and ``|z - z_center| <= half_height``:
    ``d = -level (ca + u cz)`` with ``ca = sin(pi (angle - angle_start) / span)`` and
    ``cz = sin(pi (z - z_center + half_height) / (2 half_height))`` (the code's cosines of
    ``reset_value``-mapped coordinates, read as running over -90..90 degrees) and ``u`` the
    code's per-point ``rand``: here ``u = 1`` in :meth:`deviation` (the deepest case) and drawn per
    point by :func:`simulate_random_cylinder`. So the deepest deviation is ``2 level``.
    """

    angle_span: float = math.pi / 2
    half_height: float = 1e-3
    level: float = 5e-4

    name = "thesis_random"

    def _check_params(self, radius: float) -> None:
        if not 0.0 < self.angle_span < 2.0 * math.pi:
            raise ValueError(f"damage angle span must be in (0, 2 pi) rad, got "
                             f"{self.angle_span}")
        if not self.half_height > 0:
            raise ValueError(f"damage half height must be > 0 m, got {self.half_height}")
        if not self.level > 0:
            raise ValueError(f"damage level must be > 0 m, got {self.level}")

    def max_depth(self, radius: float) -> float:
        return 2.0 * float(self.level)

    def _local_box(self, radius: float) -> tuple[float, float, float, float]:
        h = 0.5 * self.angle_span * radius
        return -h, h, -self.half_height, self.half_height

    def profile(self, s: np.ndarray, dz: np.ndarray, radius: float, u: np.ndarray | float,
                ) -> np.ndarray:
        ta = (s / radius + 0.5 * self.angle_span) / self.angle_span
        tz = (dz + self.half_height) / (2.0 * self.half_height)
        ca = np.sin(np.pi * np.clip(ta, 0.0, 1.0))
        cz = np.sin(np.pi * np.clip(tz, 0.0, 1.0))
        return -self.level * (ca + u * cz)

    def _field(self, s: np.ndarray, dz: np.ndarray, radius: float) -> np.ndarray:
        return self.profile(s, dz, radius, 1.0)

    def validate(self, radius: float, length: float) -> None:
        # The half-turn rule of the base class does not apply: the thesis allows any span.
        self._check_params(radius)
        if self.max_depth(radius) >= radius:
            raise ValueError(f"damage level {self.level} m: 2 x level must be < the radius "
                             f"{radius} m")
        z0, z1 = self.z_center - self.half_height, self.z_center + self.half_height
        if z0 < -1e-12 or z1 > length + 1e-12:
            raise ValueError(f"damage z {self.z_center} m +/- {self.half_height} m lies outside "
                             f"the part (0..{length} m)")


def simulate_random_cylinder(
    height: float = 10e-3, radius: float = 5e-3, n_points: int | None = None,
    point_spacing: float | None = None, density: float = 1e-5,
    damage_angles: tuple[float, float] | None = (0.0, math.pi / 2), damage_z: float = 1.5e-3,
    damage_level: float = 5e-4, damage_half_height: float | None = None, chaos: bool = True,
    noise_sigma: float = 0.0, resolution: float = 1e-4,
    pose: tuple[np.ndarray, np.ndarray] | None = None,
    rng: np.random.Generator | int | None = None,
) -> SimulatedScan:
    """The thesis's randomly distributed damaged cylinder (6.2.1, 6.2.3; ``damaged_cylinder_pc``).

    Points are uniform on the side wall (no end faces, no table, no occlusion), as in the
    thesis's code. Their number is ``n_points``, or the side area over ``point_spacing**2``, or
    ``floor(1 / density)`` (the code's rule: 1e-5 gives 100,000). The damage spans
    ``damage_angles`` (radians, start and end) and ``damage_z +/- damage_half_height`` (default
    ``radius / 5``, the code's ``d2``) with depth ``level (ca + u cz)`` (see
    :class:`ThesisRandomDent`; ``chaos=False`` sets ``u = 0``). ``damage_angles=None`` gives an
    undamaged cylinder. Points are grouped into pseudo-lines (rings) of ``resolution`` metres
    in z, ordered by angle. Defaults: height 10 mm, radius 5 mm, 0..90 degrees, z 1.5 mm,
    level 0.5 mm.
    """
    height = check_positive("height", height)
    radius = check_positive("radius", radius)
    resolution = check_positive("resolution", resolution)
    check_range("noise_sigma", noise_sigma, 0.0, 1e-2, "m")
    if n_points is None:
        if point_spacing is not None:
            point_spacing = check_positive("point_spacing", point_spacing)
            n_points = int(round(2 * math.pi * radius * height / point_spacing**2))
        else:
            check_range("density", density, 1e-9, 1.0)
            n_points = int(math.floor(1.0 / density + 1e-6))  # 1 / 1e-5 is 99999.99...
    if int(n_points) < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    rng = make_rng(rng)
    n = int(n_points)
    angle = rng.random(n) * 2.0 * math.pi
    z = rng.random(n) * height
    damages: list[DamageShape] = []
    rho = np.full(n, radius)
    if damage_angles is not None:
        a0, a1 = (float(v) for v in damage_angles)
        span = a1 - a0
        if not 0.0 < span < 2.0 * math.pi:
            raise ValueError(f"damage_angles must satisfy 0 < end - start < 2 pi, got "
                             f"{damage_angles}")
        hh = radius / 5.0 if damage_half_height is None else float(damage_half_height)
        shape = ThesisRandomDent(float(damage_z), (a0 + 0.5 * span) % (2 * math.pi),
                                 angle_span=span, half_height=hh, level=float(damage_level))
        damages = [shape]
        s = ((angle - shape.angle_center + math.pi) % (2 * math.pi) - math.pi) * radius
        dz = z - damage_z
        inside = (np.abs(s) <= 0.5 * span * radius) & (np.abs(dz) <= hh)
        u = rng.random(n) if chaos else np.zeros(n)
        rho[inside] += shape.profile(s[inside], dz[inside], radius, u[inside])
    part = PartSpec(radius, height, damages, top_cap=False)
    if noise_sigma > 0:
        rho = rho + rng.normal(0.0, noise_sigma, n)
    ring = np.floor(z / resolution).astype(np.int64)
    order = np.lexsort((angle, ring))
    frame = _placed(pose)
    labels = np.full(n, SURFACE, dtype=np.uint8)
    return _rings(frame, z[order], angle[order], rho[order], ring[order], labels[order], part,
                  "simulate_random_cylinder")


def simulate_ordered_grid(
    radius: float = 5e-3, height: float = 10e-3, points_per_ring: int = 1000,
    ring_pitch: float = 1e-4, flats: Sequence[tuple[float, float, float]] | None = None,
    caps: bool = True, literal: bool = False,
    pose: tuple[np.ndarray, np.ndarray] | None = None,
) -> SimulatedScan:
    """The thesis's ordered point cloud (Appendix G, ``pointcloudcylinder``).

    Rings of ``points_per_ring`` points every ``ring_pitch`` from z = 0 to ``height``, then (if
    ``caps``) the bottom and top end faces as rings every ``ring_pitch`` in radius. Each flat
    ``(y_cut, z_low, z_high)`` (metres) moves the points with ``y > y_cut`` and
    ``z_low < z < z_high`` to ``y = y_cut`` (x kept), as the code does: a chord cut with its
    plane normal at angle 90 degrees. Default flats: (3.4, 4.6, 5.6) mm and (4.8, 9, 9.78) mm.

    ``literal=True`` reproduces the printed code exactly: rings of ``points_per_ring + 1``
    points (``0:theta:2*pi`` repeats angle 0 at 2 pi) and the second cut writes column 3, so the
    points with ``y > 4.8`` and ``9 < z < 9.78`` mm move to ``z = 4.8`` mm. The truth is the
    intended flats either way. Lines are the rings, in the code's order. Ring heights are
    exact multiples of ``ring_pitch`` (rounded to 1e-12 m), so the code's strict comparisons
    leave the rings at exactly 4.6 and 5.6 mm uncut, as the thesis text reads; MATLAB's own
    ``0:0.1:10`` may differ by one rounding unit there.
    """
    radius = check_positive("radius", radius)
    height = check_positive("height", height)
    ring_pitch = check_positive("ring_pitch", ring_pitch)
    if int(points_per_ring) < 3:
        raise ValueError(f"points_per_ring must be >= 3, got {points_per_ring}")
    if flats is None:
        flats = [(3.4e-3, 4.6e-3, 5.6e-3), (4.8e-3, 9.0e-3, 9.78e-3)]
    shapes: list[DamageShape] = []
    for i, (y_cut, z_lo, z_hi) in enumerate(flats):
        if not z_lo < z_hi:
            raise ValueError(f"flats[{i}]: z_low must be < z_high, got {z_lo}, {z_hi}")
        shapes.append(Flat(0.5 * (z_lo + z_hi), math.pi / 2, height=z_hi - z_lo,
                           distance=float(y_cut)))
    part = PartSpec(radius, height, shapes, top_cap=caps)
    # Work in units of the pitch-free grid, then round, so that the strict comparisons of the
    # code are not decided by floating-point noise in k * pitch.
    n_ring = int(round(height / ring_pitch))
    z_levels = np.round(np.arange(n_ring + 1) * ring_pitch, 12)
    n_ang = int(points_per_ring) + (1 if literal else 0)
    ang = np.arange(n_ang) * (2 * math.pi / int(points_per_ring))
    zz = np.repeat(z_levels, n_ang)
    aa = np.tile(ang, z_levels.size)
    rr = np.full(zz.size, radius)
    ring = np.repeat(np.arange(z_levels.size), n_ang)
    lab = [np.full(zz.size, SURFACE, dtype=np.uint8)]
    zs, as_, rs, rings = [zz], [aa], [rr], [ring]
    if caps:
        n_cap = int(round(radius / ring_pitch))
        radii = np.round(np.arange(1, n_cap + 1) * ring_pitch, 12)
        for level, base in ((0.0, z_levels.size), (height, z_levels.size + n_cap)):
            zs.append(np.full(radii.size * n_ang, level))
            as_.append(np.tile(ang, radii.size))
            rs.append(np.repeat(radii, n_ang))
            rings.append(base + np.repeat(np.arange(n_cap), n_ang))
            lab.append(np.full(radii.size * n_ang, CAP, dtype=np.uint8))
    z = np.concatenate(zs)
    a = np.concatenate(as_)
    r = np.concatenate(rs)
    ring = np.concatenate(rings)
    labels = np.concatenate(lab)
    x, y = r * np.cos(a), r * np.sin(a)
    warnings: list[str] = []
    for i, (y_cut, z_lo, z_hi) in enumerate(flats):
        cut = (y > y_cut) & (z > z_lo) & (z < z_hi)
        if literal and i == 1:
            z = np.where(cut, y_cut, z)
            warnings.append("literal Appendix G code: the second cut sets z (not y) to "
                            f"{y_cut * 1e3:g} mm")
        else:
            y = np.where(cut, y_cut, y)
    rho = np.hypot(x, y)
    angle = np.mod(np.arctan2(y, x), 2 * math.pi)
    frame = _placed(pose)
    return _rings(frame, z, angle, rho, ring, labels, part, "simulate_ordered_grid", warnings)

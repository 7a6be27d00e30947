"""A ROS-free simulator of an AACMM laser-line scanner sweeping a damaged cylinder on a table.

Geometry (part-local frame = the true part frame of :mod:`frames`: ``x`` = angle 0, ``z`` =
axis, origin at the bottom of the part on its axis): a solid cylinder of ``radius`` and
``length`` standing on a table (the plane ``z = 0``), its lateral surface displaced radially by
the damage shapes of :mod:`damage_shapes`, its top end face flat. The whole setup is placed in
the measurement frame by a rigid pose whose axis is not aligned with any frame axis.

Scanner (Hexagon RS4, thesis Appendix C, :class:`ScannerSpec`): each laser line is a fan of rays
from the scanner position in the laser plane. A ray is intersected analytically with the nominal
cylinder (side, top face) and then corrected along the ray for the radial deviation (secant
iterations on ``rho(t) - R - d(z(t), angle(t)) = 0``); only the first hit counts, so only
surfaces facing the scanner are seen; rays missing the part hit the table (within a margin
around the part) or nothing; hits outside the stand-off window or at grazing incidence are lost.

Artefacts (:class:`ScanSpec`): several overlapping passes from different azimuths / elevations,
a hand-held path (smooth jitter of position and tilt, uneven line spacing), noise along the
viewing ray, dropouts (missing runs of points along a line), isolated outliers and outlier
clusters (ghost returns displaced along their rays), exact duplicated points, repeated lines
where the operator pauses, and a small rigid registration offset per pass plus a slow per-line
drift, as a real arm has.

The thesis's own two data sets are :func:`simulate_random_cylinder` (6.2.1 / 6.2.3) and
:func:`simulate_ordered_grid` (Appendix G). All three return a :class:`SimulatedScan`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from damage_inspection.core import report
from damage_inspection.geometry.frames import PartFrame, canonical_axis
from damage_inspection.sim.damage_shapes import DamageShape, Flat, combined_deviation

#: Per-point labels (``SimulatedScan.labels``).
SURFACE = 0  # lateral surface of the part (damaged or not)
CAP = 1  # top end face
TABLE = 2  # the table the part stands on
OUTLIER = 3  # floating points off every surface (isolated or in clusters)
DUPLICATE = 4  # exact duplicates and points of repeated lines (operator pauses)
LABEL_NAMES = {SURFACE: "surface", CAP: "cap", TABLE: "table", OUTLIER: "outlier",
               DUPLICATE: "duplicate"}

_SLICE_PITCH = 5e-5
#: Rays computed per chunk (memory / speed balance).
_CHUNK_RAYS = 1 << 18
#: A ray's corrected hit must satisfy |rho - R - d| below this, else it is lost (no return).
_HIT_TOL = 1e-8
_SECANT_STEPS = 6
#: Samples along each damaged ray checking that its hit is the first one.
_FIRST_HIT_SAMPLES = 12


def _rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _check_positive(name: str, value: float, unit: str = "m") -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0 {unit}, got {value}")
    return value


def _check_range(name: str, value: float, lo: float, hi: float, unit: str = "") -> float:
    value = float(value)
    if not np.isfinite(value) or not lo <= value <= hi:
        raise ValueError(f"{name} must be in [{lo}, {hi}] {unit}, got {value}".rstrip())
    return value


# -- specifications --------------------------------------------------------------------------


@dataclass
class PartSpec:
    """A cylinder of ``radius`` and ``length`` (metres) with damages on its lateral surface.

    ``damages`` are :mod:`damage_shapes` shapes placed in the part frame; they combine by largest
    magnitude. Impossible combinations raise ValueError at construction.
    """

    radius: float
    length: float
    damages: Sequence[DamageShape] = ()
    #: The top end face is scanned too (a real part has one); the bottom one sits on the table.
    top_cap: bool = True

    def __post_init__(self) -> None:
        self.radius = _check_positive("radius", self.radius)
        self.length = _check_positive("length", self.length)
        self.damages = tuple(self.damages)
        for i, shape in enumerate(self.damages):
            if not isinstance(shape, DamageShape):
                raise ValueError(f"damages[{i}] must be a DamageShape, got {type(shape)}")
            shape.validate(self.radius, self.length)

    def deviation(self, z: np.ndarray, angle: np.ndarray) -> np.ndarray:
        """Combined radial deviation (metres) at part-frame ``z`` (m) and ``angle`` (rad)."""
        return combined_deviation(self.damages, z, angle, self.radius)

    def max_extent(self) -> tuple[float, float]:
        """Largest outward and inward deviation magnitudes, metres."""
        out = max([s.max_depth(self.radius) for s in self.damages if s.kind == report.BUMP],
                  default=0.0)
        inward = max([s.max_depth(self.radius) for s in self.damages if s.kind == report.DENT],
                     default=0.0)
        return out, inward


@dataclass
class ScannerSpec:
    """Laser-line scanner and arm, defaults from the Hexagon RS4 (thesis Appendix C)."""

    point_rate: float = 752_000.0  # points/s
    max_points_per_line: int = 7520
    max_line_rate: float = 100.0  # lines/s
    line_width: float = 0.115  # m, at the mid stand-off
    standoff: float = 0.165  # m
    standoff_range: float = 0.050  # m, either side
    accuracy_2sigma: float = 28e-6  # m
    min_point_spacing: float = 11e-6  # m
    arm_volumetric_error: float = 40e-6  # m
    #: Returns at incidence beyond this (radians from the surface normal) are lost.
    max_incidence: float = math.radians(80.0)

    def __post_init__(self) -> None:
        for name in ("point_rate", "max_line_rate", "line_width", "standoff", "standoff_range",
                     "min_point_spacing"):
            _check_positive(name, getattr(self, name), "")
        if int(self.max_points_per_line) < 2:
            raise ValueError(f"max_points_per_line must be >= 2, got {self.max_points_per_line}")
        if self.standoff_range >= self.standoff:
            raise ValueError(f"standoff_range must be < standoff ({self.standoff} m), got "
                             f"{self.standoff_range}")
        for name in ("accuracy_2sigma", "arm_volumetric_error"):
            _check_range(name, getattr(self, name), 0.0, 1e-2, "m")
        _check_range("max_incidence", self.max_incidence, 0.0, math.pi / 2, "rad")

    @property
    def fan_half_angle(self) -> float:
        """Half opening angle of the laser fan, radians."""
        return math.atan(0.5 * self.line_width / self.standoff)


@dataclass
class ScanSpec:
    """How the part is scanned: passes, density, pose and artefacts (metres, radians).

    Density: ``points_per_line`` rays over the full fan (<= the scanner's maximum) and
    ``line_spacing`` between laser planes, or ``target_points`` (total points, approximate:
    the simulator measures the hit rate on a coarse pilot scan and chooses both so that the
    spacing is about equal along and across the lines).

    Pose: ``pose_rotation`` (3, 3) whose third column is the part axis in the measurement frame
    (its rotation about the axis does not matter: angles are those of :mod:`frames`) and
    ``pose_translation`` (3,) the bottom centre of the part; both None draws a random pose with
    the axis tilted 5-40 degrees from +z.

    ``noise_sigma`` is the 1-sigma noise along the viewing ray (None: half the scanner's 2-sigma
    accuracy, 14 um for the RS4; 0: off). :meth:`ideal` gives a scan without any artefact.
    """

    passes: int = 4
    azimuths: Sequence[float] | None = None
    elevations: Sequence[float] | None = None
    points_per_line: int = 1500
    line_spacing: float = 2e-4
    target_points: int | None = None
    noise_sigma: float | None = None
    registration_sigma: float | None = None  # per-axis, m; None: arm volumetric error / 2
    line_drift: float = 4e-6  # m, slow per-line arm drift (1 sigma)
    path_jitter: float = 3e-4  # m, hand-held position wobble (1 sigma)
    tilt_jitter: float = math.radians(0.7)  # rad, hand-held tilt wobble (1 sigma)
    spacing_jitter: float = 0.2  # relative unevenness of the line spacing
    dropout_rate: float = 0.05  # expected dropout runs per line
    dropout_length: float = 30.0  # mean run length, rays
    outlier_fraction: float = 2e-4  # isolated outliers per returned point
    outlier_clusters: float = 2.0  # expected clusters per scan
    duplicate_fraction: float = 1e-3  # exact duplicated points per returned point
    pause_probability: float = 0.3  # chance that a pass has an operator pause
    #: Angle of the laser line to the part's circumference, radians: 0 lays the line across
    #: the axis (the sweep runs along it), pi/2 along the axis (the sweep runs around it).
    line_angle: float = 0.0
    table: bool = True
    table_margin: float = 8e-3  # m of table seen around the part
    pose_rotation: np.ndarray | None = None
    pose_translation: np.ndarray | None = None
    scan_id: str = "sim"

    @classmethod
    def ideal(cls, **overrides: object) -> ScanSpec:
        """No noise, jitter, registration error, dropouts, outliers, duplicates or pauses."""
        clean: dict[str, object] = dict(
            noise_sigma=0.0, registration_sigma=0.0, line_drift=0.0, path_jitter=0.0,
            tilt_jitter=0.0, spacing_jitter=0.0, dropout_rate=0.0, outlier_fraction=0.0,
            outlier_clusters=0.0, duplicate_fraction=0.0, pause_probability=0.0,
        )
        clean.update(overrides)
        return cls(**clean)  # type: ignore[arg-type]

    def validate(self, scanner: ScannerSpec) -> None:
        """Raise ValueError naming an impossible parameter."""
        if int(self.passes) < 1:
            raise ValueError(f"passes must be >= 1, got {self.passes}")
        for name, values in (("azimuths", self.azimuths), ("elevations", self.elevations)):
            if values is not None and len(values) != int(self.passes):
                raise ValueError(f"{name} must have one value per pass ({self.passes}), got "
                                 f"{len(values)}")
        if self.elevations is not None:
            for e in self.elevations:
                _check_range("elevations[i]", e, math.radians(-30.0), math.radians(89.0), "rad")
        if not 2 <= int(self.points_per_line) <= scanner.max_points_per_line:
            raise ValueError(f"points_per_line must be in [2, {scanner.max_points_per_line}] "
                             f"(scanner maximum), got {self.points_per_line}")
        _check_positive("line_spacing", self.line_spacing)
        if self.target_points is not None and int(self.target_points) < 100:
            raise ValueError(f"target_points must be >= 100, got {self.target_points}")
        if self.noise_sigma is not None:
            _check_range("noise_sigma", self.noise_sigma, 0.0, 1e-2, "m")
        if self.registration_sigma is not None:
            _check_range("registration_sigma", self.registration_sigma, 0.0, 1e-2, "m")
        for name, hi in (("line_drift", 1e-2), ("path_jitter", 2e-2), ("tilt_jitter", 0.3),
                         ("spacing_jitter", 0.9), ("dropout_rate", 100.0),
                         ("outlier_fraction", 0.5), ("outlier_clusters", 1000.0),
                         ("duplicate_fraction", 0.5), ("pause_probability", 1.0),
                         ("table_margin", 1.0)):
            _check_range(name, getattr(self, name), 0.0, hi)
        _check_positive("dropout_length", self.dropout_length, "rays")
        _check_range("line_angle", self.line_angle, -math.pi / 2, math.pi / 2, "rad")


@dataclass
class SimulatedScan:
    """A simulated scan and its ground truth.

    Attributes
    ----------
    lines : list of (Ni, 3) float32 ndarray
        Points of each laser line, metres, measurement frame, in scan order (along the line).
    line_stamps_ns : (L,) int64
        Time stamp of each line at the scanner's line rate, nanoseconds from the scan start.
    labels : list of (Ni,) uint8 ndarray
        Per-point :data:`SURFACE` / :data:`CAP` / :data:`TABLE` / :data:`OUTLIER` /
        :data:`DUPLICATE`, aligned with ``lines``.
    line_pass : (L,) int32
        Pass index of each line (0 for the thesis modes).
    scanner_origins : (L, 3) float64
        Scanner position of each line, measurement frame (NaN for the thesis modes).
    frame : frames.PartFrame
        True part frame (axis canonical, origin at the bottom of the part on its axis).
    table_plane : tuple (normal (3,), offset) or None
        Table as ``normal . p = offset`` (unit normal towards the part), or None without table.
    truth : report.DamageReportData
        True part (radius, length, axis) and damage ranges (ids 0..n-1).
    part : PartSpec
    """

    lines: list[np.ndarray]
    line_stamps_ns: np.ndarray
    labels: list[np.ndarray]
    line_pass: np.ndarray
    scanner_origins: np.ndarray
    frame: PartFrame
    table_plane: tuple[np.ndarray, float] | None
    truth: report.DamageReportData
    part: PartSpec
    info: dict[str, float] = field(default_factory=dict)

    @property
    def n_points(self) -> int:
        return int(sum(len(line) for line in self.lines))

    def points(self) -> np.ndarray:
        """All points, (N, 3) float32, in scan order."""
        if not self.lines:
            return np.zeros((0, 3), dtype=np.float32)
        return np.concatenate(self.lines, axis=0)

    def point_labels(self) -> np.ndarray:
        """All labels, (N,) uint8, aligned with :meth:`points`."""
        if not self.labels:
            return np.zeros(0, dtype=np.uint8)
        return np.concatenate(self.labels)


# -- truth -----------------------------------------------------------------------------------


def _truth(part: PartSpec, frame: PartFrame, scan_id: str, source: str,
           n_surface: int, n_points: int, warnings: list[str] | None = None,
           ) -> report.DamageReportData:
    slice_count = max(1, int(math.ceil(part.length / _SLICE_PITCH - 1e-9)))
    ranges = [shape.truth(part.radius, i, _SLICE_PITCH, slice_count)
              for i, shape in enumerate(part.damages)]
    out_dev, in_dev = part.max_extent()
    return report.DamageReportData(
        scan_id=scan_id,
        part=report.PartEstimate(
            axis_origin=tuple(float(v) for v in frame.origin),
            axis_direction=tuple(float(v) for v in frame.axis),
            radius=part.radius, length=part.length, rms_residual=0.0,
            form_error=out_dev + in_dev, inlier_count=int(n_surface), point_count=int(n_points),
        ),
        slice_pitch=_SLICE_PITCH, slice_count=slice_count, ranges=ranges, complete=True,
        warnings=list(warnings or []), source=source, detector="ground_truth",
    )


# -- pose and passes -------------------------------------------------------------------------


def tilt_rotation(tilt: float, azimuth: float) -> np.ndarray:
    """(3, 3) rotation tilting +z by ``tilt`` radians towards ``azimuth`` (from +x, radians):
    a ``ScanSpec.pose_rotation`` whose part axis leans that way (Rodrigues' formula)."""
    k = np.array([-math.sin(azimuth), math.cos(azimuth), 0.0])
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(tilt) * kx + (1 - math.cos(tilt)) * kx @ kx


def _pose(scan: ScanSpec, rng: np.random.Generator) -> PartFrame:
    if (scan.pose_rotation is None) != (scan.pose_translation is None):
        raise ValueError("pose_rotation and pose_translation must be given together or neither")
    if scan.pose_rotation is not None:
        rot = np.asarray(scan.pose_rotation, dtype=np.float64)
        if rot.shape != (3, 3) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or \
                np.linalg.det(rot) < 0:
            raise ValueError("pose_rotation must be a (3, 3) proper rotation matrix")
        axis = rot[:, 2]
        if axis[2] <= 1e-9:
            raise ValueError(
                f"pose_rotation must keep the part upright (axis . +z > 0, the table below the "
                f"part), got axis {axis}"
            )
        origin = np.asarray(scan.pose_translation, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(origin)):
            raise ValueError(f"pose_translation must be finite, got {origin}")
        return PartFrame(origin, axis)
    tilt = rng.uniform(math.radians(5.0), math.radians(40.0))
    azim = rng.uniform(0.0, 2.0 * math.pi)
    axis = np.array([math.sin(tilt) * math.cos(azim), math.sin(tilt) * math.sin(azim),
                     math.cos(tilt)])
    origin = np.array([rng.uniform(0.35, 0.65), rng.uniform(-0.25, 0.25),
                       rng.uniform(-0.15, 0.05)])
    return PartFrame(origin, canonical_axis(axis))


@dataclass
class _Pass:
    origins: np.ndarray  # (n, 3) part-local
    view: np.ndarray  # (n, 3) central ray direction
    across: np.ndarray  # (n, 3) in-plane across direction
    repeat: np.ndarray  # (n,) bool: line repeats an earlier pose (operator pause)


def _pass_geometry(part: PartSpec, scanner: ScannerSpec, scan: ScanSpec, azimuth: float,
                   elevation: float, spacing: float, rng: np.random.Generator | None,
                   ) -> _Pass:
    """Scanner poses of every line of one pass, part-local frame."""
    ca, sa = math.cos(azimuth), math.sin(azimuth)
    ce, se = math.cos(elevation), math.sin(elevation)
    towards = np.array([ce * ca, ce * sa, se])  # from the part to the scanner
    view = -towards
    across = np.array([-sa, ca, 0.0])
    sweep = np.cross(view, across)
    sweep /= np.linalg.norm(sweep)
    if scan.line_angle:
        # The line turned about the view direction: it then crosses the axis at an angle.
        cg, sg = math.cos(scan.line_angle), math.sin(scan.line_angle)
        across, sweep = cg * across + sg * sweep, cg * sweep - sg * across
    if sweep[2] < 0:
        sweep = -sweep
    centre = np.array([0.0, 0.0, 0.5 * part.length])
    reach = part.radius + (scan.table_margin if scan.table else 0.0)
    mxy = math.hypot(sweep[0], sweep[1])
    lo = min(0.0, part.length * sweep[2]) - reach * mxy - centre @ sweep - 5e-4
    hi = max(0.0, part.length * sweep[2]) + part.radius * mxy - centre @ sweep + 5e-4
    n = max(2, int(math.ceil((hi - lo) / spacing)) + 1)
    jitter = rng is not None
    if jitter and rng is not None:
        steps = spacing * np.clip(1.0 + scan.spacing_jitter * rng.standard_normal(n - 1),
                                  0.05, None)
        s = lo + np.concatenate([[0.0], np.cumsum(steps)])
        s = s[s <= hi + spacing]
        if rng.random() < 0.5:
            s = s[::-1]  # the operator sweeps up or down
    else:
        s = np.linspace(lo, hi, n)
    n = s.size
    targets = centre + s[:, None] * sweep
    views = np.repeat(view[None], n, axis=0)
    acrosses = np.repeat(across[None], n, axis=0)
    origins = targets - scanner.standoff * views
    repeat = np.zeros(n, dtype=bool)
    if jitter and rng is not None:
        origins += _smooth_noise(rng, n, 3, scan.path_jitter)
        tilt = _smooth_noise(rng, n, 2, scan.tilt_jitter)
        views = views + tilt[:, :1] * acrosses + tilt[:, 1:] * sweep
        views /= np.linalg.norm(views, axis=1, keepdims=True)
        acrosses = acrosses - np.sum(acrosses * views, axis=1, keepdims=True) * views
        acrosses /= np.linalg.norm(acrosses, axis=1, keepdims=True)
        if rng.random() < scan.pause_probability and n > 2:
            k = int(rng.integers(0, n))
            reps = int(rng.integers(3, 21))
            idx = np.concatenate([np.arange(k + 1), np.full(reps, k), np.arange(k + 1, n)])
            repeat = np.zeros(idx.size, dtype=bool)
            repeat[k + 1:k + 1 + reps] = True
            origins, views, acrosses = origins[idx], views[idx], acrosses[idx]
    return _Pass(origins, views, acrosses, repeat)


def _smooth_noise(rng: np.random.Generator, n: int, dims: int, sigma: float) -> np.ndarray:
    """(n, dims) slowly varying noise of standard deviation ``sigma`` (hand-held wobble).

    White noise convolved with a Gaussian of 25 lines, scaled back to ``sigma``.
    """
    if sigma <= 0.0:
        return np.zeros((n, dims))
    width = 25.0
    half = int(3 * width)
    g = np.exp(-0.5 * (np.arange(-half, half + 1) / width) ** 2)
    g /= np.sqrt(np.sum(g * g))
    white = rng.standard_normal((n + 2 * half, dims))
    return sigma * np.stack([np.convolve(white[:, k], g, mode="valid") for k in range(dims)],
                            axis=1)


# -- ray casting -----------------------------------------------------------------------------


def _cast(part: PartSpec, scanner: ScannerSpec, scan: ScanSpec, origins: np.ndarray,
          views: np.ndarray, acrosses: np.ndarray, betas: np.ndarray, noise_sigma: float,
          rng: np.random.Generator | None,
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cast ``len(origins) x len(betas)`` rays; return hits of the first surface.

    Returns
    -------
    line : (M,) int64 index into ``origins``
    ray : (M,) int64 index into ``betas``
    points : (M, 3) float64 part-local
    label : (M,) uint8
    """
    rad, length = part.radius, part.length
    nr = betas.size
    cb, sb = np.cos(betas), np.sin(betas)
    d = views[:, None, :] * cb[None, :, None] + acrosses[:, None, :] * sb[None, :, None]
    d = d.reshape(-1, 3)
    o = np.repeat(origins, nr, axis=0)
    # Side of the infinite cylinder: entry root of |o_xy + t d_xy| = rad.
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
    c = o[:, 0] ** 2 + o[:, 1] ** 2 - rad * rad
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / a
    z_side = o[:, 2] + t_side * d[:, 2]
    side = (disc > 0) & (a > 1e-12) & (t_side > 0) & (z_side >= 0.0) & (z_side <= length)
    t = np.where(side, t_side, np.inf)
    label = np.full(t.shape, 255, dtype=np.uint8)
    label[side] = SURFACE
    down = d[:, 2] < -1e-12
    with np.errstate(invalid="ignore", divide="ignore"):
        if part.top_cap:
            t_cap = (length - o[:, 2]) / d[:, 2]
            pc = o[:, :2] + t_cap[:, None] * d[:, :2]
            cap = ~side & down & (o[:, 2] > length) & (np.einsum("ij,ij->i", pc, pc) <= rad * rad)
            t = np.where(cap, t_cap, t)
            label[cap] = CAP
        if scan.table:
            t_tab = -o[:, 2] / d[:, 2]
            pt = o[:, :2] + t_tab[:, None] * d[:, :2]
            r2 = np.einsum("ij,ij->i", pt, pt)
            tab = (label == 255) & down & (o[:, 2] > 0) & (r2 > rad * rad) & \
                (r2 <= (rad + scan.table_margin) ** 2)
            t = np.where(tab, t_tab, t)
            label[tab] = TABLE
    hit = label != 255
    # The scanner sees the far side of the table only where no part blocks it: first hit is
    # guaranteed by construction (the part lies above the table, rays descend).
    idx = np.flatnonzero(hit)
    t, d, o, label = t[idx], d[idx], o[idx], label[idx]
    p = o + t[:, None] * d
    # Incidence: normal radial on the side, +z on the cap and table.
    normal = np.zeros_like(p)
    is_side = label == SURFACE
    normal[is_side, :2] = p[is_side, :2] / rad
    normal[~is_side, 2] = 1.0
    cos_inc = -np.einsum("ij,ij->i", normal, d)
    keep = cos_inc >= math.cos(scanner.max_incidence)
    if part.damages and np.any(is_side & keep):
        sel = np.flatnonzero(is_side & keep)
        t_new, ok = _correct_for_damage(part, o[sel], d[sel], t[sel])
        t[sel] = t_new
        keep[sel] &= ok
        p = o + t[:, None] * d
    depth = np.einsum("ij,ij->i", (p - o), views[idx // nr])
    keep &= np.abs(depth - scanner.standoff) <= scanner.standoff_range
    if noise_sigma > 0.0 and rng is not None:
        t = t + rng.standard_normal(t.shape) * noise_sigma
        p = o + t[:, None] * d
    return idx[keep] // nr, idx[keep] % nr, p[keep], label[keep]


def _correct_for_damage(part: PartSpec, o: np.ndarray, d: np.ndarray, t0: np.ndarray,
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Move nominal side hits along their rays onto ``rho = R + dev(z, angle)``.

    Only rays whose nominal hit is near a damage are iterated (secant method). A root is kept
    only if it converged and no sample of the ray before it lies inside the material (else the
    root found is not the first hit: the ray is dropped, as shadowed). Returns the new ray
    parameters and whether each is kept.
    """
    rad = part.radius
    t = t0.copy()
    ok = np.ones(t.shape, dtype=bool)
    p = o + t[:, None] * d
    z = p[:, 2]
    ang = np.arctan2(p[:, 1], p[:, 0])
    # Parallax: a ray may meet a damage up to |d| * tan(80 deg) beyond its nominal footprint.
    near = np.zeros(t.shape, dtype=bool)
    for shape in part.damages:
        z0, z1, a0, a1 = shape.support(rad)
        pad = shape.max_depth(rad) * 6.0 + 1e-5
        da = np.mod(ang - a0 + pad / rad, 2 * np.pi)
        width = np.mod(a1 - a0, 2 * np.pi) + 2 * pad / rad
        near |= (z >= z0 - pad) & (z <= z1 + pad) & (da <= width)
    sel = np.flatnonzero(near)
    if sel.size == 0:
        return t, ok
    oo, dd = o[sel], d[sel]

    def residual(tt: np.ndarray) -> np.ndarray:
        pp = oo + tt[:, None] * dd
        rho = np.hypot(pp[:, 0], pp[:, 1])
        return rho - rad - part.deviation(pp[:, 2], np.arctan2(pp[:, 1], pp[:, 0]))

    ta = t[sel]
    fa = residual(ta)
    # First step with the nominal slope d rho / dt, then secant steps.
    pp = oo + ta[:, None] * dd
    slope = (pp[:, 0] * dd[:, 0] + pp[:, 1] * dd[:, 1]) / rad
    slope = np.where(np.abs(slope) < 1e-3, -1e-3, slope)
    tb = ta - fa / slope
    fb = residual(tb)
    for _ in range(_SECANT_STEPS):
        denom = fb - fa
        small = np.abs(denom) < 1e-15
        tc = np.where(small, tb, tb - fb * (tb - ta) / np.where(small, 1.0, denom))
        ta, fa = tb, fb
        tb = tc
        fb = residual(tb)
    pp = oo + tb[:, None] * dd
    good = (np.abs(fb) < _HIT_TOL) & (pp[:, 2] >= 0.0) & (pp[:, 2] <= part.length) & (tb > 0)
    # First-hit check from where the ray enters the damage shell (bumps stand proud of R).
    outward = part.max_extent()[0]
    t_lo = t[sel]
    if outward > 0:
        a = dd[:, 0] ** 2 + dd[:, 1] ** 2
        b = oo[:, 0] * dd[:, 0] + oo[:, 1] * dd[:, 1]
        c = oo[:, 0] ** 2 + oo[:, 1] ** 2 - (rad + outward) ** 2
        with np.errstate(invalid="ignore"):
            t_shell = (-b - np.sqrt(np.maximum(b * b - a * c, 0.0))) / a
        t_lo = np.minimum(t_lo, t_shell)
    for frac in np.arange(1, _FIRST_HIT_SAMPLES + 1) / (_FIRST_HIT_SAMPLES + 1):
        tt = t_lo + frac * (tb - t_lo)
        zz = oo[:, 2] + tt * dd[:, 2]
        good &= ~((residual(tt) < -_HIT_TOL) & (zz >= 0.0) & (zz <= part.length))
    t[sel] = np.where(good, tb, t[sel])
    ok[sel] = good
    return t, ok


# -- artefacts on the assembled scan ---------------------------------------------------------


def _dropouts(rng: np.random.Generator, n_lines: int, n_rays: int, rate: float,
              mean_len: float, line: np.ndarray, ray: np.ndarray) -> np.ndarray:
    """Keep-mask of points after removing random runs of rays along random lines."""
    n_runs = rng.poisson(rate * n_lines)
    if n_runs == 0:
        return np.ones(line.size, dtype=bool)
    # Runs start where the line actually has points (a run in empty sky removes nothing).
    pick = rng.integers(0, line.size, size=n_runs) if line.size else np.zeros(0, dtype=np.int64)
    run_line = line[pick]
    start = ray[pick]
    end = start + np.ceil(rng.exponential(mean_len, size=n_runs)).astype(np.int64)
    diff = np.zeros((n_lines, n_rays + 1), dtype=np.int32)
    np.add.at(diff, (run_line, start), 1)
    np.add.at(diff, (run_line, np.minimum(end, n_rays)), -1)
    dropped = np.cumsum(diff, axis=1)[:, :n_rays] > 0
    return ~dropped[line, ray]


def simulate_scan(
    part: PartSpec, scanner: ScannerSpec | None = None, scan: ScanSpec | None = None,
    rng: np.random.Generator | int | None = None,
) -> SimulatedScan:
    """Simulate an AACMM laser-line scan of ``part``.

    Parameters
    ----------
    part : PartSpec
    scanner : ScannerSpec, optional (RS4 defaults)
    scan : ScanSpec, optional (4 passes, RS4 noise, artefacts on, random pose)
    rng : numpy Generator, int seed or None

    Returns
    -------
    SimulatedScan
        Lines in scan order (pass by pass), float32 metres in the measurement frame, with
        per-point labels and the ground truth. Same seed, same scan.
    """
    scanner = scanner or ScannerSpec()
    scan = scan or ScanSpec()
    scan.validate(scanner)
    rng = _rng(rng)
    frame = _pose(scan, rng)
    n_pass = int(scan.passes)
    offset = rng.uniform(0.0, 2.0 * math.pi)
    azimuths = (np.asarray(scan.azimuths, dtype=np.float64) if scan.azimuths is not None
                else offset + 2.0 * math.pi * np.arange(n_pass) / n_pass
                + rng.uniform(-0.15, 0.15, n_pass))
    elevations = (np.asarray(scan.elevations, dtype=np.float64) if scan.elevations is not None
                  else rng.uniform(math.radians(20.0), math.radians(45.0), n_pass))
    noise = scanner.accuracy_2sigma / 2.0 if scan.noise_sigma is None else scan.noise_sigma
    reg_sigma = (scanner.arm_volumetric_error / 2.0 if scan.registration_sigma is None
                 else scan.registration_sigma)

    n_rays, spacing = int(scan.points_per_line), float(scan.line_spacing)
    if scan.target_points is not None:
        n_rays, spacing = _density_for_target(part, scanner, scan, azimuths, elevations,
                                              int(scan.target_points))
    half = scanner.fan_half_angle
    betas_full = np.linspace(-half, half, n_rays)
    # Only rays that can reach the part or the table margin are cast (the rest see nothing).
    reach = math.hypot(part.radius + scan.table_margin * scan.table, 0.5 * part.length) + 2e-3
    lim = math.asin(min(1.0, reach / (scanner.standoff - scanner.standoff_range)))
    ray_lo = int(np.searchsorted(betas_full, -lim, side="left"))
    ray_hi = int(np.searchsorted(betas_full, lim, side="right"))
    betas = betas_full[ray_lo:ray_hi]
    line_period_ns = int(round(1e9 * max(1.0 / scanner.max_line_rate,
                                         n_rays / scanner.point_rate)))

    rot = frame.rotation()  # rows e1, e2, axis: world = local @ rot + origin
    centre_w = frame.origin + 0.5 * part.length * frame.axis
    all_pts, all_lab, all_line, all_ray = [], [], [], []
    origins_w, stamps, line_pass, repeats = [], [], [], []
    line_base = 0
    t_ns = 0
    for k in range(n_pass):
        ps = _pass_geometry(part, scanner, scan, float(azimuths[k]), float(elevations[k]),
                            spacing, rng)
        n_lines = ps.origins.shape[0]
        chunk = max(1, _CHUNK_RAYS // max(1, betas.size))
        pieces = []
        for c0 in range(0, n_lines, chunk):
            sl = slice(c0, min(n_lines, c0 + chunk))
            li, ri, pl, lab = _cast(part, scanner, scan, ps.origins[sl], ps.view[sl],
                                    ps.across[sl], betas, noise, rng)
            pieces.append((li + c0, ri, pl, lab))
        li = np.concatenate([p[0] for p in pieces])
        ri = np.concatenate([p[1] for p in pieces])
        pl = np.concatenate([p[2] for p in pieces])
        lab = np.concatenate([p[3] for p in pieces])
        if scan.dropout_rate > 0:
            keep = _dropouts(rng, n_lines, betas.size, scan.dropout_rate, scan.dropout_length,
                             li, ri)
            li, ri, pl, lab = li[keep], ri[keep], pl[keep], lab[keep]
        lab = np.where(ps.repeat[li], DUPLICATE, lab).astype(np.uint8)
        # To the measurement frame, with this pass's registration error and the slow drift.
        pw = pl @ rot + frame.origin
        ow = ps.origins @ rot + frame.origin
        if reg_sigma > 0:
            rvec = rng.standard_normal(3) * reg_sigma / max(part.length, part.radius)
            dr = _rotvec(rvec)
            shift = rng.standard_normal(3) * reg_sigma
            pw = (pw - centre_w) @ dr.T + centre_w + shift
        if scan.line_drift > 0:
            pw = pw + _smooth_noise(rng, n_lines, 3, scan.line_drift)[li]
        all_pts.append(pw)
        all_lab.append(lab)
        all_line.append(li + line_base)
        all_ray.append(ri)
        origins_w.append(ow)
        stamps.append(t_ns + line_period_ns * np.arange(n_lines, dtype=np.int64))
        line_pass.append(np.full(n_lines, k, dtype=np.int32))
        repeats.append(ps.repeat)
        line_base += n_lines
        t_ns += line_period_ns * n_lines + int(1.5e9)  # the operator repositions the arm
    pts = np.concatenate(all_pts)
    lab = np.concatenate(all_lab)
    line = np.concatenate(all_line)
    ray = np.concatenate(all_ray)
    origins_all = np.concatenate(origins_w)

    pts, lab, line, ray = _add_outliers_and_duplicates(rng, scan, pts, lab, line, ray,
                                                       origins_all, betas.size)
    counts = np.bincount(line, minlength=line_base)
    bounds = np.cumsum(counts)[:-1]
    pts32 = pts.astype(np.float32)
    lines = np.split(pts32, bounds)
    labels = np.split(lab, bounds)
    n_surface = int(np.count_nonzero(lab == SURFACE))
    truth = _truth(part, frame, scan.scan_id, "simulate_scan", n_surface, pts.shape[0])
    table_plane = (frame.axis.copy(), float(frame.axis @ frame.origin)) if scan.table else None
    info = {"points_per_line": float(n_rays), "line_spacing": spacing,
            "noise_sigma": float(noise), "registration_sigma": float(reg_sigma),
            "rays_cast_per_line": float(betas.size)}
    return SimulatedScan(
        lines=lines, line_stamps_ns=np.concatenate(stamps), labels=labels,
        line_pass=np.concatenate(line_pass), scanner_origins=origins_all, frame=frame,
        table_plane=table_plane, truth=truth, part=part, info=info,
    )


def _rotvec(v: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues)."""
    theta = float(np.linalg.norm(v))
    if theta < 1e-15:
        return np.eye(3)
    k = v / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * kx + (1 - math.cos(theta)) * kx @ kx


def _add_outliers_and_duplicates(
    rng: np.random.Generator, scan: ScanSpec, pts: np.ndarray, lab: np.ndarray,
    line: np.ndarray, ray: np.ndarray, origins: np.ndarray, n_rays: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Insert ghost returns (isolated and clustered) and exact duplicates in scan order."""
    n = pts.shape[0]
    if n == 0:
        return pts, lab, line, ray
    extra_idx, extra_pts, extra_lab = [], [], []
    if scan.outlier_fraction > 0:
        k = rng.binomial(n, scan.outlier_fraction)
        src = rng.integers(0, n, size=k)
        # Ghost returns lie on the ray, mostly in front of the surface (multipath, dust).
        shift = rng.uniform(3e-4, 6e-3, size=k) * np.where(rng.random(k) < 0.8, -1.0, 1.0)
        extra_idx.append(src)
        extra_pts.append(_along_ray(pts[src], origins[line[src]], shift))
        extra_lab.append(np.full(k, OUTLIER, dtype=np.uint8))
    n_clusters = rng.poisson(scan.outlier_clusters) if scan.outlier_clusters > 0 else 0
    for _ in range(n_clusters):  # a few clusters, each vectorised
        seed = int(rng.integers(0, n))
        span_l, span_r = int(rng.integers(3, 16)), int(rng.integers(5, 41))
        members = np.flatnonzero((line >= line[seed]) & (line < line[seed] + span_l)
                                 & (ray >= ray[seed]) & (ray < ray[seed] + span_r))
        shift = -rng.uniform(5e-4, 5e-3) + rng.normal(0.0, 3e-5, members.size)
        extra_idx.append(members)
        extra_pts.append(_along_ray(pts[members], origins[line[members]], shift))
        extra_lab.append(np.full(members.size, OUTLIER, dtype=np.uint8))
    if scan.duplicate_fraction > 0:
        k = rng.binomial(n, scan.duplicate_fraction)
        src = rng.integers(0, n, size=k)
        extra_idx.append(src)
        extra_pts.append(pts[src])
        extra_lab.append(np.full(k, DUPLICATE, dtype=np.uint8))
    if not extra_idx:
        return pts, lab, line, ray
    src = np.concatenate(extra_idx)
    order = np.argsort(src, kind="stable")
    src = src[order]
    new_pts = np.concatenate(extra_pts)[order]
    new_lab = np.concatenate(extra_lab)[order]
    # Insert each extra right after the point it came from: same line, same ray position.
    pos = src + 1
    return (np.insert(pts, pos, new_pts, axis=0), np.insert(lab, pos, new_lab),
            np.insert(line, pos, line[src]), np.insert(ray, pos, ray[src]))


def _along_ray(p: np.ndarray, o: np.ndarray, shift: np.ndarray) -> np.ndarray:
    u = p - o
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return p + u * np.asarray(shift)[:, None]


def _density_for_target(part: PartSpec, scanner: ScannerSpec, scan: ScanSpec,
                        azimuths: np.ndarray, elevations: np.ndarray, target: int,
                        ) -> tuple[int, float]:
    """Rays per line and line spacing giving about ``target`` points, spacing ~isotropic."""
    r0, s0 = 600, 5e-4
    betas = np.linspace(-scanner.fan_half_angle, scanner.fan_half_angle, r0)
    n0 = 0
    for az, el in zip(azimuths, elevations, strict=True):
        ps = _pass_geometry(part, scanner, scan, float(az), float(el), s0, None)
        n0 += _cast(part, scanner, scan, ps.origins, ps.view, ps.across, betas, 0.0,
                    None)[0].size
    if n0 == 0:
        raise ValueError("target_points: the passes see nothing of the part; check elevations")
    width = scanner.line_width
    # n = n0 (r / r0) (s0 / s); equal spacing along and across the line: s = width / r.
    r = math.sqrt(target * r0 * width / (n0 * s0))
    r = int(np.clip(round(r), 16, scanner.max_points_per_line))
    s = n0 * r * s0 / (r0 * target)
    s = max(s, scanner.min_point_spacing)
    return r, s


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
    truth = _truth(part, frame, "thesis", source, int(np.count_nonzero(labels == SURFACE)),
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
    height = _check_positive("height", height)
    radius = _check_positive("radius", radius)
    resolution = _check_positive("resolution", resolution)
    _check_range("noise_sigma", noise_sigma, 0.0, 1e-2, "m")
    if n_points is None:
        if point_spacing is not None:
            point_spacing = _check_positive("point_spacing", point_spacing)
            n_points = int(round(2 * math.pi * radius * height / point_spacing**2))
        else:
            _check_range("density", density, 1e-9, 1.0)
            n_points = int(math.floor(1.0 / density + 1e-6))  # 1 / 1e-5 is 99999.99...
    if int(n_points) < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    rng = _rng(rng)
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
    radius = _check_positive("radius", radius)
    height = _check_positive("height", height)
    ring_pitch = _check_positive("ring_pitch", ring_pitch)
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

"""The simulator's records: the part, the scanner, the scan's settings, the simulated scan.

Units SI (metres, radians). ``PartSpec`` is the damaged cylinder, ``ScannerSpec`` the laser-line
scanner (Hexagon RS4 by default, thesis Appendix C), ``ScanSpec`` how the arm sweeps it (passes,
hand-held path, artefacts), ``SimulatedScan`` what comes out, with its ground truth.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from damage_inspection.core import report
from damage_inspection.geometry.frames import PartFrame
from damage_inspection.sim.damage_shapes import DamageShape, combined_deviation

#: Per-point labels (``SimulatedScan.labels``).
SURFACE = 0  # lateral surface of the part (damaged or not)
CAP = 1  # top end face
TABLE = 2  # the table the part stands on
OUTLIER = 3  # floating points off every surface (isolated or in clusters)
DUPLICATE = 4  # exact duplicates and points of repeated lines (operator pauses)
LABEL_NAMES = {SURFACE: "surface", CAP: "cap", TABLE: "table", OUTLIER: "outlier",
               DUPLICATE: "duplicate"}

TRUTH_SLICE_PITCH = 5e-5


def make_rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def check_positive(name: str, value: float, unit: str = "m") -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0 {unit}, got {value}")
    return value


def check_range(name: str, value: float, lo: float, hi: float, unit: str = "") -> float:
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
        self.radius = check_positive("radius", self.radius)
        self.length = check_positive("length", self.length)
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
            check_positive(name, getattr(self, name), "")
        if int(self.max_points_per_line) < 2:
            raise ValueError(f"max_points_per_line must be >= 2, got {self.max_points_per_line}")
        if self.standoff_range >= self.standoff:
            raise ValueError(f"standoff_range must be < standoff ({self.standoff} m), got "
                             f"{self.standoff_range}")
        for name in ("accuracy_2sigma", "arm_volumetric_error"):
            check_range(name, getattr(self, name), 0.0, 1e-2, "m")
        check_range("max_incidence", self.max_incidence, 0.0, math.pi / 2, "rad")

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
                check_range("elevations[i]", e, math.radians(-30.0), math.radians(89.0), "rad")
        if not 2 <= int(self.points_per_line) <= scanner.max_points_per_line:
            raise ValueError(f"points_per_line must be in [2, {scanner.max_points_per_line}] "
                             f"(scanner maximum), got {self.points_per_line}")
        check_positive("line_spacing", self.line_spacing)
        if self.target_points is not None and int(self.target_points) < 100:
            raise ValueError(f"target_points must be >= 100, got {self.target_points}")
        if self.noise_sigma is not None:
            check_range("noise_sigma", self.noise_sigma, 0.0, 1e-2, "m")
        if self.registration_sigma is not None:
            check_range("registration_sigma", self.registration_sigma, 0.0, 1e-2, "m")
        for name, hi in (("line_drift", 1e-2), ("path_jitter", 2e-2), ("tilt_jitter", 0.3),
                         ("spacing_jitter", 0.9), ("dropout_rate", 100.0),
                         ("outlier_fraction", 0.5), ("outlier_clusters", 1000.0),
                         ("duplicate_fraction", 0.5), ("pause_probability", 1.0),
                         ("table_margin", 1.0)):
            check_range(name, getattr(self, name), 0.0, hi)
        check_positive("dropout_length", self.dropout_length, "rays")
        check_range("line_angle", self.line_angle, -math.pi / 2, math.pi / 2, "rad")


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


def truth_report(part: PartSpec, frame: PartFrame, scan_id: str, source: str,
           n_surface: int, n_points: int, warnings: list[str] | None = None,
           ) -> report.DamageReportData:
    slice_count = max(1, int(math.ceil(part.length / TRUTH_SLICE_PITCH - 1e-9)))
    ranges = [shape.truth(part.radius, i, TRUTH_SLICE_PITCH, slice_count)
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
        slice_pitch=TRUTH_SLICE_PITCH, slice_count=slice_count, ranges=ranges, complete=True,
        warnings=list(warnings or []), source=source, detector="ground_truth",
    )

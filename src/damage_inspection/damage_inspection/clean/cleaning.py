"""Point-cloud cleaning: per laser line as it arrives, and over the whole scan at the end.

Per line: :mod:`lines` (as each line arrives, and many lines at once).

Whole scan (:func:`clean_scan` chains these, each point dropped is counted once, by the first
reason that drops it):

1. non-finite points;
2. the clipping plane (:func:`table.find_table_plane`, :func:`table.table_mask`): the table
   the part stands on is found, not asked for; points in a band about it and everything on
   its far side go;
3. outliers and disconnected points, thesis 3.3.3 (:func:`outliers.remove_outliers`): a
   voxel-occupancy grid, not a k-d tree over every point;
4. duplicated and overlaid points from overlapping passes, thesis 7.2
   (:func:`outliers.remove_duplicates`): a fine voxel hash keeps one point per cell;
5. optional decimation that keeps the surface, thesis 3.3.1.1 (:func:`outliers.decimate`).

All coordinates are metres. Every function is numpy in, numpy out.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from damage_inspection.clean.arrays import (
    as_points,
    finite_rows,
    select_rows,
    subsample_indices,
)
from damage_inspection.clean.outliers import (
    decimate,
    remove_duplicates,
    remove_outliers,
)
from damage_inspection.clean.table import (
    PlaneFit,
    find_table_plane,
    table_mask,
)
from damage_inspection.core.parameters import check, param

#: Reasons a point can be dropped, in the order :func:`clean_scan` applies them.
REASONS = (
    "non_finite",
    "table_band",
    "below_table",
    "outlier_sparse",
    "outlier_disconnected",
    "duplicate",
    "decimated",
)


@dataclass(frozen=True)
class CleanParams:
    """Parameters of :func:`clean_scan` (metres). See the functions each one is passed to.

    Each field's description, unit and range are declared once, with the field
    (:func:`core.parameters.param`); :meth:`validate` checks them and the nodes declare their
    parameters from them. ``table_band`` is widened to 6 times the table's RMS flatness when
    that is larger.
    """

    find_table: bool = param(True, "find the table plane the part stands on and clip it")
    table_threshold: float = param(2e-4, "RANSAC inlier distance of the table plane, m",
                                   1e-6, 0.01)
    table_band: float = param(3e-4, "least half-width of the band removed about the table, m",
                              1e-6, 0.01)
    table_min_fraction: float = param(0.03, "least share of the sample a plane must hold to "
                                      "count as the table", 0.0, 1.0, node=False)
    outliers: bool = param(True, "remove sparse and disconnected points (thesis 3.3.3)",
                           ros_name="remove_outliers")
    outlier_voxel: float | None = param(None, "voxel edge of the outlier grid, m (None: from "
                                        "the density)", 1e-6, 0.1, none_as=0.0, node=False)
    outlier_points_per_voxel: float = param(20.0, "points an automatic outlier voxel holds on "
                                            "the surface", 1.0, 1e4, node=False)
    outlier_density_fraction: float = param(0.05, "a point whose voxel and the 26 around it "
                                            "hold less than this share of the median such "
                                            "count is a sparse outlier", 0.0, 1.0, node=False)
    outlier_min_neighbourhood: int = param(3, "least points in a point's voxel and the 26 "
                                           "around it", 1, 1000, node=False)
    min_cluster_fraction: float = param(0.01, "clusters holding less than this share of the "
                                        "largest one's points are disconnected outliers",
                                        0.0, 1.0, node=False)
    cluster_gap: int = param(1, "empty voxels a cluster may bridge", 0, 100, node=False)
    duplicates: bool = param(True, "merge duplicated and overlaid points of overlapping "
                             "passes (thesis 7.2)", ros_name="remove_duplicates")
    duplicate_tolerance: float = param(2e-6, "points closer than this are one, m", 1e-9, 1e-4)
    decimate_voxel: float | None = param(None, "voxel size of the optional decimation that "
                                         "keeps the surface, m (0: off)", 1e-6, 0.01,
                                         none_as=0.0)
    decimate_method: str = param("centroid", "point kept per decimation voxel",
                                 choices=("centroid", "first"), node=False)
    sample_size: int = param(20_000, "subsample for the table search", 100, 10_000_000,
                             node=False)

    def validate(self) -> None:
        """Raise ValueError naming the first parameter out of its range (the table above)."""
        check(self)


@dataclass
class CleanResult:
    """What :func:`clean_scan` kept and why it dropped the rest.

    ``points`` (M, 3) metres; ``counts`` maps each reason of :data:`REASONS` to the points it
    dropped (they add up to ``input_count - len(points)``); ``table`` is the clipping plane or
    None; ``timing_s`` the seconds per step; ``point_pass`` the pass of each kept point when
    the input's was given (None otherwise, or after decimation, which merges passes).
    """

    points: np.ndarray
    input_count: int
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REASONS, 0))
    table: PlaneFit | None = None
    warnings: list[str] = field(default_factory=list)
    timing_s: dict[str, float] = field(default_factory=dict)
    point_pass: np.ndarray | None = None

    @property
    def kept_count(self) -> int:
        return int(self.points.shape[0])

    @property
    def dropped_count(self) -> int:
        return int(sum(self.counts.values()))




def _take_rows(points: np.ndarray, keep: np.ndarray, owned: bool) -> np.ndarray:
    """``points[keep]``. When ``points`` is ``owned`` (nobody else will read it), the kept rows
    are moved to its front instead, and the result is a view of that prefix: no second copy
    of the cloud."""
    return select_rows(points, keep, points if owned else None)


#: The cleaner's warning when it found no table (the slicer may still find it from the part's
#: axis: :func:`end_faces.table_below`, which then takes the warning back).
NO_TABLE = "no table plane found: nothing clipped below the part"
#: A table the scanner-sized threshold misses is looked for again at this many times the scan's
#: surface noise (:func:`surface_thickness`) ...
TABLE_NOISE_SIGMAS = 5.0
#: ... when that is this many times the threshold or more (else the first look stands).
TABLE_RETRY_FACTOR = 1.5
#: Points and neighbours of :func:`surface_thickness`.
_THICKNESS_SAMPLE = 2000
_THICKNESS_POOL = 50_000
_THICKNESS_NEIGHBOURS = 12


def surface_thickness(points: np.ndarray, rng: np.random.Generator | int | None = None
                      ) -> float:
    """Robust scatter of the points about their local surface, metres.

    For a sample of points, the ``k`` nearest neighbours (among a pool of the cloud) are fitted
    with a plane (PCA); the RMS distance to it is the surface's local thickness there: the
    sensor's noise, plus curvature across the neighbourhood, which is small where the points
    are dense against the surface's radius. Returns the median over the sample (NaN for fewer
    than ``k + 1`` finite points).
    """
    from scipy.spatial import cKDTree

    pts = as_points(points)
    gen = np.random.default_rng(rng)
    pool = pts[subsample_indices(pts.shape[0], _THICKNESS_POOL, gen)].astype(np.float64)
    pool = pool[np.isfinite(pool).all(axis=1)]
    k = _THICKNESS_NEIGHBOURS
    if pool.shape[0] <= k:
        return math.nan
    centre = pool.mean(axis=0)
    pool -= centre
    probe = pool[subsample_indices(pool.shape[0], _THICKNESS_SAMPLE, gen)]
    _, idx = cKDTree(pool).query(probe, k=k)
    nb = pool[idx]  # (S, k, 3)
    nb -= nb.mean(axis=1, keepdims=True)
    cov = np.einsum("skd,ske->sde", nb, nb) / k
    smallest = np.linalg.eigvalsh(cov)[:, 0]
    return float(np.sqrt(max(float(np.median(smallest)), 0.0)))


def clipped_band(params: CleanParams, plane: PlaneFit) -> float:
    """Half-width of the band clipped about the table: ``table_band``, widened to 6 times the
    table's RMS flatness when that is larger (metres)."""
    return max(params.table_band, 6.0 * plane.rms)


def _find_table(pts: np.ndarray, params: CleanParams, gen: np.random.Generator,
                warnings: list[str]) -> PlaneFit | None:
    """The table plane at the scanner-sized threshold, else at the scan's own surface noise
    when that is far coarser (said in ``warnings``); None when there is none."""
    plane = find_table_plane(
        pts,
        gen,
        threshold=params.table_threshold,
        band=params.table_band,
        sample_size=params.sample_size,
        min_inlier_fraction=params.table_min_fraction,
    )
    if plane is not None:
        return plane
    # A noisier sensor (stereo, mm-level) puts a table's points farther from its plane
    # than the scanner-sized threshold: look again at the scan's own surface noise.
    noise = surface_thickness(pts, gen)
    if TABLE_NOISE_SIGMAS * noise <= TABLE_RETRY_FACTOR * params.table_threshold:
        return None
    plane = find_table_plane(
        pts,
        gen,
        threshold=TABLE_NOISE_SIGMAS * noise,
        band=1.5 * TABLE_NOISE_SIGMAS * noise,
        sample_size=params.sample_size,
        min_inlier_fraction=params.table_min_fraction,
    )
    if plane is not None:
        warnings.append(f"table plane found at the scan's own surface noise "
                        f"({noise * 1e3:.3g} mm): the points are noisier than a laser "
                        "line scanner's")
    return plane


def clean_scan(
    points: np.ndarray,
    params: CleanParams | None = None,
    rng: np.random.Generator | int | None = None,
    overwrite_input: bool = False,
    on_table_clipped: Callable[[np.ndarray], None] | None = None,
    point_pass: np.ndarray | None = None,
) -> CleanResult:
    """Clean a whole scan: non-finite, table, outliers, duplicates, optional decimation.

    Parameters
    ----------
    points : (N, 3) float32 or float64, metres
    params : CleanParams or None (defaults)
    rng : numpy Generator, seed or None
    overwrite_input : bool
        The caller gives ``points`` away: the steps move the rows they keep to its front rather
        than copy them (a float32 or float64 array is then overwritten), so the scan is held
        once rather than twice. Otherwise the first step that drops points copies, and the
        steps after it work on that copy in place.
    on_table_clipped : callable or None
        Called with the points once the non-finite rows and the table are gone, before the
        outlier and duplicate steps (the node suite starts the cylinder fit on them then). The
        array is only lent: the steps after overwrite it; copy what is kept.
    point_pass : (N,) integer array or None
        The pass of each point (:class:`scan_assembly.AssembledScan`), kept alongside the
        points (``result.point_pass``) for the per-pass registration of the slicer.

    Returns
    -------
    CleanResult; its ``warnings`` say when no table was found or when nothing is left. Its
    ``points`` are a new array (or ``points`` itself when nothing was dropped).
    """
    params = params or CleanParams()
    params.validate()
    gen = np.random.default_rng(rng)
    pts = as_points(points)
    # Whether pts is ours to overwrite (as_points converts non-float input: a copy).
    owned = (overwrite_input and pts.flags.writeable) or pts is not points
    del points
    result = CleanResult(points=pts, input_count=int(pts.shape[0]))
    passes = None if point_pass is None else np.asarray(point_pass).reshape(-1)
    if passes is not None and passes.shape[0] != pts.shape[0]:
        raise ValueError(f"point_pass must have one value per point ({pts.shape[0]}), got "
                         f"{passes.shape[0]}")
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        result.timing_s[name] = now - clock
        clock = now

    def take(keep: np.ndarray) -> None:
        """Keep the rows ``keep`` of the points, and their passes with them."""
        nonlocal pts, owned, passes
        pts, owned = _take_rows(pts, keep, owned), True
        if passes is not None:
            passes = passes[keep]

    finite = finite_rows(pts)
    result.counts["non_finite"] = int(pts.shape[0] - np.count_nonzero(finite))
    if result.counts["non_finite"]:
        take(finite)
    del finite
    lap("non_finite")

    if params.find_table and pts.shape[0]:
        plane = _find_table(pts, params, gen, result.warnings)
        result.table = plane
        if plane is None:
            result.warnings.append(NO_TABLE)
        else:
            band = clipped_band(params, plane)
            keep, counts = table_mask(pts, plane, band)
            result.counts.update(counts)
            take(keep)
            del keep
        lap("table")
    if on_table_clipped is not None:
        on_table_clipped(pts)

    if params.outliers and pts.shape[0]:
        keep, counts = remove_outliers(
            pts,
            voxel=params.outlier_voxel,
            points_per_voxel=params.outlier_points_per_voxel,
            density_fraction=params.outlier_density_fraction,
            min_neighbourhood=params.outlier_min_neighbourhood,
            min_cluster_fraction=params.min_cluster_fraction,
            cluster_gap=params.cluster_gap,
            rng=gen,
        )
        result.counts.update(counts)
        take(keep)
        del keep
        lap("outliers")

    if params.duplicates and pts.shape[0] > 1:
        try:
            keep, counts = remove_duplicates(pts, tolerance=params.duplicate_tolerance)
        except ValueError as exc:
            # A cloud kilometres wide on a micrometre grid (metres taken for millimetres,
            # a stray far point): say so and go on without this step.
            result.warnings.append(f"duplicates not removed: {exc}")
        else:
            result.counts.update(counts)
            if counts["duplicate"]:
                take(keep)
            del keep
        lap("duplicates")

    if params.decimate_voxel is not None and pts.shape[0] > 1:
        pts, counts = decimate(pts, params.decimate_voxel, method=params.decimate_method)
        result.counts.update(counts)
        if passes is not None and np.any(passes != passes[0]):
            result.warnings.append("passes not registered to the cylinder: decimation merges "
                                   "points of different passes")
        passes = None
        lap("decimate")

    if pts.base is not None and pts.base.size > pts.size:
        # A prefix of a larger array (rows moved in place): copied to its own, so that the
        # larger one can be freed.
        pts = pts.copy()
    if pts.shape[0] == 0:
        result.warnings.append("cleaning left no points")
    result.points = pts
    result.point_pass = passes
    return result

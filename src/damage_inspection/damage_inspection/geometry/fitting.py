"""Cylinder detection without a region of interest, and its robust refinement.

The thesis (5.2.1) needed a hand-drawn region of interest before MATLAB's ``pcfitcylinder``
(MSAC) found the part. Here the cylinder is found in the whole cleaned scan:

1. normals by PCA of small neighbourhoods, on a subsample only (a k-d tree over at most
   ``pool_size`` points, queried at ``seed_count`` seeds);
2. MSAC over minimal two-points-with-normals hypotheses: the axis is ``n1 x n2``, the centre
   where the two normal lines cross in the plane normal to it, the radius the mean distance;
   hypotheses are scored on a random evaluation subsample. Big flat planes (the end face of a
   ring or a disc, table left in) are found first and left out of the hypotheses and their
   scoring: a huge cylinder tangent to a face otherwise outscores a short part's flank;
3. robust least squares (``scipy.optimize.least_squares``, soft-L1 loss) over the axis direction
   (2 parameters), the axis position (2) and the radius (1), on a larger subsample, re-selecting
   the inliers with the refined model a few times, so damage and clutter do not pull the nominal;
4. residuals of all points, vectorised, in the cloud's own precision (float32 for a scan:
   :meth:`frames.PartFrame.to_cylindrical`): the inliers, the part frame (:mod:`frames`),
   length, RMS residual and form error; the inlier share that must reach
   ``min_inlier_fraction`` counts the flat end faces normal to the axis as part of the part.

Steps 1-3 (:func:`estimate_cylinder`) see at most ``pool_size + refine_size`` points whatever
the scan's size, drawn from an even stride of the scan (:func:`fit_sample`) in the pipeline;
step 4 (:func:`finish_cylinder`) is the only pass over every point. The two run apart in the
node suite: the fitter runs steps 1-3 on the stride the cleaner sends once the table is clipped,
the slicer step 4 on the cleaned cloud (``pipeline.fit_stage``, ``pipeline.seat_stage``).

This module holds the results and the two drivers; the steps' pieces are in
``cylinder_search`` (1, 2), ``cylinder_refine`` (3), ``cylinder_extent`` (4) and
``cylinder_math`` (a point's axial and radial coordinates). Units are metres and radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from damage_inspection.clean.arrays import finite_rows
from damage_inspection.core.report import PartEstimate
from damage_inspection.core.robust import mad_sigma
from damage_inspection.geometry.cylinder_extent import (
    arc_coverage,
    end_face_count,
    inlier_run,
)
from damage_inspection.geometry.cylinder_math import radial_distance
from damage_inspection.geometry.cylinder_refine import irls, refine
from damage_inspection.geometry.cylinder_search import (
    chunked_costs,
    dominant_planes,
    off_planes,
    pair_hypotheses,
    pca_normals,
    subsample,
)
from damage_inspection.geometry.frames import PartFrame, canonical_axis

#: Points the axis is found on at most (:func:`fit_sample`); steps 1-3 subsample it further.
FIT_SAMPLE_POINTS = 200_000


@dataclass(frozen=True)
class FailedFit:
    """No cylinder found (falsy). ``reason`` says why, for the log and the report."""

    reason: str
    point_count: int = 0
    warnings: tuple[str, ...] = ()

    def __bool__(self) -> bool:
        return False


@dataclass(frozen=True)
class CylinderEstimate:
    """Axis, radius and noise of the dominant cylinder, from steps 1-3 (truthy).

    Found on a sample of the scan (:func:`estimate_cylinder`); :func:`finish_cylinder` completes
    it over every point. Measurement frame, metres.
    """

    centre: np.ndarray
    axis: np.ndarray
    radius: float
    noise: float

    def __bool__(self) -> bool:
        return True


@dataclass
class CylinderFit:
    """A fitted cylinder in the measurement frame (truthy). SI units.

    Attributes
    ----------
    origin : (3,) float64
        Part-frame origin: the point on the axis at the lowest axial coordinate of the inliers.
    axis : (3,) float64
        Unit axis, signed per :func:`frames.canonical_axis`.
    radius, length : float, metres
        ``length`` is the axial extent (max - min z) of the inliers.
    rms_residual : float, metres
        RMS radial residual of the inliers.
    form_error : float, metres
        Cylindricity: max minus min radial deviation of the inliers.
    noise : float, metres
        Robust (MAD) standard deviation of the radial residuals near the surface.
    inlier_threshold : float, metres
        |radial residual| at or below which a point is an inlier.
    arc_coverage : float, radians
        Angle around the axis that the inliers cover (2 pi minus the largest empty gap).
    inlier_count, point_count : int
    inlier_mask : (N,) bool or None
        Per input point (None when not requested).
    warnings : list of str
    """

    origin: np.ndarray
    axis: np.ndarray
    radius: float
    length: float
    rms_residual: float
    form_error: float
    noise: float
    inlier_threshold: float
    arc_coverage: float
    inlier_count: int
    point_count: int
    inlier_mask: np.ndarray | None = None
    warnings: list[str] = field(default_factory=list)

    def __bool__(self) -> bool:
        return True

    @property
    def frame(self) -> PartFrame:
        return PartFrame(self.origin, self.axis)

    def residuals(self, points: np.ndarray) -> np.ndarray:
        """(N,) float64 radial deviation ``rho - radius`` (metres, positive outside)."""
        return radial_distance(np.asarray(points, dtype=np.float64), self.origin,
                                self.axis) - self.radius

    def to_part_estimate(self) -> PartEstimate:
        """The PartGeometry record of :mod:`report`."""
        return PartEstimate(
            shape="cylinder",
            axis_origin=tuple(float(v) for v in self.origin),
            axis_direction=tuple(float(v) for v in self.axis),
            radius=float(self.radius),
            length=float(self.length),
            rms_residual=float(self.rms_residual),
            form_error=float(self.form_error),
            inlier_count=int(self.inlier_count),
            point_count=int(self.point_count),
        )


# --------------------------------------------------------------------------------------------
# public


@dataclass(frozen=True)
class CylinderSearch:
    """Settings of the sample-consensus cylinder search (:func:`estimate_cylinder`).

    Attributes
    ----------
    threshold : float > 0 or None, metres
        MSAC inlier distance; None: 3 times the noise estimated from the normals' PCA.
    min_points : int >= 10
        Fewer finite points give ``FailedFit("too few points ...")``.
    max_radius : float > 0 or None, metres
        Hypotheses with larger radii are ignored; None: the diagonal of the cloud's box.
    inlier_sigma : float > 0
        Final inliers: |radial residual| <= inlier_sigma * noise.
    max_noise_ratio : float > 1
        The radial residual spread about the fit may exceed the local noise (out-of-plane spread
        of the small neighbourhoods) at most this many times: a sphere or a free-form surface
        fits some cylinder, but only loosely.
    pool_size, seed_count, neighbours, hypotheses, eval_size, refine_size : int
        Subsample sizes: k-d tree pool for normals, seeds with normals, neighbours per normal,
        MSAC hypotheses, points scoring each hypothesis, points of the refinement.
    """

    threshold: float | None = None
    min_points: int = 30
    max_radius: float | None = None
    inlier_sigma: float = 3.0
    max_noise_ratio: float = 5.0
    pool_size: int = 100_000
    seed_count: int = 2_000
    neighbours: int = 16
    hypotheses: int = 1_500
    eval_size: int = 4_000
    refine_size: int = 60_000

    def validate(self) -> None:
        """Raise ValueError naming the first setting out of its range."""
        t, r = self.threshold, self.max_radius
        if t is not None and not (np.isfinite(t) and t > 0):
            raise ValueError(f"threshold must be > 0 m or None, got {t}")
        if self.min_points < 10:
            raise ValueError(f"min_points must be >= 10, got {self.min_points}")
        if r is not None and not (np.isfinite(r) and r > 0):
            raise ValueError(f"max_radius must be > 0 m or None, got {r}")
        if not self.inlier_sigma > 0:
            raise ValueError(f"inlier_sigma must be > 0, got {self.inlier_sigma}")
        if not self.max_noise_ratio > 1:
            raise ValueError(f"max_noise_ratio must be > 1, got {self.max_noise_ratio}")
        for name, least in (("pool_size", 100), ("seed_count", 10), ("neighbours", 5),
                            ("hypotheses", 1), ("eval_size", 50), ("refine_size", 50)):
            if getattr(self, name) < least:
                raise ValueError(f"{name} must be >= {least}, got {getattr(self, name)}")


def fit_cylinder(
    points: np.ndarray,
    rng: np.random.Generator | int | None = None,
    search: CylinderSearch | None = None,
    *,
    min_inlier_fraction: float = 0.25,
    min_arc: float = math.radians(30.0),
    return_mask: bool = True,
) -> CylinderFit | FailedFit:
    """Find the dominant cylinder in a point cloud and fit it robustly.

    :func:`estimate_cylinder` (steps 1-3), then :func:`finish_cylinder` (step 4). A caller
    that has a sample of the scan before the whole of it (a node) may run the two apart, the
    first on :func:`fit_sample`.

    Parameters
    ----------
    points : (N, 3) float, metres; non-finite rows are ignored
    rng : numpy Generator, seed or None
    search : CylinderSearch, optional
        The sample-consensus search's settings (defaults: ``CylinderSearch()``).
    min_inlier_fraction : float in (0, 1]
        Least share of the points the cylinder must explain (a plane or a sphere does not):
        its lateral inliers plus the points on its flat end faces (planes normal to the axis at
        the ends of the inliers, inside the rim), which outnumber the lateral surface on a
        short wide part.
    min_arc : float in (0, 2 pi], radians
        Least angle around the axis the inliers must cover (a flat patch fits any huge cylinder).
    return_mask : bool
        Keep the (N,) inlier mask in the result.

    Returns
    -------
    CylinderFit, or FailedFit (falsy) with the reason when no cylinder is found.
    """
    search = search or CylinderSearch()
    estimate = estimate_cylinder(points, rng, search)
    if not estimate:
        return estimate
    return finish_cylinder(estimate, points, min_inlier_fraction=min_inlier_fraction,
                           min_arc=min_arc, inlier_sigma=search.inlier_sigma,
                           return_mask=return_mask)


def fit_sample(points: np.ndarray, max_points: int = FIT_SAMPLE_POINTS) -> np.ndarray:
    """The rows of a scan that the axis is found on: an even stride of at most ``max_points``.

    A view (no copy). Scan order is line by line, so a stride keeps every line. The cleaner
    sends it to the fitter mid-cleaning; ``detect`` takes the same rows.
    """
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    n = np.asarray(points).shape[0]
    return points[:: max(1, -(-n // max_points))]


def _polish(points: np.ndarray, centre: np.ndarray, axis: np.ndarray, radius: float,
            threshold: float, floor: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """One MSAC candidate refined on ``points``: four rounds of inlier selection (a band of
    twice ``threshold``, then four of its residuals' robust sigmas) and soft-L1 Gauss-Newton
    steps; the refined centre, axis, radius and robust sigma (at least ``floor``)."""
    band, sigma = 2.0 * threshold, threshold / 3.0
    for _ in range(4):
        res = radial_distance(points, centre, axis) - radius
        sel = np.abs(res) < band
        if np.count_nonzero(sel) < 10:
            break
        centre, axis, radius = irls(points[sel], centre, axis, radius, sigma)
        res = radial_distance(points, centre, axis) - radius
        near = res[np.abs(res) < band]
        if near.size < 10:
            break
        sigma = max(mad_sigma(near), floor)
        band = 4.0 * sigma
    return centre, axis, radius, sigma


def estimate_cylinder(
    points: np.ndarray,
    rng: np.random.Generator | int | None = None,
    search: CylinderSearch | None = None,
) -> CylinderEstimate | FailedFit:
    """Steps 1-3 of the module docstring: the axis, radius and noise of the dominant cylinder.

    Parameters as :func:`fit_cylinder` (``search`` the settings, validated here); every step
    works on subsamples of ``points``, so a sample of the scan (:func:`fit_sample`) gives the
    axis as well as the whole scan does.

    Returns
    -------
    CylinderEstimate, or FailedFit (falsy) with the reason.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    search = search or CylinderSearch()
    search.validate()
    threshold, min_points, max_radius = search.threshold, search.min_points, search.max_radius
    pool_size, seed_count, neighbours = search.pool_size, search.seed_count, search.neighbours
    hypotheses, eval_size, refine_size = search.hypotheses, search.eval_size, search.refine_size
    inlier_sigma, max_noise_ratio = search.inlier_sigma, search.max_noise_ratio
    gen = np.random.default_rng(rng)

    n_total = pts.shape[0]
    if not np.issubdtype(pts.dtype, np.floating):
        pts = pts.astype(np.float64)
    finite = finite_rows(pts)
    n_finite = int(np.count_nonzero(finite))
    if n_finite < min_points:
        return FailedFit(f"too few points: {n_finite} finite, need {min_points}", n_total)
    finite_idx = np.flatnonzero(finite) if n_finite < n_total else None

    def take(idx: np.ndarray) -> np.ndarray:
        rows = idx if finite_idx is None else finite_idx[idx]
        return pts[rows].astype(np.float64)

    pool = take(subsample(n_finite, pool_size, gen))
    centroid = pool.mean(axis=0)
    pool -= centroid
    # Per column: a reduction over axis 0 of an (N, 3) array is 15x slower in numpy.
    diag = float(np.linalg.norm([np.ptp(pool[:, k]) for k in range(3)]))
    if diag <= 0.0:
        return FailedFit("all points coincide", n_total)
    r_max = max_radius if max_radius is not None else diag

    k = min(neighbours, pool.shape[0])
    seeds = pool[subsample(pool.shape[0], seed_count, gen)]
    normals, spread, _ = pca_normals(pool, seeds, k)
    noise0 = float(np.median(spread)) * math.sqrt(k / max(k - 3, 1))
    t = threshold if threshold is not None else max(3.0 * noise0, 1e-9 * diag)

    evaluation = pool[subsample(pool.shape[0], eval_size, gen)]
    # Big flat planes (the end face of a ring or a disc, a table left in) are no cylinder, but
    # a huge cylinder tangent to one explains a strip of it: on a short wide part that strip
    # outscores the flank, whose pairs are then also a small share of all pairs. The planes'
    # points are left out of the hypotheses and of their scoring (unless nearly nothing else
    # is left: then the scan is a plane, and the checks below say so).
    planes = dominant_planes(evaluation, seeds, normals, t, noise0, gen)
    if planes:
        seeds_off = off_planes(seeds, planes)
        eval_off = off_planes(evaluation, planes)
        if min(np.count_nonzero(seeds_off) / seeds.shape[0],
               np.count_nonzero(eval_off) / evaluation.shape[0]) >= 0.05:
            seeds, normals, evaluation = seeds[seeds_off], normals[seeds_off], \
                evaluation[eval_off]
        else:
            planes = []

    # MSAC over two-points-with-normals hypotheses.
    pairs = gen.integers(0, seeds.shape[0], size=(hypotheses, 2))
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    centres, axes, radii = pair_hypotheses(seeds, normals, pairs, math.sin(math.radians(5.0)),
                                       r_max)
    if radii.size == 0:
        return FailedFit("no cylinder hypothesis: the normals are (nearly) parallel, "
                         "the points look like a plane", n_total)
    # Score every hypothesis on a small evaluation sample, the best few on a larger one.
    # A stride, not a prefix: the subsample is sorted, so its first rows are the first laser
    # lines in scan order (one end face, say), not a random share of the part.
    screen = evaluation[:: max(1, evaluation.shape[0] // max(50, eval_size // 8))]
    costs = chunked_costs(screen, centres, axes, radii, t)
    top = np.argsort(costs)[: max(3, min(radii.size, 64))]
    costs = chunked_costs(evaluation, centres[top], axes[top], radii[top], t)
    top = top[np.argsort(costs)]

    refine_pts = take(subsample(n_finite, refine_size, gen)) - centroid
    # The candidates compete on about 15 000 of them (a stride of a random subset is random).
    small = refine_pts[:: max(1, refine_pts.shape[0] // 15_000)]
    if planes:
        small = small[off_planes(small, planes)]
    best = None
    for j in top[:3]:
        centre, axis, radius, sigma = _polish(small, centres[j], axes[j], float(radii[j]), t,
                                              1e-9 * diag)
        if not (np.isfinite(radius) and 0 < radius < r_max):
            continue
        res = radial_distance(small, centre, axis) - radius
        inl_share = float(np.mean(np.abs(res) <= inlier_sigma * sigma))
        # Rank by inlier share; among equals, the tighter fit.
        key = (round(inl_share, 2), -sigma)
        if best is None or key > best[0]:
            best = (key, centre, axis, radius, sigma)
    if best is None:
        return FailedFit("no cylinder hypothesis survived refinement", n_total)
    _, centre, axis, radius, sigma = best
    # Final robust least squares (soft-L1) on the points near the surface.
    res = radial_distance(refine_pts, centre, axis) - radius
    sel = np.abs(res) < 4.0 * sigma
    if np.count_nonzero(sel) >= 10:
        centre, axis, radius = refine(refine_pts[sel], centre, axis, radius, f_scale=sigma)
        res = radial_distance(refine_pts, centre, axis) - radius
        near = res[np.abs(res) < 4.0 * sigma]
        if near.size >= 10:
            sigma = max(mad_sigma(near), 1e-9 * diag)

    # Noise-free data has noise0 == 0: compare against the same numerical floor as sigma.
    noise_floor = max(noise0, 1e-9 * diag)
    if sigma > max_noise_ratio * noise_floor:
        return FailedFit(
            f"no cylinder: the best candidate (radius {radius * 1e3:.3f} mm) leaves residuals "
            f"of {sigma * 1e6:.1f} um, {sigma / noise_floor:.1f} times the local noise "
            f"({noise0 * 1e6:.1f} um)",
            n_total,
        )

    return CylinderEstimate(centre=centre + centroid, axis=canonical_axis(axis),
                            radius=float(radius), noise=float(sigma))


def finish_cylinder(
    estimate: CylinderEstimate,
    points: np.ndarray,
    *,
    min_inlier_fraction: float = 0.25,
    min_arc: float = math.radians(30.0),
    inlier_sigma: float = 3.0,
    return_mask: bool = True,
    cylindrical: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> CylinderFit | FailedFit:
    """Step 4 of the module docstring over every point of the scan: the fit, or why not.

    Parameters as :func:`fit_cylinder`; ``estimate`` from :func:`estimate_cylinder`, on a
    stride of these points or of the same scan before its whole-scan cleaning.
    ``cylindrical``: ``(z, angle, rho)`` of every row of ``points`` in
    ``PartFrame(estimate.centre, estimate.axis)`` when the caller has them (the slicer needs
    them anyway): then ``points`` is not read again. NaN rows are no inliers.
    """
    if not 0.0 < min_inlier_fraction <= 1.0:
        raise ValueError(f"min_inlier_fraction must be in (0, 1], got {min_inlier_fraction}")
    if not 0.0 < min_arc <= 2 * np.pi:
        raise ValueError(f"min_arc must be in (0, 2*pi] rad, got {min_arc}")
    if not inlier_sigma > 0:
        raise ValueError(f"inlier_sigma must be > 0, got {inlier_sigma}")
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    if not np.issubdtype(pts.dtype, np.floating):
        pts = pts.astype(np.float64)
    n_total = pts.shape[0]
    centre, axis, radius = estimate.centre, estimate.axis, estimate.radius
    sigma = estimate.noise
    if cylindrical is None:
        finite = finite_rows(pts)
        n_finite = int(np.count_nonzero(finite))
        finite_idx = np.flatnonzero(finite) if n_finite < n_total else None
        all_pts = pts if finite_idx is None else pts[finite_idx]
        # Residuals of all points, in the cloud's own precision (float32 for a scan: a few nm
        # of round-off on coordinates relative to the axis, half the time of float64).
        z_all, ang_all, rho_all = PartFrame(centre, axis).to_cylindrical(
            all_pts, dtype=None, angle=False)
    else:
        z_all, ang_all, rho_all = cylindrical
        if not z_all.shape == ang_all.shape == rho_all.shape == (n_total,):
            raise ValueError(f"cylindrical must be three arrays of shape ({n_total},)")
        finite_idx = None
        n_finite = int(np.count_nonzero(np.isfinite(rho_all)))
    if n_finite == 0:
        return FailedFit("too few points: 0 finite", n_total)
    thr = inlier_sigma * sigma
    res_all, inl, z_in, (z_lo, z_hi) = inlier_run(z_all, rho_all, radius, thr)
    # Part frame per frames.py: the origin moves to the lowest axial coordinate of the inliers.
    frame = PartFrame(centre, axis)
    if z_in.size:
        frame = PartFrame(frame.origin + float(z_in.min()) * axis, axis)
    # The inliers' spread around the axis, on a stride of them (the angle does not depend on
    # where along the axis the origin is).
    inl_rows = np.flatnonzero(inl)[:: max(1, z_in.size // 50_000)]
    if ang_all is not None:
        angles = ang_all[inl_rows]
    else:
        angles = frame.to_cylindrical(all_pts[inl_rows])[1] if inl_rows.size else np.zeros(0)
    n_inl = int(np.count_nonzero(inl))
    warnings: list[str] = []
    # The end faces are part of the part: a ring or a disc shows more face than flank.
    # Counted on a stride of the points (a share needs no more), scaled back.
    step = max(1, z_all.size // 500_000)
    n_face = step * end_face_count(z_all[::step], rho_all[::step], radius, z_lo, z_hi,
                                    thr) if z_in.size else 0
    share = (n_inl + n_face) / n_finite
    if share < min_inlier_fraction:
        return FailedFit(
            f"no cylinder: the best candidate (radius {radius * 1e3:.3f} mm) explains only "
            f"{100 * share:.1f} % of the points (lateral surface and end faces), "
            f"need {100 * min_inlier_fraction:.0f} %",
            n_total,
        )
    coverage = arc_coverage(angles)
    if coverage < min_arc:
        return FailedFit(
            f"no cylinder: the inliers cover {math.degrees(coverage):.1f} deg around the axis, "
            f"need {math.degrees(min_arc):.0f} deg (a flat or nearly flat patch)",
            n_total,
        )
    if coverage < math.radians(90.0):
        warnings.append(f"the inliers cover only {math.degrees(coverage):.0f} deg around the "
                        "axis: radius and axis are less certain")
    if share < 0.5:
        warnings.append(f"the cylinder explains only {100 * share:.0f} % of the points "
                        f"({100 * n_inl / n_finite:.0f} % lateral surface)")

    res_in = res_all[inl]
    mask = None
    if return_mask:
        mask = np.zeros(n_total, dtype=bool)
        if finite_idx is None:
            mask[:] = inl
        else:
            mask[finite_idx[inl]] = True
    return CylinderFit(
        origin=frame.origin,
        axis=frame.axis,
        radius=float(radius),
        length=float(z_in.max() - z_in.min()),
        rms_residual=float(np.sqrt(np.mean(np.square(res_in), dtype=np.float64))),
        form_error=float(res_in.max() - res_in.min()),
        noise=float(sigma),
        inlier_threshold=float(thr),
        arc_coverage=float(coverage),
        inlier_count=n_inl,
        point_count=int(n_total),
        inlier_mask=mask,
        warnings=warnings,
    )



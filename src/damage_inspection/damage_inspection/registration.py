"""Per-pass registration against the fitted cylinder (ROS-free, numpy in, numpy out).

An articulated arm places each pass of the scanner with its own small rigid error (the arm's
volumetric error, about 0.040 mm for the RS4 on a ROMER arm): the passes of one scan disagree
by tens of micrometres where they overlap, and each pass sits a little off the nominal
cylinder in a pattern that spans its whole arc. Those offsets are regions of the same depth,
size and shape as shallow damage. Each pass is therefore registered to the cylinder fitted to
the whole scan before the deviation map is built.

Passes are told apart by the operator's pauses: a gap between consecutive laser lines much
longer than the line period (:func:`passes_from_stamps`). A rigid motion of a pass moves its
points radially by (to first order in the small rotation)

    delta(phi, z) = (a + b zeta) cos(phi) + (c + d zeta) sin(phi),

with ``phi`` the point's angle about the axis and ``zeta`` its normalised axial position: a
translation perpendicular to the axis (``a``, ``c``) and a rotation about an axis
perpendicular to it (``b``, ``d``). The two other rigid motions, along and about the axis,
move a cylinder onto itself and cannot be seen (they shift damage by tens of micrometres, less
than a slice). The four coefficients are fitted robustly to the pass's radial residuals and
subtracted: a sample consensus of cell medians for a start, then a Tukey biweight at the
points' own noise, so that damage, even a flat along the whole part, does not pull them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: A new pass starts where consecutive lines are further apart in time than this many line
#: periods (median spacing of the stamps) and at least :data:`MIN_PASS_GAP_S`.
PASS_GAP_PERIODS = 20.0
MIN_PASS_GAP_S = 0.2
#: Passes with fewer points, or seeing less arc than this, are left as they are.
MIN_PASS_POINTS = 2000
MIN_PASS_ARC = math.radians(20.0)
#: Points per pass the coefficients are fitted on (a stride; more changes nothing).
FIT_POINTS = 20_000
#: Cells of the consensus start (:func:`_consensus_start`): degrees of arc, rows along the axis,
#: least points, model slack (line drift and the second-order terms, metres), draws.
CELL_DEGREES = 10.0
CELL_ROWS = 4
CELL_MIN_POINTS = 20
CELL_SLACK = 5e-6
CONSENSUS_DRAWS = 300
#: Least scale of the biweight, metres (a noise-free scan) ...
MIN_SCALE = 2e-6
#: ... kept while at least this fraction of the pass's points has weight.
MIN_WEIGHTED = 0.4
#: Corrections larger than this are reported (a pass this far off is a fault, not arm error).
LARGE_OFFSET = 2e-4
_TUKEY_C = 4.685
_ITERATIONS = 8
#: Share of the points in registered passes for a map to count as registered.
REGISTERED_SHARE = 0.9
#: Passes named at most in one warning.
MAX_NAMED = 5
#: Pass index of points whose pass is not known (they are not moved).
UNKNOWN_PASS = -1
#: The field of the cleaned PointCloud2 (cleaner -> slicer) that carries each point's pass.
PASS_FIELD = "pass"


@dataclass
class PassRegistration:
    """What :func:`register_passes` did.

    ``coefficients`` (P, 4): ``a, b, c, d`` of each pass in metres (NaN: pass left alone);
    ``max_offset`` (P,): the largest radial correction of the pass's points, metres;
    ``points`` (P,): points per pass; ``warnings``: passes left alone or corrected by much.
    """

    coefficients: np.ndarray
    max_offset: np.ndarray
    points: np.ndarray
    warnings: list[str] = field(default_factory=list)

    @property
    def registered(self) -> int:
        """How many passes were moved."""
        return int(np.count_nonzero(np.isfinite(self.coefficients[:, 0])))

    @property
    def offsets_removed(self) -> bool:
        """The pass offsets are out of the points: two passes or more, and those moved hold
        at least :data:`REGISTERED_SHARE` of the points. One pass is not enough to say so:
        stamps without pauses (a converted point file's) cannot tell one pass from several."""
        if self.points.size < 2:
            return False
        moved = np.isfinite(self.coefficients[:, 0])
        return bool(self.points[moved].sum() >= REGISTERED_SHARE * max(self.points.sum(), 1))


def passes_from_stamps(stamps_ns: np.ndarray, gap_periods: float = PASS_GAP_PERIODS,
                       min_gap_s: float = MIN_PASS_GAP_S) -> np.ndarray:
    """Pass index of every line from the lines' time stamps.

    Parameters
    ----------
    stamps_ns : (L,) int64
        Stamp of each line in scan order, nanoseconds.
    gap_periods, min_gap_s : float
        A pass ends where the next line comes more than ``max(min_gap_s, gap_periods *
        median line period)`` later (or earlier: a clock that jumps back also breaks a pass).

    Returns
    -------
    (L,) int32, 0 for the first pass. All zeros when the stamps say nothing (fewer than three
    lines, or all equal).
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    out = np.zeros(stamps.size, dtype=np.int32)
    if stamps.size < 3:
        return out
    step = np.diff(stamps)
    forward = step[step > 0]
    if forward.size == 0:
        return out
    gap = max(min_gap_s * 1e9, gap_periods * float(np.median(forward)))
    breaks = (step > gap) | (step < 0)
    out[1:] = np.cumsum(breaks)
    return out


def _consensus_start(phi: np.ndarray, zeta: np.ndarray, design: np.ndarray,
                     residual: np.ndarray) -> tuple[np.ndarray, float | None]:
    """A start and a scale for :func:`_tukey_fit` that a damage covering much of the pass
    cannot pull.

    A biweight fit started from zero takes its scale from residuals that still hold the pass's
    offset (tens of um): a flat across a third of the pass's arc, 0.1 mm deep, then keeps
    weight and pulls the fit, and reads 0.04 mm deep. So the pass is first cut into cells
    (:data:`CELL_DEGREES` of arc by :data:`CELL_ROWS` along the axis); the coefficients that
    most cells' medians agree with, within three of their own noise sigmas and
    :data:`CELL_SLACK` (sample consensus over 4-cell draws, seeded: the same scan gives the
    same answer), fitted by least squares over those cells, are the start. The scale is the
    points' noise, the median spread within a cell (a cell is too small to hold the pass's
    offset pattern), not the spread about the fit, which a wide damage inflates until it
    keeps weight. Damage then lies many noise sigmas off the start and gets none. None for
    the scale when the pass has too few cells.
    """
    sector = np.floor(np.mod(phi, 2.0 * math.pi) * (180.0 / math.pi) / CELL_DEGREES)
    row = np.clip(np.floor((zeta + 1.0) * 0.5 * CELL_ROWS), 0, CELL_ROWS - 1)
    cell = (sector * CELL_ROWS + row).astype(np.int64)
    order = np.argsort(cell, kind="stable")
    cells, first, counts = np.unique(cell[order], return_index=True, return_counts=True)
    keep = counts >= CELL_MIN_POINTS
    if np.count_nonzero(keep) < 8:
        return np.zeros(design.shape[1]), None
    med = np.empty(cells.size)
    spread = np.empty(cells.size)
    mean_design = np.empty((cells.size, design.shape[1]))
    for i, (a, n) in enumerate(zip(first, counts, strict=True)):
        rows = order[a:a + n]
        values = residual[rows]
        med[i] = np.median(values)
        spread[i] = 1.4826 * np.median(np.abs(values - med[i]))
        mean_design[i] = design[rows].mean(axis=0)
    med, spread, mean_design, counts = med[keep], spread[keep], mean_design[keep], counts[keep]
    point_sigma = float(np.median(spread))
    # The median of a cell of n points has a sigma of about 1.25 sigma / sqrt(n).
    cell_sigma = 1.25 * point_sigma / np.sqrt(counts)
    band = 3.0 * cell_sigma + CELL_SLACK
    rng = np.random.default_rng(0)
    best, best_cost = np.zeros(design.shape[1]), float(np.sum(np.minimum(med**2, band**2)))
    for _ in range(CONSENSUS_DRAWS):
        pick = rng.choice(med.size, design.shape[1], replace=False)
        a = mean_design[pick]
        if abs(np.linalg.det(a)) < 1e-12:
            continue
        coef = np.linalg.solve(a, med[pick])
        cost = float(np.sum(np.minimum((med - mean_design @ coef) ** 2, band**2)))
        if cost < best_cost:
            best, best_cost = coef, cost
    inliers = np.abs(med - mean_design @ best) < band
    if np.count_nonzero(inliers) >= 2 * design.shape[1]:
        sol, *_ = np.linalg.lstsq(mean_design[inliers], med[inliers], rcond=None)
        best = sol
    # A floor keeps a noise-free scan's scale above zero.
    return best, max(point_sigma, MIN_SCALE)


def _tukey_fit(design: np.ndarray, residual: np.ndarray, start: np.ndarray | None = None,
               fixed_scale: float | None = None) -> np.ndarray | None:
    """Biweight regression of ``residual`` on ``design`` (IRLS from ``start``, default zero;
    the scale re-estimated from the residuals unless ``fixed_scale``); None if singular."""
    coef = np.zeros(design.shape[1]) if start is None else np.asarray(start, float).copy()
    weights = np.ones(residual.size)
    for _ in range(_ITERATIONS):
        r = residual - design @ coef
        scale = (fixed_scale if fixed_scale is not None
                 else 1.4826 * float(np.median(np.abs(r - np.median(r)))))
        if not scale > 0:
            break
        u = r / (_TUKEY_C * scale)
        weights = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
        if fixed_scale is not None and np.count_nonzero(weights) < MIN_WEIGHTED * r.size:
            # The model does not describe most of the pass at the noise level (form error of
            # a real part, not a rigid offset): the scale follows the residuals instead.
            fixed_scale = None
            continue
        if np.count_nonzero(weights) < 4 * design.shape[1]:
            return None
        wd = design * weights[:, None]
        normal = wd.T @ design
        # A whisker of ridge keeps a pass that sees little arc (tangential shift barely seen)
        # solvable; it moves the fitted offsets by far less than a nanometre.
        normal += np.eye(design.shape[1]) * 1e-9 * np.trace(normal)
        try:
            new = np.linalg.solve(normal, wd.T @ residual)
        except np.linalg.LinAlgError:
            return None
        if np.max(np.abs(new - coef)) < 1e-8:
            coef = new
            break
        coef = new
    return coef


def _arc(angle: np.ndarray) -> float:
    """Angular extent covered by ``angle`` (radians, 1-degree bins): the full turn less the
    widest gap between seen bins."""
    seen = np.unique((np.mod(angle, 2.0 * math.pi) * (180.0 / math.pi)).astype(np.int64) % 360)
    if seen.size == 0:
        return 0.0
    gaps = np.diff(np.append(seen, seen[0] + 360)) - 1
    return math.radians(360 - int(gaps.max()))


def register_passes(z: np.ndarray, angle: np.ndarray, rho: np.ndarray, radius: float,
                    pass_index: np.ndarray, z_range: tuple[float, float] | None = None,
                    inlier_band: float | None = None) -> PassRegistration:
    """Move every pass onto the nominal cylinder: ``rho`` is corrected in place.

    Parameters
    ----------
    z, angle, rho : (N,) arrays
        Part-frame cylindrical coordinates of the cleaned points (metres, radians).
    radius : float
        Nominal radius, metres.
    pass_index : (N,) integer array
        Pass of each point; :data:`UNKNOWN_PASS` (or any negative value) is not moved.
    z_range : (lo, hi) or None
        The lateral surface's axial extent: only points inside it fit the coefficients (end
        faces are not the cylinder), and ``zeta`` is normalised over it. None: all points.
    inlier_band : float or None
        Points further than this from the nominal radius (after the coarse offset) are left
        out of the fit (end faces, deep damage). None: 1 mm or a tenth of the radius.

    Returns
    -------
    PassRegistration
    """
    pass_index = np.asarray(pass_index).reshape(-1)
    n_pass = int(pass_index.max()) + 1 if pass_index.size and pass_index.max() >= 0 else 0
    # Lines arrive pass after pass and the cleaning keeps their order: each pass is then one
    # slice of the arrays, with no gather (unknown passes, negative, come first).
    in_order = bool(np.all(pass_index[1:] >= pass_index[:-1]))
    order = None if in_order else np.argsort(pass_index, kind="stable")
    starts = np.searchsorted(pass_index if in_order else pass_index[order],
                             np.arange(n_pass + 1))
    result = PassRegistration(np.full((n_pass, 4), np.nan), np.zeros(n_pass),
                              np.diff(starts).astype(np.int64))
    coefficients, max_offset = result.coefficients, result.max_offset
    if n_pass < 2:
        return result
    lo, hi = z_range if z_range is not None else (float(np.nanmin(z)), float(np.nanmax(z)))
    mid, half = 0.5 * (lo + hi), max(0.5 * (hi - lo), 1e-6)
    band = inlier_band if inlier_band is not None else min(1e-3, 0.1 * radius)
    skipped = []
    for k in range(n_pass):
        a, b = int(starts[k]), int(starts[k + 1])
        if b - a < MIN_PASS_POINTS:
            skipped.append(f"{k} ({b - a} points)")
            continue
        step = max(1, (b - a) // FIT_POINTS)
        # The pass's rows: a slice in scan order, else its run of the sort.
        rows: slice | np.ndarray = slice(a, b) if order is None else order[a:b]
        sample = np.arange(a, b, step) if order is None else order[a:b:step]
        zs = z[sample].astype(np.float64)
        ok = np.isfinite(zs) & (zs >= lo) & (zs <= hi)
        r = rho[sample].astype(np.float64) - radius
        ok &= np.isfinite(r) & (np.abs(r) < band)
        if np.count_nonzero(ok) < MIN_PASS_POINTS // 4 or _arc(angle[sample][ok]) < MIN_PASS_ARC:
            skipped.append(f"{k} (too little of the surface)")
            continue
        phi = angle[sample][ok].astype(np.float64)
        zeta = (zs[ok] - mid) / half
        c, s = np.cos(phi), np.sin(phi)
        design = np.stack([c, zeta * c, s, zeta * s], axis=1)
        start, scale = _consensus_start(phi, zeta, design, r[ok])
        coef = _tukey_fit(design, r[ok], start, scale)
        if coef is None:
            skipped.append(f"{k} (no robust fit)")
            continue
        # In the coordinates' own precision (float32 for a scan: nm of round-off on a
        # correction of tens of um, half the time).
        ft = rho.dtype.type
        phi_all = angle[rows].astype(rho.dtype, copy=False)
        zeta_all = (z[rows].astype(rho.dtype) - ft(mid)) * ft(1.0 / half)
        delta = np.cos(phi_all) * (ft(coef[0]) + ft(coef[1]) * zeta_all)
        delta += np.sin(phi_all) * (ft(coef[2]) + ft(coef[3]) * zeta_all)
        rho[rows] -= delta
        coefficients[k] = coef
        max_offset[k] = float(np.max(np.abs(delta))) if delta.size else 0.0
    if skipped:
        # A stamp stream that breaks at every line makes thousands of passes: name a few.
        shown = ", ".join(skipped[:MAX_NAMED])
        more = f" and {len(skipped) - MAX_NAMED} more" if len(skipped) > MAX_NAMED else ""
        result.warnings.append(f"{len(skipped)} of {n_pass} passes not registered to the "
                               f"cylinder: {shown}{more}")
    large = np.flatnonzero(max_offset > LARGE_OFFSET)
    if large.size:
        more = f" and {large.size - MAX_NAMED} more" if large.size > MAX_NAMED else ""
        result.warnings.append(
            "passes far off the cylinder, moved back: " + ", ".join(
                f"{k} by {1e3 * max_offset[k]:.3f} mm" for k in large[:MAX_NAMED])
            + more + " (more than the arm's error: check the arm's registration)")
    return result

"""Damaged slices + deviation map -> damage ranges (z interval, angle interval, kind, size).

The classifier (or the threshold detector) says which slices are damaged; the deviation map says
where around the axis and how deep. A range is one connected region of out-of-tolerance bins
(8-connected, wrapping through angle 0, one sign: dents and bumps are separate ranges) that
meets at least one damaged slice, grown by hysteresis to where its deviation leaves the noise
(:func:`threshold_detector.hysteresis_regions`). Two damages at the same z but different angles
are two ranges. The z interval of a range is the extent of its region, at bin faces (the map
locates a boundary better than a per-slice label can); damaged slices with no region under them
still give a range (the classifier's z interval, the angles of the strongest deviation there)
and a warning.

Depths are those of the residual map (deviation minus its robust low-order background), which
is the deviation from the nominal with what the nominal fit left behind (radius, axis, ovality
errors) taken out; ``max_depth`` is the largest per-bin robust statistic, not a single point.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from . import report
from .slicing import DeviationMap
from .threshold_detector import (
    MIN_CORE_BINS,
    MIN_TOLERANCE,
    auto_tolerance,
    grow_level,
    hysteresis_regions,
    label_wrapped,
)

_TWO_PI = 2.0 * math.pi


#: Damaged slices this close to a region's slices are its boundary, not a damage of their own.
EDGE_SLICES = 3
#: Least core level inside the damaged slices, metres (see ``extract_ranges``).
INSIDE_MIN_TOLERANCE = 60e-6
#: A damaged run with no region under it is reported only if its largest deviation is at least
#: this many map sigmas (the largest of a few hundred noise bins is about 3.5 sigma).
FALLBACK_MIN_SIGMA = 5.0


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive (start, end) index pairs of the runs of True."""
    d = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), (np.flatnonzero(d == -1) - 1).tolist(),
                    strict=True))


def _circular_interval(occupied: np.ndarray) -> tuple[int, int]:
    """Smallest circular interval ``[start, end]`` (inclusive columns) covering ``occupied``.

    The complement of the largest circular run of unoccupied columns; ``(0, n-1)`` when every
    column is occupied.
    """
    n = occupied.size
    if occupied.all():
        return 0, n - 1
    shift = int(np.argmax(occupied))  # an occupied column: no free run crosses index 0 now
    free = ~np.roll(occupied, -shift)
    d = np.diff(np.concatenate([[0], free.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    k = int(np.argmax(stops - starts))
    return (int(stops[k]) + shift) % n, (int(starts[k]) - 1 + shift) % n


def extract_ranges(
    dmap: DeviationMap,
    slice_probability: np.ndarray,
    damage_mask: np.ndarray | None = None,
    threshold: float = 0.5,
    tolerance: float | None = None,
    *,
    k_sigma: float = 4.0,
    min_area: float | None = None,
    grow_sigma: float = 2.5,
    min_tolerance: float = MIN_TOLERANCE,
    inside_min_tolerance: float | None = INSIDE_MIN_TOLERANCE,
    warnings: list[str] | None = None,
) -> list[report.DamageRange]:
    """Turn per-slice damage probabilities and a deviation map into damage ranges.

    Parameters
    ----------
    dmap : DeviationMap
    slice_probability : (n_slices,) array_like
        Damage probability of each slice, in [0, 1].
    damage_mask : (n_slices, n_angles) bool or None
        Damage bins from another detector (e.g. :attr:`ThresholdResult.mask`); split by the sign
        of the residual into dent and bump regions. ``None``: found here by hysteresis on the
        residual (core above the tolerance, grown to ``grow_sigma`` map sigmas).
    threshold : float
        A slice is damaged when its probability is >= threshold, in [0, 1].
    tolerance : float or None
        Core level, metres, > 0; ``None``: :func:`threshold_detector.auto_tolerance`.
    k_sigma, min_area, grow_sigma, min_tolerance
        As :func:`threshold_detector.threshold_detect`.
    inside_min_tolerance : float or None
        Inside the damaged slices the core level drops to ``k_sigma`` map sigmas, but not below
        this (metres): the classifier has already said a damage is there, so a region there
        only has to stand out of the map's own noise, not the arm-error floor
        (``min_tolerance``) that keeps pass-registration steps out of the rest of the part.
        None: one level everywhere. Ignored when ``tolerance`` is given.
    warnings : list of str or None
        Appended to with what could not be resolved (damaged slices with no region under them).

    Returns
    -------
    list of report.DamageRange
        Sorted by z_start then angle_start, ids 0..n-1. ``angle_end < angle_start`` when a range
        wraps through 0; a range all around the axis has ``angle_start = 0`` and
        ``angle_end = 2*pi``. Empty when no slice is damaged.
    """
    prob = np.asarray(slice_probability, dtype=np.float64).reshape(-1)
    if prob.size != dmap.n_slices:
        raise ValueError(f"slice_probability must have n_slices = {dmap.n_slices} entries, "
                         f"got {prob.size}")
    if not 0.0 <= float(threshold) <= 1.0:
        raise ValueError(f"threshold must be in [0, 1], got {threshold}")
    if tolerance is not None and (not math.isfinite(float(tolerance)) or tolerance <= 0):
        raise ValueError(f"tolerance must be a finite number > 0 m or None, got {tolerance}")
    if min_area is not None and (not math.isfinite(float(min_area)) or min_area < 0):
        raise ValueError(f"min_area must be a finite number >= 0 m^2 or None, got {min_area}")
    if damage_mask is not None and np.shape(damage_mask) != dmap.deviation.shape:
        raise ValueError(f"damage_mask must have shape {dmap.deviation.shape}, got "
                         f"{np.shape(damage_mask)}")
    warn = warnings if warnings is not None else []
    damaged = np.nan_to_num(prob, nan=0.0) >= threshold
    if dmap.n_slices == 0 or not damaged.any():
        return []

    residual = dmap.residual
    tol = auto_tolerance(dmap, k_sigma, min_tolerance) if tolerance is None else float(tolerance)
    low = grow_level(dmap, tol, grow_sigma)
    high: float | np.ndarray = tol
    if tolerance is None and inside_min_tolerance is not None:
        tol_in = min(tol, auto_tolerance(dmap, k_sigma, float(inside_min_tolerance),
                                         sigma=dmap.map_sigma))
        if tol_in < tol:
            rows = damaged[:, None]
            high = np.where(rows, np.float32(tol_in), np.float32(tol))
            low = np.where(rows, grow_level(dmap, tol_in, grow_sigma), low)
    if damage_mask is None:
        min_bins = MIN_CORE_BINS if min_area is None else max(1, math.ceil(
            min_area / dmap.bin_area - 1e-9))
        labels, signs = hysteresis_regions(residual, high, low, min_bins,
                                           observed=dmap.observed)
    else:
        labels, signs = _split_by_sign(np.asarray(damage_mask, bool), residual)

    n_reg = signs.size
    hit = np.zeros(n_reg + 1, bool)
    if n_reg:
        hit_rows = labels[damaged]
        hit[np.unique(hit_rows[hit_rows > 0])] = True
    hit[0] = False
    out: list[report.DamageRange] = []
    covered = np.zeros(dmap.n_slices, bool)
    peak = _peak_map(residual)
    boxes = ndimage.find_objects(labels, max_label=n_reg) if n_reg else []
    for lab in np.flatnonzero(hit):
        box = boxes[lab - 1]
        rng = _region_range(dmap, residual, peak, labels, int(lab), box, int(signs[lab - 1]),
                            prob)
        covered[rng.slice_start:rng.slice_end + 1] = True
        out.append(rng)
    sigma = dmap.map_sigma if math.isfinite(dmap.map_sigma) and dmap.map_sigma > 0 else tol
    significant = FALLBACK_MIN_SIGMA * sigma
    edge_slices = quiet_slices = 0
    for a, b in _runs(damaged & ~covered):
        # Only the parts of a damaged run that no region explains.
        if _touches(covered, a, b, EDGE_SLICES):
            # The classifier's boundary a few slices off a region's: the map's boundary stands.
            edge_slices += b - a + 1
            continue
        rng = _fallback_range(dmap, residual, a, b, prob, low[a:b + 1], peak[:, a:b + 1])
        if rng.max_depth < significant:
            # Nothing beyond the noise there: reporting it would be reporting noise as damage.
            quiet_slices += b - a + 1
            continue
        warn.append(
            f"slices {a}-{b} (z {dmap.z_edges[a] * 1e3:.3f}-{dmap.z_edges[b + 1] * 1e3:.3f} mm) "
            "are labelled damaged but no out-of-tolerance region lies there; reported with the "
            "classifier's z interval and the angles of the largest deviation")
        out.append(rng)
    if edge_slices:
        warn.append(f"{edge_slices} slices labelled damaged just beyond reported ranges show no "
                    "out-of-tolerance deviation; the ranges keep the deviation map's boundaries")
    if quiet_slices:
        warn.append(f"{quiet_slices} slices labelled damaged show no deviation above "
                    f"{FALLBACK_MIN_SIGMA:g} sigma ({significant * 1e6:.0f} um): no range "
                    "reported for them")
    out.sort(key=lambda r: (r.z_start, r.angle_start))
    for i, r in enumerate(out):
        r.id = i
    return out


def _split_by_sign(mask: np.ndarray, residual: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Label a given damage mask into dent (r < 0) and bump (r > 0) regions."""
    labels = np.zeros(mask.shape, np.int32)
    signs = []
    total = 0
    with np.errstate(invalid="ignore"):
        for sign in (-1, 1):
            lab, n = label_wrapped(mask & (sign * residual > 0))
            if n:
                labels = np.where(lab > 0, lab + total, labels)
                signs.append(np.full(n, sign, np.int8))
                total += n
    return labels, (np.concatenate(signs) if signs else np.zeros(0, np.int8))


def _peak_map(residual: np.ndarray) -> np.ndarray:
    """(2, n_slices, n_angles) residual averaged over 3 bins along z and along the angle.

    The deepest point of a range is read from these (the larger of the two at each bin): a
    3-bin mean cuts the noise of the maximum by sqrt(3) while a narrow scratch keeps its depth
    along its own direction. NaN bins do not count in the means.
    """
    finite = np.isfinite(residual)
    v = np.where(finite, residual, 0.0).astype(np.float64)
    w = finite.astype(np.float64)
    out = np.empty((2,) + residual.shape)
    for k, (axis, mode) in enumerate(((0, "nearest"), (1, "wrap"))):
        num = ndimage.uniform_filter1d(v, 3, axis=axis, mode=mode)
        den = ndimage.uniform_filter1d(w, 3, axis=axis, mode=mode)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[k] = np.where(den > 0, num / den, np.nan)
    return out


def _region_range(dmap: DeviationMap, residual: np.ndarray, peak: np.ndarray,
                  labels: np.ndarray, lab: int, box: tuple[slice, slice], sign: int,
                  prob: np.ndarray) -> report.DamageRange:
    """One DamageRange from one labelled region."""
    rows = box[0]
    sub = labels[rows] == lab  # full width: a wrapped region spans the seam
    vals = np.abs(residual[rows][sub]).astype(np.float64)
    deepest = float(np.nanmax(sign * peak[:, rows][:, sub]))
    r0, r1 = rows.start, rows.stop - 1
    cols_occ = sub.any(axis=0)
    c0, c1 = _circular_interval(cols_occ)
    step = dmap.angle_step
    if cols_occ.all():
        a_start, a_end = 0.0, _TWO_PI
    else:
        a_start, a_end = c0 * step, ((c1 + 1) * step) % _TWO_PI
    kind = report.DENT if sign < 0 else report.BUMP
    return report.DamageRange(
        kind=kind, z_start=float(dmap.z_edges[r0]), z_end=float(dmap.z_edges[r1 + 1]),
        angle_start=float(a_start),
        angle_end=float(a_end), max_depth=max(deepest, 0.0), mean_depth=float(vals.mean()),
        area=float(vals.size * dmap.bin_area), volume=float(vals.sum() * dmap.bin_area),
        slice_start=int(r0), slice_end=int(r1), confidence=float(np.mean(prob[r0:r1 + 1])))


def _touches(covered: np.ndarray, a: int, b: int, reach: int) -> bool:
    """Whether slices ``a..b`` lie within ``reach`` slices of a covered slice."""
    lo, hi = max(0, a - reach), min(covered.size, b + reach + 1)
    return bool(covered[lo:a].any() or covered[b + 1:hi].any())


def _fallback_range(dmap: DeviationMap, residual: np.ndarray, a: int, b: int, prob: np.ndarray,
                    low: np.ndarray, peak: np.ndarray) -> report.DamageRange:
    """A range for damaged slices ``a..b`` that no region explains.

    ``peak`` is :func:`_peak_map` over those slices: the depth is read from it, as for regions,
    so the maximum is not the noisiest single bin.
    """
    block = residual[a:b + 1]
    finite = np.isfinite(block)
    if not finite.any():
        return report.DamageRange(
            kind=report.DENT, z_start=float(dmap.z_edges[a]), z_end=float(dmap.z_edges[b + 1]),
            angle_start=0.0, angle_end=_TWO_PI, slice_start=a, slice_end=b,
            confidence=float(np.mean(prob[a:b + 1])))
    mag = np.where(finite, np.abs(block), 0.0)
    i, j = np.unravel_index(int(np.argmax(mag)), mag.shape)
    sign = -1 if block[i, j] < 0 else 1
    with np.errstate(invalid="ignore"):
        grown, _ = label_wrapped(sign * block > low)
    lab = grown[i, j]
    region = grown == lab if lab > 0 else np.zeros_like(finite)
    region[i, j] = True
    vals = np.abs(block[region]).astype(np.float64)
    with np.errstate(invalid="ignore"):
        deepest = float(np.nanmax(sign * peak[:, region]))
    c0, c1 = _circular_interval(region.any(axis=0))
    step = dmap.angle_step
    full = bool(region.any(axis=0).all())
    return report.DamageRange(
        kind=report.DENT if sign < 0 else report.BUMP, z_start=float(dmap.z_edges[a]),
        z_end=float(dmap.z_edges[b + 1]), angle_start=0.0 if full else c0 * step,
        angle_end=_TWO_PI if full else ((c1 + 1) * step) % _TWO_PI,
        max_depth=max(deepest, 0.0) if math.isfinite(deepest) else float(vals.max()),
        mean_depth=float(vals.mean()),
        area=float(vals.size * dmap.bin_area), volume=float(vals.sum() * dmap.bin_area),
        slice_start=a, slice_end=b, confidence=float(np.mean(prob[a:b + 1])))

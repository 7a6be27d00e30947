"""Damaged slices + deviation map -> damage ranges (z interval, angle interval, kind, size).

The classifier (or the threshold detector) says which slices are damaged; the deviation map says
where around the axis and how deep. A range is one connected region of out-of-tolerance bins
(8-connected, wrapping through angle 0, one sign: dents and bumps are separate ranges) that
meets at least one damaged slice, grown by hysteresis to where its deviation leaves the noise
(:func:`threshold_detector.hysteresis_regions`). Two damages at the same z but different angles
are two ranges; damaged slices with no region under them still give a range (the classifier's z
interval, the angles of the strongest deviation there) and a warning.

Two steps make a region's extent the damage's extent:

- **Fragments are joined.** A long scratch or gouge whose bins dip into the noise (a shallow
  stretch, its walls occluded, a sparse scan between two laser lines) comes out as several
  pieces of one sign along its line. Pieces less than :data:`MERGE_GAP` apart, or elongated
  pieces aligned along one line less than :data:`LINE_GAP` apart, are one range when the
  slices between them are damaged (:func:`_merge_fragments`, :func:`_join_lines`). On a
  sparse scan the laser line that crossed a damage's tip leaves a piece too small to be a
  region; within :data:`CHAIN_GAP` of one region, in damaged slices, it is part of that
  region (:func:`_attach_fringe`).
- **The z boundaries are refined** (:func:`_refine_z`). Hysteresis stops where the deviation
  sinks under the grow level, short of the true rim by ``level / slope``: a sloped or shallow
  rim loses bins there. The deviation profile across the boundary is extrapolated to where it
  meets the surrounding surface's level, at most :data:`REFINE_MAX_BINS` beyond the region; a
  step (the first measured bin inside is already deep) is put inside the unmeasured gap before
  it rather than at the gap's outer end, since interpolated bins there only join the two
  measured ends. Around the axis the region's faces stand: an angle bin (1 degree, 0.1-1 mm of
  arc) is already coarse next to a rim, and extrapolating over such bins added more error than
  it removed on the evaluation scans.

Depths are those of the residual map (deviation minus its robust low-order background), which
is the deviation from the nominal with what the nominal fit left behind (radius, axis, ovality
errors) taken out. ``max_depth`` is the largest 3-bin mean, or on a wide region the largest mean
over a window of measured bins when the two differ by no more than noise
(:func:`_averaged_depth`): not a single point.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import ndimage
from scipy.cluster.hierarchy import DisjointSet

from damage_inspection.core import report
from damage_inspection.core.metrics import angle_overlap
from damage_inspection.detect.slicing import DeviationMap
from damage_inspection.detect.threshold_detector import (
    MIN_CORE_BINS,
    MIN_TOLERANCE,
    auto_tolerance,
    grow_level,
    hysteresis_regions,
    label_wrapped,
    renumber_kept,
)

_TWO_PI = 2.0 * math.pi


#: Damaged slices this close to a region's slices are its boundary, not a damage of their own.
EDGE_SLICES = 3
#: Least core level inside the damaged slices, metres (see ``extract_ranges``). 60 um before
#: the passes were registered to the cylinder (``registration``); their offsets then made
#: regions of 30-60 um on intact surface (a 30 um floor gave 50 false ranges on 120 scans, now
#: none more than at 60 um).
INSIDE_MIN_TOLERANCE = 30e-6
#: ... and inside those of a map whose passes were not registered
#: (``DeviationMap.passes_registered`` false: no line stamps, or registration off).
UNREGISTERED_INSIDE_MIN_TOLERANCE = 60e-6
#: A damaged run with no region under it is reported only if its largest deviation is at least
#: this many map sigmas (the largest of a few hundred noise bins is about 3.5 sigma).
FALLBACK_MIN_SIGMA = 5.0
#: A fallback range grows from the columns where the damaged slices' measured bins stand out
#: most: each bin adds what it stands above this many map sigmas (:func:`_fallback_seed`)...
FALLBACK_SEED_SIGMA = 3.0
#: ...capped at this many, so that one wild bin weighs no more than one bin of a damage.
FALLBACK_SEED_CAP = 4.0
#: Damaged slices running on beyond a region's end are a damage of their own only where at
#: least this many measured bins stand :data:`FALLBACK_SEED_SIGMA` out at the fallback's angle
#: (one wild bin is an outlier as often as not).
FALLBACK_MIN_BINS = 2
#: Same-sign regions this close (metres on the surface) with damaged slices between them are
#: one damage (see :func:`_merge_fragments`).
MERGE_GAP = 1e-3
#: ... when the shallower of the two is at least this fraction of the deeper one's depth: the
#: noise beside a deep damage holds pieces of a few map sigmas that would otherwise stretch its
#: range over them (a 0.6 mm gouge 22 degrees wider than it is on a foreign scan), while the
#: pieces of one scratch whose depth varies along it stay one (at 0.25, the seed 0 suite's
#: z boundary p95 went from 1.48 to 1.81 mm).
MERGE_DEPTH_RATIO = 0.1
#: Elongated same-sign pieces along one line at most this far apart (metres) with damaged
#: slices between them are one scratch (see :func:`_join_lines`) ...
LINE_GAP = 3e-3
#: ... when the line between them is within this many degrees of both their axes ...
LINE_ANGLE = 20.0
#: ... and both are at least this elongated (ratio of principal standard deviations).
LINE_ASPECT = 2.0
#: Rows (metres along z) kept on either side of the damaged slices (see ``extract_ranges``):
#: more than a join (LINE_GAP) and a refined boundary (OUTER_BINS) reach ...
BAND_MARGIN = 5e-3
#: ... and rows at a cut edge of that band that no piece of a region may reach.
BAND_GUARD = 12
#: A map is sampled sparsely where its measured bins lie more than this many bins apart (median,
#: along z or around the axis): only there do small pieces form chains or a region's fringe.
SPARSE_SPACING = 1.5
#: A small piece joins a region beside it (:func:`_attach_fringe`) only when at most this share
#: of the bins between them was measured: the gap is the sampling's, not intact surface.
FRINGE_MEASURED_SHARE = 0.5
#: Pieces of a sparse scan's damage this close (metres) form one chain (:func:`_add_chains`).
CHAIN_GAP = 0.5e-3
#: Largest radius (metres) of the window a wide region's depth is averaged over, and at most
#: this fraction of the region's width (see :func:`_averaged_depth`) ...
DEPTH_WINDOW = 0.5e-3
DEPTH_WINDOW_FRACTION = 0.25
#: ... over at least this many measured bins ...
DEPTH_MIN_BINS = 3
#: ... when the largest 3-bin mean is at most this many map sigmas deeper.
DEPTH_NOISE_SIGMA = 4.0
#: Bins beyond a region's face that a refined z boundary may move (see :func:`_rim_offset`).
REFINE_MAX_BINS = 8
#: Bins outside a face whose profile gives the level of the surrounding surface.
OUTER_BINS = 8
#: Most bins inside a face that the rim fit looks at (and at most half the region).
INNER_MAX_BINS = 40
#: The rim is the part of the profile below this fraction of its rise above the surroundings.
RAMP_FRACTION = 0.5
#: Profile values at least this many map sigmas above the surrounding level are on the rim.
RAMP_MARGIN = 1.0
#: How far (map sigmas) the fitted rim line may pass above a resolved bin outward of it.
RIM_TOLERANCE = 1.0
#: Bins at a region's tip (first rows) whose columns, widened by one, carry the edge profile.
TIP_BINS = 3
#: Where in an unresolved gap before a step its boundary is put, from the gap's outer end.
STEP_FRACTION = 0.25
#: Bins above that level a region needs before its width is judged (:func:`_one_bin_across`).
NARROW_MIN_BINS = 3
#: Depth (map sigmas) a region needs before its width is judged.
NARROW_MIN_SIGMA = 10.0
#: Fraction of a region's depth above which its width is judged (a V-groove's floor is
#: narrower than its mouth at any level; a quarter of the way down it is 3/4 of its width).
NARROW_LEVEL = 0.25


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
    inside_min_tolerance: float | str | None = "auto",
    merge_gap: float = MERGE_GAP,
    refine_boundaries: bool = True,
    chain_gap: float = CHAIN_GAP,
    attach_fringe: bool = True,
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
    inside_min_tolerance : float, "auto" or None
        Inside the damaged slices the core level drops to ``k_sigma`` map sigmas, but not below
        this (metres): the classifier has already said a damage is there, so a region there
        only has to stand out of the map's own noise, not the arm-error floor
        (``min_tolerance``) that keeps pass-registration steps out of the rest of the part.
        "auto": :data:`INSIDE_MIN_TOLERANCE` on a map whose passes were registered
        (``dmap.passes_registered``), else :data:`UNREGISTERED_INSIDE_MIN_TOLERANCE`. None: one
        level everywhere. Ignored when ``tolerance`` is given.
    merge_gap : float
        Same-sign regions closer than this on the surface (metres, >= 0) whose gap lies in
        damaged slices are one range (:func:`_merge_fragments`); elongated pieces along one
        line are joined over up to :data:`LINE_GAP` (:func:`_join_lines`). 0: neither.
    refine_boundaries : bool
        Move each region's z boundaries to where its rim profile meets the surrounding level
        (:func:`_refine_z`); False: the region's bin faces.
    chain_gap : float
        On a sparse scan, pieces with too few measured core bins on their own that lie within
        this (metres, >= 0) of each other are one region when together they have enough
        (:func:`_add_chains`); 0: off. Not used with ``damage_mask``, nor on a map whose
        measured bins lie at most :data:`SPARSE_SPACING` bins apart.
    attach_fringe : bool
        Small pieces within ``chain_gap`` of one region, in damaged slices (a laser line's
        crossing of a damage's tapering tip), join that region (:func:`_attach_fringe`);
        False: they are dropped as its fringe.
    warnings : list of str or None
        Appended to with what could not be resolved (damaged slices with no region under them).

    Returns
    -------
    list of report.DamageRange
        Sorted by z_start then angle_start, ids 0..n-1. ``angle_end < angle_start`` when a range
        wraps through 0; a range all around the axis has ``angle_start = 0`` and
        ``angle_end = 2*pi``. Empty when no slice is damaged. ``slice_start``/``slice_end``
        are the slices the z interval overlaps.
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
    if not math.isfinite(float(merge_gap)) or merge_gap < 0:
        raise ValueError(f"merge_gap must be a finite number >= 0 m, got {merge_gap}")
    if not math.isfinite(float(chain_gap)) or chain_gap < 0:
        raise ValueError(f"chain_gap must be a finite number >= 0 m, got {chain_gap}")
    if damage_mask is not None and np.shape(damage_mask) != dmap.deviation.shape:
        raise ValueError(f"damage_mask must have shape {dmap.deviation.shape}, got "
                         f"{np.shape(damage_mask)}")
    if isinstance(inside_min_tolerance, str):
        if inside_min_tolerance != "auto":
            raise ValueError(f"inside_min_tolerance must be a number, 'auto' or None, got "
                             f"{inside_min_tolerance!r}")
        # Where the pass offsets are still in the map they make regions of 30-60 um.
        inside_min_tolerance = (INSIDE_MIN_TOLERANCE if dmap.passes_registered
                                else UNREGISTERED_INSIDE_MIN_TOLERANCE)
    warn = warnings if warnings is not None else []
    damaged = np.nan_to_num(prob, nan=0.0) >= threshold
    if dmap.n_slices == 0 or not damaged.any():
        return []
    if not _sampled_sparsely(dmap):
        # Chains and fringes stand for the laser lines a sparse scan did not take; on a dense
        # one the surface between small pieces was measured, and they are noise.
        chain_gap = 0.0
    opts = dict(tolerance=tolerance, k_sigma=k_sigma, min_area=min_area, grow_sigma=grow_sigma,
                min_tolerance=min_tolerance, inside_min_tolerance=inside_min_tolerance,
                merge_gap=merge_gap, refine_boundaries=refine_boundaries, chain_gap=chain_gap,
                attach_fringe=attach_fringe)
    # Only regions that meet a damaged slice are reported: the work is done on the band of
    # rows around the damaged ones. If anything found there comes near a cut edge of the band
    # (it may reach beyond it), the whole map is worked on instead, so the result is the same.
    rows = np.flatnonzero(damaged)
    margin = math.ceil(BAND_MARGIN / dmap.slice_pitch)
    lo, hi = max(0, int(rows[0]) - margin), min(dmap.n_slices, int(rows[-1]) + 1 + margin)
    if hi - lo < dmap.n_slices:
        band = _rows_of(dmap, lo, hi)
        mask = None if damage_mask is None else np.asarray(damage_mask, bool)[lo:hi]
        found = _extract(band, prob[lo:hi], damaged[lo:hi], mask, warn, lo,
                         (lo > 0, hi < dmap.n_slices), **opts)
        if found is not None:
            return found
    return _extract(dmap, prob, damaged, damage_mask, warn, 0, (False, False), **opts)


def _sampled_sparsely(dmap: DeviationMap) -> bool:
    """Whether the measured bins lie apart (along z or around the axis) by more than
    :data:`SPARSE_SPACING` bins, or the map does not say (no effective spacing)."""
    pitch, step = dmap.effective_pitch, dmap.effective_angle_step
    if not (math.isfinite(pitch) and math.isfinite(step)):
        return True
    return pitch > SPARSE_SPACING * dmap.slice_pitch or step > SPARSE_SPACING * dmap.angle_step


def _rows(level: float | np.ndarray, rows: slice) -> float | np.ndarray:
    """``level[rows]`` for a per-bin level, the level itself for a scalar."""
    return level[rows] if np.ndim(level) == 2 else level


def _crosses(residual: np.ndarray, high: float | np.ndarray, low: float | np.ndarray,
             pieces: np.ndarray) -> bool:
    """Whether a region may run through these rows at a cut edge of the band.

    A hysteresis region grows only through core bins, areas at least 3 x 3 bins above the
    grow level, and a fringe of a few bins beyond them; rows holding none of these (nor a
    piece found in the band) cannot carry a region from beyond the cut into the band.
    """
    if pieces.any():
        return True
    with np.errstate(invalid="ignore"):
        for sign in (-1, 1):
            r = sign * residual
            if np.any(r > high):
                return True
            block = ndimage.minimum_filter(r > low, size=3, mode=("nearest", "wrap"))
            if block[1:-1].any():
                return True
    return False


def _rows_of(dmap: DeviationMap, lo: int, hi: int) -> DeviationMap:
    """The map's slices ``lo..hi-1`` (views; the scalar noise figures of the whole map)."""
    return dataclasses.replace(
        dmap, deviation=dmap.deviation[lo:hi], counts=dmap.counts[lo:hi],
        observed=dmap.observed[lo:hi], background=dmap.background[lo:hi],
        z_edges=dmap.z_edges[lo:hi + 1], warnings=[])


def _extract(dmap: DeviationMap, prob: np.ndarray, damaged: np.ndarray,
             damage_mask: np.ndarray | None, warn: list[str], row0: int,
             cut: tuple[bool, bool], *, tolerance: float | None, k_sigma: float,
             min_area: float | None, grow_sigma: float, min_tolerance: float,
             inside_min_tolerance: float | None, merge_gap: float, refine_boundaries: bool,
             chain_gap: float, attach_fringe: bool) -> list[report.DamageRange] | None:
    """:func:`extract_ranges` on ``dmap`` (slices ``row0..`` of the caller's map).

    ``cut`` says whether the first / last row is a cut through the caller's map; None when a
    piece of a region comes within :data:`BAND_GUARD` rows of such a cut.
    """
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
        labels, signs, pieces = _regions(residual, high, low, dmap, min_bins,
                                         float(chain_gap), damaged if attach_fringe else None)
    else:
        labels, signs = _split_by_sign(np.asarray(damage_mask, bool), residual)
        pieces = labels
    for at_cut, rows in ((cut[0], slice(0, BAND_GUARD)), (cut[1], slice(-BAND_GUARD, None))):
        if at_cut and _crosses(residual[rows], _rows(high, rows), _rows(low, rows),
                               pieces[rows]):
            return None

    n_reg = signs.size
    hit = np.zeros(n_reg + 1, bool)
    if n_reg:
        hit_rows = labels[damaged]
        hit[np.unique(hit_rows[hit_rows > 0])] = True
    hit[0] = False
    if merge_gap > 0 and np.count_nonzero(hit) > 1:
        labels, hit = _merge_fragments(labels, signs, hit, damaged, dmap, float(merge_gap))
    if merge_gap > 0 and np.count_nonzero(hit) > 1:
        labels, hit = _join_lines(labels, signs, hit, damaged, dmap)
    out: list[report.DamageRange] = []
    covered = np.zeros(dmap.n_slices, bool)
    peak = _peak_map(residual, dmap.observed)
    sigma = dmap.map_sigma if math.isfinite(dmap.map_sigma) and dmap.map_sigma > 0 else tol
    boxes = ndimage.find_objects(labels, max_label=n_reg) if n_reg else []
    norm = residual / np.float32(sigma) if refine_boundaries and hit.any() else None
    narrow: dict[int, str] = {}  # id(range) -> the direction it is one bin wide in
    for lab in np.flatnonzero(hit):
        box = boxes[lab - 1]
        rng = _region_range(dmap, residual, peak, labels, int(lab), box, int(signs[lab - 1]),
                            prob)
        across = _one_bin_across(residual, labels, int(lab), box, int(signs[lab - 1]),
                                 rng.max_depth, sigma)
        if across:
            narrow[id(rng)] = across
        if norm is not None:
            _refine_z(rng, dmap, norm, labels, int(lab), box[0], int(signs[lab - 1]))
        covered[rng.slice_start:rng.slice_end + 1] = True
        out.append(rng)
    significant = FALLBACK_MIN_SIGMA * sigma
    edge_slices = quiet_slices = 0
    for a, b in _runs(damaged & ~covered):
        # Only the parts of a damaged run that no region explains. Its first and last
        # EDGE_SLICES beside a region are the classifier's boundary a few slices off the
        # region's: the map's boundary stands. Beyond them may lie a damage of its own (a
        # groove running on from where a gouge ends), if it is not at the region's angles
        # and the passes were registered.
        lo_edge, hi_edge = _edge_rows(covered, a, b, EDGE_SLICES)
        beside = bool(lo_edge or hi_edge)
        # Without registration the arm's pass offsets leave seams along z, lines a run beside
        # a region would take for a groove of its own (6 and 2 more false ranges on two
        # 60-scan suites).
        if beside and (lo_edge + hi_edge > b - a or not dmap.passes_registered):
            edge_slices += b - a + 1
            continue
        rng, support = _fallback_range(dmap, residual, a + lo_edge, b - hi_edge, prob,
                                       low[a + lo_edge:b - hi_edge + 1],
                                       peak[:, a + lo_edge:b - hi_edge + 1])
        if beside and (support < FALLBACK_MIN_BINS or any(
                _angles_meet(rng, r) for r in out
                if r.slice_start - EDGE_SLICES <= b and r.slice_end + EDGE_SLICES >= a)):
            # The region's own damage where the classifier reaches further, or one wild bin.
            edge_slices += b - a + 1
            continue
        edge_slices += lo_edge + hi_edge
        a, b = a + lo_edge, b - hi_edge
        if rng.max_depth < significant:
            # Nothing beyond the noise there: reporting it would be reporting noise as damage.
            quiet_slices += b - a + 1
            continue
        warn.append(
            f"slices {a + row0}-{b + row0} (z {dmap.z_edges[a] * 1e3:.3f}-"
            f"{dmap.z_edges[b + 1] * 1e3:.3f} mm) "
            "are labelled damaged but no out-of-tolerance region lies there; reported with the "
            "classifier's z interval and the angles where the deviation stands out most along "
            "them")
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
        r.slice_start += row0
        r.slice_end += row0
        if id(r) in narrow:
            size = (dmap.radius * dmap.angle_step if narrow[id(r)] == "angle"
                     else dmap.slice_pitch)
            where = "around the axis" if narrow[id(r)] == "angle" else "along z"
            warn.append(f"range {i} (z {r.z_start * 1e3:.3f}-{r.z_end * 1e3:.3f} mm) is one map "
                        f"bin ({size * 1e3:.2f} mm) wide {where}: a narrower groove or pit reads "
                        f"shallower than it is, so its depth {r.max_depth * 1e6:.0f} um is "
                        "likely a lower bound")
    return out


def _one_bin_across(residual: np.ndarray, labels: np.ndarray, lab: int,
                    box: tuple[slice, slice], sign: int, depth: float, sigma: float) -> str:
    """"angle" or "z" when the region is one bin wide in that direction where it is deeper
    than :data:`NARROW_LEVEL` of its depth (the median over its rows, or columns), else "".

    A groove narrower than a bin is averaged with the surface beside it in every bin it
    crosses; the map cannot say how deep its floor is. Only judged on regions deeper than
    :data:`NARROW_MIN_SIGMA` map sigmas (``sigma``), where that level stands out of the
    noise: in a shallower one, single bins above it are noise, not a groove.
    """
    if not depth > NARROW_MIN_SIGMA * sigma:
        return ""
    rows = box[0]
    with np.errstate(invalid="ignore"):
        core = (labels[rows] == lab) & (sign * residual[rows] > NARROW_LEVEL * depth)
    if np.count_nonzero(core) < NARROW_MIN_BINS:
        return ""
    per_row = core.sum(axis=1)
    per_col = core.sum(axis=0)
    if float(np.median(per_row[per_row > 0])) <= 1.0:
        return "angle"
    if float(np.median(per_col[per_col > 0])) <= 1.0:
        return "z"
    return ""


def _near(mask: np.ndarray, gap: float, dmap: DeviationMap) -> np.ndarray:
    """``mask`` grown by half of ``gap`` (metres on the surface) along z and along the arc,
    wrapping in angle: two parts of it within ``gap`` of each other touch."""
    n_ang = mask.shape[1]
    half_r = max(1, math.ceil(0.5 * gap / dmap.slice_pitch))
    half_c = min(max(1, math.ceil(0.5 * gap / (dmap.radius * dmap.angle_step))), n_ang // 2)
    pad = np.concatenate([mask[:, n_ang - half_c:], mask, mask[:, :half_c]], axis=1)
    return ndimage.maximum_filter(pad, size=(2 * half_r + 1, 2 * half_c + 1), mode="constant",
                                  cval=False)[:, half_c:half_c + n_ang]


def _regions(residual: np.ndarray, high: float | np.ndarray, low: float | np.ndarray,
             dmap: DeviationMap, min_bins: int, chain_gap: float,
             damaged: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hysteresis regions with ``min_bins`` measured core bins, then the chains of smaller
    pieces (:func:`_add_chains`; none when ``chain_gap`` is 0).

    One hysteresis pass with a single core bin as the least: its pieces with ``min_bins``
    measured core bins are exactly the regions of ``hysteresis_regions(..., min_bins)`` (the
    least only filters whole pieces after growth and bridging), numbered the same way, and
    the rest are what chains are made of. Returns ``(labels, signs, pieces)``, ``pieces``
    the labels of every piece with a core bin.
    """
    pieces, piece_signs = hysteresis_regions(residual, high, low, 1, observed=dmap.observed)
    n = piece_signs.size
    with np.errstate(invalid="ignore"):
        core = np.abs(residual) > high
    core &= dmap.observed
    n_core = np.bincount(pieces[core], minlength=n + 1)
    keep = n_core >= max(1, min_bins)
    keep[0] = False
    labels = renumber_kept(pieces, keep)
    signs = piece_signs[keep[1:]]
    if chain_gap <= 0 or keep[1:].all():
        return labels, signs, pieces
    small = np.where(keep[pieces], 0, pieces)
    return (*_add_chains(labels, signs, small, piece_signs, core, dmap, min_bins, chain_gap,
                         damaged), pieces)


def _add_chains(labels: np.ndarray, signs: np.ndarray, small: np.ndarray,
                small_signs: np.ndarray, core: np.ndarray, dmap: DeviationMap, min_bins: int,
                gap: float, damaged: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Add the regions of a sparse scan whose core bins lie apart: chains of small pieces.

    On a sparse scan (laser lines further apart than the bins) a scratch is measured only
    where a line crosses it: one or two measured core bins per crossing, the bins between
    interpolated, and no piece reaches ``min_bins`` measured core bins on its own. The
    pieces with fewer (``small``: labels, 0 elsewhere; ``small_signs`` by label; ``core``
    the measured core bins) that lie within ``gap`` of each other and of no accepted region
    of their sign form a chain; a chain with ``min_bins`` measured core bins in all is a
    region (the evidence the hysteresis asks of one piece). Each new chain then takes in the
    other small pieces within :data:`LINE_GAP` of it (a scratch's further crossings), unless
    they are as near another new chain. Small pieces too few for a chain but within ``gap``
    of one accepted region join it (:func:`_attach_fringe`, with ``damaged``: slice flags).

    Returns ``labels`` with the chains added (ids after the existing ones) and their signs.
    """
    labels = labels.copy()
    new_signs = [signs]
    total = signs.size
    for sign in (-1, 1):
        ids = np.flatnonzero(small_signs == sign) + 1
        if ids.size == 0:
            continue
        mine = np.isin(small, ids)
        if not mine.any():
            continue
        accepted = np.isin(labels, np.flatnonzero(signs == sign) + 1)
        groups, n = label_wrapped(_near(mine, gap, dmap))
        chain = np.where(mine, groups, 0)
        keep = np.bincount(chain[core & mine], minlength=n + 1) >= min_bins
        keep[0] = False
        keep[np.unique(groups[accepted])] = False  # beside an accepted region: its fringe
        if damaged is not None and accepted.any():
            labels = _attach_fringe(labels, chain, groups, ~keep, accepted, damaged, dmap, gap)
        k = int(keep.sum())
        if k == 0:
            continue
        chains = renumber_kept(chain, keep, total)
        labels = np.where(chains > 0, chains, labels)
        new_signs.append(np.full(k, sign, np.int8))
        # Further crossings: free pieces within LINE_GAP of exactly one new chain join it.
        free = mine & (chains == 0) & (labels == 0)  # not given to an accepted region
        if free.any():
            reach, m = label_wrapped(_near((chains > 0) | free, LINE_GAP, dmap))
            owner = np.zeros(m + 1, np.int32)
            owners = np.zeros(m + 1, np.int64)
            for lab in range(total + 1, total + k + 1):
                at = np.unique(reach[labels == lab])
                owner[at] = lab
                owners[at] += 1
            owner[owners != 1] = 0
            owner[0] = 0
            join = free & (owner[reach] > 0)
            labels = np.where(join, owner[reach], labels).astype(np.int32)
        total += k
    return labels, np.concatenate(new_signs)


def _attach_fringe(labels: np.ndarray, chain: np.ndarray, groups: np.ndarray,
                   dropped: np.ndarray, accepted: np.ndarray, damaged: np.ndarray,
                   dmap: DeviationMap, gap: float) -> np.ndarray:
    """Give the small pieces within ``gap`` of one accepted region to that region.

    ``chain`` labels the small pieces of one sign by their group (``groups``: the pieces
    grown by half of ``gap``, :func:`_near`); ``accepted`` marks the bins of the accepted
    regions of that sign. A group within ``gap`` of exactly one accepted region, in at least
    one damaged slice (``damaged``, by row), becomes part of it: on a sparse scan the laser
    line that crossed a damage's tapering tip measured a core bin or two there, apart from
    the region by the unmeasured rows before the next line, and the damage reaches that line.
    Groups that form chains of their own (not ``dropped``, by group id) are left to
    :func:`_add_chains`. A group is given only across bins that were not measured (at most
    :data:`FRINGE_MEASURED_SHARE` of the bins between it and the region): on a dense scan the
    measured surface between says the damage stops short of it. Returns the relabelled
    ``labels``.
    """
    observed = dmap.observed
    half_r = max(1, math.ceil(0.5 * gap / dmap.slice_pitch))
    # Only the rows within half a gap of the accepted regions can hold a group that reaches them.
    rows = np.flatnonzero(accepted.any(axis=1))
    r0, r1 = max(0, int(rows[0]) - half_r), min(len(labels), int(rows[-1]) + 1 + half_r)
    cand = np.unique(groups[r0:r1][_near(accepted[r0:r1], gap, dmap)])
    cand = cand[(cand > 0) & dropped[cand]]
    if cand.size == 0:
        return labels
    boxes = ndimage.find_objects(chain)
    out = labels.copy()
    for g in cand.tolist():
        box = boxes[g - 1]
        # The group reaches half a gap beyond its pieces, the owner's bins another half.
        lo, hi = max(0, box[0].start - 2 * half_r), min(len(labels), box[0].stop + 2 * half_r)
        piece = chain[lo:hi] == g
        if not damaged[lo:hi][piece.any(axis=1)].any():
            continue
        owners = np.unique(labels[lo:hi][_near(groups[lo:hi] == g, gap, dmap)
                                          & accepted[lo:hi]])
        if owners.size != 1:
            continue
        # Only across unmeasured bins: where the bins between the piece and the region were
        # measured, the surface there showed no damage, and the piece is noise beside it.
        owner = labels[lo:hi] == owners[0]
        bridge = _near(piece, gap, dmap) & _near(owner, gap, dmap) & ~piece & ~owner
        if np.count_nonzero(bridge & observed[lo:hi]) > FRINGE_MEASURED_SHARE * max(
                1, np.count_nonzero(bridge)):
            continue
        out[lo:hi][piece] = owners[0]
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


def _peak_map(residual: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """(2, n_slices, n_angles) residual averaged over 3 bins along z and along the angle.

    The deepest point of a range is read from these (the larger of the two at each bin): a
    3-bin mean cuts the noise of the maximum by sqrt(3) while a narrow scratch keeps its depth
    along its own direction. Only measured bins (``observed``) count in the means: an
    interpolated bin beside a pit crossed by one line repeats the pit's shallower neighbours,
    and with it the pit read 20-50 % shallow. NaN where none of the three is measured.
    """
    finite = np.isfinite(residual) & np.asarray(observed, bool)
    v = np.where(finite, residual, 0.0).astype(np.float64)
    w = finite.astype(np.float64)
    out = np.empty((2,) + residual.shape)
    for k, (axis, mode) in enumerate(((0, "nearest"), (1, "wrap"))):
        num = ndimage.uniform_filter1d(v, 3, axis=axis, mode=mode)
        den = ndimage.uniform_filter1d(w, 3, axis=axis, mode=mode)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[k] = np.where(den > 0, num / den, np.nan)
    return out


def _averaged_depth(dmap: DeviationMap, residual: np.ndarray, rows: slice, sub: np.ndarray,
                    sign: int, peak_depth: float) -> float:
    """Depth of a wide region from a mean over a window of measured bins, where that is sound.

    The largest 3-bin mean (``peak_depth``) over a region of hundreds of bins is its deepest
    noise as much as its deepest point: on the evaluation scans it read dents, bumps and flats
    ~2 map sigmas too deep. Here the residual is averaged over the measured bins within
    :data:`DEPTH_WINDOW` (at most :data:`DEPTH_WINDOW_FRACTION` of the region's median width
    along z and around the axis, so a narrow scratch is not averaged with its surroundings)
    and the largest such mean in the region, over at least :data:`DEPTH_MIN_BINS` measured
    bins, is the depth, provided the 3-bin peak lies within :data:`DEPTH_NOISE_SIGMA` map
    sigmas of it: then the difference is noise. A larger difference is a real peak the window
    is too wide for (a deep pit, a steep-walled gouge) and ``peak_depth`` stands, as it does
    for a region too narrow for any window.
    """
    sigma = dmap.map_sigma
    if not (math.isfinite(sigma) and sigma > 0 and math.isfinite(peak_depth)):
        return peak_depth
    arc = dmap.radius * dmap.angle_step
    width_arc = float(np.median(sub.sum(axis=1)[sub.any(axis=1)])) * arc
    width_z = float(np.median(sub.sum(axis=0)[sub.any(axis=0)])) * dmap.slice_pitch
    reach = min(DEPTH_WINDOW, DEPTH_WINDOW_FRACTION * min(width_arc, width_z))
    hz, hc = int(reach / dmap.slice_pitch), int(reach / arc)
    if hz == 0 and hc == 0:
        return peak_depth
    lo, hi = max(0, rows.start - hz), min(dmap.n_slices, rows.stop + hz)
    block = residual[lo:hi]
    measured = dmap.observed[lo:hi] & np.isfinite(block)
    v = np.where(measured, sign * block, 0.0).astype(np.float64)
    size = (2 * hz + 1, 2 * min(hc, dmap.angle_bins // 2) + 1)
    num = ndimage.uniform_filter(v, size, mode=("nearest", "wrap"))
    den = ndimage.uniform_filter(measured.astype(np.float64), size, mode=("nearest", "wrap"))
    n = den * (size[0] * size[1])
    inside = np.zeros(block.shape, bool)
    inside[rows.start - lo:rows.stop - lo] = sub
    inside &= n >= DEPTH_MIN_BINS - 1e-6
    if not inside.any():
        return peak_depth
    mean = float((num[inside] / den[inside]).max())
    return mean if peak_depth - mean <= DEPTH_NOISE_SIGMA * sigma else peak_depth


def _region_range(dmap: DeviationMap, residual: np.ndarray, peak: np.ndarray,
                  labels: np.ndarray, lab: int, box: tuple[slice, slice], sign: int,
                  prob: np.ndarray) -> report.DamageRange:
    """One DamageRange from one labelled region."""
    rows = box[0]
    sub = labels[rows] == lab  # full width: a wrapped region spans the seam
    vals = np.abs(residual[rows][sub]).astype(np.float64)
    at = sign * peak[:, rows][:, sub]
    # A region of interpolated bins alone (none measured) has no peak: its largest bin stands.
    deepest = float(np.nanmax(at)) if np.isfinite(at).any() else float(
        np.nanmax(sign * residual[rows][sub]))
    deepest = _averaged_depth(dmap, residual, rows, sub, sign, deepest)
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


def _angles_meet(r1: report.DamageRange, r2: report.DamageRange,
                 margin: float = math.radians(10.0)) -> bool:
    """Whether the angle intervals of two ranges overlap once each is widened by ``margin``
    (a range with equal ends is taken all the way round)."""
    widened = []
    for r in (r1, r2):
        width = (r.angle_end - r.angle_start) % _TWO_PI or _TWO_PI
        if width + 2 * margin >= _TWO_PI:
            return True
        widened.append((r.angle_start - margin, r.angle_end + margin))
    return angle_overlap(widened[0], widened[1]) > 0


def _edge_rows(covered: np.ndarray, a: int, b: int, reach: int) -> tuple[int, int]:
    """Of the uncovered slices ``a..b``, how many at the start and how many at the end lie
    within ``reach`` slices of a covered slice beyond that end (together at most all)."""
    n = b - a + 1
    lo = max(0, a - reach)
    before = np.flatnonzero(covered[lo:a])
    after = np.flatnonzero(covered[b + 1:b + 1 + reach])
    # A covered slice c before the run reaches slices a..c + reach; one after it, d - reach..b.
    first = min(int(before[-1]) + lo + reach - a + 1, n) if before.size else 0
    last = reach - int(after[0]) if after.size else 0
    return first, min(last, n - first)


def _fallback_range(dmap: DeviationMap, residual: np.ndarray, a: int, b: int, prob: np.ndarray,
                    low: np.ndarray, peak: np.ndarray) -> tuple[report.DamageRange, int]:
    """A range for damaged slices ``a..b`` that no region explains, and how many measured
    bins support it (:func:`_fallback_seed`).

    ``peak`` is :func:`_peak_map` over those slices: the depth is read from it, as for regions
    (where none of the region's bins is measured, from its largest bin).
    """
    block = residual[a:b + 1]
    finite = np.isfinite(block)
    if not finite.any():
        return report.DamageRange(
            kind=report.DENT, z_start=float(dmap.z_edges[a]), z_end=float(dmap.z_edges[b + 1]),
            angle_start=0.0, angle_end=_TWO_PI, slice_start=a, slice_end=b,
            confidence=float(np.mean(prob[a:b + 1]))), 0
    i, j, sign, support = _fallback_seed(dmap, block, a, b)
    with np.errstate(invalid="ignore"):
        grown, _ = label_wrapped(sign * block > low)
    lab = grown[i, j]
    region = grown == lab if lab > 0 else np.zeros_like(finite)
    region[i, j] = True
    vals = np.abs(block[region]).astype(np.float64)
    at = sign * peak[:, region]
    deepest = float(np.nanmax(at)) if np.isfinite(at).any() else math.nan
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
        slice_start=a, slice_end=b, confidence=float(np.mean(prob[a:b + 1]))), support


def _fallback_seed(dmap: DeviationMap, block: np.ndarray, a: int, b: int
                   ) -> tuple[int, int, int, int]:
    """The bin ``(i, j)`` a fallback range of slices ``a..b`` (``block`` their residual) grows
    from, its sign, and how many measured bins of its columns stand out with it.

    The largest single deviation of the rows is an outlier as often as damage: a damage too
    sparse for a region (a groove crossed by a few lines, one measured bin each) still stands
    out at the same angle row after row. Each measured bin adds what it stands above
    :data:`FALLBACK_SEED_SIGMA` map sigmas, capped at :data:`FALLBACK_SEED_CAP` (noise adds
    about nothing, one wild bin no more than a damage's bin), summed per sign over a column and
    its neighbours along the rows, among the columns that hold a deviation of
    :data:`FALLBACK_MIN_SIGMA` (the least a fallback range is reported for); the seed is the
    largest deviation of that sign within the columns of most evidence. Without any such
    column it is the largest deviation of the rows.
    """
    finite = np.isfinite(block)
    mag = np.where(finite, np.abs(block), 0.0)
    i, j = np.unravel_index(int(np.argmax(mag)), mag.shape)
    support = 0
    sigma = dmap.map_sigma
    if math.isfinite(sigma) and sigma > 0:
        measured = finite & np.asarray(dmap.observed[a:b + 1], bool)
        with np.errstate(invalid="ignore"):
            norm = np.where(measured, block / np.float32(sigma), 0.0)
        best, pick = 0.0, None
        for sign in (1, -1):
            gain = np.clip(sign * norm - FALLBACK_SEED_SIGMA, 0.0, FALLBACK_SEED_CAP).sum(axis=0)
            gain = gain + np.roll(gain, 1) + np.roll(gain, -1)
            # Only columns holding a deviation a fallback range may be reported for (else an
            # arm's offset summed over the rows could outweigh the one deep bin of a pit).
            tall = (np.where(finite, sign * block, 0.0) >= FALLBACK_MIN_SIGMA * sigma).any(axis=0)
            gain = np.where(_widen(tall), gain, 0.0)
            c = int(np.argmax(gain))
            if gain[c] > best:
                best, pick = float(gain[c]), (sign, c)
        if pick is not None:
            sign, c = pick
            cols = np.zeros(block.shape[1], bool)
            cols[c] = True
            cols = _widen(cols)
            cand = np.where(finite & cols[None, :], sign * block, -np.inf)
            i, j = np.unravel_index(int(np.argmax(cand)), cand.shape)
            support = int(np.count_nonzero(sign * norm[:, cols] > FALLBACK_SEED_SIGMA))
    return int(i), int(j), -1 if block[i, j] < 0 else 1, support


def _merge_fragments(labels: np.ndarray, signs: np.ndarray, hit: np.ndarray, damaged: np.ndarray,
                     dmap: DeviationMap, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Join the reported same-sign regions that are pieces of one damage.

    Two regions are joined when they come within ``gap`` metres of each other on the surface
    (along z and along the arc, each), the slices between them, if any, are damaged (at most
    :data:`EDGE_SLICES` are not): the classifier saw one damage running through the gap, and
    the shallower is at least :data:`MERGE_DEPTH_RATIO` of the deeper one's depth.
    This is what a scratch or gouge needs when stretches of it sink into the noise, its walls
    are occluded or a sparse scan leaves interpolated bins between its pieces; two damages of
    one sign with intact surface between them stay apart unless they are within ``gap``.

    Returns the relabelled ``labels`` (a joined region takes the id of its deepest piece) and
    the updated ``hit`` flags.
    """
    residual = dmap.residual
    half_r = max(1, math.ceil(0.5 * gap / dmap.slice_pitch))
    half_c = max(1, math.ceil(0.5 * gap / (dmap.radius * dmap.angle_step)))
    labels = labels.copy()
    hit = hit.copy()
    n_ang = labels.shape[1]
    half_c = min(half_c, n_ang // 2)
    for sign in (-1, 1):
        ids = np.flatnonzero(hit[1:] & (signs == sign)) + 1
        if ids.size < 2:
            continue
        mine = np.isin(labels, ids)
        # Each piece grown by half the gap: pieces within the gap touch (wrapping in angle).
        pad = np.concatenate([mine[:, n_ang - half_c:], mine, mine[:, :half_c]], axis=1)
        near = ndimage.maximum_filter(pad, size=(2 * half_r + 1, 2 * half_c + 1),
                                      mode="constant", cval=False)[:, half_c:half_c + n_ang]
        groups, n = label_wrapped(near)
        depth = _piece_depths(residual, labels, ids, sign)
        for k in range(1, n + 1):
            members = np.unique(labels[(groups == k) & mine])
            if members.size < 2:
                continue
            spans = sorted((int(rows[0]), int(rows[-1]), int(m)) for m in members
                           for rows in [np.flatnonzero((labels == m).any(axis=1))])
            # Deepest first: each piece joins the deepest piece within the gap that it is
            # alike with (in depth, and with damaged slices between), or starts one of its own.
            rows = np.flatnonzero((groups == k).any(axis=1))
            band = slice(int(rows[0]), int(rows[-1]) + 1)
            order = sorted(spans, key=lambda s: -depth[s[2]])
            roots: list[list] = []  # [root id, first row, last row, depth, bins within gap]
            for first, last, m in order:
                own = labels[band] == m
                for root in roots:
                    lo, hi = sorted(((root[1], root[2]), (first, last)))
                    if (depth[m] >= MERGE_DEPTH_RATIO * root[3] and (root[4] & own).any()
                            and np.count_nonzero(~damaged[lo[1] + 1:hi[0]]) <= EDGE_SLICES):
                        labels[band][own] = root[0]
                        hit[m] = False
                        root[1], root[2] = min(root[1], first), max(root[2], last)
                        root[4] |= _near(own, 2.0 * gap, dmap)  # the union's reach
                        break
                else:
                    roots.append([m, first, last, depth[m], _near(own, 2.0 * gap, dmap)])
    return labels, hit


def _piece_depths(residual: np.ndarray, labels: np.ndarray, ids: np.ndarray, sign: int
                  ) -> dict[int, float]:
    """Deepest residual (metres, along ``sign``) of each labelled piece in ``ids``."""
    depths = ndimage.maximum(np.where(np.isfinite(residual), sign * residual, 0.0), labels, ids)
    return dict(zip(ids.tolist(), np.atleast_1d(depths).tolist(), strict=True))


def _piece_axes(labels: np.ndarray, ids: np.ndarray, dmap: DeviationMap
                ) -> dict[int, tuple[np.ndarray, np.ndarray, float, float, int, int]]:
    """Shape of each piece on the unrolled surface (metres: z, arc).

    Returns ``{id: (centre, unit principal axis, half-length along it, aspect, first row,
    last row)}``; the aspect is the ratio of the principal standard deviations.
    """
    arc = dmap.radius * dmap.angle_step
    n_ang = labels.shape[1]
    out = {}
    boxes = ndimage.find_objects(labels)
    for m in ids:
        box = boxes[m - 1] if m - 1 < len(boxes) else None
        if box is None:
            continue
        r, c = np.nonzero(labels[box[0]] == m)
        if r.size < 2:
            continue
        r = r + box[0].start
        # Columns unwrapped about the piece's circular mean: a piece over angle 0 stays whole.
        theta = c * (_TWO_PI / n_ang)
        mid = math.atan2(float(np.sin(theta).mean()), float(np.cos(theta).mean())) % _TWO_PI
        mid_c = mid / (_TWO_PI / n_ang)
        cu = mid_c + (c - mid_c + 0.5 * n_ang) % n_ang - 0.5 * n_ang
        pts = np.stack([(r + 0.5) * dmap.slice_pitch, (cu + 0.5) * arc], axis=1)
        centre = pts.mean(axis=0)
        var, vec = np.linalg.eigh(np.cov((pts - centre).T))
        axis = vec[:, 1]
        along = (pts - centre) @ axis
        aspect = math.sqrt(max(float(var[1]), 0.0) / max(float(var[0]), 1e-24))
        out[int(m)] = (centre, axis, 0.5 * float(along.max() - along.min()), aspect,
                       int(r.min()), int(r.max()))
    return out


def _join_lines(labels: np.ndarray, signs: np.ndarray, hit: np.ndarray, damaged: np.ndarray,
                dmap: DeviationMap) -> tuple[np.ndarray, np.ndarray]:
    """Join elongated same-sign pieces that lie along one line: the pieces of one scratch.

    Two pieces join when both are elongated (principal aspect >= :data:`LINE_ASPECT`), the
    line between their centres runs within :data:`LINE_ANGLE` degrees of both their axes, the
    gap between their ends along it is at most :data:`LINE_GAP`, the slices between them
    are damaged (at most :data:`EDGE_SLICES` are not) and their depths are alike (as in
    :func:`_merge_fragments`). A scratch crossing a sparse scan, or
    sinking into the noise over a stretch, leaves such pieces further apart than
    :data:`MERGE_GAP`; two separate damages are rarely both elongated and aligned with each
    other. Returns the relabelled ``labels`` and updated ``hit``.
    """
    residual = dmap.residual
    labels = labels.copy()
    hit = hit.copy()
    circ = dmap.radius * _TWO_PI
    cos_max = math.cos(math.radians(LINE_ANGLE))
    for sign in (-1, 1):
        ids = np.flatnonzero(hit[1:] & (signs == sign)) + 1
        if ids.size < 2:
            continue
        geo = _piece_axes(labels, ids, dmap)
        keys = sorted((k for k in geo if geo[k][3] >= LINE_ASPECT), key=lambda k: geo[k][4])
        depth = _piece_depths(residual, labels, ids, sign)
        pieces = DisjointSet(keys)
        for i, a in enumerate(keys):
            ca, xa, la, _, a0, a1 = geo[a]
            for b in keys[i + 1:]:
                if min(depth[a], depth[b]) < MERGE_DEPTH_RATIO * max(depth[a], depth[b]):
                    continue
                cb, xb, lb, _, b0, b1 = geo[b]
                d = cb - ca
                d[1] = (d[1] + 0.5 * circ) % circ - 0.5 * circ
                dist = float(np.hypot(d[0], d[1]))
                if dist <= 0.0 or dist - la - lb > LINE_GAP:
                    continue
                if abs(d @ xa) < cos_max * dist or abs(d @ xb) < cos_max * dist:
                    continue
                (_, end), (start, _) = sorted(((a0, a1), (b0, b1)))
                if np.count_nonzero(~damaged[end + 1:start]) > EDGE_SLICES:
                    continue
                pieces.merge(a, b)
        for k in keys:
            top = pieces[k]
            if top != k:
                labels[labels == k] = top
                hit[k] = False
    return labels, hit


def _refine_z(rng: report.DamageRange, dmap: DeviationMap, norm: np.ndarray,
              labels: np.ndarray, lab: int, rows: slice, sign: int) -> None:
    """Move ``rng``'s z boundaries to where the region's rim meets the surrounding level.

    ``norm`` is the residual in map sigmas. Each end is refined on its own profile
    (:func:`_edge_profile`, :func:`_rim_offset`); ``slice_start``/``slice_end`` follow.
    """
    r0, r1 = rows.start, rows.stop - 1
    n = dmap.n_slices
    lo = max(0, r0 - OUTER_BINS)
    hi = min(n, r1 + 1 + OUTER_BINS)
    window = labels[lo:hi]
    with np.errstate(invalid="ignore"):
        # Other regions' bins are not this damage's surroundings.
        v = np.where((window == 0) | (window == lab), sign * norm[lo:hi], np.nan)
    mine = window == lab
    obs = dmap.observed[lo:hi]
    start = _edge_offset(v, obs, mine, r0 - lo, r1 - lo)
    end = _edge_offset(v[::-1], obs[::-1], mine[::-1], hi - 1 - r1, hi - 1 - r0)
    pitch = dmap.slice_pitch
    z_lo, z_hi = float(dmap.z_edges[0]), float(dmap.z_edges[-1])
    z_start = max(z_lo, float(dmap.z_edges[r0]) - start * pitch)
    z_end = min(z_hi, float(dmap.z_edges[r1 + 1]) + end * pitch)
    if not z_start < z_end:
        return
    rng.z_start, rng.z_end = z_start, z_end
    # The slices the interval overlaps (a boundary on a slice face does not reach past it).
    rng.slice_start = int(np.clip(math.floor((z_start - z_lo) / pitch + 1e-9), 0, n - 1))
    rng.slice_end = int(np.clip(math.ceil((z_end - z_lo) / pitch - 1e-9) - 1,
                                rng.slice_start, n - 1))


def _edge_offset(v: np.ndarray, obs: np.ndarray, mine: np.ndarray, first: int, last: int
                 ) -> float:
    """Bins outward of the face before row ``first`` (region in rows ``first..last``) at which
    the region's rim meets the surrounding level; see :func:`_rim_offset`.

    The profile runs over the columns where the region reaches furthest in z (its first
    :data:`TIP_BINS` rows, then as far in as the rim goes, widened by a column): beyond the
    boundary that is where the damage ends last, and other columns would only add noise.
    """
    n_in = max(1, min(INNER_MAX_BINS, (last - first + 2) // 2))
    tip = mine[first:first + TIP_BINS].any(axis=0)
    cols = _widen(tip)
    inner = slice(first, first + n_in)
    e_in = _edge_profile(v[inner], obs[inner], cols)
    fin = np.isfinite(e_in)
    if fin.any():
        # The columns of the rim as far in as the fit reaches, not only of the tip rows.
        deep = np.flatnonzero(fin & (e_in >= RAMP_FRACTION * np.nanmax(e_in)))
        k_rim = int(deep[0]) if deep.size else 0
        cols = _widen(mine[first:first + max(k_rim + 1, TIP_BINS)].any(axis=0))
        e_in = _edge_profile(v[inner], obs[inner], cols)
    lo = max(0, first - OUTER_BINS)
    e_out = _edge_profile(v[lo:first], obs[lo:first], cols)[::-1]
    return _rim_offset(e_out, e_in, REFINE_MAX_BINS)


def _widen(cols: np.ndarray) -> np.ndarray:
    """Columns and their neighbours (wrapping through angle 0)."""
    return cols | np.roll(cols, 1) | np.roll(cols, -1)


def _edge_profile(v: np.ndarray, obs: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Per row, the largest measured value of ``v`` over ``cols``; NaN where not resolved.

    A row is resolved when its largest finite value over ``cols`` (interpolated bins
    included) is a measured bin or lies next to one in the same row. An interpolated bin
    only joins measured bins along z; where the deepest bin of a row is such a bin with no
    measurement beside it, the row's measured bins say nothing about the damage there (they
    may lie beside a narrow tip), and the row is left out. Beside a measured bin the surface
    is smooth on the scale of a bin, and the measurement overrules the interpolation.
    """
    if not cols.any():
        return np.full(len(v), np.nan)
    vv = v[:, cols]
    fin = np.isfinite(vv)
    near = obs.copy()
    near[:, 1:] |= obs[:, :-1]
    near[:, :-1] |= obs[:, 1:]
    near[:, 0] |= obs[:, -1]
    near[:, -1] |= obs[:, 0]
    measured = np.where(fin & obs[:, cols], vv, -np.inf).max(axis=1)
    k = np.argmax(np.where(fin, vv, -np.inf), axis=1)
    rows = np.arange(len(v))
    resolved = fin[rows, k] & near[:, cols][rows, k] & np.isfinite(measured)
    return np.where(resolved, measured, np.nan)


def _rim_offset(e_out: np.ndarray, e_in: np.ndarray, max_out: float) -> float:
    """Where a rim meets the surrounding level, in bins outward of the region's face.

    Parameters
    ----------
    e_out : (k,) float
        Edge profile (map sigmas, NaN unresolved) of the bins outside the face, nearest first:
        bin ``j`` is centred at ``-(j + 0.5)``.
    e_in : (m,) float
        Of the bins inside, from the face inward: bin ``j`` centred at ``j + 0.5``.
    max_out : float
        Farthest the boundary may move outward, bins.

    The surrounding level is the median of ``e_out`` (a maximum over several columns of noise
    sits above zero, and a registration offset may shift it). The rim is the part of
    ``e_in`` below :data:`RAMP_FRACTION` of its peak and at least :data:`RAMP_MARGIN` above
    that level; a straight line fitted to it is followed outward to the level (a cap's
    profile is close to linear near its rim), but not beyond the first rim bin inward, nor
    more than ``max_out`` bins out, nor where it would pass more than :data:`RIM_TOLERANCE`
    above the nearest resolved bin outward of the rim. With fewer than two rim bins the edge
    is a step: the boundary lies in the gap between the last resolved bin before it and the
    first deep one, and is put :data:`STEP_FRACTION` of the way in from the outer end. Nothing
    was measured in the gap: a sloped rim hidden there ends near its outer end (the map's
    interpolation across it is then right), a true step lies anywhere in it; a quarter of the
    way did better on the evaluation scans than either end or the middle. The gap may lie
    inside the region when its edge bins are interpolated. Returns 0 when the profile cannot
    say (fewer than two resolved bins outside, nothing above the level).
    """
    fin_out = np.isfinite(e_out)
    fin_in = np.isfinite(e_in)
    if np.count_nonzero(fin_out) < 2 or not fin_in.any():
        return 0.0
    level = float(np.median(e_out[fin_out]))
    peak = float(np.nanmax(e_in))
    if peak <= level + RAMP_MARGIN:
        return 0.0  # nothing inside stands above the surroundings
    k_deep = int(np.flatnonzero(fin_in & (e_in - level >= RAMP_FRACTION * (peak - level)))[0])
    x = np.arange(k_deep + 1) + 0.5
    e = e_in[:k_deep + 1]
    rim = np.isfinite(e) & (e >= level + RAMP_MARGIN)
    k_rim = int(np.flatnonzero(rim)[0]) if rim.any() else k_deep
    # The nearest resolved bin outward of the rim: the surface there is at its level.
    before = np.flatnonzero(np.isfinite(e[:k_rim]))
    if before.size:
        x_lo, e_lo = before[-1] + 0.5, float(e[before[-1]])
    else:
        j = int(np.flatnonzero(fin_out)[0])
        x_lo, e_lo = -(j + 0.5), float(e_out[j])
    if np.count_nonzero(rim) < 2:
        return float(min(-(x_lo + STEP_FRACTION * (x[k_deep] - x_lo)), max_out))
    x, e = x[rim], e[rim]
    xm, em = float(x.mean()), float(e.mean())
    slope = float(((x - xm) * (e - em)).sum() / ((x - xm) ** 2).sum())
    if slope <= 0.0:
        return 0.0
    # The line may not run more than RIM_TOLERANCE above the resolved bin outward of the rim:
    # a rim steeper at its foot than further in (a steep-walled dent) is not extrapolated
    # past surface measured at its level.
    x0 = max(xm - (em - level) / slope, x_lo - (e_lo - level + RIM_TOLERANCE) / slope)
    x0 = min(max(x0, -max_out), float(x[0]))
    return float(-x0)


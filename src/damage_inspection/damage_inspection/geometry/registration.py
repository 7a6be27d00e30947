"""Per-pass registration against the fitted cylinder (ROS-free, numpy in, numpy out).

An articulated arm places each pass of the scanner with its own small rigid error (the arm's
volumetric error, about 0.040 mm for the RS4 on a ROMER arm): the passes of one scan disagree
by tens of micrometres where they overlap, and each pass sits a little off the nominal
cylinder in a pattern that spans its whole arc. Those offsets are regions of the same depth,
size and shape as shallow damage. Each pass is therefore registered to the cylinder fitted to
the whole scan before the deviation map is built.

Passes are told apart by the operator's pauses: a gap between consecutive laser lines much
longer than the line period (:func:`scan_assembly.passes_from_stamps`). Input without stamps (a
point file, a bag converted from one) but still in scan order is cut where the side of the part
that the scanner faces jumps (:func:`passes_from_sequence`): every pass sees the part from its
own azimuth; once the passes are fitted, each end is settled where the lines on either side fit
their own pass's correction (:func:`settle_pass_ends`). :func:`register_scan` chooses. A rigid
motion of a pass moves its points radially by (to first order in the small rotation)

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

from damage_inspection.core.robust import MAD_TO_SIGMA

#: Without stamps, a pass ends where the mean direction (about the axis) of the next
#: points turns from that of the points before by more than this (radians) ...
SEQUENCE_JUMP = math.radians(30.0)
#: ... over windows of this share of the points, within the bounds below ...
SEQUENCE_WINDOW_SHARE = 0.01
SEQUENCE_WINDOW_MIN = 500
SEQUENCE_WINDOW_MAX = 20_000
#: ... where both windows' points lie on one side (mean resultant length at least this: a
#: pass sees an arc of at most about 180 degrees, 0.64; points spread around the whole part
#: have no direction to jump) ...
SEQUENCE_MIN_RESULTANT = 0.3
#: ... and when the points are in scan order: neighbours in the array are closer than this
#: share of the distance between points half the array apart (shuffled or voxel-ordered
#: points have both about equal).
SEQUENCE_ORDER_RATIO = 0.1
#: Pairs of points the order test looks at, and surface points the jumps are looked for on.
ORDER_SAMPLE = 5000
SEQUENCE_SAMPLE = 400_000
#: In scan order the points run along laser lines, each across much of the side facing the
#: scanner: the median run of the angle one way spans at least this arc (radians) or this
#: length (metres) of the surface (simulated scans: 100-147 degrees, 14 mm and more). Points
#: sorted in space (an export ordered by voxel) run through one cell (at most 39 degrees and
#: 4 mm for 1-5 mm cells): their jumps between cells are no passes.
SEQUENCE_MIN_LINE_ARC = math.radians(60.0)
SEQUENCE_MIN_LINE_LENGTH = 10e-3
#: Consecutive surface points the line test looks at, and the most passes a scan in scan
#: order is taken to have (more: the order is not of passes).
LINE_SAMPLE = 20_000
SEQUENCE_MAX_PASSES = 16
#: A laser line starts where the step between consecutive points is this many times their
#: median step (the jump back across the arc; ``line_cuts.group_into_lines`` uses the same).
LINE_JUMP = 8.0
#: Surface points either side of a pass's end that :func:`settle_pass_ends` may move it by,
#: and the least gain (metres of capped residual per point moved) that moves it.
SETTLE_POINTS = 2000
SETTLE_MIN_GAIN = 3e-6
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
#: The warning of a scan whose passes nothing told apart (:func:`register_scan`).
UNTOLD_PASSES = ("passes not registered to the cylinder: neither pauses in the line stamps nor "
                 "the point order tell them apart; if the scan has several passes, the arm's "
                 "offsets between them stay in the map, and the range stage keeps its higher "
                 "floor inside damaged slices")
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
    ``points`` (P,): points per pass; ``warnings``: passes left alone or corrected by much;
    ``passes_from``: what told the passes apart, ``"stamps"`` (the operator's pauses),
    ``"scan order"`` (:func:`passes_from_sequence`) or ``""`` (nothing: :func:`register_scan`
    left the scan as one pass); ``z_centre``, ``z_half``: the axial
    position and half length that ``zeta`` is normalised by, metres.
    """

    coefficients: np.ndarray
    max_offset: np.ndarray
    points: np.ndarray
    warnings: list[str] = field(default_factory=list)
    passes_from: str = "stamps"
    z_centre: float = 0.0
    z_half: float = 1.0

    def correction(self, k: int, z: np.ndarray, angle: np.ndarray) -> np.ndarray:
        """The radial correction (metres, float64) that pass ``k`` takes off at ``z, angle``;
        zeros for a pass left alone."""
        coef = self.coefficients[k] if 0 <= k < len(self.coefficients) else np.full(4, np.nan)
        phi = np.asarray(angle, dtype=np.float64)
        if not np.isfinite(coef[0]):
            return np.zeros(phi.shape)
        zeta = (np.asarray(z, dtype=np.float64) - self.z_centre) / self.z_half
        return np.cos(phi) * (coef[0] + coef[1] * zeta) + np.sin(phi) * (coef[2] + coef[3] * zeta)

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


def passes_from_sequence(z: np.ndarray, angle: np.ndarray, rho: np.ndarray, radius: float,
                         z_range: tuple[float, float] | None = None,
                         inlier_band: float | None = None) -> np.ndarray:
    """Pass index of every point of a scan without line stamps, from the point order alone.

    Each pass of an articulated-arm scan sees the part from its own azimuth, so in scan order
    the side of the part the points lie on jumps where a pass ends. With ``u = exp(i angle)``
    and windows of ``W`` points (:data:`SEQUENCE_WINDOW_SHARE` of them, clipped to
    :data:`SEQUENCE_WINDOW_MIN`..:data:`SEQUENCE_WINDOW_MAX`), the turn between the mean of
    ``u`` over the ``W`` points before index ``i`` and over the ``W`` points from ``i`` on is
    largest where a pass ends (each window then holds one pass only). A pass ends near each
    run's peak of that turn above :data:`SEQUENCE_JUMP`, where both windows have a mean
    resultant length of at least :data:`SEQUENCE_MIN_RESULTANT`. A pass holds at least
    ``2 W`` surface points; of the two ends of a shorter one, the one with the smaller turn
    goes. Each end is then put where the points split best between the two passes' arcs
    (:func:`_refine_cut`): on simulated scans, within a few points of the true end.

    Only points on the lateral surface (inside ``z_range``, within ``inlier_band`` of the
    radius) are judged: an end face, seen at the start of a sweep, lies all round the axis.
    Each other point takes the pass of the surface point before it. Two passes from nearly
    the same azimuth stay one (registered together); a pass cut in two is registered as two.

    Parameters
    ----------
    z, angle, rho : (N,) arrays
        Part-frame cylindrical coordinates of the points (metres, radians), in the order they
        were measured.
    radius : float
        Nominal radius, metres.
    z_range, inlier_band
        As :func:`register_passes`'s.

    Returns
    -------
    (N,) int32, 0 for the first pass. All zeros when the order says nothing: fewer than two
    windows of points, points not in scan order (:data:`SEQUENCE_ORDER_RATIO`), points that
    do not run along laser lines (:func:`_runs_like_lines`: sorted in space), more than
    :data:`SEQUENCE_MAX_PASSES` passes, or no jump.
    """
    angle = np.asarray(angle).reshape(-1)
    out = np.zeros(angle.size, dtype=np.int32)
    band = inlier_band if inlier_band is not None else min(1e-3, 0.1 * radius)
    z = np.asarray(z).reshape(-1)
    lo, hi = z_range if z_range is not None else (-np.inf, np.inf)
    with np.errstate(invalid="ignore"):
        judged = np.flatnonzero((np.abs(np.asarray(rho).reshape(-1) - radius) < band)
                                & (z >= lo) & (z <= hi))
    n = judged.size
    w = int(np.clip(round(SEQUENCE_WINDOW_SHARE * n), SEQUENCE_WINDOW_MIN, SEQUENCE_WINDOW_MAX))
    if n < 2 * w:
        return out
    # The order test on a sample of neighbouring and of far pairs: medians of thousands.
    pick = np.unique(np.linspace(0, n - 2, min(n - 1, ORDER_SAMPLE)).astype(np.int64))
    near = _distance(z, angle, radius, judged[pick], judged[pick + 1])
    half = n // 2
    pick = np.unique(np.linspace(0, n - half - 1, min(n - half, ORDER_SAMPLE)).astype(np.int64))
    far = _distance(z, angle, radius, judged[pick], judged[pick + half])
    with np.errstate(invalid="ignore"):
        if not np.nanmedian(near) < SEQUENCE_ORDER_RATIO * np.nanmedian(far):
            return out
    if not _runs_like_lines(z, angle, radius, judged):
        return out
    # The jumps are found on every q-th surface point (a window's mean direction needs no
    # more), the ends then placed at full resolution near each (_refine_cut).
    q = max(1, n // SEQUENCE_SAMPLE)
    ws = max(1, w // q)
    u = np.exp(1j * angle[judged[::q]].astype(np.float64))
    u[~np.isfinite(u)] = 0.0
    ns = u.size
    c = np.zeros(ns + 1, dtype=np.complex128)
    np.cumsum(u, out=c[1:])
    del u
    # The turn on a coarse grid finds the jumps, then at every sampled point near each for
    # its peak.
    stride = max(1, ws // 64)
    grid = np.arange(ws, ns - ws + 1, stride)
    hot = np.concatenate([[0], (_turn(c, grid, ws) > SEQUENCE_JUMP).astype(np.int8), [0]])
    edges = np.flatnonzero(np.diff(hot))
    cuts, turns = [], []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        fine = np.arange(max(ws, int(grid[a]) - stride),
                         min(ns - ws, int(grid[b - 1]) + stride) + 1)
        turn = _turn(c, fine, ws)
        cuts.append(q * int(fine[np.argmax(turn)]))
        turns.append(float(turn.max()))
    # A pass holds at least two windows of surface points: where the sweep runs off an end
    # of the part few surface points are left, and their windows turn without a new pass.
    while cuts:
        sizes = np.diff([0, *cuts, n])
        short = int(np.argmin(sizes))
        if sizes[short] >= 2 * w:
            break
        sides = [k for k in (short - 1, short) if 0 <= k < len(cuts)]
        drop = min(sides, key=lambda k: turns[k])
        del cuts[drop], turns[drop]
    if len(cuts) + 1 > SEQUENCE_MAX_PASSES:
        return out
    bounds = [0, *cuts, n]
    for k in range(1, len(bounds) - 1):
        bounds[k] = _refine_cut(z, angle, radius, judged, bounds[k - 1], bounds[k],
                                bounds[k + 1], w)
        # From the first surface point of the new pass on (the points before it that were
        # not judged stay with the pass before).
        out[judged[bounds[k]]:] += 1
    return out


def _runs_like_lines(z: np.ndarray, angle: np.ndarray, radius: float, judged: np.ndarray
                     ) -> bool:
    """Whether the surface points ``judged`` run along laser lines.

    Along a line the angle moves one way, ray after ray, across the side facing the scanner;
    the next line starts with a jump back. So over :data:`LINE_SAMPLE` consecutive points from
    the middle of the scan, the runs of one sign of the angle step (3 points or more) must
    span, in the median, :data:`SEQUENCE_MIN_LINE_ARC` or :data:`SEQUENCE_MIN_LINE_LENGTH`
    of the surface. (Steps by length do not cut lines reliably: near the silhouette the rays
    land far apart.) Points sorted by voxel run, in scan order, only through one cell.
    """
    mid = judged.size // 2
    rows = judged[max(0, mid - LINE_SAMPLE // 2):mid + LINE_SAMPLE // 2]
    with np.errstate(invalid="ignore"):
        step = np.angle(np.exp(1j * np.diff(angle[rows].astype(np.float64))))
    step = step[np.isfinite(step)]
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(np.sign(step)) != 0) + 1,
                             [step.size]])
    long_enough = np.diff(bounds) >= 3
    if not long_enough.any():
        return False
    sums = np.add.reduceat(step, bounds[:-1]) if step.size else np.zeros(0)
    span = float(np.median(np.abs(sums[long_enough])))
    return span >= SEQUENCE_MIN_LINE_ARC or radius * span >= SEQUENCE_MIN_LINE_LENGTH


def _refine_cut(z: np.ndarray, angle: np.ndarray, radius: float, judged: np.ndarray, lo: int,
                cut: int, hi: int, w: int) -> int:
    """The end of a pass (a position in ``judged``, the surface points) within ``2 w`` points
    of ``cut`` that best splits their angles between the arcs that the two passes see.

    The turn peaks where the windows hold one pass each only where both are alike all
    through; where a sweep runs off the part's end its last lines see a narrower arc, and the
    peak moves. Each pass's arc is its histogram of angles (10-degree bins, one added to
    every bin) away from the cut; the end is where the log-likelihood of the points before it
    under the first pass and after it under the second is largest, among the starts of lines
    (a step on the unrolled surface from the point before more than :data:`LINE_JUMP` times
    the median step there: the jump back across the arc) if there are any: a line is
    measured whole by one pass, and a point where two passes' arcs overlap says little on its
    own, a whole line much more.
    """
    before = angle[judged[max(lo, cut - 8 * w):max(lo, cut - w)]]
    after = angle[judged[min(hi, cut + w):min(hi, cut + 8 * w)]]
    if before.size < w // 2 or after.size < w // 2:
        return cut
    edges = np.linspace(0.0, 2.0 * math.pi, 37)

    def log_density(a: np.ndarray) -> np.ndarray:
        h = np.histogram(np.mod(a, 2.0 * math.pi), edges)[0] + 1.0
        return np.log(h / h.sum())

    a, b = max(lo + 1, cut - 2 * w), min(hi - 1, cut + 2 * w)
    rows = judged[a - 1:b]
    bins = np.clip((np.mod(angle[rows[1:]], 2.0 * math.pi) * (36 / (2.0 * math.pi)))
                   .astype(int), 0, 35)
    gain = (log_density(before) - log_density(after))[bins]
    score = np.concatenate([[0.0], np.cumsum(gain)])  # score[j]: the pass ends at a + j
    starts = _line_starts(z, angle, radius, rows) - 1  # j: a line starts at a + j
    if starts.size:
        return a + int(starts[np.argmax(score[starts])])
    return a + int(np.argmax(score))


def _line_starts(z: np.ndarray, angle: np.ndarray, radius: float, rows: np.ndarray
                 ) -> np.ndarray:
    """Positions ``j`` (1 .. ``len(rows) - 1``) where a laser line starts at point
    ``rows[j]``: a step on the unrolled surface from ``rows[j - 1]`` of more than
    :data:`LINE_JUMP` times the median step over ``rows`` (the jump back across the arc).

    Near the silhouette, where rays land far apart, a line may be cut more than once: that
    only adds candidate ends, it does not lose the true one.
    """
    step = _distance(z, angle, radius, rows[:-1], rows[1:])
    with np.errstate(invalid="ignore"):
        return np.flatnonzero(step > LINE_JUMP * np.nanmedian(step)) + 1


def _distance(z: np.ndarray, angle: np.ndarray, radius: float, a: np.ndarray, b: np.ndarray
              ) -> np.ndarray:
    """Distance on the unrolled surface between points ``a`` and ``b`` (index arrays); NaN
    where either is not finite."""
    with np.errstate(invalid="ignore"):
        turn = np.angle(np.exp(1j * (angle[b].astype(np.float64) - angle[a])))
        return np.hypot(z[b].astype(np.float64) - z[a], radius * turn)


def _turn(c: np.ndarray, at: np.ndarray, w: int) -> np.ndarray:
    """Angle (radians) between the mean directions of the ``w`` points before and from each
    index ``at``, from the cumulative sum ``c`` of ``exp(i angle)``; 0 where either window is
    spread round the axis (mean resultant under :data:`SEQUENCE_MIN_RESULTANT`)."""
    before, after = c[at] - c[at - w], c[at + w] - c[at]
    sided = np.minimum(np.abs(before), np.abs(after)) >= SEQUENCE_MIN_RESULTANT * w
    return np.where(sided, np.abs(np.angle(after * np.conj(before))), 0.0)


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
        spread[i] = MAD_TO_SIGMA * np.median(np.abs(values - med[i]))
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
                 else MAD_TO_SIGMA * float(np.median(np.abs(r - np.median(r)))))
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
    result.z_centre, result.z_half = mid, half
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


def settle_pass_ends(z: np.ndarray, angle: np.ndarray, rho: np.ndarray, radius: float,
                     pass_index: np.ndarray, registration: PassRegistration,
                     z_range: tuple[float, float] | None = None,
                     inlier_band: float | None = None) -> int:
    """Move each end between passes found in the point order to the line start where the
    points on either side fit their own pass's correction best; ``rho`` (corrected by
    :func:`register_passes`) and ``pass_index`` are updated in place.

    Where two passes' arcs overlap much, a whole line at a pass's end may sit where both
    passes see the part, and the angles alone (:func:`passes_from_sequence`) cannot say whose
    it is. Once both passes are fitted it can: the line's points lie on the cylinder with its
    own pass's correction and tens of micrometres off with the other's, as far as the two
    corrections differ there (where they do not, it does not matter whose the line is). Among
    line starts within :data:`SETTLE_POINTS` surface points of each end, the end goes where the
    summed loss of the surface points between them is least, each point corrected by the pass
    of its side, if moving it there gains at least :data:`SETTLE_MIN_GAIN` per point moved;
    the loss is the absolute residual capped at three times the points' robust scale, so that
    a damage, off under either correction, weighs the same on both sides.

    Returns the number of points moved to the other pass.
    """
    pass_index = np.asarray(pass_index)
    change = np.diff(pass_index)
    if not change.any() or np.any(change < 0):
        return 0  # one pass, or passes not in scan order: nothing to settle
    ends = np.flatnonzero(change) + 1
    z = np.asarray(z).reshape(-1)
    band = inlier_band if inlier_band is not None else min(1e-3, 0.1 * radius)
    lo, hi = z_range if z_range is not None else (-np.inf, np.inf)
    with np.errstate(invalid="ignore"):
        # The band of register_passes, widened by the most a pass is moved unremarked: rho
        # is corrected already.
        judged = np.flatnonzero((np.abs(rho - radius) < band + LARGE_OFFSET)
                                & (z >= lo) & (z <= hi))
    if judged.size < 3:
        return 0
    moved = 0
    for e in ends:
        before, after = int(pass_index[e - 1]), int(pass_index[e])
        at = int(np.searchsorted(judged, e))
        first = max(1, at - SETTLE_POINTS + 1)
        # Line starts near the end (rows[k] is the surface point at first - 1 + k).
        near = first - 1 + _line_starts(z, angle, radius,
                                        judged[first - 1:min(judged.size, at + SETTLE_POINTS)])
        cand = np.union1d(near, [at])
        a, b = int(cand[0]), int(cand[-1])
        if b <= a:
            continue
        rows = judged[a:b]
        zr, ar = z[rows], angle[rows]
        # The points as measured, then as each pass would correct them.
        raw = rho[rows].astype(np.float64) - radius + np.where(
            rows < e, registration.correction(before, zr, ar),
            registration.correction(after, zr, ar))
        res_a = raw - registration.correction(before, zr, ar)
        res_b = raw - registration.correction(after, zr, ar)
        scale = MAD_TO_SIGMA * float(np.median(np.abs(np.where(rows < e, res_a, res_b))))
        cap = 3.0 * max(scale, MIN_SCALE)
        loss_a, loss_b = np.minimum(np.abs(res_a), cap), np.minimum(np.abs(res_b), cap)
        # What moving the end to each candidate gains: the points between change sides.
        prefer_a = np.concatenate([[0.0], np.cumsum(loss_b - loss_a)])
        gain = prefer_a[cand - a] - prefer_a[at - a]
        count = np.abs(cand - at)
        # A stretch whose two corrections differ by less than SETTLE_MIN_GAIN per point is
        # left where it is: there it does not matter whose it is, and the sum over a long
        # stretch of what each pass's fit leaves would decide.
        ok = (count > 0) & (gain >= SETTLE_MIN_GAIN * np.maximum(count, 1))
        if not ok.any():
            continue
        choice = int(cand[ok][np.argmax(gain[ok])])
        new_end = int(judged[choice])
        if new_end == e:
            continue
        # Every point between the old and the new end (judged or not) changes pass.
        lo_i, hi_i = min(e, new_end), max(e, new_end)
        span = slice(lo_i, hi_i)
        # An end moved later gives the points between to the first pass, earlier to the second.
        now, was = (before, after) if new_end > e else (after, before)
        zs, angs = z[span], angle[span]
        fix = registration.correction(was, zs, angs) - registration.correction(now, zs, angs)
        rho[span] += fix.astype(rho.dtype)
        pass_index[span] = now
        moved += hi_i - lo_i
    return moved


def register_scan(z: np.ndarray, angle: np.ndarray, rho: np.ndarray, radius: float,
                  pass_index: np.ndarray | None, z_range: tuple[float, float] | None = None
                  ) -> PassRegistration:
    """Register a scan's passes to the cylinder, telling them apart as the input allows.

    ``pass_index`` from the line stamps (:func:`scan_assembly.passes_from_stamps`) names the
    passes when it names two or more. When it is None or names one pass (no stamps, or stamps
    without pauses: a point file, a bag converted from one), the passes are looked for in the point
    order (:func:`passes_from_sequence`), and after the fit each end between them is settled
    (:func:`settle_pass_ends`). ``rho`` is corrected in place (:func:`register_passes`).

    Returns
    -------
    PassRegistration
        ``passes_from`` says what told the passes apart. When nothing did (no pauses in the
        stamps and none found in the order: one pass, or points shuffled or sorted in space)
        no pass is moved and ``warnings`` says so: several passes' offsets stay in the map.
    """
    from_order = pass_index is None or _one_value(pass_index)
    if from_order:
        found = passes_from_sequence(z, angle, rho, radius, z_range)
        if not (found.size and found[-1] > 0):
            one = PassRegistration(np.full((1, 4), np.nan), np.zeros(1),
                                   np.array([np.asarray(z).size]), passes_from="")
            one.warnings.append(UNTOLD_PASSES)
            return one
        pass_index = found
    registration = register_passes(z, angle, rho, radius, pass_index, z_range)
    if from_order:
        registration.passes_from = "scan order"
        settle_pass_ends(z, angle, rho, radius, pass_index, registration, z_range)
    return registration


def _one_value(values: np.ndarray) -> bool:
    values = np.asarray(values)
    return values.size == 0 or bool(values.min() == values.max())


"""Per laser line cleaning, as each line arrives and for many lines at once.

The points of one laser line are ordered along the line, so non-finite points, isolated
spikes, tiny fragments left between dropouts and ghost returns are found in one vectorised
pass along the line (:func:`clean_line_mask`, :func:`clean_line`). :func:`clean_lines` does
the same to many lines at once (a bag read offline), with the same masks and counts, without
numpy's per-call cost per line. Metres.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np
from scipy import ndimage

from damage_inspection.clean.arrays import (
    as_points,
    check_positive,
    dot_cols,
    dot_rows,
    finite_rows,
    median_of,
    running_median,
    select_rows,
)
from damage_inspection.core.robust import MAD_TO_SIGMA

#: Skip links of the per-line chains reach this many points ahead (two returns per camera
#: column interleave with a step of 2; 3 also bridges one stray point).
_CHAIN_REACH = 3
#: A floating segment bounded by cliffs is judged as a ghost only up to this many points.
_MAX_GHOST_RUN = 64
#: Points over which the local spacing of a line is a running median.
_SPACING_WINDOW = 9


def _line_noise(p: np.ndarray) -> float:
    """Robust per-point noise of an ordered line from its second differences, metres.

    The noise of a laser line is along the viewing ray, so ``p[i-1] - 2 p[i] + p[i+1]`` is
    about one-dimensional with variance 6 sigma^2 (curvature over two steps is far smaller).
    The smaller of that and the same over two-point steps is taken, so that two interleaved
    layers (see :func:`_ghost_mask`) do not pass for noise; 0.6 is the ratio of the median of
    that minimum to the median of one of them for correlated normal noise.
    """
    if p.shape[0] < 5:
        return 0.0
    stride = int(np.clip(p.shape[0] // 200, 1, 8))  # a median needs no more than 200
    c = p[2:-2:stride]
    dd = p[1:-3:stride] - 2.0 * c + p[3:-1:stride]
    dd2 = p[:-4:stride] - 2.0 * c + p[4::stride]
    small = np.minimum(dot_rows(dd, dd), dot_rows(dd2, dd2))
    return math.sqrt(median_of(small)) / (0.6 * math.sqrt(6.0) / MAD_TO_SIGMA)


def _may_have_layers(p: np.ndarray, step: np.ndarray, floor: float) -> bool:
    """Whether two steps of an ordered line longer than ``floor`` and of opposite direction
    lie within :data:`_MAX_GHOST_RUN` + 1 points of each other (cheap gate of
    :func:`_ghost_mask`). ``step`` (m-1,) is the length of each step, metres."""
    long_steps = np.flatnonzero(step > floor)
    if long_steps.size < 2:
        return False
    if long_steps.size > 256:
        return True
    d = p[long_steps + 1] - p[long_steps]
    close = np.abs(long_steps[:, None] - long_steps[None, :]) <= _MAX_GHOST_RUN + 1
    return bool(np.any(close & (d @ d.T < 0.0)))


def _chains(dist: np.ndarray, back: np.ndarray, cl: np.ndarray, seg_lo: np.ndarray,
            seg_hi: np.ndarray) -> tuple[np.ndarray, ...]:
    """Chains of mutual nearest links along a line's points, and how each sits among the rest.

    ``dist[k-1, j]`` / ``back[k-1, j]`` are the lengths of the steps from point ``j`` to the
    ``k``-th point after / before it (inf across windows), ``cl`` each point's cliff level,
    ``seg_lo``/``seg_hi`` the first and last point of its window. Shared by the per-line and
    the batched ghost test. Returns ``lab, size, first, last, bad, short, has_before,
    has_after, before, after, bridged, contiguous`` (per point: ``lab``; per chain: the rest).
    """
    k_max, mq = dist.shape
    j = np.arange(mq)
    fk = np.argmin(dist, axis=0)
    fwd = j + fk + 1
    fd = dist[fk, j]
    bwd = j - np.argmin(back, axis=0) - 1
    fwd_c = np.minimum(fwd, mq - 1)
    link = (fd <= cl) & (fwd < mq) & (bwd[fwd_c] == j)
    # A chain is a path (one link out, one in, at most): its head is found by pointer
    # doubling along the links back, and numbers it.
    src = np.flatnonzero(link)
    root = np.arange(mq)
    root[fwd_c[src]] = src
    for _ in range(max(1, int(mq).bit_length())):
        nxt = root[root]
        if np.array_equal(nxt, root):
            break
        root = nxt
    is_head = root == j
    lab = (np.cumsum(is_head) - 1)[root]
    n_lab = int(np.count_nonzero(is_head))
    size = np.bincount(lab, minlength=n_lab)
    first = np.flatnonzero(is_head)
    last = np.zeros(n_lab, dtype=np.int64)
    tails = np.flatnonzero(~link)
    last[lab[tails]] = tails
    has_before = first > seg_lo[first]
    has_after = last < seg_hi[last]
    before = lab[np.maximum(first - 1, 0)]
    after = lab[np.minimum(last + 1, mq - 1)]

    # Distance of each point to the nearest point of another chain within the reach.
    other = np.full(mq, np.inf)
    for k in range(1, k_max + 1):
        jj = np.minimum(j + k, mq - 1)
        other = np.minimum(other, np.where(lab[jj] != lab, dist[k - 1], np.inf))
        jj = np.maximum(j - k, 0)
        other = np.minimum(other, np.where(lab[jj] != lab, back[k - 1], np.inf))
    # Interleaved: most points have another chain's point within the reach; far: most of
    # those are beyond the cliff level from it.
    near_pt = np.isfinite(other)
    near = np.bincount(lab, weights=near_pt, minlength=n_lab)
    far = np.bincount(lab, weights=near_pt & (other > cl), minlength=n_lab)
    far = (near >= 0.5 * size) & (far >= 0.5 * near)
    contiguous = size == last - first + 1
    # Interleaved with a larger chain that runs on beyond it: that one is the surface.
    covered = (has_before & (last[before] > first) & (size[before] >= size)) | (
        has_after & (first[after] < last) & (size[after] >= size))
    bad = covered & ~contiguous & far
    bridged = has_before & has_after & (before == after) & (size[before] >= size) & far
    short = bridged & contiguous
    return (lab, size, first, last, bad, short, has_before, has_after, before, after, bridged,
            contiguous)


def _ghost_runs(q: np.ndarray, a: np.ndarray, b: np.ndarray, cl: np.ndarray,
                seg_lo: np.ndarray, seg_hi: np.ndarray, run_size: np.ndarray) -> np.ndarray:
    """Which candidate runs ``q[a..b]`` (rows of one window) are ghost copies of the surface.

    ``cl`` is the cliff level per point, ``seg_lo``/``seg_hi`` each point's window bounds,
    ``run_size`` the points of each run. Shared by the per-line and the batched ghost test.
    """
    k_max = _CHAIN_REACH
    pa, pb, pl, pr = q[a], q[b], q[a - 1], q[b + 1]
    j_in, j_out = pa - pl, pr - pb
    n_in = np.linalg.norm(j_in, axis=1)
    n_out = np.linalg.norm(j_out, axis=1)
    chord = pr - pl
    n_chord = np.linalg.norm(chord, axis=1)
    run = pb - pa
    n_run = np.linalg.norm(run, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        # Opposite: each cliff is the shift along the ray plus one step along the line,
        # so the two are 120 deg or more apart when the shift is at least two steps.
        ok = dot_rows(j_in, j_out) < -0.5 * n_in * n_out
        ok &= (n_in < 2.0 * n_out) & (n_out < 2.0 * n_in)  # similar
        ok &= (n_in > cl[a - 1]) & (n_out > cl[b])  # cliffs
        # The run fills the gap: a copy of the missing surface, about as long.
        step = 0.5 * (cl[a - 1] + cl[b + 1])
        ok &= np.abs(n_chord - n_run - step) <= step + 0.05 * n_run
        ok &= dot_rows(run, chord) > 0.95 * n_run * n_chord
        u = chord / n_chord[:, None]

        def along(q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
            dq = q1 - q0
            return dot_rows(dq, u) > 0.7 * np.linalg.norm(dq, axis=1)

        # The surface on either side runs along the chord, and so do the run's ends.
        lo = np.maximum(a - 1 - k_max, seg_lo[a])
        hi = np.minimum(b + 1 + k_max, seg_hi[b])
        ok &= (lo < a - 1) & (hi > b + 1)
        ok &= along(q[lo], pl) & along(pr, q[hi])
        s = np.minimum(k_max, run_size - 1)
        ok &= along(pa, q[a + s]) & along(q[b - s], pb)
    return ok


def _ghost_mask(p: np.ndarray, cliff: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points of an ordered line that lie off the line's surface: a second layer, or spikes.

    Parameters
    ----------
    p : (m, 3) float64, metres, in line order
    cliff : (m,) float64, metres
        A step from point ``i`` longer than ``cliff[i]`` is a cliff, not surface.

    Returns
    -------
    ghost, spike : (m,) bool each
        Second layers and floating runs; runs of one or two points the surface bridges.

    A laser-line scanner returns one point per camera column, so along a line the surface is
    one chain of points, each a short step from the next. Points are chained by
    mutual-nearest links reaching up to :data:`_CHAIN_REACH` points ahead; these chains are
    not surface:

    - a chain interleaved with a larger one that runs on beyond it on one side at least:
      a second return beside the true one in the same columns (ghost, multipath); or a run
      of one or two points that the surrounding chain bridges (a spike). Dropped when most
      of its points are beyond the cliff level from every point of other chains nearby.
    - a contiguous run of at most :data:`_MAX_GHOST_RUN` points (and half the line) between
      two cliffs of
      opposite direction and similar size, whose outer neighbours agree with each other:
      the chord between them continues the surface on either side and is as long as the
      run plus its two steps, and the run is parallel to it and runs along it at its ends.
      That is a copy of the missing piece of surface displaced along the viewing rays: a
      ghost that replaced the true returns. (A real feature with walls parallel to the rays
      looks the same to one line; the slicer's layer rule and other passes see real ones.)

    Only the points within reach of a cliff are examined (windows about the cliffs), so a
    clean line costs one pass.
    """
    m = p.shape[0]
    ghost = np.zeros(m, dtype=bool)
    spike = np.zeros(m, dtype=bool)
    if m < 4:
        return ghost, spike
    d = p[1:] - p[:-1]
    cliffs = np.flatnonzero(np.sqrt(dot_rows(d, d)) > cliff[:-1])
    # Every layer or run off the surface leaves it by a cliff and comes back by an opposite
    # one within the longest run; a dropout or the silhouette of a wide part does not.
    pair = dot_rows(d[cliffs[:-1]], d[cliffs[1:]]) < 0.0
    pair &= cliffs[1:] - cliffs[:-1] <= _MAX_GHOST_RUN + 1
    if not pair.any():
        return ghost, spike
    steep = np.zeros(m - 1, dtype=bool)
    steep[cliffs[:-1][pair]] = True
    steep[cliffs[1:][pair]] = True
    # Windows: points within half the longest run (plus the reach) of a cliff step; a run
    # between two cliffs is then covered by their windows, which merge.
    w = _MAX_GHOST_RUN // 2 + _CHAIN_REACH + 1
    c = np.concatenate([[0], np.cumsum(steep)])
    i = np.arange(m)
    active = c[np.minimum(i + w, m - 1)] - c[np.maximum(i - w - 1, 0)] > 0
    sub = np.flatnonzero(active)
    q = p[sub]

    def steps(k: int) -> np.ndarray:
        d = q[k:] - q[:-k]
        return np.sqrt(dot_rows(d, d))

    bad, short = _window_verdicts(q, steps, cliff[sub], np.diff(sub) > 1,
                                  np.full(sub.size, m // 2))
    ghost[sub] = bad
    spike[sub] = short
    return ghost, spike


def _window_verdicts(rows: np.ndarray, steps: Callable[[int], np.ndarray], cliff: np.ndarray,
                     brk: np.ndarray, half_line: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ghost and spike verdicts of the active points (windows about cliffs) of one or many
    lines, as :func:`_ghost_mask` describes them.

    ``rows`` (q, 3) the points; ``steps(k)`` the lengths of their ``k``-point steps (each
    caller in its own layout); ``cliff`` (q,); ``brk`` (q - 1,) True where a window ends
    (a gap between active points, or a new line); ``half_line`` (q,) half the length of each
    point's line. Returns (q,) bool ghost and spike.
    """
    mq = rows.shape[0]
    seg = np.zeros(mq, dtype=np.int64)
    np.cumsum(brk, out=seg[1:])
    starts = np.flatnonzero(np.concatenate([[True], brk]))
    ends = np.concatenate([starts[1:] - 1, [mq - 1]])
    seg_lo, seg_hi = starts[seg], ends[seg]
    k_max = _CHAIN_REACH
    dist = np.full((k_max, mq), np.inf)
    back = np.full((k_max, mq), np.inf)
    for k in range(1, k_max + 1):
        if mq <= k:
            break
        dk = steps(k)
        dk[seg[k:] != seg[:-k]] = np.inf  # no link between windows
        dist[k - 1, :mq - k] = dk
        back[k - 1, k:] = dk
    (lab, size, first, last, bad, short, has_before, has_after, before, after, bridged,
     contiguous) = _chains(dist, back, cliff, seg_lo, seg_hi)
    # Contiguous runs between opposite cliffs whose outer neighbours agree.
    longest = np.minimum(_MAX_GHOST_RUN, half_line[first])
    cand = np.flatnonzero(has_before & has_after & ~bridged & ~bad & (before != after)
                          & contiguous & (size <= longest) & (size >= 2))
    if cand.size:
        a, b = first[cand], last[cand]
        ok = _ghost_runs(rows, a, b, cliff, seg_lo, seg_hi, size[cand])
        bad[cand[ok]] = True
    return bad[lab], short[lab]


@dataclass
class LineCleanStats:
    """Counts of one :func:`clean_line` call (or a sum of them: ``a + b``).

    ``spacing`` and ``noise`` are the line's median point spacing and robust noise estimate in
    metres (NaN when the line was too short to tell); in a sum they are those of the last line.
    ``ghosts`` counts points dropped as a second layer off the line's surface (see
    :func:`clean_line`).
    """

    input_count: int = 0
    non_finite: int = 0
    spikes: int = 0
    fragments: int = 0
    kept: int = 0
    spacing: float = math.nan
    noise: float = math.nan
    ghosts: int = 0

    @property
    def dropped(self) -> int:
        return self.non_finite + self.spikes + self.fragments + self.ghosts

    def __add__(self, other: LineCleanStats) -> LineCleanStats:
        return LineCleanStats(
            self.input_count + other.input_count,
            self.non_finite + other.non_finite,
            self.spikes + other.spikes,
            self.fragments + other.fragments,
            self.kept + other.kept,
            other.spacing,
            other.noise,
            self.ghosts + other.ghosts,
        )

    def as_counts(self) -> dict[str, int]:
        return {"non_finite": self.non_finite, "spike": self.spikes, "fragment": self.fragments,
                "ghost": self.ghosts}


@dataclass(frozen=True)
class LineOptions:
    """Settings of per-line cleaning (:func:`clean_line`, :func:`clean_lines`).

    Attributes
    ----------
    spike_sigma, spike_spacing : float > 0
        A spike stands farther than ``max(spike_sigma * noise, spike_spacing * spacing)`` from
        the running median across the line; a ghost's cliff is a step beyond
        ``max(spike_sigma * noise, ghost_spacing * spacing)``.
    spike_window : odd int >= 3
        Points of the running median; up to ``spike_window // 2`` consecutive spikes are found.
    gap_factor : float > 0
        A gap is a step longer than this many local median spacings.
    min_fragment : int >= 1
        Runs of fewer points between gaps are fragments.
    ghost_spacing : float > 0
        See ``spike_sigma``.
    """

    spike_sigma: float = 6.0
    spike_spacing: float = 3.0
    spike_window: int = 5
    gap_factor: float = 5.0
    min_fragment: int = 5
    ghost_spacing: float = 2.0

    def validate(self) -> None:
        """Raise ValueError naming the first option out of its range."""
        check_positive("spike_sigma", self.spike_sigma)
        check_positive("spike_spacing", self.spike_spacing)
        check_positive("gap_factor", self.gap_factor)
        check_positive("ghost_spacing", self.ghost_spacing)
        w, f = self.spike_window, self.min_fragment
        if not (isinstance(w, (int, np.integer)) and w >= 3 and w % 2 == 1):
            raise ValueError(f"spike_window must be an odd integer >= 3, got {w}")
        if not (isinstance(f, (int, np.integer)) and f >= 1):
            raise ValueError(f"min_fragment must be an integer >= 1, got {f}")


def clean_line_mask(
    points: np.ndarray, options: LineOptions | None = None
) -> tuple[np.ndarray, LineCleanStats]:
    """Which points of one ordered laser line to keep; see :func:`clean_line`.

    Returns
    -------
    keep : (N,) bool
    stats : LineCleanStats
    """
    pts = as_points(points)
    options = options or LineOptions()
    options.validate()
    spike_sigma, spike_spacing = options.spike_sigma, options.spike_spacing
    spike_window, gap_factor = options.spike_window, options.gap_factor
    min_fragment, ghost_spacing = options.min_fragment, options.ghost_spacing

    n = pts.shape[0]
    finite = finite_rows(pts) if n else np.zeros(0, dtype=bool)
    n_finite = int(np.count_nonzero(finite))
    stats = LineCleanStats(input_count=n, non_finite=n - n_finite)
    idx = None if n_finite == n else np.flatnonzero(finite)
    p = (pts if idx is None else pts[idx]).astype(np.float64, copy=False)
    m = p.shape[0]
    if m >= max(spike_window, 4):
        # Second layers first: two returns in the same columns defeat a running median.
        # Spacing per column: where two layers interleave, a column's next point is two
        # steps on, so the shorter of the one- and two-point steps is taken.
        delta = p[1:] - p[:-1]
        step1 = np.sqrt(dot_rows(delta, delta))
        delta = p[2:] - p[:-2]
        steps = np.minimum(step1[:-1], np.sqrt(dot_rows(delta, delta)))
        positive = steps[steps > 0.0]
        spacing = median_of(positive) if positive.size else 0.0
        # Every cliff is longer than ``jump``, and a layer or run off the surface needs two
        # of them: a line without such a pair (most lines) needs no more.
        floor = ghost_spacing * spacing
        if spacing > 0.0 and np.count_nonzero(step1 > floor) >= 2:
            jump = max(spike_sigma * _line_noise(p), floor)
        else:
            jump = math.inf
        if math.isfinite(jump) and _may_have_layers(p, step1, jump):
            # Local spacing: it grows where the line runs steeply away from the scanner.
            local = ndimage.median_filter(np.concatenate([steps[:1], steps, steps[-1:]]),
                                          size=_SPACING_WINDOW, mode="nearest")
            ghost, spike = _ghost_mask(p, np.maximum(ghost_spacing * local, jump))
            off = ghost | spike
            if off.any():
                stats.ghosts = int(np.count_nonzero(ghost))
                stats.spikes = int(np.count_nonzero(spike))
                sub = np.flatnonzero(~off)
                idx = sub if idx is None else idx[sub]
                p = p[sub]
                m = p.shape[0]
    keep_f = np.ones(m, dtype=bool)

    if m >= spike_window:
        centred = p - (np.ones(m) @ p) / m  # gemv: numpy's axis-0 mean of (m, 3) is slow
        delta = centred[1:] - centred[:-1]
        steps = np.sqrt(dot_rows(delta, delta))
        positive = steps[steps > 0.0]
        spacing = median_of(positive) if positive.size else 0.0
        # Coordinates across the line (in the laser plane, and out of it). Along a line each of
        # them is locally monotonic or smooth, so a running median reproduces a surface point
        # and ignores up to window//2 consecutive spikes.
        _, vecs = np.linalg.eigh(centred.T @ centred)
        across = vecs[:, :2].T @ centred.T  # (2, m): the two smallest-variance directions
        # In the laser plane (the middle direction on a curved line): running median.
        dev1 = across[1] - running_median(across[1], spike_window)
        noise = MAD_TO_SIGMA * median_of(np.abs(dev1))
        # Out of it: a laser line is planar, so the coordinate is plain noise about a constant
        # and needs no filter; when it is not (a straight line, where the plane is undefined,
        # or a non-planar line) it is filtered like the other.
        dev0 = across[0] - median_of(across[0])
        if MAD_TO_SIGMA * median_of(np.abs(dev0)) > 1.5 * noise:
            dev0 = across[0] - running_median(across[0], spike_window)
        resid = np.hypot(dev0, dev1)
        noise = MAD_TO_SIGMA * median_of(resid)
        threshold = max(spike_sigma * noise, spike_spacing * spacing)
        spikes = resid > threshold if threshold > 0.0 else np.zeros(m, dtype=bool)
        n_spikes = int(np.count_nonzero(spikes))
        stats.spikes += n_spikes
        stats.spacing, stats.noise = spacing, noise

        if spacing > 0.0:
            # Fragments: runs between gaps, steps longer than gap_factor times the local
            # median spacing (only steps longer than gap_factor * spacing can be gaps, so the
            # local medians are taken at those alone).
            if n_spikes:
                keep_f &= ~spikes
                kept_idx = np.flatnonzero(keep_f)
                q = centred[kept_idx]
                delta = q[1:] - q[:-1]
                steps = np.sqrt(dot_rows(delta, delta))
            else:
                kept_idx = None
            cand = np.flatnonzero(steps > gap_factor * spacing)
            if cand.size and steps.size >= 9:
                window = np.clip(cand[:, None] + np.arange(-4, 5), 0, steps.size - 1)
                local = np.partition(steps[window], 4, axis=1)[:, 4]
                gaps = np.zeros(steps.size, dtype=bool)
                gaps[cand[steps[cand] > gap_factor * np.maximum(local, spacing)]] = True
                if gaps.any():
                    run_id = np.concatenate(([0], np.cumsum(gaps)))
                    short = np.bincount(run_id)[run_id] < min_fragment
                    keep_f[short if kept_idx is None else kept_idx[short]] = False
                    stats.fragments = int(np.count_nonzero(short))

    if idx is None:
        keep = keep_f
    else:
        keep = np.zeros(n, dtype=bool)
        keep[idx[keep_f]] = True
    stats.kept = int(np.count_nonzero(keep))
    return keep, stats


def clean_line(
    points: np.ndarray, options: LineOptions | None = None
) -> tuple[np.ndarray, LineCleanStats]:
    """Clean one laser line whose points are ordered along the line.

    Drops, in this order and counted by reason:

    - non-finite points (dropouts some scanners export as NaN);
    - ghosts: a second layer of points off the line's surface (see :func:`_ghost_mask`):
      chains of points interleaved with, or bridged by, the surface chain through the same
      columns, and runs displaced from the surface between two opposite cliffs whose outer
      neighbours agree. A step is a cliff beyond ``max(spike_sigma * noise,
      ghost_spacing * spacing)`` (``noise`` from the line's second differences);
    - spikes: points farther from the running median (``spike_window`` points) of the
      coordinates across the line than ``max(spike_sigma * noise, spike_spacing * spacing)``,
      where ``noise`` is the line's robust (MAD) deviation from that median and ``spacing`` its
      median point spacing. Up to ``spike_window // 2`` consecutive spikes are found;
    - fragments: runs of fewer than ``min_fragment`` points between gaps (steps longer than
      ``gap_factor`` times the local median spacing), only when the line has a gap at all.

    Parameters
    ----------
    points : (N, 3) float32 or float64, metres, in line order
    options : LineOptions, optional
        The thresholds above (defaults: ``LineOptions()``).

    Returns
    -------
    kept : (M, 3) array of the input dtype, in line order
    stats : LineCleanStats
    """
    pts = as_points(points)
    keep, stats = clean_line_mask(pts, options)
    return pts[keep], stats


# --------------------------------------------------------------------------------------------
# many laser lines at once
#
# clean_lines does to each line what clean_line_mask does, with array operations over a batch
# of lines. Per-line quantities (spacing, noise, thresholds) are (L,) arrays, per-point ones
# hold the batch's points in line order, line ``l`` at ``off[l]:off[l + 1]``, mostly as (3, M)
# coordinate columns. The masks are exactly the per-line ones because every step is the same
# arithmetic: element-wise operations give the same bits wherever an element sits in an array,
# dot products are summed in one order (dot_rows / dot_cols), medians are selections, and
# the three BLAS products of the spike test (mean, scatter matrix, projection) are still made
# line by line, on the same (m, 3) arrays as clean_line_mask makes them.

#: Points per batch of :func:`clean_lines`: enough to amortise numpy's per-call cost, few
#: enough for a batch's temporaries to stay in cache (of 2^15, 2^16 and 2^17, 2^16 was the
#: fastest on the lines of a simulated 10 M-point scan, 1.2 k points each).
LINE_BATCH_POINTS = 1 << 16


@dataclass
class LineBatchStats:
    """Per-line counts of :func:`clean_lines`, one entry per line (see :class:`LineCleanStats`).

    Attributes
    ----------
    input_count, non_finite, spikes, fragments, ghosts, kept : (L,) int64
    spacing, noise : (L,) float64, metres (NaN where the line was too short to tell)
    """

    input_count: np.ndarray
    non_finite: np.ndarray
    spikes: np.ndarray
    fragments: np.ndarray
    ghosts: np.ndarray
    kept: np.ndarray
    spacing: np.ndarray
    noise: np.ndarray

    @classmethod
    def empty(cls, lengths: np.ndarray) -> LineBatchStats:
        """Stats of lines of ``lengths`` points that nothing has been dropped from yet."""
        n = lengths.size
        return cls(np.asarray(lengths, dtype=np.int64).copy(),
                   *[np.zeros(n, dtype=np.int64) for _ in range(5)],
                   np.full(n, math.nan), np.full(n, math.nan))

    def __len__(self) -> int:
        return int(self.input_count.size)

    def line(self, i: int) -> LineCleanStats:
        """Line ``i`` as :func:`clean_line_mask` counts it."""
        return LineCleanStats(
            input_count=int(self.input_count[i]), non_finite=int(self.non_finite[i]),
            spikes=int(self.spikes[i]), fragments=int(self.fragments[i]),
            kept=int(self.kept[i]), spacing=float(self.spacing[i]),
            noise=float(self.noise[i]), ghosts=int(self.ghosts[i]))

    def total(self) -> LineCleanStats:
        """The lines summed in order, as ``LineCleanStats.__add__`` sums them (spacing and
        noise are the last line's)."""
        last = len(self) - 1
        return LineCleanStats(
            input_count=int(self.input_count.sum()), non_finite=int(self.non_finite.sum()),
            spikes=int(self.spikes.sum()), fragments=int(self.fragments.sum()),
            kept=int(self.kept.sum()),
            spacing=float(self.spacing[last]) if last >= 0 else math.nan,
            noise=float(self.noise[last]) if last >= 0 else math.nan,
            ghosts=int(self.ghosts.sum()))

    def take(self, lines: slice) -> LineBatchStats:
        """The entries of ``lines`` only."""
        return LineBatchStats(*[getattr(self, f.name)[lines] for f in fields(self)])

    @classmethod
    def concatenate(cls, parts: list[LineBatchStats]) -> LineBatchStats:
        if not parts:
            return cls.empty(np.zeros(0, dtype=np.int64))
        return cls(*[np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)])


def _offsets(lengths: np.ndarray) -> np.ndarray:
    """(L + 1,) int64: where each of L consecutive runs of ``lengths`` starts, then the total."""
    out = np.zeros(lengths.size + 1, dtype=np.int64)
    np.cumsum(lengths, out=out[1:])
    return out


def _run_counts(flags: np.ndarray, off: np.ndarray) -> np.ndarray:
    """(L,) True flags in each run ``off[l]:off[l + 1]``; ``flags`` may stop short of
    ``off[-1]`` (the missing ones are False)."""
    c = np.zeros(int(off[-1]) + 1, dtype=np.int32 if off[-1] < 2**31 else np.int64)
    np.cumsum(flags, out=c[1:flags.size + 1])
    c[flags.size + 1:] = c[flags.size]
    return (c[off[1:]] - c[off[:-1]]).astype(np.int64)


def _run_medians(values: np.ndarray, off: np.ndarray, empty: float = math.nan) -> np.ndarray:
    """(L,) upper median (:func:`median_of`) of each run of ``values``, ``empty`` for an empty
    run. Partitions ``values`` in place."""
    bounds = off.tolist()
    out = [empty] * (len(bounds) - 1)
    for i in range(len(out)):
        a, b = bounds[i], bounds[i + 1]
        if b > a:
            x = values[a:b]
            k = (b - a) // 2
            x.partition(k)
            out[i] = x[k]
    return np.array(out, dtype=np.float64)


def _medians_where(values: np.ndarray, flags: np.ndarray, off: np.ndarray,
                   empty: float = math.nan) -> np.ndarray:
    """(L,) :func:`_run_medians` of the flagged values of each run."""
    return _run_medians(values[flags[:values.size]], _offsets(_run_counts(flags, off)), empty)


def _median5(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, e: np.ndarray
             ) -> np.ndarray:
    """Element-wise median of five arrays: :func:`running_median`'s min/max network."""
    lo = np.maximum(np.minimum(a, b), np.minimum(c, d))
    hi = np.minimum(np.maximum(a, b), np.maximum(c, d))
    return np.maximum(np.minimum(lo, hi), np.minimum(np.maximum(lo, hi), e))


def _run_running_median(v: np.ndarray, off: np.ndarray, size: int) -> np.ndarray:
    """:func:`running_median` of each run ``v[off[l]:off[l + 1]]`` ("nearest" edges), for
    all runs at once: the median over shifted views of the whole array, then again for the
    ``size // 2`` values at either end of each run, their windows clipped to the run. Each
    value is a median of the same values as per run, so the same value."""
    n = v.size
    h = size // 2
    out = np.empty(n)
    if n > 2 * h:
        if size == 5:
            out[2:-2] = _median5(v[:-4], v[1:-3], v[2:-2], v[3:-1], v[4:])
        else:
            out[h:-h] = ndimage.median_filter(v, size=size, mode="nearest")[h:-h]
    lengths = np.diff(off)
    full = lengths > 0
    r = np.arange(h)
    fix = np.unique(np.concatenate([(off[:-1][full][:, None] + r).ravel(),
                                    (off[1:][full][:, None] - 1 - r).ravel()]))
    fix = fix[fix < n]
    run = np.searchsorted(off, fix, side="right") - 1
    win = np.clip(fix[:, None] + np.arange(-h, h + 1), off[run][:, None],
                  (off[run + 1] - 1)[:, None])
    if size == 5:
        out[fix] = _median5(*(v[win[:, k]] for k in range(5)))
    else:
        out[fix] = np.partition(v[win], h, axis=1)[:, h]
    return out


def _sq_steps(x: np.ndarray, k: int) -> np.ndarray:
    """Squared lengths of the ``k``-point steps of (3, M) columns, as :func:`dot_rows`."""
    d = x[:, k:] - x[:, :-k]
    np.multiply(d, d, out=d)
    s = d[0] + d[2]
    s += d[1]
    return s


def _step_lengths(x: np.ndarray, k: int) -> np.ndarray:
    """Lengths of the ``k``-point steps of (3, M) columns (``sqrt`` of :func:`_sq_steps`)."""
    s = _sq_steps(x, k)
    return np.sqrt(s, out=s)


def _line_noise_batch(x: np.ndarray, off: np.ndarray, lines: np.ndarray) -> np.ndarray:
    """:func:`_line_noise` of the given lines of (3, M) columns ``x``."""
    m = np.diff(off)[lines]
    noise = np.zeros(lines.size)
    big = m >= 5
    if not big.any():
        return noise
    mb = m[big]
    stride = np.clip(mb // 200, 1, 8)
    count = (mb - 4 + stride - 1) // stride  # len(range(2, m - 2, stride))
    coff = _offsets(count)
    k = np.arange(int(coff[-1])) - np.repeat(coff[:-1], count)
    ci = np.repeat(off[lines[big]] + 2, count) + np.repeat(stride, count) * k
    c = x[:, ci]
    dd = x[:, ci - 1] - 2.0 * c + x[:, ci + 1]
    dd2 = x[:, ci - 2] - 2.0 * c + x[:, ci + 2]
    small = np.minimum(dot_cols(dd, dd), dot_cols(dd2, dd2))
    noise[big] = np.sqrt(_run_medians(small, coff)) / (0.6 * math.sqrt(6.0) / MAD_TO_SIGMA)
    return noise


def _may_have_layers_batch(p: np.ndarray, x: np.ndarray, step1: np.ndarray, off: np.ndarray,
                           inside1: np.ndarray, jump: np.ndarray) -> np.ndarray:
    """:func:`_may_have_layers` of every line (its floor ``jump``; inf: False), (L,) bool.

    ``p`` (M, 3) and ``x`` (3, M) are the points, ``step1`` (M - 1,) the lengths of their
    steps and ``inside1`` which steps stay in their line. The per-line test takes the signs of
    the steps' dot products from a BLAS product, which may round otherwise than
    :func:`dot_cols`: a line with a product too close to zero for its sign to be sure is
    decided by :func:`_may_have_layers` itself.
    """
    n_lines = off.size - 1
    out = np.zeros(n_lines, dtype=bool)
    long = np.flatnonzero((step1 > np.repeat(jump, np.diff(off))[:-1]) & inside1)
    owner = np.searchsorted(off, long, side="right") - 1
    count = np.bincount(owner, minlength=n_lines)
    out[count > 256] = True
    test = (count >= 2) & (count <= 256)
    keep = test[owner]
    long, owner = long[keep], owner[keep]
    dirs = x[:, long + 1] - x[:, long]
    # Every pair of long steps of one line at most _MAX_GHOST_RUN + 1 apart: step t with the
    # steps after it up to reach[t] (the key keeps lines apart).
    key = long + owner * (int(off[-1]) + _MAX_GHOST_RUN + 2)
    reach = np.searchsorted(key, key + _MAX_GHOST_RUN + 1, side="right")
    n_after = reach - np.arange(long.size) - 1
    ta = np.repeat(np.arange(long.size), n_after)
    tb = ta + 1 + (np.arange(ta.size) - np.repeat(_offsets(n_after)[:-1], n_after))
    da, db = dirs[:, ta], dirs[:, tb]
    dot = dot_cols(da, db)
    out[owner[ta[dot < 0.0]]] = True
    unsure = np.zeros(n_lines, dtype=bool)
    unsure[owner[ta[np.abs(dot) <= 1e-12 * dot_cols(np.abs(da), np.abs(db))]]] = True
    for i in np.flatnonzero(unsure).tolist():
        a, b = int(off[i]), int(off[i + 1])
        out[i] = _may_have_layers(p[a:b], step1[a:b - 1], float(jump[i]))
    return out


def _ghost_masks(p: np.ndarray, x: np.ndarray, off: np.ndarray, cliff: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_ghost_mask` of every line (``p`` (M, 3), ``x`` (3, M) the same points, line
    ``l`` at ``off[l]:off[l + 1]``) in one pass: windows and chains end at a line's ends."""
    n = p.shape[0]
    ghost = np.zeros(n, dtype=bool)
    spike = np.zeros(n, dtype=bool)
    lengths = np.diff(off)
    if n < 4:
        return ghost, spike
    line = np.repeat(np.arange(lengths.size), lengths)
    d = x[:, 1:] - x[:, :-1]
    inside = (line[1:] == line[:-1]) & (lengths[line[1:]] >= 4)
    cliffs = np.flatnonzero((np.sqrt(dot_cols(d, d)) > cliff[:-1]) & inside)
    pair = line[cliffs[1:]] == line[cliffs[:-1]]
    pair &= dot_cols(d[:, cliffs[:-1]], d[:, cliffs[1:]]) < 0.0
    pair &= cliffs[1:] - cliffs[:-1] <= _MAX_GHOST_RUN + 1
    if not pair.any():
        return ghost, spike
    steep = np.zeros(n - 1, dtype=bool)
    steep[cliffs[:-1][pair]] = True
    steep[cliffs[1:][pair]] = True
    w = _MAX_GHOST_RUN // 2 + _CHAIN_REACH + 1
    c = np.zeros(n, dtype=np.int64)
    np.cumsum(steep, out=c[1:])
    s0 = off[:-1][line]
    i = np.arange(n) - s0
    m_pt = lengths[line]
    active = (c[s0 + np.minimum(i + w, m_pt - 1)] - c[s0 + np.maximum(i - w - 1, 0)] > 0)
    active &= m_pt >= 4
    sub = np.flatnonzero(active)
    q = x[:, sub]
    sub_line = line[sub]
    # Windows end at a gap between active points and at a line's end; the candidate tests
    # are made on (k, 3) rows as in _ghost_mask.
    ghost[sub], spike[sub] = _window_verdicts(
        p[sub], lambda k: _step_lengths(q, k), cliff[sub],
        (np.diff(sub) > 1) | (sub_line[1:] != sub_line[:-1]), lengths[sub_line] // 2)
    return ghost, spike


def _within(off: np.ndarray, k: int, size: int) -> np.ndarray:
    """(size,) bool: True at ``i`` where points ``i`` and ``i + k`` are in the same run of
    ``off`` (the steps of ``k`` points that stay in their line)."""
    inside = np.ones(size, dtype=bool)
    starts, ends = off[:-1], off[1:]
    for j in range(1, k + 1):
        pos = ends - j
        inside[pos[(pos >= starts) & (pos < size)]] = False
    return inside


def _clean_line_batch(pts: np.ndarray, lengths: np.ndarray, spike_sigma: float,
                      spike_spacing: float, spike_window: int, gap_factor: float,
                      min_fragment: int, ghost_spacing: float
                      ) -> tuple[np.ndarray, LineBatchStats]:
    """:func:`clean_lines` of one batch: ``pts`` (N, 3) holds lines of ``lengths`` points.

    The blocks and names follow :func:`clean_line_mask`'s.
    """
    stats = LineBatchStats.empty(lengths)
    n = pts.shape[0]
    in_off = _offsets(lengths)
    if n == 0:
        return np.zeros(0, dtype=bool), stats
    finite = finite_rows(pts)
    m = _run_counts(finite, in_off)
    stats.non_finite[:] = lengths - m
    idx = None if m.sum() == n else np.flatnonzero(finite)
    p = (pts if idx is None else pts[idx]).astype(np.float64, copy=False)
    off = _offsets(m)

    # -- second layers, on lines of at least max(spike_window, 4) points
    in_g = m >= max(spike_window, 4)
    if in_g.any():
        x = np.ascontiguousarray(p.T)
        step1 = _step_lengths(x, 1)
        steps = _step_lengths(x, 2)
        np.minimum(step1[:-1], steps, out=steps)
        spacing = _medians_where(steps, _within(off, 2, steps.size) & (steps > 0.0), off,
                                 empty=0.0)
        floor = ghost_spacing * spacing
        inside1 = _within(off, 1, step1.size)
        over = _run_counts((step1 > np.repeat(floor, m)[:-1]) & inside1, off)
        gate = np.flatnonzero(in_g & (spacing > 0.0) & (over >= 2))
        jump = np.full(m.size, math.inf)
        jump[gate] = np.maximum(spike_sigma * _line_noise_batch(x, off, gate), floor[gate])
        may = _may_have_layers_batch(p, x, step1, off, inside1, jump)
        if may.any():
            gm = np.flatnonzero(may)
            mm = m[gm]
            moff = _offsets(mm)
            at = np.arange(int(moff[-1])) + np.repeat(off[gm] - moff[:-1], mm)
            # Local spacing: the running median of [steps[0], steps..., steps[-1]] (m values;
            # a line has m - 2 steps) with "nearest" edges, as in clean_line_mask.
            start = np.repeat(off[gm], mm)
            e = steps[np.clip(at - 1, start, start + np.repeat(mm - 3, mm))]
            local = _run_running_median(e, moff, _SPACING_WINDOW)
            cliff = np.maximum(ghost_spacing * local, np.repeat(jump[gm], mm))
            ghost, spike = _ghost_masks(p[at], x[:, at], moff, cliff)
            off_pts = ghost | spike
            if off_pts.any():
                stats.ghosts[gm] = _run_counts(ghost, moff)
                stats.spikes[gm] = _run_counts(spike, moff)
                kept = np.ones(p.shape[0], dtype=bool)
                kept[at[off_pts]] = False
                p = select_rows(p, kept)
                idx = np.flatnonzero(kept) if idx is None else idx[kept]
                m = m - _run_counts(~kept, off)
                off = _offsets(m)
        del x, steps, step1

    keep_f = np.ones(p.shape[0], dtype=bool)
    sl = np.flatnonzero(m >= spike_window)
    if sl.size:
        # -- spikes: the BLAS products line by line (as clean_line_mask), the rest at once
        centred = np.zeros_like(p)
        across = np.zeros((2, p.shape[0]))
        cov = np.empty((sl.size, 3, 3))
        bounds = off.tolist()
        ones = np.ones(int(m[sl].max()))
        for i, ln in enumerate(sl.tolist()):
            a, b = bounds[ln], bounds[ln + 1]
            pl = p[a:b]
            c = centred[a:b]
            np.subtract(pl, (ones[:b - a] @ pl) / (b - a), out=c)
            cov[i] = c.T @ c
        _, vecs = np.linalg.eigh(cov)
        for i, ln in enumerate(sl.tolist()):
            a, b = bounds[ln], bounds[ln + 1]
            across[:, a:b] = vecs[i][:, :2].T @ centred[a:b].T
        short_line = np.repeat(m < spike_window, m)
        delta = centred[1:] - centred[:-1]
        np.multiply(delta, delta, out=delta)
        steps = delta[:, 0] + delta[:, 2]  # dot_rows, in place
        steps += delta[:, 1]
        np.sqrt(steps, out=steps)
        del delta
        inside1 = _within(off, 1, steps.size)
        spacing = _medians_where(steps, inside1 & (steps > 0.0), off, empty=0.0)
        dev1 = across[1] - _run_running_median(across[1], off, spike_window)
        noise = MAD_TO_SIGMA * _run_medians(np.abs(dev1), off)
        dev0 = across[0] - np.repeat(_run_medians(across[0].copy(), off), m)
        filt = MAD_TO_SIGMA * _run_medians(np.abs(dev0), off) > 1.5 * noise
        if filt.any():
            f_pt = np.repeat(filt, m)
            rm0 = _run_running_median(across[0], off, spike_window)
            dev0[f_pt] = across[0][f_pt] - rm0[f_pt]
            del rm0, f_pt
        resid = np.hypot(dev0, dev1)
        del dev0, dev1, across
        noise = MAD_TO_SIGMA * _run_medians(resid.copy(), off)
        threshold = np.maximum(spike_sigma * noise, spike_spacing * spacing)
        spikes = resid > np.repeat(threshold, m)
        spikes &= np.repeat(threshold > 0.0, m)
        spikes[short_line] = False
        del resid
        stats.spikes[sl] += _run_counts(spikes, off)[sl]
        stats.spacing[sl], stats.noise[sl] = spacing[sl], noise[sl]

        # -- fragments, on lines with a spacing (a line without one keeps its spikes)
        fr = (m >= spike_window) & (spacing > 0.0)
        if fr.any():
            fr_pt = np.repeat(fr, m)
            keep_f[spikes & fr_pt] = False
            fr_pt &= keep_f
            k_pts = np.flatnonzero(fr_pt)
            nk = _run_counts(fr_pt, off)
            del fr_pt
            k_off = _offsets(nk)
            # Steps between consecutive kept points: where no spike was dropped between two,
            # the step is the one already measured (the same subtraction), else it is measured.
            cur, nxt = k_pts[:-1], k_pts[1:]
            ks = steps[cur]
            bridged = np.flatnonzero(nxt != cur + 1)
            dq = centred[nxt[bridged]] - centred[cur[bridged]]
            ks[bridged] = np.sqrt(dot_rows(dq, dq))
            ns = np.maximum(nk - 1, 0)
            limit = np.where(ns >= 9, gap_factor * spacing, math.inf)
            cand = np.flatnonzero((ks > np.repeat(limit, nk)[:-1])
                                  & _within(k_off, 1, ks.size))
            if cand.size:
                c_line = np.searchsorted(k_off, cand, side="right") - 1
                c_local = cand - k_off[c_line]
                win = k_off[c_line][:, None] + np.clip(c_local[:, None] + np.arange(-4, 5), 0,
                                                       (ns[c_line] - 1)[:, None])
                local_med = np.partition(ks[win], 4, axis=1)[:, 4]
                is_gap = ks[cand] > gap_factor * np.maximum(local_med, spacing[c_line])
                has_gap = np.bincount(c_line[is_gap], minlength=m.size) > 0
                if has_gap.any():
                    # Runs between gaps, numbered over the batch: a run starts at a line's
                    # first kept point and after each gap.
                    new_run = np.zeros(k_pts.size, dtype=bool)
                    new_run[k_off[:-1][nk > 0]] = True
                    new_run[cand[is_gap] + 1] = True
                    run = np.cumsum(new_run) - 1
                    short = np.bincount(run)[run] < min_fragment
                    short &= np.repeat(has_gap, nk)
                    keep_f[k_pts[short]] = False
                    stats.fragments[:] = _run_counts(short, k_off)
    if idx is None:
        keep = keep_f
    else:
        keep = np.zeros(n, dtype=bool)
        keep[idx[keep_f]] = True
    stats.kept[:] = _run_counts(keep, in_off)
    return keep, stats


def clean_lines(
    points: np.ndarray,
    line_starts: np.ndarray,
    options: LineOptions | None = None,
    *,
    batch_points: int = LINE_BATCH_POINTS,
) -> tuple[np.ndarray, LineBatchStats]:
    """:func:`clean_line_mask` of many laser lines at once: the same masks and counts (for
    lines of a C-contiguous array, as the lines of a bag are: the per-line BLAS products
    depend on the memory layout).

    Parameters
    ----------
    points : (N, 3) float32 or float64, metres
        The lines one after another, each in line order.
    line_starts : (L,) int
        Index of each line's first point: non-decreasing, the first 0; line ``l`` is
        ``points[line_starts[l]:line_starts[l + 1]]``, the last one runs to N (empty lines
        are allowed).
    options : LineOptions, optional
        As for :func:`clean_line`.
    batch_points : int >= 1
        Lines are cleaned in batches of about this many points (a longer line alone).

    Returns
    -------
    keep : (N,) bool
    stats : LineBatchStats, one entry per line
    """
    pts = as_points(points)
    options = options or LineOptions()
    options.validate()
    if batch_points < 1:
        raise ValueError(f"batch_points must be >= 1, got {batch_points}")
    n = pts.shape[0]
    starts = np.asarray(line_starts, dtype=np.int64).reshape(-1)
    if (starts.size == 0 and n) or (starts.size and (
            starts[0] != 0 or starts[-1] > n or np.any(np.diff(starts) < 0))):
        raise ValueError("line_starts must be non-decreasing indices into points, the first 0")
    bounds = np.append(starts, n)
    batch_options = dataclasses.asdict(options) | {"spike_window": int(options.spike_window),
                                                   "min_fragment": int(options.min_fragment)}
    keep = np.zeros(n, dtype=bool)
    parts = []
    first = 0
    while first < starts.size:
        # Whole lines, up to batch_points points (one line at least).
        last = int(np.searchsorted(bounds, bounds[first] + batch_points, side="right")) - 1
        last = min(max(last, first + 1), starts.size)
        a, b = int(bounds[first]), int(bounds[last])
        keep[a:b], part = _clean_line_batch(pts[a:b], np.diff(bounds[first:last + 1]),
                                            **batch_options)
        parts.append(part)
        first = last
    return keep, LineBatchStats.concatenate(parts)



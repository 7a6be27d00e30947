"""Point-cloud cleaning: per laser line as it arrives, and over the whole scan at the end.

Per line (:func:`clean_line`): the points of one laser line are ordered along the line, so
non-finite points, isolated spikes and tiny fragments left between dropouts are found in one
vectorised pass along the line. :func:`clean_lines` does the same to many lines at once (a
bag read offline), with the same masks and counts, without numpy's per-call cost per line.

Whole scan (:func:`clean_scan` chains these, each point dropped is counted once, by the first
reason that drops it):

1. non-finite points;
2. the clipping plane (:func:`find_table_plane`, :func:`table_mask`): the table the part stands
   on is found, not asked for; points in a band about it and everything on its far side go;
3. outliers and disconnected points, thesis 3.3.3 (:func:`remove_outliers`): a voxel-occupancy
   grid, not a k-d tree over every point;
4. duplicated and overlaid points from overlapping passes, thesis 7.2
   (:func:`remove_duplicates`): a fine voxel hash keeps one point per cell;
5. optional decimation that keeps the surface, thesis 3.3.1.1 (:func:`decimate`).

All coordinates are metres. Every function is numpy in, numpy out.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields

import numpy as np
from scipy import ndimage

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

_GOLDEN64 = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing multiplier (2**64 / phi)


# --------------------------------------------------------------------------------------------
# helpers


def _as_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    return arr


def _check_positive(name: str, value: float, upper: float = math.inf) -> None:
    if not (np.isfinite(value) and 0.0 < value <= upper):
        raise ValueError(f"{name} must be in (0, {upper}], got {value}")


def _check_fraction(name: str, value: float) -> None:
    if not (np.isfinite(value) and 0.0 <= value <= 1.0):
        raise ValueError(f"{name} must be in [0, 1], got {value}")


def _subsample_indices(n: int, m: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted random indices, about ``min(n, m)`` of them (drawn with replacement, deduplicated:
    ``Generator.choice`` without replacement is far slower on 10 M points)."""
    if n <= m:
        return np.arange(n)
    return _sorted_unique(rng.integers(0, n, m))


def _sorted_unique(values: np.ndarray) -> np.ndarray:
    """``np.unique`` of a 1-D integer array by a sort (NumPy 2's hashed unique is ~50 times
    slower on the 20 k-200 k samples drawn here)."""
    v = np.sort(values)
    if v.size < 2:
        return v
    keep = np.empty(v.size, dtype=bool)
    keep[0] = True
    np.not_equal(v[1:], v[:-1], out=keep[1:])
    return v[keep]


def finite_rows(points: np.ndarray) -> np.ndarray:
    """(N,) bool, True where all three coordinates are finite.

    One matrix-vector product instead of ``isfinite(points).all(1)`` (20 times faster): a NaN
    or an infinity in a row makes its sum non-finite. Rows whose finite coordinates sum past
    the float range (|x| ~ 1e38 m) also count as non-finite, which they are for any scanner.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        return np.isfinite(points @ np.ones(3, dtype=points.dtype))


def _cell_column(column: np.ndarray, lo: float, inv: float, top: int,
                 dtype: type = np.int64) -> np.ndarray:
    """(N,) integer cell index ``floor((x - lo) * inv)`` clipped to ``[0, top]``, computed in
    the column's float type (cell indices need no more precision than the coordinates)."""
    f = column - column.dtype.type(lo)
    f *= column.dtype.type(inv)
    np.clip(f, 0, top, out=f)
    return f.astype(dtype)


#: Rows per block where a whole-cloud step works block by block: its temporaries stay small
#: enough to be reused from the heap rather than mapped (and faulted in) afresh each time.
_BLOCK_ROWS = 1 << 16


def _bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis min and max, (3,) float64 each (column by column: numpy's axis-0 reduction
    of an (N, 3) array is 20 times slower)."""
    lo = np.array([float(points[:, k].min()) for k in range(3)])
    hi = np.array([float(points[:, k].max()) for k in range(3)])
    return lo, hi


def _median(values: np.ndarray) -> float:
    """Upper median of a 1-D array via one partition (np.median costs more on short arrays)."""
    k = values.size // 2
    return float(np.partition(values, k)[k])


def _dot_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of two (n, 3) arrays, summed as ``(a0 b0 + a2 b2) + a1 b1``.

    That is the order ``einsum("ij,ij->i")`` adds three terms in (numpy 2.x), spelled out so
    that :func:`clean_lines`, which works on coordinate columns (:func:`_dot_cols`), gets the
    same bits as the per-line code, whatever einsum does.
    """
    x = a * b
    return (x[:, 0] + x[:, 2]) + x[:, 1]


def _dot_cols(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`_dot_rows` of (3, n) coordinate columns."""
    x = a * b
    return (x[0] + x[2]) + x[1]


def _running_median(values: np.ndarray, size: int) -> np.ndarray:
    """Running median over ``size`` points with edge values repeated (ndimage's "nearest").

    A window of 5 is a min/max network on shifted views, twice as fast as
    ``ndimage.median_filter`` on a laser line's ~1000 points (the per-line hot spot); it picks
    the same element, so the result is identical.
    """
    if size != 5 or values.size == 0:
        return ndimage.median_filter(values, size=size, mode="nearest")
    p = np.concatenate([values[:1], values[:1], values, values[-1:], values[-1:]])
    a, b, c, d, e = p[:-4], p[1:-3], p[2:-2], p[3:-1], p[4:]
    # median(a..e) = median of e, max(min(a,b), min(c,d)) and min(max(a,b), max(c,d)).
    lo = np.maximum(np.minimum(a, b), np.minimum(c, d))
    hi = np.minimum(np.maximum(a, b), np.maximum(c, d))
    return np.maximum(np.minimum(lo, hi), np.minimum(np.maximum(lo, hi), e))


def _voxel_grid(points: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Origin (3,), cells per axis (3,) int64 and inverse size of the voxel grid of ``size``
    metres over ``points``' bounding box (see :func:`_voxel_keys`)."""
    lo, hi = _bounds(points)
    span = hi - lo
    dims = np.floor(span / size).astype(np.int64) + 1
    if float(np.prod(dims.astype(np.float64))) >= 2.0**62:
        raise ValueError(
            f"voxel size {size} m is too small for a cloud spanning {span.max():.3g} m"
        )
    return lo, dims, 1.0 / size


def _voxel_keys(points: np.ndarray, size: float,
                grid: tuple[np.ndarray, np.ndarray, float] | None = None) -> np.ndarray:
    """(N,) int64 linear voxel key of each point for cubic cells of ``size`` metres, on the
    grid over these points (or ``grid``, :func:`_voxel_grid` of a cloud they belong to).
    Computed block by block: the temporaries are a block's, not the cloud's."""
    lo, dims, inv = grid if grid is not None else _voxel_grid(points, size)
    n = points.shape[0]
    key = np.empty(n, dtype=np.int64)
    for a in range(0, n, _BLOCK_ROWS):
        part = points[a:a + _BLOCK_ROWS]
        k = key[a:a + _BLOCK_ROWS]
        k[:] = _cell_column(part[:, 0], lo[0], inv, int(dims[0] - 1))
        for axis in (1, 2):
            k *= dims[axis]
            k += _cell_column(part[:, axis], lo[axis], inv, int(dims[axis] - 1))
    return key


def _sorted_cells(points: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Points ordered by voxel with one plain (SIMD) sort and no argsort.

    The voxel key is hashed into the high bits of a uint64 and the point index packed into the
    low bits, so sorting orders points by hashed cell, lowest index first. Returns ``packed``
    (N,) sorted uint64, ``repeat`` (R,) positions p in ``packed`` whose point shares its cell
    with the point at p - 1 (the keys are compared exactly, so a hash collision never merges
    two cells) and the number of index bits. One (N,) uint64 array in all: the keys are hashed
    in place, and computed again for the few points whose hashes collide.
    """
    n = points.shape[0]
    grid = _voxel_grid(points, size)
    index_bits = max(1, int(n - 1).bit_length())
    bits = np.uint64(index_bits)
    packed = _voxel_keys(points, size, grid).view(np.uint64)
    packed *= _GOLDEN64
    packed >>= bits
    packed <<= bits
    for a in range(0, n, _BLOCK_ROWS):
        packed[a:a + _BLOCK_ROWS] |= np.arange(a, min(n, a + _BLOCK_ROWS), dtype=np.uint64)
    packed.sort()
    candidate = np.concatenate([np.zeros(0, dtype=np.int64)] + [
        np.flatnonzero((packed[a:a + _BLOCK_ROWS] >> bits)
                       == (packed[a - 1:a - 1 + _BLOCK_ROWS][:min(_BLOCK_ROWS, n - a)] >> bits))
        + a for a in range(1, n, _BLOCK_ROWS)])
    mask = np.uint64((1 << index_bits) - 1)
    this = (packed[candidate] & mask).astype(np.int64)
    prev = (packed[candidate - 1] & mask).astype(np.int64)
    same = _voxel_keys(points[this], size, grid) == _voxel_keys(points[prev], size, grid)
    return packed, candidate[same], index_bits


# --------------------------------------------------------------------------------------------
# per laser line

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
    small = np.minimum(_dot_rows(dd, dd), _dot_rows(dd2, dd2))
    return math.sqrt(_median(small)) / (0.6 * 0.6745 * math.sqrt(6.0))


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
        ok = _dot_rows(j_in, j_out) < -0.5 * n_in * n_out
        ok &= (n_in < 2.0 * n_out) & (n_out < 2.0 * n_in)  # similar
        ok &= (n_in > cl[a - 1]) & (n_out > cl[b])  # cliffs
        # The run fills the gap: a copy of the missing surface, about as long.
        step = 0.5 * (cl[a - 1] + cl[b + 1])
        ok &= np.abs(n_chord - n_run - step) <= step + 0.05 * n_run
        ok &= _dot_rows(run, chord) > 0.95 * n_run * n_chord
        u = chord / n_chord[:, None]

        def along(q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
            dq = q1 - q0
            return _dot_rows(dq, u) > 0.7 * np.linalg.norm(dq, axis=1)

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
    cliffs = np.flatnonzero(np.sqrt(_dot_rows(d, d)) > cliff[:-1])
    # Every layer or run off the surface leaves it by a cliff and comes back by an opposite
    # one within the longest run; a dropout or the silhouette of a wide part does not.
    pair = _dot_rows(d[cliffs[:-1]], d[cliffs[1:]]) < 0.0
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
        return np.sqrt(_dot_rows(d, d))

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


def _check_line_options(spike_sigma: float, spike_spacing: float, spike_window: int,
                        gap_factor: float, min_fragment: int, ghost_spacing: float) -> None:
    """Raise ValueError naming the first per-line cleaning option out of its range."""
    _check_positive("spike_sigma", spike_sigma)
    _check_positive("spike_spacing", spike_spacing)
    _check_positive("gap_factor", gap_factor)
    _check_positive("ghost_spacing", ghost_spacing)
    if not (isinstance(spike_window, (int, np.integer)) and spike_window >= 3
            and spike_window % 2 == 1):
        raise ValueError(f"spike_window must be an odd integer >= 3, got {spike_window}")
    if not (isinstance(min_fragment, (int, np.integer)) and min_fragment >= 1):
        raise ValueError(f"min_fragment must be an integer >= 1, got {min_fragment}")


def clean_line_mask(
    points: np.ndarray,
    *,
    spike_sigma: float = 6.0,
    spike_spacing: float = 3.0,
    spike_window: int = 5,
    gap_factor: float = 5.0,
    min_fragment: int = 5,
    ghost_spacing: float = 2.0,
) -> tuple[np.ndarray, LineCleanStats]:
    """Which points of one ordered laser line to keep; see :func:`clean_line`.

    Returns
    -------
    keep : (N,) bool
    stats : LineCleanStats
    """
    pts = _as_points(points)
    _check_line_options(spike_sigma, spike_spacing, spike_window, gap_factor, min_fragment,
                        ghost_spacing)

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
        step1 = np.sqrt(_dot_rows(delta, delta))
        delta = p[2:] - p[:-2]
        steps = np.minimum(step1[:-1], np.sqrt(_dot_rows(delta, delta)))
        positive = steps[steps > 0.0]
        spacing = _median(positive) if positive.size else 0.0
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
        steps = np.sqrt(_dot_rows(delta, delta))
        positive = steps[steps > 0.0]
        spacing = _median(positive) if positive.size else 0.0
        # Coordinates across the line (in the laser plane, and out of it). Along a line each of
        # them is locally monotonic or smooth, so a running median reproduces a surface point
        # and ignores up to window//2 consecutive spikes.
        _, vecs = np.linalg.eigh(centred.T @ centred)
        across = vecs[:, :2].T @ centred.T  # (2, m): the two smallest-variance directions
        # In the laser plane (the middle direction on a curved line): running median.
        dev1 = across[1] - _running_median(across[1], spike_window)
        noise = 1.4826 * _median(np.abs(dev1))
        # Out of it: a laser line is planar, so the coordinate is plain noise about a constant
        # and needs no filter; when it is not (a straight line, where the plane is undefined,
        # or a non-planar line) it is filtered like the other.
        dev0 = across[0] - _median(across[0])
        if 1.4826 * _median(np.abs(dev0)) > 1.5 * noise:
            dev0 = across[0] - _running_median(across[0], spike_window)
        resid = np.hypot(dev0, dev1)
        noise = 1.4826 * _median(resid)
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
                steps = np.sqrt(_dot_rows(delta, delta))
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
    points: np.ndarray,
    *,
    spike_sigma: float = 6.0,
    spike_spacing: float = 3.0,
    spike_window: int = 5,
    gap_factor: float = 5.0,
    min_fragment: int = 5,
    ghost_spacing: float = 2.0,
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
    spike_sigma, spike_spacing : float > 0
    spike_window : odd int >= 3
    gap_factor : float > 0
    min_fragment : int >= 1
    ghost_spacing : float > 0

    Returns
    -------
    kept : (M, 3) array of the input dtype, in line order
    stats : LineCleanStats
    """
    pts = _as_points(points)
    keep, stats = clean_line_mask(
        pts,
        spike_sigma=spike_sigma,
        spike_spacing=spike_spacing,
        spike_window=spike_window,
        gap_factor=gap_factor,
        min_fragment=min_fragment,
        ghost_spacing=ghost_spacing,
    )
    return pts[keep], stats


# --------------------------------------------------------------------------------------------
# many laser lines at once
#
# clean_lines does to each line what clean_line_mask does, with array operations over a batch
# of lines. Per-line quantities (spacing, noise, thresholds) are (L,) arrays, per-point ones
# hold the batch's points in line order, line ``l`` at ``off[l]:off[l + 1]``, mostly as (3, M)
# coordinate columns. The masks are exactly the per-line ones because every step is the same
# arithmetic: element-wise operations give the same bits wherever an element sits in an array,
# dot products are summed in one order (_dot_rows / _dot_cols), medians are selections, and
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
    """(L,) upper median (:func:`_median`) of each run of ``values``, ``empty`` for an empty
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
    """Element-wise median of five arrays: :func:`_running_median`'s min/max network."""
    lo = np.maximum(np.minimum(a, b), np.minimum(c, d))
    hi = np.minimum(np.maximum(a, b), np.maximum(c, d))
    return np.maximum(np.minimum(lo, hi), np.minimum(np.maximum(lo, hi), e))


def _run_running_median(v: np.ndarray, off: np.ndarray, size: int) -> np.ndarray:
    """:func:`_running_median` of each run ``v[off[l]:off[l + 1]]`` ("nearest" edges), for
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
    """Squared lengths of the ``k``-point steps of (3, M) columns, as :func:`_dot_rows`."""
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
    small = np.minimum(_dot_cols(dd, dd), _dot_cols(dd2, dd2))
    noise[big] = np.sqrt(_run_medians(small, coff)) / (0.6 * 0.6745 * math.sqrt(6.0))
    return noise


def _may_have_layers_batch(p: np.ndarray, x: np.ndarray, step1: np.ndarray, off: np.ndarray,
                           inside1: np.ndarray, jump: np.ndarray) -> np.ndarray:
    """:func:`_may_have_layers` of every line (its floor ``jump``; inf: False), (L,) bool.

    ``p`` (M, 3) and ``x`` (3, M) are the points, ``step1`` (M - 1,) the lengths of their
    steps and ``inside1`` which steps stay in their line. The per-line test takes the signs of
    the steps' dot products from a BLAS product, which may round otherwise than
    :func:`_dot_cols`: a line with a product too close to zero for its sign to be sure is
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
    dot = _dot_cols(da, db)
    out[owner[ta[dot < 0.0]]] = True
    unsure = np.zeros(n_lines, dtype=bool)
    unsure[owner[ta[np.abs(dot) <= 1e-12 * _dot_cols(np.abs(da), np.abs(db))]]] = True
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
    cliffs = np.flatnonzero((np.sqrt(_dot_cols(d, d)) > cliff[:-1]) & inside)
    pair = line[cliffs[1:]] == line[cliffs[:-1]]
    pair &= _dot_cols(d[:, cliffs[:-1]], d[:, cliffs[1:]]) < 0.0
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
        steps = delta[:, 0] + delta[:, 2]  # _dot_rows, in place
        steps += delta[:, 1]
        np.sqrt(steps, out=steps)
        del delta
        inside1 = _within(off, 1, steps.size)
        spacing = _medians_where(steps, inside1 & (steps > 0.0), off, empty=0.0)
        dev1 = across[1] - _run_running_median(across[1], off, spike_window)
        noise = 1.4826 * _run_medians(np.abs(dev1), off)
        dev0 = across[0] - np.repeat(_run_medians(across[0].copy(), off), m)
        filt = 1.4826 * _run_medians(np.abs(dev0), off) > 1.5 * noise
        if filt.any():
            f_pt = np.repeat(filt, m)
            rm0 = _run_running_median(across[0], off, spike_window)
            dev0[f_pt] = across[0][f_pt] - rm0[f_pt]
            del rm0, f_pt
        resid = np.hypot(dev0, dev1)
        del dev0, dev1, across
        noise = 1.4826 * _run_medians(resid.copy(), off)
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
            ks[bridged] = np.sqrt(_dot_rows(dq, dq))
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
    *,
    spike_sigma: float = 6.0,
    spike_spacing: float = 3.0,
    spike_window: int = 5,
    gap_factor: float = 5.0,
    min_fragment: int = 5,
    ghost_spacing: float = 2.0,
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
    spike_sigma, spike_spacing, spike_window, gap_factor, min_fragment, ghost_spacing
        As for :func:`clean_line`.
    batch_points : int >= 1
        Lines are cleaned in batches of about this many points (a longer line alone).

    Returns
    -------
    keep : (N,) bool
    stats : LineBatchStats, one entry per line
    """
    pts = _as_points(points)
    _check_line_options(spike_sigma, spike_spacing, spike_window, gap_factor, min_fragment,
                        ghost_spacing)
    if batch_points < 1:
        raise ValueError(f"batch_points must be >= 1, got {batch_points}")
    n = pts.shape[0]
    starts = np.asarray(line_starts, dtype=np.int64).reshape(-1)
    if (starts.size == 0 and n) or (starts.size and (
            starts[0] != 0 or starts[-1] > n or np.any(np.diff(starts) < 0))):
        raise ValueError("line_starts must be non-decreasing indices into points, the first 0")
    bounds = np.append(starts, n)
    options = dict(spike_sigma=spike_sigma, spike_spacing=spike_spacing,
                   spike_window=int(spike_window), gap_factor=gap_factor,
                   min_fragment=int(min_fragment), ghost_spacing=ghost_spacing)
    keep = np.zeros(n, dtype=bool)
    parts = []
    first = 0
    while first < starts.size:
        # Whole lines, up to batch_points points (one line at least).
        last = int(np.searchsorted(bounds, bounds[first] + batch_points, side="right")) - 1
        last = min(max(last, first + 1), starts.size)
        a, b = int(bounds[first]), int(bounds[last])
        keep[a:b], part = _clean_line_batch(pts[a:b], np.diff(bounds[first:last + 1]),
                                            **options)
        parts.append(part)
        first = last
    return keep, LineBatchStats.concatenate(parts)


# --------------------------------------------------------------------------------------------
# table plane


@dataclass(frozen=True)
class PlaneFit:
    """A plane ``normal . p = offset`` (metres); ``normal`` points to the part's side.

    ``rms`` is the RMS distance of the plane's inliers in the sample that found it, metres.
    """

    normal: np.ndarray
    offset: float
    inlier_count: int
    rms: float
    extent: float = 0.0

    def height(self, points: np.ndarray) -> np.ndarray:
        """(N,) signed distance to the plane (the points' float type), positive on the part's
        side."""
        pts = _as_points(points)
        h = pts @ self.normal.astype(pts.dtype)
        h -= pts.dtype.type(self.offset)
        return h


def _plane_ransac(
    sample: np.ndarray, threshold: float, iterations: int, rng: np.random.Generator
) -> tuple[np.ndarray, float] | None:
    """Best MSAC plane on ``sample`` (M, 3) float64, refined by least squares on its inliers.

    ``sample`` should be ordered so that points near in the array are near in space."""
    m = sample.shape[0]
    if m < 3:
        return None
    best_cost, best = math.inf, None
    # Scored at a quarter of the threshold: a flat patch keeps its points within it, a curved
    # surface crossing the plane (a cylinder's flank) loses most of its band.
    t2 = (0.25 * threshold) ** 2
    # Hypotheses are scored on a few thousand points; the winner is polished on all of them.
    score = sample[rng.integers(0, m, 3000)] if m > 3000 else sample
    # Scored in float32 (about the centroid: nm of round-off against a threshold of 0.2 mm),
    # half the memory traffic of the (points x hypotheses) distance block.
    score = score.astype(np.float32)
    chunk = max(1, min(iterations, 2_000_000 // score.shape[0]))
    for start in range(0, iterations, chunk):
        k = min(chunk, iterations - start)
        tri = rng.integers(0, m, size=(k, 3))
        # Every other hypothesis is local: two more points within 20 places of the first in
        # the (cell-ordered) sample.
        local = tri[::2, 0:1] + rng.integers(-20, 21, size=(tri[::2].shape[0], 2))
        tri[::2, 1:] = np.clip(local, 0, m - 1)
        a, b, c = sample[tri[:, 0]], sample[tri[:, 1]], sample[tri[:, 2]]
        normals = np.cross(b - a, c - a)
        norm = np.linalg.norm(normals, axis=1)
        ok = norm > 0.0
        if not ok.any():
            continue
        normals = normals[ok] / norm[ok, None]
        offsets = (normals * a[ok]).sum(axis=1)
        dist = score @ normals.T.astype(np.float32)
        dist -= offsets.astype(np.float32)
        np.multiply(dist, dist, out=dist)
        cost = np.minimum(dist, np.float32(t2), out=dist).sum(axis=0, dtype=np.float64)
        j = int(np.argmin(cost))
        if cost[j] < best_cost:
            best_cost, best = float(cost[j]), (normals[j], float(offsets[j]))
    if best is None:
        return None
    normal, offset = best
    for _ in range(2):  # least-squares polish on the inliers
        inl = np.abs(sample @ normal - offset) < threshold
        if np.count_nonzero(inl) < 3:
            break
        pts = sample[inl]
        centre = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - centre, full_matrices=False)
        normal = vt[2]
        offset = float(normal @ centre)
    return normal, offset


def _is_curved(inliers: np.ndarray, normal: np.ndarray) -> bool:
    """True when a plane's inlier band is a strip of a curved surface (a cylinder's flank, say)
    rather than a flat patch: a quadratic height model then explains most of its spread."""
    if inliers.shape[0] < 20:
        return True
    centre = inliers.mean(axis=0)
    local = inliers - centre
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(normal, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    u, v, h = local @ e1, local @ e2, local @ normal
    # Stray points far out in the plane would lever the quadratic: keep the 2-98 % box.
    (u_lo, v_lo), (u_hi, v_hi) = np.percentile(np.stack([u, v], axis=1), [2.0, 98.0], axis=0)
    box = (u >= u_lo) & (u <= u_hi) & (v >= v_lo) & (v <= v_hi)
    if np.count_nonzero(box) < 20:
        return True
    u, v, h = u[box], v[box], h[box]
    scale = max(float(np.sqrt(np.mean(u * u + v * v))), 1e-12)
    u, v = u / scale, v / scale
    design = np.stack([np.ones_like(u), u, v, u * u, v * v, u * v], axis=1)
    coef, *_ = np.linalg.lstsq(design, h, rcond=None)
    resid = h - design @ coef
    # One robust pass: refit without the points the first fit explains worst.
    mad = float(np.median(np.abs(resid)))
    good = np.abs(resid) <= 4.0 * 1.4826 * mad
    if np.count_nonzero(good) >= 20:
        design, h = design[good], h[good]
        coef, *_ = np.linalg.lstsq(design, h, rcond=None)
        resid = h - design @ coef
    quad = design[:, 3:] @ coef[3:]
    quad -= quad.mean()
    rms_quad = float(np.sqrt(np.mean(quad * quad)))
    rms_resid = float(np.sqrt(np.mean(resid * resid)))
    # Principal curvatures (1/m) of the fitted height: a table bends far less than 2/m (0.5 m
    # radius), a part's flank (radius < 0.1 m) far more; a narrow strip's sagitta can be
    # close to the noise, so a curvature that clearly shows counts too.
    a, b, c = coef[3:] / (scale * scale)
    kappa = float(np.abs(np.linalg.eigvalsh(np.array([[2 * a, c], [c, 2 * b]]))).max())
    return rms_quad > 2.0 * rms_resid or (kappa > 2.0 and rms_quad > 0.5 * rms_resid)


def _fill_fraction(inliers: np.ndarray, normal: np.ndarray) -> float:
    """Share of the cells of a grid over the inliers' in-plane 2-98 % box that hold a point,
    the grid sized for about 4 points per cell: near 1 for a plate (or a ring around the part),
    small for a thin strip or curve."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(normal, helper)
    e1 /= np.linalg.norm(e1)
    uv = inliers @ np.stack([e1, np.cross(normal, e1)], axis=1)
    side = int(np.clip(math.sqrt(inliers.shape[0] / 4.0), 2, 32))
    lo, hi = np.percentile(uv, [2.0, 98.0], axis=0)
    cells = np.floor((uv - lo) / np.maximum(hi - lo, 1e-12) * side).astype(np.int64)
    ok = ((cells >= 0) & (cells < side)).all(axis=1)
    occupied = _sorted_unique(cells[ok, 0] * side + cells[ok, 1]).size
    return occupied / float(side * side)


def _in_plane_extent(points: np.ndarray, normal: np.ndarray) -> float:
    """Geometric mean of the two in-plane standard deviations of ``points`` (M, 3), metres."""
    flat = points - points.mean(axis=0)
    flat -= np.outer(flat @ normal, normal)
    eig = np.linalg.eigvalsh(flat.T @ flat / points.shape[0])
    return float(np.sqrt(max(eig[2], 0.0) * max(eig[1], 0.0)))


def find_table_plane(
    points: np.ndarray,
    rng: np.random.Generator | int | None = None,
    *,
    threshold: float = 2e-4,
    band: float = 3e-4,
    sample_size: int = 20_000,
    iterations: int = 1000,
    min_inlier_fraction: float = 0.03,
    max_far_side_fraction: float = 0.1,
    max_candidates: int = 5,
) -> PlaneFit | None:
    """Find the table plane the part stands on, or None when the scan has none.

    MSAC planes are found one after another on a random subsample (each found plane's inliers
    removed before the next). A candidate counts as a table when it holds at least
    ``min_inlier_fraction`` of the sample, is flat (a quadratic height model does not explain its
    spread: this rejects a strip along a cylinder's flank), and has the rest of the points on one
    side (at most ``max_far_side_fraction`` of the points off the plane on the other side: the
    outliers below the table), its inliers crowd near it (90 % within half the threshold) and
    cover an area rather than a strip or a curve (a cylinder's flank crossing a plane fails
    these). Of those, the widest (largest inlier area) wins: a visible end cap of the part is
    flat and one-sided too, but no wider than the part.

    Parameters
    ----------
    points : (N, 3) float, metres; non-finite rows are ignored
    rng : numpy Generator, seed or None
    threshold : float > 0, metres: inlier distance of the RANSAC
    band : float > 0, metres: points closer than this count as on the plane for the side test
    sample_size : int >= 100
    iterations : int >= 1, plane hypotheses per candidate
    min_inlier_fraction, max_far_side_fraction : float in [0, 1]
    max_candidates : int >= 1

    Returns
    -------
    PlaneFit with its normal pointing to the part, or None (no table found).
    """
    pts = _as_points(points)
    _check_positive("threshold", threshold)
    _check_positive("band", band)
    _check_fraction("min_inlier_fraction", min_inlier_fraction)
    _check_fraction("max_far_side_fraction", max_far_side_fraction)
    if sample_size < 100:
        raise ValueError(f"sample_size must be >= 100, got {sample_size}")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if max_candidates < 1:
        raise ValueError(f"max_candidates must be >= 1, got {max_candidates}")
    gen = np.random.default_rng(rng)

    sample = pts[_subsample_indices(pts.shape[0], sample_size, gen)].astype(np.float64)
    sample = sample[np.isfinite(sample).all(axis=1)]
    m = sample.shape[0]
    if m < 20:
        return None
    centre = sample.mean(axis=0)
    local = sample - centre  # conditioning: work about the centroid
    # Order the sample by coarse cell so that neighbours in the array are neighbours in space:
    # the RANSAC then also draws local triples, which find a plane holding few of the points.
    cell = max(float(np.linalg.norm(np.ptp(local, axis=0))) / 16.0, 1e-12)
    local = local[np.argsort(_voxel_keys(local, cell), kind="stable")]
    remaining = np.ones(m, dtype=bool)
    best: PlaneFit | None = None
    for _ in range(max_candidates):
        pool = local[remaining]
        if pool.shape[0] < max(20, min_inlier_fraction * m):
            break
        found = _plane_ransac(pool, threshold, iterations, gen)
        if found is None:
            break
        normal, offset = found
        dist = local @ normal - offset
        inl = (np.abs(dist) < threshold) & remaining
        n_inl = int(np.count_nonzero(inl))
        remaining &= ~inl
        if n_inl < min_inlier_fraction * m:
            break
        off = np.abs(dist) > band
        n_off = int(np.count_nonzero(off))
        n_pos = int(np.count_nonzero(dist[off] > 0.0))
        if n_off and min(n_pos, n_off - n_pos) > max_far_side_fraction * n_off:
            continue  # points on both sides: a plane through the part, not under it
        # A flat patch holds its points near the plane (noise well inside the threshold); a
        # curved surface crossing the plane spreads them across the band, and along a thin
        # curve or strip rather than over an area.
        if np.count_nonzero(np.abs(dist[inl]) < 0.5 * threshold) < 0.9 * n_inl:
            continue
        if _is_curved(local[inl], normal) or _fill_fraction(local[inl], normal) < 0.25:
            continue
        if n_pos < n_off - n_pos:
            normal, offset, dist = -normal, -offset, -dist
        area = _in_plane_extent(local[inl], normal)
        plane = PlaneFit(
            normal=normal,
            offset=float(offset + normal @ centre),
            inlier_count=n_inl,
            rms=float(np.sqrt(np.mean(dist[inl] ** 2))),
            extent=area,
        )
        if best is None or plane.extent > best.extent:
            best = plane
    return best


def table_mask(
    points: np.ndarray, plane: PlaneFit, band: float = 3e-4
) -> tuple[np.ndarray, dict[str, int]]:
    """Keep mask for the points clear of the table.

    Drops points within ``band`` metres of the plane (``table_band``) and all points beyond it,
    on the side away from the part (``below_table``).

    Returns
    -------
    keep : (N,) bool
    counts : {"table_band": int, "below_table": int}
    """
    _check_positive("band", band)
    h = plane.height(points)
    below = h < -band
    keep = h > band
    n_below = int(np.count_nonzero(below))
    return keep, {
        "table_band": int(h.shape[0] - np.count_nonzero(keep) - n_below),
        "below_table": n_below,
    }


# --------------------------------------------------------------------------------------------
# outliers


def _auto_voxel(sample: np.ndarray, n_total: int, target: float) -> float:
    """Voxel edge (m) at which a surface sampled like ``sample`` holds about ``target`` of the
    ``n_total`` points per occupied cell: the surface area is estimated from the sample's
    occupancy at a trial voxel, and points per cell grow with the cell's area."""
    span = np.ptp(sample, axis=0)
    diag = float(np.linalg.norm(span))
    if diag <= 0.0:
        return 1e-3
    trial = diag / 64.0
    cells = _sorted_unique(np.floor((sample - sample.min(axis=0)) / trial).astype(np.int64)
                           @ np.array([1 << 42, 1 << 21, 1], dtype=np.int64)).size
    # A surface crosses about 1.5 cells per cell-area on average (oblique crossings).
    area = cells * trial * trial / 1.5
    return float(math.sqrt(target * area / max(n_total, 1)))


def remove_outliers(
    points: np.ndarray,
    *,
    voxel: float | None = None,
    points_per_voxel: float = 20.0,
    density_fraction: float = 0.05,
    min_neighbourhood: int = 3,
    min_cluster_fraction: float = 0.01,
    cluster_gap: int = 1,
    max_cells: int = 1 << 24,
    sample_size: int = 100_000,
    rng: np.random.Generator | int | None = None,
) -> tuple[np.ndarray, dict[str, int]]:
    """Keep mask without outliers and disconnected points (thesis 3.3.3), on a voxel grid.

    The points are binned into a dense occupancy grid of cubic voxels. A point is a sparse
    outlier (``outlier_sparse``) when its voxel and the 26 around it hold fewer than
    ``max(min_neighbourhood, density_fraction * median)`` points (the median over all points of
    the same count): outliers are scattered with a density well below the surface's. The kept
    voxels are then grouped into 26-connected clusters, after bridging gaps of up to
    ``cluster_gap`` voxels, and clusters holding fewer than ``min_cluster_fraction`` of the points
    of the largest are dropped (``outlier_disconnected``), as are points outside the grid's box
    (the 0.5-99.5 % quantile box of a subsample, widened by 10 % of its size each way).

    Parameters
    ----------
    points : (N, 3) float, metres (finite)
    voxel : float > 0 or None, metres; None picks it so that about ``points_per_voxel`` points
        fall in an occupied surface voxel (then widened if the grid would exceed ``max_cells``)
    points_per_voxel : float > 0
    density_fraction, min_cluster_fraction : float in [0, 1]
    min_neighbourhood : int >= 1
    cluster_gap : int >= 0, voxels
    max_cells : int >= 1000
    sample_size : int >= 100
    rng : numpy Generator, seed or None (the subsample for the box and the voxel size)

    Returns
    -------
    keep : (N,) bool
    counts : {"outlier_sparse": int, "outlier_disconnected": int}
    """
    pts = _as_points(points)
    if voxel is not None:
        _check_positive("voxel", voxel)
    _check_positive("points_per_voxel", points_per_voxel)
    _check_fraction("density_fraction", density_fraction)
    _check_fraction("min_cluster_fraction", min_cluster_fraction)
    if min_neighbourhood < 1:
        raise ValueError(f"min_neighbourhood must be >= 1, got {min_neighbourhood}")
    if cluster_gap < 0:
        raise ValueError(f"cluster_gap must be >= 0, got {cluster_gap}")
    if max_cells < 1000:
        raise ValueError(f"max_cells must be >= 1000, got {max_cells}")
    if sample_size < 100:
        raise ValueError(f"sample_size must be >= 100, got {sample_size}")
    n = pts.shape[0]
    counts = {"outlier_sparse": 0, "outlier_disconnected": 0}
    if n == 0:
        return np.ones(0, dtype=bool), counts
    gen = np.random.default_rng(rng)

    sample = pts[_subsample_indices(n, sample_size, gen)].astype(np.float64)
    q_lo, q_hi = np.quantile(sample, [0.005, 0.995], axis=0)
    margin = 0.1 * (q_hi - q_lo)
    lo, hi = q_lo - margin, q_hi + margin
    span = np.maximum(hi - lo, 1e-9)
    inside_s = ((sample >= lo) & (sample <= hi)).all(axis=1)
    size = voxel if voxel is not None else _auto_voxel(sample[inside_s], n, points_per_voxel)
    # The grid must fit in max_cells (padding of one cell each side included).
    size = max(size, float(np.prod(span)) ** (1.0 / 3.0) / max_cells ** (1.0 / 3.0) * 1.01)
    dims = np.floor(span / size).astype(np.int64) + 3
    while int(np.prod(dims)) > max_cells:
        size *= 1.05
        dims = np.floor(span / size).astype(np.int64) + 3
    # Recentre the box on the grid so the padding cells are exactly the border.
    lo = lo - 0.5 * ((dims - 2) * size - span)

    # Cell of each point; points beyond the box land in the one-cell border, which counts as
    # outside (so the 27-neighbourhood gathers below never leave the grid). Cell numbers and
    # counts are int32 (the grid has at most max_cells cells): half the memory of int64.
    n_cells = int(np.prod(dims))
    index = np.int32 if n_cells < 2**31 and n < 2**31 else np.int64
    inv = 1.0 / size
    lin = _cell_column(pts[:, 0], lo[0] - size, inv, int(dims[0] - 1), index)
    for axis in (1, 2):
        lin *= index(dims[axis])
        lin += _cell_column(pts[:, axis], lo[axis] - size, inv, int(dims[axis] - 1), index)
    occupancy = np.zeros(n_cells, dtype=index)
    np.add.at(occupancy, lin, index(1))  # as bincount, in int32 and faster on a large grid
    occupied = np.flatnonzero(occupancy)
    ijk = np.stack(np.unravel_index(occupied, tuple(dims)), axis=1)
    interior = ((ijk >= 1) & (ijk <= dims - 2)).all(axis=1)
    border_cells, occupied, ijk = occupied[~interior], occupied[interior], ijk[interior]
    occupancy[border_cells] = 0  # outside points are nobody's neighbours

    # Points in each occupied voxel's 3x3x3 neighbourhood (gathers only at occupied cells).
    sy, sz = int(dims[1] * dims[2]), int(dims[2])
    offsets = np.array(
        [dx * sy + dy * sz + dz for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)]
    )
    neighbourhood = np.zeros(occupied.size, dtype=np.int64)
    for off in offsets:
        neighbourhood += occupancy[occupied + off]
    weights = occupancy[occupied].astype(np.int64)
    del occupancy  # the grid is not needed past here
    order = np.argsort(neighbourhood, kind="stable")
    cum = np.cumsum(weights[order])
    median = float(neighbourhood[order[np.searchsorted(cum, cum[-1] / 2.0)]]) if cum.size else 0
    threshold = max(float(min_neighbourhood), density_fraction * median)
    dense = neighbourhood >= threshold

    # 0 = empty, 1 = keep, 2 = sparse, 3 = disconnected (or outside the box).
    code = np.zeros(n_cells, dtype=np.int8)
    code[border_cells] = 3
    code[occupied[~dense]] = 2
    good_cells, good_ijk = occupied[dense], ijk[dense]
    if good_cells.size:
        # Clusters: 26-connected components on a grid coarser by 1 + cluster_gap, which
        # bridges gaps of about cluster_gap voxels (cheaper than dilating the fine grid).
        factor = 1 + cluster_gap
        coarse = good_ijk // factor
        cdims = coarse.max(axis=0) + 1
        clin = np.ravel_multi_index(tuple(coarse.T), tuple(cdims))
        grid = np.zeros(int(np.prod(cdims)), dtype=bool)
        grid[clin] = True
        labels, _ = ndimage.label(grid.reshape(tuple(cdims)),
                                  structure=np.ones((3, 3, 3), dtype=bool))
        del grid
        cell_label = labels.reshape(-1)[clin]
        del labels
        sizes = np.bincount(cell_label, weights=weights[dense])
        big = sizes >= min_cluster_fraction * sizes.max()
        code[good_cells] = np.where(big[cell_label], 1, 3).astype(np.int8)

    point_code = code[lin]
    keep = point_code == 1
    counts["outlier_sparse"] = int(np.count_nonzero(point_code == 2))
    counts["outlier_disconnected"] = int(n - np.count_nonzero(keep) - counts["outlier_sparse"])
    return keep, counts


# --------------------------------------------------------------------------------------------
# duplicates and decimation


def remove_duplicates(
    points: np.ndarray, *, tolerance: float = 2e-6
) -> tuple[np.ndarray, dict[str, int]]:
    """Keep mask with one point per cubic cell of ``tolerance`` metres (thesis 7.2).

    Exact duplicates and points overlaid by overlapping passes closer than the cell merge into
    the first of them (lowest index); the kept points are original, unmodified measurements.
    Two points closer than ``tolerance`` but on either side of a cell boundary both stay.

    Parameters
    ----------
    points : (N, 3) float, metres (finite)
    tolerance : float > 0, metres

    Returns
    -------
    keep : (N,) bool
    counts : {"duplicate": int}
    """
    pts = _as_points(points)
    _check_positive("tolerance", tolerance)
    n = pts.shape[0]
    if n < 2:
        return np.ones(n, dtype=bool), {"duplicate": 0}
    packed, repeat, index_bits = _sorted_cells(pts, tolerance)
    keep = np.ones(n, dtype=bool)
    keep[(packed[repeat] & np.uint64((1 << index_bits) - 1)).astype(np.int64)] = False
    return keep, {"duplicate": int(repeat.size)}


def decimate(
    points: np.ndarray, voxel: float, *, method: str = "centroid"
) -> tuple[np.ndarray, dict[str, int]]:
    """One point per cubic voxel of ``voxel`` metres (thesis 3.3.1.1).

    ``method="centroid"`` returns each voxel's mean point (it also averages the noise; its bias
    on a surface of radius R is about ``voxel**2 / (8 R)``), ``"first"`` the voxel's
    first measured point unchanged. Output is ordered by voxel, not by input.

    Returns
    -------
    points : (M, 3) float64 (centroid) or the input dtype (first)
    counts : {"decimated": N - M}
    """
    pts = _as_points(points)
    _check_positive("voxel", voxel)
    if method not in ("centroid", "first"):
        raise ValueError(f"method must be 'centroid' or 'first', got {method!r}")
    n = pts.shape[0]
    if n < 2:
        return pts.copy(), {"decimated": 0}
    packed, repeat, index_bits = _sorted_cells(pts, voxel)
    order = (packed & np.uint64((1 << index_bits) - 1)).astype(np.int64)
    first = np.ones(n, dtype=bool)
    first[repeat] = False
    starts = np.flatnonzero(first)
    if method == "first":
        out = pts[order[starts]]
    else:
        # Cell number of each point, then weighted bincounts: no gather of the points.
        group = np.empty(n, dtype=np.int64)
        group[order] = np.cumsum(first) - 1
        count = np.bincount(group, minlength=starts.size)
        out = np.stack([np.bincount(group, weights=pts[:, k], minlength=starts.size)
                        for k in range(3)], axis=1) / count[:, None]
    return out, {"decimated": int(n - starts.size)}


# --------------------------------------------------------------------------------------------
# whole scan


@dataclass(frozen=True)
class CleanParams:
    """Parameters of :func:`clean_scan` (metres). See the functions each one is passed to.

    Attributes
    ----------
    find_table : bool
        Look for the table plane and clip it.
    table_threshold : float > 0
        RANSAC inlier distance of the table plane.
    table_band : float > 0
        Least half-width of the band removed about the table; widened to 6 times the table's
        RMS flatness when that is larger.
    table_min_fraction : float in [0, 1]
        Least share of the sample a plane must hold to count as the table.
    outliers : bool
    outlier_voxel : float > 0 or None (auto)
    outlier_points_per_voxel : float > 0
    outlier_density_fraction : float in [0, 1]
    outlier_min_neighbourhood : int >= 1
    min_cluster_fraction : float in [0, 1]
    cluster_gap : int >= 0
    duplicates : bool
    duplicate_tolerance : float > 0
    decimate_voxel : float > 0 or None (no decimation)
    decimate_method : "centroid" or "first"
    sample_size : int >= 100, subsample for the table search
    """

    find_table: bool = True
    table_threshold: float = 2e-4
    table_band: float = 3e-4
    table_min_fraction: float = 0.03
    outliers: bool = True
    outlier_voxel: float | None = None
    outlier_points_per_voxel: float = 20.0
    outlier_density_fraction: float = 0.05
    outlier_min_neighbourhood: int = 3
    min_cluster_fraction: float = 0.01
    cluster_gap: int = 1
    duplicates: bool = True
    duplicate_tolerance: float = 2e-6
    decimate_voxel: float | None = None
    decimate_method: str = "centroid"
    sample_size: int = 20_000

    def validate(self) -> None:
        """Raise ValueError naming the first parameter out of its range."""
        _check_positive("table_threshold", self.table_threshold)
        _check_positive("table_band", self.table_band)
        _check_fraction("table_min_fraction", self.table_min_fraction)
        if self.outlier_voxel is not None:
            _check_positive("outlier_voxel", self.outlier_voxel)
        _check_positive("outlier_points_per_voxel", self.outlier_points_per_voxel)
        _check_fraction("outlier_density_fraction", self.outlier_density_fraction)
        if self.outlier_min_neighbourhood < 1:
            raise ValueError(
                f"outlier_min_neighbourhood must be >= 1, got {self.outlier_min_neighbourhood}"
            )
        _check_fraction("min_cluster_fraction", self.min_cluster_fraction)
        if self.cluster_gap < 0:
            raise ValueError(f"cluster_gap must be >= 0, got {self.cluster_gap}")
        _check_positive("duplicate_tolerance", self.duplicate_tolerance)
        if self.decimate_voxel is not None:
            _check_positive("decimate_voxel", self.decimate_voxel)
        if self.decimate_method not in ("centroid", "first"):
            raise ValueError(
                f"decimate_method must be 'centroid' or 'first', got {self.decimate_method!r}"
            )
        if self.sample_size < 100:
            raise ValueError(f"sample_size must be >= 100, got {self.sample_size}")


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


def select_rows(points: np.ndarray, keep: np.ndarray, out: np.ndarray | None = None
                ) -> np.ndarray:
    """``points[keep]`` for an (N, 3) array, optionally written into ``out`` (its first rows).

    Rows are selected as single 12- or 24-byte items of a void view, block by block: numpy's
    boolean indexing of (N, 3) rows is several times slower, and the blocks keep the
    temporaries small (on 10 M rows: 0.09 s instead of 0.7 s).
    """
    if not points.flags.c_contiguous or (out is not None and not out.flags.c_contiguous):
        kept = points[keep]
        if out is None:
            return kept
        out[:kept.shape[0]] = kept
        return out[:kept.shape[0]]
    row = np.dtype((np.void, points.dtype.itemsize * 3))
    src = points.view(row).reshape(-1)
    if out is None:
        out = np.empty((int(np.count_nonzero(keep)), 3), dtype=points.dtype)
    dst = out.view(row).reshape(-1)
    w = 0
    for a in range(0, keep.size, _BLOCK_ROWS):
        kept = src[a:a + _BLOCK_ROWS][keep[a:a + _BLOCK_ROWS]]
        dst[w:w + kept.size] = kept  # in place (out is points): w <= a, rows already read
        w += kept.size
    return out[:w]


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

    pts = _as_points(points)
    gen = np.random.default_rng(rng)
    pool = pts[_subsample_indices(pts.shape[0], _THICKNESS_POOL, gen)].astype(np.float64)
    pool = pool[np.isfinite(pool).all(axis=1)]
    k = _THICKNESS_NEIGHBOURS
    if pool.shape[0] <= k:
        return math.nan
    centre = pool.mean(axis=0)
    pool -= centre
    probe = pool[_subsample_indices(pool.shape[0], _THICKNESS_SAMPLE, gen)]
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
    pts = _as_points(points)
    # Whether pts is ours to overwrite (_as_points converts non-float input: a copy).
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
        plane = find_table_plane(
            pts,
            gen,
            threshold=params.table_threshold,
            band=params.table_band,
            sample_size=params.sample_size,
            min_inlier_fraction=params.table_min_fraction,
        )
        if plane is None:
            # A noisier sensor (stereo, mm-level) puts a table's points farther from its plane
            # than the scanner-sized threshold: look again at the scan's own surface noise.
            noise = surface_thickness(pts, gen)
            if TABLE_NOISE_SIGMAS * noise > TABLE_RETRY_FACTOR * params.table_threshold:
                plane = find_table_plane(
                    pts,
                    gen,
                    threshold=TABLE_NOISE_SIGMAS * noise,
                    band=1.5 * TABLE_NOISE_SIGMAS * noise,
                    sample_size=params.sample_size,
                    min_inlier_fraction=params.table_min_fraction,
                )
                if plane is not None:
                    result.warnings.append(
                        f"table plane found at the scan's own surface noise "
                        f"({noise * 1e3:.3g} mm): the points are noisier than a laser "
                        "line scanner's")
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

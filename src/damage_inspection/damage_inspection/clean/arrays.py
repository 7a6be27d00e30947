"""Array helpers of the cleaning steps: argument checks, voxel keys and cells, medians,
row selection. numpy in, numpy out; metres."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

#: Fibonacci hashing multiplier (2**64 / phi).
GOLDEN64 = np.uint64(0x9E3779B97F4A7C15)


def as_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    """``points`` as an (N, 3) floating array (integers become float64); ValueError naming
    ``name`` for any other shape."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    return arr


def check_positive(name: str, value: float, upper: float = math.inf) -> None:
    """ValueError naming ``name`` unless ``0 < value <= upper``."""
    if not (np.isfinite(value) and 0.0 < value <= upper):
        raise ValueError(f"{name} must be in (0, {upper}], got {value}")


def check_fraction(name: str, value: float) -> None:
    """ValueError naming ``name`` unless ``0 <= value <= 1``."""
    if not (np.isfinite(value) and 0.0 <= value <= 1.0):
        raise ValueError(f"{name} must be in [0, 1], got {value}")


def subsample_indices(n: int, m: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted random indices, about ``min(n, m)`` of them (drawn with replacement, deduplicated:
    ``Generator.choice`` without replacement is far slower on 10 M points)."""
    if n <= m:
        return np.arange(n)
    return sorted_unique(rng.integers(0, n, m))


def sorted_unique(values: np.ndarray) -> np.ndarray:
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


def cell_column(column: np.ndarray, lo: float, inv: float, top: int,
                 dtype: type = np.int64) -> np.ndarray:
    """(N,) integer cell index ``floor((x - lo) * inv)`` clipped to ``[0, top]``, computed in
    the column's float type (cell indices need no more precision than the coordinates)."""
    f = column - column.dtype.type(lo)
    f *= column.dtype.type(inv)
    np.clip(f, 0, top, out=f)
    return f.astype(dtype)


#: Rows per block where a whole-cloud step works block by block: its temporaries stay small
#: enough to be reused from the heap rather than mapped (and faulted in) afresh each time.
BLOCK_ROWS = 1 << 16


def _bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis min and max, (3,) float64 each (column by column: numpy's axis-0 reduction
    of an (N, 3) array is 20 times slower)."""
    lo = np.array([float(points[:, k].min()) for k in range(3)])
    hi = np.array([float(points[:, k].max()) for k in range(3)])
    return lo, hi


def median_of(values: np.ndarray) -> float:
    """Upper median of a 1-D array via one partition (np.median costs more on short arrays)."""
    k = values.size // 2
    return float(np.partition(values, k)[k])


def dot_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of two (n, 3) arrays, summed as ``(a0 b0 + a2 b2) + a1 b1``.

    That is the order ``einsum("ij,ij->i")`` adds three terms in (numpy 2.x), spelled out so
    that :func:`clean_lines`, which works on coordinate columns (:func:`dot_cols`), gets the
    same bits as the per-line code, whatever einsum does.
    """
    x = a * b
    return (x[:, 0] + x[:, 2]) + x[:, 1]


def dot_cols(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`dot_rows` of (3, n) coordinate columns."""
    x = a * b
    return (x[0] + x[2]) + x[1]


def running_median(values: np.ndarray, size: int) -> np.ndarray:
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
    metres over ``points``' bounding box (see :func:`voxel_keys`)."""
    lo, hi = _bounds(points)
    span = hi - lo
    dims = np.floor(span / size).astype(np.int64) + 1
    if float(np.prod(dims.astype(np.float64))) >= 2.0**62:
        raise ValueError(
            f"voxel size {size} m is too small for a cloud spanning {span.max():.3g} m"
        )
    return lo, dims, 1.0 / size


def voxel_keys(points: np.ndarray, size: float,
                grid: tuple[np.ndarray, np.ndarray, float] | None = None) -> np.ndarray:
    """(N,) int64 linear voxel key of each point for cubic cells of ``size`` metres, on the
    grid over these points (or ``grid``, :func:`_voxel_grid` of a cloud they belong to).
    Computed block by block: the temporaries are a block's, not the cloud's."""
    lo, dims, inv = grid if grid is not None else _voxel_grid(points, size)
    n = points.shape[0]
    key = np.empty(n, dtype=np.int64)
    for a in range(0, n, BLOCK_ROWS):
        part = points[a:a + BLOCK_ROWS]
        k = key[a:a + BLOCK_ROWS]
        k[:] = cell_column(part[:, 0], lo[0], inv, int(dims[0] - 1))
        for axis in (1, 2):
            k *= dims[axis]
            k += cell_column(part[:, axis], lo[axis], inv, int(dims[axis] - 1))
    return key


def sorted_cells(points: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray, int]:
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
    packed = voxel_keys(points, size, grid).view(np.uint64)
    packed *= GOLDEN64
    packed >>= bits
    packed <<= bits
    for a in range(0, n, BLOCK_ROWS):
        packed[a:a + BLOCK_ROWS] |= np.arange(a, min(n, a + BLOCK_ROWS), dtype=np.uint64)
    packed.sort()
    candidate = np.concatenate([np.zeros(0, dtype=np.int64)] + [
        np.flatnonzero((packed[a:a + BLOCK_ROWS] >> bits)
                       == (packed[a - 1:a - 1 + BLOCK_ROWS][:min(BLOCK_ROWS, n - a)] >> bits))
        + a for a in range(1, n, BLOCK_ROWS)])
    mask = np.uint64((1 << index_bits) - 1)
    this = (packed[candidate] & mask).astype(np.int64)
    prev = (packed[candidate - 1] & mask).astype(np.int64)
    same = voxel_keys(points[this], size, grid) == voxel_keys(points[prev], size, grid)
    return packed, candidate[same], index_bits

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
    for a in range(0, keep.size, BLOCK_ROWS):
        kept = src[a:a + BLOCK_ROWS][keep[a:a + BLOCK_ROWS]]
        dst[w:w + kept.size] = kept  # in place (out is points): w <= a, rows already read
        w += kept.size
    return out[:w]

"""Outliers and disconnected points (thesis 3.3.3, :func:`remove_outliers`: a voxel-occupancy
grid, not a k-d tree over every point), duplicated and overlaid points of overlapping passes
(thesis 7.2, :func:`remove_duplicates`) and decimation that keeps the surface (thesis 3.3.1.1,
:func:`decimate`). Metres."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from damage_inspection.clean.arrays import (
    as_points,
    cell_column,
    check_fraction,
    check_positive,
    sorted_cells,
    sorted_unique,
    subsample_indices,
)


def _auto_voxel(sample: np.ndarray, n_total: int, target: float) -> float:
    """Voxel edge (m) at which a surface sampled like ``sample`` holds about ``target`` of the
    ``n_total`` points per occupied cell: the surface area is estimated from the sample's
    occupancy at a trial voxel, and points per cell grow with the cell's area."""
    span = np.ptp(sample, axis=0)
    diag = float(np.linalg.norm(span))
    if diag <= 0.0:
        return 1e-3
    trial = diag / 64.0
    cells = sorted_unique(np.floor((sample - sample.min(axis=0)) / trial).astype(np.int64)
                           @ np.array([1 << 42, 1 << 21, 1], dtype=np.int64)).size
    # A surface crosses about 1.5 cells per cell-area on average (oblique crossings).
    area = cells * trial * trial / 1.5
    return float(math.sqrt(target * area / max(n_total, 1)))


def _voxel_grid(sample: np.ndarray, n: int, voxel: float | None, points_per_voxel: float,
                max_cells: int) -> tuple[np.ndarray, float, np.ndarray]:
    """The occupancy grid of :func:`remove_outliers`: its low corner (metres, one border cell
    below the box), voxel size and dims (the border included), from a subsample of the ``n``
    points: the 0.5-99.5 % quantile box widened by 10 % of its size each way, the voxel the
    given one or chosen for ``points_per_voxel``, widened until the grid fits ``max_cells``."""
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
    return lo - 0.5 * ((dims - 2) * size - span), size, dims


def _in_big_clusters(ijk: np.ndarray, weights: np.ndarray, cluster_gap: int,
                     min_cluster_fraction: float) -> np.ndarray:
    """Whether each dense voxel (``ijk`` (M, 3), ``weights`` its points) lies in a cluster of
    at least ``min_cluster_fraction`` of the largest's points: 26-connected components on a
    grid coarser by ``1 + cluster_gap``, which bridges gaps of about ``cluster_gap`` voxels
    (cheaper than dilating the fine grid)."""
    coarse = ijk // (1 + cluster_gap)
    cdims = coarse.max(axis=0) + 1
    clin = np.ravel_multi_index(tuple(coarse.T), tuple(cdims))
    grid = np.zeros(int(np.prod(cdims)), dtype=bool)
    grid[clin] = True
    labels, _ = ndimage.label(grid.reshape(tuple(cdims)),
                              structure=np.ones((3, 3, 3), dtype=bool))
    del grid
    cell_label = labels.reshape(-1)[clin]
    del labels
    sizes = np.bincount(cell_label, weights=weights)
    return (sizes >= min_cluster_fraction * sizes.max())[cell_label]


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
    pts = as_points(points)
    if voxel is not None:
        check_positive("voxel", voxel)
    check_positive("points_per_voxel", points_per_voxel)
    check_fraction("density_fraction", density_fraction)
    check_fraction("min_cluster_fraction", min_cluster_fraction)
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

    sample = pts[subsample_indices(n, sample_size, gen)].astype(np.float64)
    lo, size, dims = _voxel_grid(sample, n, voxel, points_per_voxel, max_cells)

    # Cell of each point; points beyond the box land in the one-cell border, which counts as
    # outside (so the 27-neighbourhood gathers below never leave the grid). Cell numbers and
    # counts are int32 (the grid has at most max_cells cells): half the memory of int64.
    n_cells = int(np.prod(dims))
    index = np.int32 if n_cells < 2**31 and n < 2**31 else np.int64
    inv = 1.0 / size
    lin = cell_column(pts[:, 0], lo[0] - size, inv, int(dims[0] - 1), index)
    for axis in (1, 2):
        lin *= index(dims[axis])
        lin += cell_column(pts[:, axis], lo[axis] - size, inv, int(dims[axis] - 1), index)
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
    good_cells = occupied[dense]
    if good_cells.size:
        big = _in_big_clusters(ijk[dense], weights[dense], cluster_gap, min_cluster_fraction)
        code[good_cells] = np.where(big, 1, 3).astype(np.int8)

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
    pts = as_points(points)
    check_positive("tolerance", tolerance)
    n = pts.shape[0]
    if n < 2:
        return np.ones(n, dtype=bool), {"duplicate": 0}
    packed, repeat, index_bits = sorted_cells(pts, tolerance)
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
    pts = as_points(points)
    check_positive("voxel", voxel)
    if method not in ("centroid", "first"):
        raise ValueError(f"method must be 'centroid' or 'first', got {method!r}")
    n = pts.shape[0]
    if n < 2:
        return pts.copy(), {"decimated": 0}
    packed, repeat, index_bits = sorted_cells(pts, voxel)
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



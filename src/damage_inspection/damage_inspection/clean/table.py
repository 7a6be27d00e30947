"""The table the part stands on: found by sample consensus, not asked for
(:func:`find_table_plane`), and the band about it with everything beyond it
(:func:`table_mask`). Metres."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from damage_inspection.clean.arrays import (
    as_points,
    check_fraction,
    check_positive,
    sorted_unique,
    subsample_indices,
    voxel_keys,
)
from damage_inspection.core.robust import MAD_TO_SIGMA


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
        pts = as_points(points)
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
    good = np.abs(resid) <= 4.0 * MAD_TO_SIGMA * mad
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
    occupied = sorted_unique(cells[ok, 0] * side + cells[ok, 1]).size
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
    pts = as_points(points)
    check_positive("threshold", threshold)
    check_positive("band", band)
    check_fraction("min_inlier_fraction", min_inlier_fraction)
    check_fraction("max_far_side_fraction", max_far_side_fraction)
    if sample_size < 100:
        raise ValueError(f"sample_size must be >= 100, got {sample_size}")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    if max_candidates < 1:
        raise ValueError(f"max_candidates must be >= 1, got {max_candidates}")
    gen = np.random.default_rng(rng)

    sample = pts[subsample_indices(pts.shape[0], sample_size, gen)].astype(np.float64)
    sample = sample[np.isfinite(sample).all(axis=1)]
    m = sample.shape[0]
    if m < 20:
        return None
    centre = sample.mean(axis=0)
    local = sample - centre  # conditioning: work about the centroid
    # Order the sample by coarse cell so that neighbours in the array are neighbours in space:
    # the RANSAC then also draws local triples, which find a plane holding few of the points.
    cell = max(float(np.linalg.norm(np.ptp(local, axis=0))) / 16.0, 1e-12)
    local = local[np.argsort(voxel_keys(local, cell), kind="stable")]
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
    check_positive("band", band)
    h = plane.height(points)
    below = h < -band
    keep = h > band
    n_below = int(np.count_nonzero(below))
    return keep, {
        "table_band": int(h.shape[0] - np.count_nonzero(keep) - n_below),
        "below_table": n_below,
    }



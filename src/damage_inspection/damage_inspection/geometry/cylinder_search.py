"""Steps 1 and 2 of the cylinder search (``fitting``): normals by PCA of small
neighbourhoods on a subsample, the big flat planes (end faces, a table left in) kept out, and
the MSAC costs of the cylinders through pairs of points with normals. Metres."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from damage_inspection.core.robust import MAD_TO_SIGMA


def subsample(n: int, m: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted distinct indices of ``m`` draws (with replacement) from ``range(n)``: the same
    as ``np.unique`` of them, which is 4x slower (its hash-based path)."""
    if n <= m:
        return np.arange(n)
    idx = np.sort(rng.integers(0, n, m))
    first = np.empty(idx.size, dtype=bool)
    first[0] = True
    np.not_equal(idx[1:], idx[:-1], out=first[1:])
    return idx[first]


def pca_normals(pool: np.ndarray, seeds: np.ndarray, k: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit normals (S, 3), out-of-plane spread ``sqrt(l0)`` (S,) and surface variation
    ``l0 / (l0 + l1 + l2)`` (S,) at ``seeds``, from their ``k`` nearest neighbours in ``pool``."""
    # Sliding-midpoint tree without node compaction: 3-4x faster to build on a scan's pool,
    # and the k nearest neighbours (an exact search) are the same.
    tree = cKDTree(pool, balanced_tree=False, compact_nodes=False)
    _, nn = tree.query(seeds, k=k)
    nb = pool[nn]
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("sni,snj->sij", nb, nb) / k
    vals, vecs = np.linalg.eigh(cov)
    variation = vals[:, 0] / np.maximum(vals.sum(axis=1), 1e-300)
    return vecs[:, :, 0], np.sqrt(np.maximum(vals[:, 0], 0.0)), variation


def pair_hypotheses(p: np.ndarray, n: np.ndarray, pairs: np.ndarray, min_sin: float,
                max_radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cylinders through point pairs with normals: centres (K,3), axes (K,3), radii (K,)."""
    p1, p2 = p[pairs[:, 0]], p[pairs[:, 1]]
    n1, n2 = n[pairs[:, 0]], n[pairs[:, 1]]
    axes = np.cross(n1, n2)
    s = np.linalg.norm(axes, axis=1)
    ok = s > min_sin
    p1, p2, n1, n2, axes = p1[ok], p2[ok], n1[ok], n2[ok], axes[ok] / s[ok, None]

    # Project onto the plane normal to the axis; solve p1 + a n1 = p2 + b n2 there.
    def flat(v: np.ndarray) -> np.ndarray:
        return v - (v * axes).sum(axis=1, keepdims=True) * axes

    q1, q2, m1, m2 = flat(p1), flat(p2), flat(n1), flat(n2)
    d = q2 - q1
    # a m1 - b m2 = d: least squares in 3-D coordinates of the 2-D plane.
    m11 = (m1 * m1).sum(axis=1)
    m22 = (m2 * m2).sum(axis=1)
    m12 = (m1 * m2).sum(axis=1)
    det = m11 * m22 - m12 * m12
    good = det > 1e-12
    d1 = (m1 * d).sum(axis=1)
    d2 = (m2 * d).sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (d1 * m22 - d2 * m12) / det
        b = (d1 * m12 - d2 * m11) / det
    c1 = q1 + a[:, None] * m1
    c2 = q2 + b[:, None] * m2
    centres = 0.5 * (c1 + c2)
    r1 = np.linalg.norm(q1 - centres, axis=1)
    r2 = np.linalg.norm(q2 - centres, axis=1)
    radii = 0.5 * (r1 + r2)
    good &= np.isfinite(radii) & (radii < max_radius) & (radii > 0.0)
    # The two normal lines must nearly meet (they do exactly on a cylinder).
    good &= np.linalg.norm(c1 - c2, axis=1) < 0.2 * radii
    return centres[good], axes[good], radii[good]


def dominant_planes(points: np.ndarray, seeds: np.ndarray, normals: np.ndarray,
                     threshold: float, noise: float, rng: np.random.Generator,
                     min_share: float = 0.1, max_planes: int = 2, tries: int = 300
                     ) -> list[tuple[np.ndarray, float, float]]:
    """Flat planes that hold at least ``min_share`` of ``points`` (M, 3) each.

    Hypotheses are the seeds' tangent planes (``seeds``, ``normals`` (S, 3)), scored loosely
    (a PCA normal is a fraction of a degree off, which tilts a 100 mm face by tenths of a mm),
    the best few polished by least squares on their inliers. A plane counts only when its
    points scatter about it no more than twice the local ``noise``: a strip along a curved
    flank spreads across its band. Returns ``(normal (3,), offset, half_width)`` per plane,
    points within ``half_width`` of ``normal . p = offset`` being its inliers (metres).
    """
    planes: list[tuple[np.ndarray, float, float]] = []
    left = np.ones(points.shape[0], dtype=bool)
    loose = 10.0 * threshold
    for _ in range(max_planes):
        rest = points[left]
        if rest.shape[0] < max(50, min_share * points.shape[0]):
            break
        pick = rng.integers(0, seeds.shape[0], min(tries, seeds.shape[0]))
        n, off = normals[pick], (normals[pick] * seeds[pick]).sum(axis=1)
        score = rest[:: max(1, rest.shape[0] // 1000)]
        d = score @ n.T - off
        cost = np.minimum(d * d, loose * loose).sum(axis=0)
        found = None
        for j in np.argsort(cost)[:3]:
            normal, offset, band = n[j], float(off[j]), loose
            sigma = math.inf
            for _ in range(5):
                inl = rest[np.abs(rest @ normal - offset) < band]
                if inl.shape[0] < 10:
                    break
                centre = inl.mean(axis=0)
                normal = np.linalg.svd(inl - centre, full_matrices=False)[2][2]
                offset = float(normal @ centre)
                d = inl @ normal - offset
                sigma = MAD_TO_SIGMA * float(np.median(np.abs(d)))
                band = max(threshold, 4.0 * sigma)
            count = int(np.count_nonzero(np.abs(rest @ normal - offset) < band))
            if sigma <= 2.0 * noise + 1e-12 and (found is None or count > found[0]):
                found = (count, normal, offset, band)
        if found is None or found[0] < min_share * points.shape[0]:
            break
        _, normal, offset, band = found
        planes.append((normal, offset, band))
        left &= np.abs(points @ normal - offset) >= band
    return planes


def off_planes(points: np.ndarray, planes: list[tuple[np.ndarray, float, float]]
                ) -> np.ndarray:
    """(M,) bool: True where a point lies on none of ``planes`` (see dominant_planes)."""
    keep = np.ones(points.shape[0], dtype=bool)
    for normal, offset, band in planes:
        keep &= np.abs(points @ normal - offset) >= band
    return keep


def msac_costs(points: np.ndarray, centres: np.ndarray, axes: np.ndarray,
                radii: np.ndarray, threshold: float) -> np.ndarray:
    """(K,) MSAC cost of each hypothesis on ``points`` (M, 3), with matrix products."""
    sq = (points * points).sum(axis=1)[:, None]
    along = points @ axes.T - (centres * axes).sum(axis=1)[None, :]
    d2 = sq - 2.0 * points @ centres.T + (centres * centres).sum(axis=1)[None, :] - along**2
    res = np.sqrt(np.maximum(d2, 0.0)) - radii[None, :]
    return np.minimum(res * res, threshold * threshold).sum(axis=0)


def chunked_costs(points: np.ndarray, centres: np.ndarray, axes: np.ndarray,
                   radii: np.ndarray, threshold: float) -> np.ndarray:
    costs = np.empty(radii.size)
    step = max(1, 2_000_000 // max(points.shape[0], 1))
    for s in range(0, radii.size, step):
        costs[s:s + step] = msac_costs(points, centres[s:s + step], axes[s:s + step],
                                        radii[s:s + step], threshold)
    return costs

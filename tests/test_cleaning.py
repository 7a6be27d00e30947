"""Tests of damage_inspection.clean.cleaning: per-line and whole-scan cleaning."""

from __future__ import annotations

import math

import numpy as np
import pytest

from damage_inspection.clean.cleaning import REASONS, CleanParams, clean_scan
from damage_inspection.clean.lines import LineCleanStats, LineOptions, clean_line, clean_line_mask
from damage_inspection.clean.outliers import decimate, remove_duplicates, remove_outliers
from damage_inspection.clean.table import find_table_plane, table_mask
from damage_inspection.geometry.fitting import fit_cylinder

GOOD, NAN, SPIKE, FRAGMENT = 0, 1, 2, 3
PART, TABLE, OVERLAP, OUTLIER, BELOW, CLUSTER, CAP = range(7)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


def make_line(seed: int, n: int = 7520, spacing: float = 15e-6, radius: float = 12.5e-3,
              noise: float = 14e-6, spikes: int = 20, nans: int = 30, fragments: int = 3):
    """One laser line across a cylinder lying on a table (a semicircular bump on a flat
    profile), ordered along the line, in a random pose. Spikes (single and double) move points
    0.15-3 mm along the depth; each fragment is a 3-point island between two dropouts.

    Returns (points (M, 3) float32, label (M,) int: GOOD / NAN / SPIKE / FRAGMENT).
    """
    rng = np.random.default_rng(seed)
    u = (np.arange(n) - n / 2) * spacing
    w = np.sqrt(np.maximum(radius**2 - u**2, 0.0)) + rng.normal(0.0, noise, n)
    pts = np.stack([u, w, np.zeros(n)], axis=1)
    label = np.zeros(n, dtype=int)
    for _ in range(fragments):
        c = int(rng.integers(300, n - 300))
        label[c - 40:c - 2] = -1  # dropped out
        label[c + 1:c + 40] = -1
        label[c - 2:c + 1] = FRAGMENT
        pts[c - 2:c + 1, 1] += 0.3e-3
    for i in rng.choice(np.flatnonzero(label == GOOD)[5:-5], spikes, replace=False):
        k = 2 if rng.random() < 0.3 else 1
        label[i:i + k] = SPIKE
        pts[i:i + k, 1] += rng.choice([-1.0, 1.0]) * rng.uniform(0.15e-3, 3e-3)
    nan = rng.choice(np.flatnonzero(label == GOOD), nans, replace=False)
    pts[nan] = np.nan
    label[nan] = NAN
    pts, label = pts[label >= 0], label[label >= 0]
    rot = random_rotation(rng)
    return (pts @ rot.T + rng.uniform(-0.3, 0.3, 3)).astype(np.float32), label


def make_scene(seed: int, radius: float = 12.5e-3, length: float = 35e-3,
               n_part: int = 100_000, n_table: int = 50_000, noise: float = 14e-6,
               outlier_fraction: float = 0.01, table: bool = True, cap: bool = False):
    """A cylinder standing on a table: 220 degrees of its side visible, a second pass over a
    patch of it shifted by 20 um, a table plate around it, outliers above the table, points
    below it, a dense clump of spurious points away from the part, optionally the top cap;
    in a random pose.

    Returns (points (N, 3), label (N,), table normal (3,), rotation (3, 3), shift (3,)).
    """
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.0, math.radians(220.0), n_part)
    z = rng.uniform(0.0, length, n_part)
    rho = radius + rng.normal(0.0, noise, n_part)
    part = np.stack([rho * np.cos(theta), rho * np.sin(theta), z], axis=1)
    pieces, labels = [part, part[theta < 0.5] + [20e-6, 0.0, 0.0]], [PART, OVERLAP]
    if table:
        xy = rng.uniform(-40e-3, 40e-3, (2 * n_table, 2))
        xy = xy[np.hypot(xy[:, 0], xy[:, 1]) > radius][:n_table]
        pieces.append(np.column_stack([xy, rng.normal(0.0, noise, len(xy))]))
        labels.append(TABLE)
    if cap:
        r = radius * np.sqrt(rng.uniform(0.0, 1.0, n_part // 4))
        a = rng.uniform(0.0, 2 * np.pi, r.size)
        pieces.append(np.column_stack([r * np.cos(a), r * np.sin(a),
                                       length + rng.normal(0.0, noise, r.size)]))
        labels.append(CAP)
    n = sum(len(p) for p in pieces)
    pieces.append(rng.uniform([-40e-3, -40e-3, 1e-3], [40e-3, 40e-3, 2 * length],
                              (int(outlier_fraction * n), 3)))
    labels.append(OUTLIER)
    if table:
        pieces.append(rng.uniform([-40e-3, -40e-3, -20e-3], [40e-3, 40e-3, -2e-3],
                                  (n // 500, 3)))
        labels.append(BELOW)
    pieces.append(rng.normal([30e-3, 30e-3, 20e-3], 0.3e-3, (300, 3)))
    labels.append(CLUSTER)
    label = np.concatenate([np.full(len(p), lab) for p, lab in zip(pieces, labels, strict=True)])
    rot = random_rotation(rng)
    shift = rng.uniform(-0.3, 0.3, 3)
    return np.concatenate(pieces) @ rot.T + shift, label, rot[:, 2], rot, shift


# --------------------------------------------------------------------------------------------
# per line


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_clean_line_drops_nan_spikes_and_fragments(seed, dtype):
    pts, label = make_line(seed)
    pts = pts.astype(dtype)
    keep, stats = clean_line_mask(pts)
    assert not keep[label == NAN].any()
    assert not keep[label == SPIKE].any()
    assert not keep[label == FRAGMENT].any()
    assert np.count_nonzero(~keep & (label == GOOD)) <= 3
    assert stats.non_finite == 30
    assert stats.input_count == len(pts) == stats.kept + stats.dropped
    # A two-point spike is also a run floating between opposite cliffs (a ghost).
    assert stats.spikes + stats.ghosts >= np.count_nonzero(label == SPIKE)
    assert stats.fragments >= np.count_nonzero(label == FRAGMENT)
    assert 14e-6 < stats.spacing < 30e-6
    kept, stats2 = clean_line(pts)
    assert kept.dtype == dtype and np.array_equal(kept, pts[keep]) and stats2 == stats


def test_clean_line_keeps_a_clean_straight_line():
    # A line on the flat table alone: no laser plane to find, nothing to drop.
    rng = np.random.default_rng(0)
    u = np.arange(3000) * 15e-6
    pts = np.column_stack([u, np.zeros_like(u), rng.normal(0.0, 14e-6, u.size)])
    keep, stats = clean_line_mask(pts @ random_rotation(rng).T)
    assert keep.all() and stats.dropped == 0


@pytest.mark.parametrize("n", [0, 1, 2, 4])
def test_clean_line_tiny(n):
    pts = np.arange(3 * n, dtype=np.float64).reshape(n, 3) * 1e-5
    kept, stats = clean_line(pts)
    assert len(kept) == n and stats.kept == n and stats.dropped == 0


def test_clean_line_all_nan_and_duplicates():
    kept, stats = clean_line(np.full((50, 3), np.nan))
    assert len(kept) == 0 and stats.non_finite == 50
    kept, stats = clean_line(np.ones((50, 3)))  # zero spacing: nothing can be judged
    assert len(kept) == 50


def test_line_stats_add():
    total = LineCleanStats(10, 1, 2, 3, 4, ghosts=2) + LineCleanStats(5, 0, 1, 0, 4, ghosts=1)
    assert (total.input_count, total.non_finite, total.spikes, total.fragments, total.kept,
            total.ghosts) == (15, 1, 3, 3, 8, 3)
    assert total.as_counts() == {"non_finite": 1, "spike": 3, "fragment": 3, "ghost": 3}
    assert total.dropped == 10


def test_clean_line_bad_arguments():
    with pytest.raises(ValueError, match="points"):
        clean_line(np.zeros((5, 2)))
    with pytest.raises(ValueError, match="spike_window"):
        clean_line(np.zeros((5, 3)), LineOptions(spike_window=4))
    with pytest.raises(ValueError, match="min_fragment"):
        clean_line(np.zeros((5, 3)), LineOptions(min_fragment=0))
    with pytest.raises(ValueError, match="spike_sigma"):
        clean_line(np.zeros((5, 3)), LineOptions(spike_sigma=0.0))


def scanner_line(seed: int, spacing: float = 0.18e-3, noise: float = 14e-6,
                 radius: float = 12.5e-3, standoff: float = 165e-3,
                 bump: tuple[float, float, float] | None = None):
    """One laser line across a cylinder seen from a scanner at the origin: rays in a fan,
    one return per ray (camera column), noise along the ray, in a random pose.

    ``bump`` = (centre ray angle, rad; half-width, rad; height, m): a smooth real bump
    (the surface rises towards the scanner, no cliffs). Returns (points (N, 3) float64 in
    the random pose, unit ray directions (N, 3) in the same pose, rotation, shift).
    """
    rng = np.random.default_rng(seed)
    centre = np.array([0.0, standoff, 0.0])
    half = 0.9 * math.asin(radius / standoff)
    beta = np.arange(-half, half, spacing / (standoff - radius))
    d = np.stack([np.sin(beta), np.cos(beta), np.zeros_like(beta)], axis=1)
    dc = d @ centre
    t = dc - np.sqrt(dc**2 - centre @ centre + radius**2)
    if bump is not None:
        b0, bw, bh = bump
        t -= bh * np.exp(-0.5 * ((beta - b0) / bw) ** 2)
    t += rng.normal(0.0, noise, t.size)
    rot = random_rotation(rng)
    shift = rng.uniform(-0.3, 0.3, 3)
    return (t[:, None] * d) @ rot.T + shift, d @ rot.T, rot, shift


def _insert_ghosts(pts, rays, start, count, shift, replace):
    """Ghost returns moved ``shift`` m towards the scanner along their rays, for ``count``
    columns from ``start``: each right after its true point, or in its place."""
    ghosts = pts[start:start + count] - shift * rays[start:start + count]
    if replace:
        out = pts.copy()
        out[start:start + count] = ghosts
        label = np.zeros(len(pts), dtype=int)
        label[start:start + count] = 1
        return out, label
    out = np.insert(pts, np.arange(start, start + count) + 1, ghosts, axis=0)
    label = np.zeros(len(out), dtype=int)
    label[np.arange(count) * 2 + start + 1] = 1
    return out, label


@pytest.mark.parametrize("replace", [False, True])
@pytest.mark.parametrize("shift", [0.5e-3, 1.2e-3, 4e-3])
@pytest.mark.parametrize(("spacing", "count"), [(0.18e-3, 5), (0.18e-3, 41), (0.05e-3, 25)])
def test_clean_line_drops_ghost_layers(replace, shift, spacing, count):
    # A patch of ghost returns (multipath) in front of the surface, beside the true returns of
    # the same columns or in their place: all of them go, no surface point does.
    seed = int(1e6 * shift) + count
    pts, rays, _, _ = scanner_line(seed, spacing=spacing)
    start = len(pts) // 3
    line, label = _insert_ghosts(pts, rays, start, count, shift, replace)
    keep, stats = clean_line_mask(line)
    assert not keep[label == 1].any()
    assert keep[label == 0].all()
    assert stats.ghosts + stats.spikes == np.count_nonzero(label == 1)


@pytest.mark.parametrize("seed", range(3))
def test_clean_line_keeps_a_real_bump_beside_a_ghost_patch(seed):
    # A smooth bump 0.3 mm high (real: no cliffs, rises out of the surface) and, a few mm
    # along the line, a ghost patch 0.8 mm in front of the surface.
    pts, rays, _, _ = scanner_line(seed, bump=(0.0, 0.004, 0.3e-3))
    n = len(pts)
    line, label = _insert_ghosts(pts, rays, n // 2 + 25, 20, 0.8e-3, replace=False)
    keep, _ = clean_line_mask(line)
    assert not keep[label == 1].any()
    assert keep[label == 0].all()  # the bump's points included


def test_clean_line_keeps_a_line_crossing_dropouts_and_a_step():
    # Dropouts (missing columns) and a real step in the surface are not ghost layers.
    pts, _, _, _ = scanner_line(7)
    n = len(pts)
    pts = np.delete(pts, np.r_[n // 5:n // 5 + 12, n // 2:n // 2 + 2], axis=0)
    k = 3 * n // 4  # a 0.6 mm step in the surface, across the line
    across = np.cross(pts[k + 1] - pts[k], np.cross(pts[k + 1] - pts[k], pts[k] - pts[0]))
    pts[k:] += 0.6e-3 * across / np.linalg.norm(across)
    keep, stats = clean_line_mask(pts)
    assert keep.all() and stats.dropped == 0


# --------------------------------------------------------------------------------------------
# table plane


@pytest.mark.parametrize("seed", range(3))
def test_find_table_plane(seed):
    pts, label, normal, _, _ = make_scene(seed)
    plane = find_table_plane(pts, seed)
    assert plane is not None
    assert math.degrees(math.acos(min(1.0, float(plane.normal @ normal)))) < 0.05
    h = plane.height(pts)
    assert np.abs(h[label == TABLE]).max() < 0.1e-3
    assert (h[label == PART] > -0.1e-3).all()  # normal points to the part
    assert 10e-6 < plane.rms < 30e-6
    keep, counts = table_mask(pts, plane, 3e-4)
    assert not keep[label == TABLE].any() and not keep[label == BELOW].any()
    assert counts["below_table"] == np.count_nonzero(label == BELOW)
    assert counts["table_band"] + counts["below_table"] == len(pts) - keep.sum()


def test_table_is_preferred_to_the_top_cap():
    pts, label, normal, _, _ = make_scene(4, cap=True)
    plane = find_table_plane(pts, 4)
    assert plane is not None and float(plane.normal @ normal) > 0.9999
    assert np.abs(plane.height(pts[label == TABLE])).max() < 0.1e-3


def test_no_table_gives_none():
    # The cylinder alone: its flank holds planar-looking strips, none is a table.
    pts, *_ = make_scene(2, table=False)
    assert find_table_plane(pts, 2) is None
    result = clean_scan(pts, rng=2)
    assert result.table is None
    assert any("no table" in w for w in result.warnings)


def test_find_table_plane_degenerate():
    assert find_table_plane(np.zeros((0, 3)), 0) is None
    assert find_table_plane(np.full((500, 3), np.nan), 0) is None
    with pytest.raises(ValueError, match="threshold"):
        find_table_plane(np.zeros((10, 3)), threshold=0.0)


# --------------------------------------------------------------------------------------------
# whole scan


def test_clean_scan_end_to_end():
    pts, label, _, _, _ = make_scene(0)
    pts[::1000] = np.nan
    label[::1000] = -1
    result = clean_scan(pts, rng=0)
    counts = result.counts
    assert set(counts) == set(REASONS)
    assert result.dropped_count == len(pts) - result.kept_count
    assert counts["non_finite"] == np.count_nonzero(label == -1)
    assert result.table is not None and result.warnings == []
    # Find which input points survived (all kept points are unmodified input points).
    kept = np.zeros(len(pts), dtype=bool)
    finite = np.isfinite(pts).all(axis=1)
    lookup = {tuple(p): i for i, p in enumerate(pts[finite].tolist())}
    idx = np.flatnonzero(finite)
    kept[idx[[lookup[tuple(p)] for p in result.points.tolist()]]] = True
    assert not kept[label == TABLE].any() and not kept[label == BELOW].any()
    assert not kept[label == CLUSTER].any()
    assert np.mean(kept[label == OUTLIER]) < 0.05
    # The part loses only its lowest 0.3 mm (the band about the table): 0.9 %.
    assert np.mean(kept[label == PART]) > 0.985
    fit = fit_cylinder(result.points, 0)
    assert fit and abs(fit.radius - 12.5e-3) < 5e-6


def test_clean_scan_float32_and_params():
    pts, label, *_ = make_scene(1)
    params = CleanParams(decimate_voxel=0.2e-3, duplicates=False)
    result = clean_scan(pts.astype(np.float32), params, rng=1)
    assert result.counts["decimated"] > 0 and result.counts["duplicate"] == 0
    assert result.dropped_count == len(pts) - result.kept_count
    assert set(result.timing_s) >= {"table", "outliers", "decimate"}


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_clean_scan_overwrite_input_gives_the_same_cloud(dtype):
    # With the input given away the kept rows are moved within it instead of copied; the
    # result is the same, and without overwrite_input the input is left as it was.
    pts, *_ = make_scene(2)
    pts[::997] = np.nan
    pts = np.concatenate([pts, pts[:3000]]).astype(dtype)  # duplicates too
    before = pts.copy()
    ref = clean_scan(pts, rng=2)
    np.testing.assert_array_equal(pts, before)
    given = pts.copy()
    got = clean_scan(given, rng=2, overwrite_input=True)
    np.testing.assert_array_equal(got.points, ref.points)
    assert got.counts == ref.counts and min(got.counts["non_finite"],
                                             got.counts["duplicate"]) > 0
    # The result is an array of its own (the given one can be freed), its rows the given
    # array's first ones.
    assert got.points.base is None and got.points.dtype == dtype
    np.testing.assert_array_equal(given[:got.kept_count], got.points)


def test_clean_scan_empty_and_bad_params():
    result = clean_scan(np.zeros((0, 3)))
    assert result.kept_count == 0 and "cleaning left no points" in result.warnings
    result = clean_scan(np.full((10, 3), np.nan))
    assert result.counts["non_finite"] == 10
    for bad in (dict(table_band=0.0), dict(outlier_voxel=-1.0), dict(cluster_gap=-1),
                dict(decimate_method="mean"), dict(min_cluster_fraction=2.0)):
        name = next(iter(bad))
        with pytest.raises(ValueError, match=name):
            clean_scan(np.zeros((5, 3)), CleanParams(**bad))


def test_remove_outliers_keeps_the_surface():
    pts, label, *_ = make_scene(3, table=False)
    keep, counts = remove_outliers(pts, rng=3)
    assert np.mean(keep[label == PART]) > 0.999
    assert not keep[label == CLUSTER].any()
    assert np.mean(keep[label == OUTLIER]) < 0.05
    assert counts["outlier_sparse"] + counts["outlier_disconnected"] == len(pts) - keep.sum()


@pytest.mark.parametrize("n", [0, 1, 5])
def test_remove_outliers_tiny(n):
    keep, counts = remove_outliers(np.arange(3 * n, dtype=float).reshape(n, 3))
    assert keep.shape == (n,)
    assert counts["outlier_sparse"] + counts["outlier_disconnected"] == n - keep.sum()


def test_remove_duplicates():
    rng = np.random.default_rng(0)
    base = rng.uniform(0.0, 0.05, (20_000, 3))
    exact = base[:5000]
    near = base[5000:10000] + rng.uniform(-0.05e-6, 0.05e-6, (5000, 3))
    pts = np.concatenate([base, exact, near])
    keep, counts = remove_duplicates(pts, tolerance=2e-6)
    assert keep[:20_000].all()  # the originals come first and stay
    assert not keep[20_000:25_000].any()
    # Near duplicates 0.05 um off merge unless a cell boundary falls between (about 7 %).
    assert np.mean(keep[25_000:]) < 0.15
    assert counts["duplicate"] == len(pts) - keep.sum()
    assert remove_duplicates(np.zeros((1, 3)))[0].all()
    with pytest.raises(ValueError, match="tolerance"):
        remove_duplicates(pts, tolerance=0.0)


def test_decimate_keeps_the_surface():
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(0.0, 0.01, (50_000, 2)), rng.normal(0.0, 14e-6, 50_000)])
    out, counts = decimate(pts, 0.5e-3)
    assert len(out) <= 20 * 20 * 2 and counts["decimated"] == len(pts) - len(out)
    assert np.abs(out[:, 2]).max() < 20e-6  # centroids average the noise
    first, _ = decimate(pts, 0.5e-3, method="first")
    assert len(first) == len(out)
    assert {tuple(p) for p in first.tolist()} <= {tuple(p) for p in pts.tolist()}
    with pytest.raises(ValueError, match="method"):
        decimate(pts, 1e-3, method="median")


@pytest.mark.parametrize("n", [1, 2, 4, 5, 6, 1240])
@pytest.mark.parametrize("ties", [False, True])
def test_running_median_of_five_matches_ndimage(n, ties):
    from scipy import ndimage

    from damage_inspection.clean.arrays import running_median

    rng = np.random.default_rng(n)
    for _ in range(20):
        x = rng.integers(0, 3, n).astype(float) if ties else rng.normal(size=n)
        assert np.array_equal(running_median(x, 5),
                              ndimage.median_filter(x, size=5, mode="nearest"))
    assert running_median(np.zeros(0), 5).size == 0


def test_sorted_unique_is_numpys_unique():
    from damage_inspection.clean.arrays import sorted_unique

    rng = np.random.default_rng(3)
    for values in (rng.integers(0, 1000, 5000), rng.integers(-5, 5, 7), np.zeros(0, np.int64),
                   np.array([4]), np.array([2, 2, 2])):
        assert np.array_equal(sorted_unique(values), np.unique(values))


@pytest.mark.parametrize("overwrite", [False, True])
def test_clean_scan_lends_the_table_clipped_points_once(overwrite):
    # The hook sees the scan with non-finite rows and the table gone, outliers and duplicates
    # still in; what it copies stays as it was after the later steps (which may overwrite).
    pts, label, *_ = make_scene(3)
    pts[::501] = np.nan
    pts = np.concatenate([pts, pts[:2000]])
    label = np.concatenate([label, label[:2000]])
    seen: list[np.ndarray] = []
    result = clean_scan(pts.copy(), rng=3, overwrite_input=overwrite,
                        on_table_clipped=lambda p: seen.append(p.copy()))
    assert len(seen) == 1
    lent = seen[0]
    finite = np.isfinite(pts).all(axis=1)
    assert np.isfinite(lent).all()
    c = result.counts
    assert lent.shape[0] == finite.sum() - c["table_band"] - c["below_table"]
    assert lent.shape[0] == (result.kept_count + c["outlier_sparse"]
                             + c["outlier_disconnected"] + c["duplicate"])
    assert c["duplicate"] > 0 and c["outlier_sparse"] + c["outlier_disconnected"] > 0
    assert result.table is not None
    dist = lent @ result.table.normal - result.table.offset
    assert dist.min() > 0.0  # nothing left on or below the table


def test_clean_scan_on_a_cloud_too_wide_for_the_duplicate_grid_warns_and_goes_on():
    # A plate 40 m across (millimetres written as metres): no micrometre grid spans it. The
    # duplicate step is left out with a warning; the other steps run, nothing is raised. (The
    # table search is off: at the plate's own noise it would find the plate a table and clip
    # it all.)
    rng = np.random.default_rng(8)
    x, y = np.meshgrid(np.linspace(0, 40, 300), np.linspace(0, 30, 200))
    plate = np.column_stack([x.ravel(), y.ravel(), rng.normal(0, 0.01, x.size)])
    result = clean_scan(plate, CleanParams(find_table=False), rng=8)
    assert any(w.startswith("duplicates not removed: voxel size") for w in result.warnings)
    assert result.counts.get("duplicate", 0) == 0
    assert result.kept_count + result.dropped_count == plate.shape[0]
    assert "duplicates" in result.timing_s

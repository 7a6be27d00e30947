"""clean_lines (many laser lines at once) gives exactly clean_line_mask's masks and counts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from damage_inspection.clean.line_batches import LineBatchStats, clean_lines
from damage_inspection.clean.lines import LineCleanStats, LineOptions, clean_line_mask
from damage_inspection.sim import damage_shapes as ds
from damage_inspection.sim import simulator as sim

STAT_FIELDS = ("input_count", "non_finite", "spikes", "fragments", "ghosts", "kept", "spacing",
               "noise")


def _with_artefacts(line: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A laser line with what the cleaner is for, at random: NaN dropouts, spikes along the
    line's depth, a patch of ghost returns beside the surface, a removed run (a dropout)."""
    pts = line.astype(np.float64)
    n = len(pts)
    if n < 12:
        return pts
    if rng.random() < 0.3:  # NaN dropouts
        pts[rng.choice(n, size=int(rng.integers(1, 6)), replace=False)] = np.nan
    span = np.linalg.norm(pts[-1] - pts[0]) if np.isfinite(pts[[0, -1]]).all() else 1e-2
    depth = np.cross(pts[-1] - pts[0], [0.0, 0.0, 1.0]) if span > 0 else np.array([0, 0, 1.0])
    depth /= max(np.linalg.norm(depth), 1e-12)
    if rng.random() < 0.5:  # spikes, single and double
        for i in rng.choice(np.arange(2, n - 3), size=int(rng.integers(1, 4)), replace=False):
            k = 2 if rng.random() < 0.3 else 1
            pts[i:i + k] += rng.choice([-1.0, 1.0]) * rng.uniform(0.2e-3, 2e-3) * depth
    if rng.random() < 0.3 and n > 60:  # ghost patch interleaved with the surface
        a = int(rng.integers(10, n - 40))
        c = int(rng.integers(5, 25))
        ghosts = pts[a:a + c] + rng.uniform(0.5e-3, 3e-3) * depth
        pts = np.insert(pts, np.arange(a, a + c) + 1, ghosts, axis=0)
    if rng.random() < 0.2 and n > 60:  # a ghost patch in place of the surface
        a = int(rng.integers(10, n - 40))
        pts[a:a + 12] += 1.2e-3 * depth
    if rng.random() < 0.2 and n > 40:  # a dropout leaving a short fragment
        a = int(rng.integers(10, n - 30))
        pts = np.delete(pts, np.r_[a:a + 8, a + 11:a + 19], axis=0)
    return pts


@pytest.fixture(scope="module")
def scan_lines() -> list[np.ndarray]:
    """Lines of a seeded simulated scan (ghost returns, outliers, duplicates, dropouts of its
    own), with more artefacts added, plus lines too short for some steps and empty ones."""
    part = sim.PartSpec(10e-3, 15e-3, [ds.Dent(7e-3, 1.0, width=3e-3, height=3e-3,
                                               depth=4e-4)])
    scan = sim.simulate_scan(part, sim.ScannerSpec(), sim.ScanSpec(passes=2,
                                                                   target_points=40_000),
                             rng=11)
    rng = np.random.default_rng(5)
    lines = [_with_artefacts(line, rng) for line in scan.lines]
    lines[3] = lines[3][:0]  # empty
    lines[4] = lines[4][:3]  # too short for anything
    lines[5] = lines[5][:4]  # long enough for the ghost test, not the spikes
    lines[6] = np.full((9, 3), np.nan)  # all dropouts
    lines[7] = np.repeat(lines[8][:1], 12, axis=0)  # no spacing at all
    return lines


def _per_line(lines: list[np.ndarray], options: LineOptions | None = None
              ) -> tuple[np.ndarray, list[LineCleanStats]]:
    masks, stats = zip(*(clean_line_mask(line, options) for line in lines), strict=True)
    return np.concatenate(masks), list(stats)


def _assert_same(batch: LineBatchStats, stats: list[LineCleanStats]) -> None:
    assert len(batch) == len(stats)
    for i, ref in enumerate(stats):
        got = batch.line(i)
        for name in STAT_FIELDS:
            a, b = getattr(got, name), getattr(ref, name)
            assert a == b or (math.isnan(a) and math.isnan(b)), (i, name, a, b)


@pytest.mark.parametrize("batch_points", [1, 5_000, 1 << 16])
def test_clean_lines_matches_clean_line_mask(scan_lines, batch_points) -> None:
    points = np.concatenate(scan_lines)
    starts = np.cumsum([0] + [len(line) for line in scan_lines[:-1]])
    keep_ref, stats_ref = _per_line(scan_lines)
    keep, stats = clean_lines(points, starts, batch_points=batch_points)
    np.testing.assert_array_equal(keep, keep_ref)
    _assert_same(stats, stats_ref)
    # The scan had work to do: every kind of drop happened.
    total = stats.total()
    assert min(total.non_finite, total.spikes, total.ghosts, total.fragments) > 0
    assert total.kept == np.count_nonzero(keep)
    assert total.input_count == total.kept + total.dropped == len(points)


def test_clean_lines_matches_float32_lines_and_other_options(scan_lines) -> None:
    lines = [line.astype(np.float32) for line in scan_lines[:120]]
    options = LineOptions(spike_window=7, spike_sigma=5.0, gap_factor=4.0, min_fragment=8,
                          ghost_spacing=2.5)
    keep_ref, stats_ref = _per_line(lines, options)
    keep, stats = clean_lines(np.concatenate(lines),
                              np.cumsum([0] + [len(line) for line in lines[:-1]]), options)
    np.testing.assert_array_equal(keep, keep_ref)
    _assert_same(stats, stats_ref)


def test_line_batch_stats_total_is_the_sum_of_the_lines(scan_lines) -> None:
    lines = scan_lines[10:40]
    _, stats = clean_lines(np.concatenate(lines),
                           np.cumsum([0] + [len(line) for line in lines[:-1]]))
    total = LineCleanStats()
    for i in range(len(stats)):
        total = total + stats.line(i)
    assert stats.total() == total
    assert stats.total().spacing == stats.spacing[-1]


def test_clean_lines_edge_cases() -> None:
    keep, stats = clean_lines(np.zeros((0, 3)), np.zeros(0, dtype=int))
    assert keep.shape == (0,) and len(stats) == 0 and stats.total().input_count == 0
    keep, stats = clean_lines(np.zeros((0, 3)), [0, 0])  # two empty lines
    assert len(stats) == 2 and stats.input_count.tolist() == [0, 0]
    with pytest.raises(ValueError, match="line_starts"):
        clean_lines(np.zeros((5, 3)), [1])
    with pytest.raises(ValueError, match="line_starts"):
        clean_lines(np.zeros((5, 3)), [0, 3, 2])
    with pytest.raises(ValueError, match="line_starts"):
        clean_lines(np.zeros((5, 3)), [])
    with pytest.raises(ValueError, match="spike_window"):
        clean_lines(np.zeros((5, 3)), [0], LineOptions(spike_window=4))
    with pytest.raises(ValueError, match="batch_points"):
        clean_lines(np.zeros((5, 3)), [0], batch_points=0)


@pytest.mark.parametrize("back", [1.0, 0.0, -1.0])
def test_clean_lines_steps_at_right_angles(back: float) -> None:
    # Two cliffs whose dot product is exactly zero (or nearly so) have no sure sign in another
    # summation order: such a line is decided by the per-line test itself.
    x = np.arange(400) * 1e-4
    x[200:] -= 1e-4  # the cliffs are straight across the line
    x[230:] -= 1e-4
    line = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=1)
    line[200:, 1] += 2e-3  # a cliff along +y
    line[230:, 2] += 2e-3 * (1.0 - abs(back))  # then one along +z (at right angles) ...
    line[230:, 1] += 2e-3 * back  # ... or along +y / -y
    lines = [line, line[::-1].copy(), line[50:].copy()]
    keep_ref, stats_ref = _per_line(lines)
    keep, stats = clean_lines(np.concatenate(lines), [0, 400, 800])
    np.testing.assert_array_equal(keep, keep_ref)
    _assert_same(stats, stats_ref)

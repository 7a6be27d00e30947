"""Lines cleaned in worker processes (clean.line_pool) give what cleaning in-process gives."""

from __future__ import annotations

import dataclasses
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from damage_inspection.clean.line_batches import LineBatchStats, clean_lines
from damage_inspection.clean.line_pool import LineCleaningPool
from damage_inspection.clean.lines import LineOptions
from damage_inspection.clean.scan_assembly import AssembledScan, ScanAssembler
from damage_inspection.io.scan_bags import feed_bag_to_assembler
from damage_inspection.io.scan_bags.reading import POOL_MIN_BAG_BYTES, cleaning_workers

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "several_damages.mcap"


def _lines(rng: np.random.Generator, n_lines: int) -> tuple[np.ndarray, np.ndarray]:
    """Laser-line-like arcs with spikes, NaNs and a ghost layer, one after another."""
    parts, starts, at = [], [], 0
    for i in range(n_lines):
        n = int(rng.integers(20, 900))
        t = np.linspace(-0.6, 0.6, n)
        pts = np.column_stack([0.0125 * np.sin(t), np.full(n, i * 1e-4), 0.0125 * np.cos(t)])
        pts += rng.normal(scale=1e-5, size=pts.shape)
        spikes = rng.random(n) < 0.01
        pts[spikes, 2] += 2e-3
        pts[rng.random(n) < 0.005] = np.nan
        parts.append(pts.astype(np.float32))
        starts.append(at)
        at += n
    return np.concatenate(parts), np.array(starts)


def _same_stats(a: LineBatchStats, b: LineBatchStats) -> None:
    for f in dataclasses.fields(LineBatchStats):
        np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name), err_msg=f.name)


def _batches(points: np.ndarray, starts: np.ndarray, per: int) -> list[tuple[int, int, int]]:
    """(first line, end line, first point) of consecutive batches of ``per`` lines."""
    bounds = np.append(starts, points.shape[0])
    return [(i, min(i + per, starts.size), int(bounds[i])) for i in range(0, starts.size, per)]


def test_pool_gives_each_batch_what_clean_lines_gives_in_order() -> None:
    points, starts = _lines(np.random.default_rng(0), 120)
    bounds = np.append(starts, points.shape[0])
    options = LineOptions()
    with LineCleaningPool(2, options) as pool:
        done = []
        for i, j, a in _batches(points, starts, 7):
            done += pool.submit(points[a:bounds[j]].copy(), starts[i:j] - a, tag=(i, j, a))
        done += pool.drain()
    assert [tag for tag, *_ in done] == _batches(points, starts, 7)  # in submission order
    for (i, j, a), keep, stats in done:
        want_keep, want_stats = clean_lines(points[a:bounds[j]], starts[i:j] - a, options)
        np.testing.assert_array_equal(keep, want_keep)
        _same_stats(stats, want_stats)


def test_a_killed_worker_leaves_the_result_unchanged() -> None:
    points, starts = _lines(np.random.default_rng(1), 60)
    bounds = np.append(starts, points.shape[0])
    with LineCleaningPool(2) as pool:
        first = _batches(points, starts, 10)
        pool.submit(points[:bounds[10]].copy(), starts[:10], tag=first[0])
        pool.drain()  # the workers are up
        for pid in list(pool._executor._processes):
            os.kill(pid, signal.SIGKILL)
        done = []
        for i, j, a in first[1:]:
            done += pool.submit(points[a:bounds[j]].copy(), starts[i:j] - a, tag=(i, j, a))
        done += pool.drain()
        assert pool.broken
    assert [tag for tag, *_ in done] == first[1:]
    for (i, j, a), keep, stats in done:
        want_keep, want_stats = clean_lines(points[a:bounds[j]], starts[i:j] - a)
        np.testing.assert_array_equal(keep, want_keep)
        _same_stats(stats, want_stats)


def _same_scan(a: AssembledScan, b: AssembledScan) -> None:
    for f in dataclasses.fields(AssembledScan):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert x == y, f.name


@pytest.mark.parametrize("max_points", [50_000_000, 200_000])
def test_bag_read_with_workers_is_the_bag_read_in_one_process(max_points: int) -> None:
    # 200 k points: the cap cuts the scan inside a batch cleaned by a worker.
    one, info_one = feed_bag_to_assembler(BAG, ScanAssembler(max_points=max_points), workers=1)
    two, info_two = feed_bag_to_assembler(BAG, ScanAssembler(max_points=max_points), workers=2)
    _same_scan(one, two)
    assert info_one == info_two
    assert (one.over_cap_points > 0) == (max_points < 1_000_000)


def test_workers_by_default_only_for_a_large_bag(tmp_path: Path) -> None:
    assert cleaning_workers(BAG, None) == 1  # a bundled bag is small
    big = tmp_path / "big.mcap"
    with big.open("wb") as f:
        f.truncate(POOL_MIN_BAG_BYTES)
    assert cleaning_workers(big, None) == max(1, len(os.sched_getaffinity(0)))
    assert cleaning_workers(BAG, 3) == 3
    with pytest.raises(ValueError, match="workers"):
        cleaning_workers(BAG, 0)

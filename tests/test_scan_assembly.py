"""Every line of a scan is accounted for: received, malformed, cleaned away or lost."""

from __future__ import annotations

import numpy as np
import pytest

from damage_inspection.clean.scan_assembly import ScanAssembler


def line(n: int = 200, seed: int = 0) -> np.ndarray:
    """A straight laser line across a surface, 0.1 mm spacing, 5 um noise."""
    rng = np.random.default_rng(seed)
    x = np.arange(n) * 1e-4
    return np.stack([x, np.zeros(n), 0.165 + rng.normal(0, 5e-6, n)], axis=1).astype(np.float32)


def test_complete_scan_keeps_every_point_and_says_complete() -> None:
    asm = ScanAssembler()
    asm.start("s1")
    for i in range(10):
        asm.add_line(line(seed=i))
    assert asm.end("s1", "COMPLETED", 10, 2000)
    scan = asm.finish()
    assert scan.complete and scan.warnings == []
    assert (scan.lines_received, scan.points_received) == (10, 2000)
    assert scan.points.shape == (2000, 3) and scan.points.dtype == np.float32
    assert not asm.active


def test_lost_lines_are_counted_and_make_the_scan_incomplete() -> None:
    asm = ScanAssembler()
    asm.start("s2")
    for i in range(7):
        asm.add_line(line(seed=i))
    assert not asm.end("s2", "COMPLETED", 10, 2000)
    scan = asm.finish()
    assert not scan.complete
    assert scan.lines_expected == 10 and scan.lines_received == 7
    assert any("lost 3 of 10 lines (30.00 %) and 600 of 2000 points" in w for w in scan.warnings)


def test_malformed_lines_are_counted_with_their_reason_and_points() -> None:
    asm = ScanAssembler()
    asm.start("s3")
    asm.add_line(line())
    asm.add_malformed("no x/y/z fields", declared_points=200)
    asm.add_malformed("no x/y/z fields", declared_points=200)
    asm.add_malformed("data length mismatch", declared_points=50)
    asm.end("s3", "COMPLETED", 4, 650)
    scan = asm.finish()
    assert not scan.complete
    assert scan.malformed_lines == 3
    assert scan.removed_counts()["malformed_line_points"] == 450
    assert any("3 malformed line messages skipped (2 no x/y/z fields, 1 data length mismatch)"
               in w for w in scan.warnings)


def test_non_finite_points_and_spikes_are_dropped_and_counted() -> None:
    pts = line(300)
    pts[10] = np.nan
    pts[150, 2] += 5e-3  # a 5 mm spike off the line
    asm = ScanAssembler()
    asm.start("s4")
    asm.add_line(pts)
    asm.end("s4", "COMPLETED", 1, 300)
    scan = asm.finish()
    counts = scan.removed_counts()
    assert counts["line_non_finite"] == 1
    assert counts["line_spike"] >= 1
    assert scan.points.shape[0] == 300 - counts["line_non_finite"] - counts["line_spike"] \
        - counts["line_fragment"]
    assert np.isfinite(scan.points).all()
    assert scan.complete  # cleaning is not loss: every line arrived


def test_aborted_scan_and_missing_end_marker_are_incomplete() -> None:
    asm = ScanAssembler()
    asm.start("s5")
    asm.add_line(line())
    asm.end("s5", "ABORTED", 1, 200)
    aborted = asm.finish()
    assert not aborted.complete and any("aborted" in w for w in aborted.warnings)
    asm.start("s6")
    asm.add_line(line())
    quiet = asm.finish("no line for 10 s")
    assert not quiet.complete
    assert any("no end marker" in w and "no line for 10 s" in w for w in quiet.warnings)


def test_lines_before_started_are_kept_and_flagged() -> None:
    asm = ScanAssembler()
    asm.add_line(line())
    asm.end("late", "COMPLETED", 1, 200)
    scan = asm.finish()
    assert scan.scan_id == "late"
    assert scan.points.shape[0] == 200
    assert any("before a STARTED marker" in w for w in scan.warnings)


def test_a_new_start_closes_the_open_scan_as_cut_short() -> None:
    asm = ScanAssembler()
    asm.start("a")
    asm.add_line(line())
    previous = asm.start("b")
    assert previous is not None and previous.scan_id == "a" and not previous.complete
    assert asm.scan_id == "b" and asm.lines_received == 0


@pytest.mark.parametrize("clean_lines", [True, False])
def test_empty_lines_count_as_lines(clean_lines: bool) -> None:
    asm = ScanAssembler(clean_lines=clean_lines)
    asm.start("e")
    asm.add_line(np.empty((0, 3), np.float32))
    asm.end("e", "COMPLETED", 1, 0)
    scan = asm.finish()
    assert scan.complete and scan.lines_received == 1 and scan.points.shape == (0, 3)


def test_discard_forgets_history_without_a_result() -> None:
    asm = ScanAssembler()
    asm.start("old")
    asm.discard()
    assert not asm.active and asm.lines_received == 0


def test_lines_that_overtake_their_started_marker_join_the_scan() -> None:
    asm = ScanAssembler()
    asm.add_line(line(seed=1))
    asm.add_line(line(seed=2))
    assert asm.start("overtaken") is None
    asm.add_line(line(seed=3))
    asm.end("overtaken", "COMPLETED", 3, 600)
    scan = asm.finish()
    assert scan.scan_id == "overtaken"
    assert scan.complete and scan.warnings == []
    assert scan.points.shape[0] == 600


def _messy_lines(n_lines: int = 12) -> list[np.ndarray]:
    """Lines with NaNs, spikes and an empty one."""
    lines = []
    for i in range(n_lines):
        pts = line(150 + 20 * i, seed=i)
        if i % 3 == 0:
            pts[5 + i] = np.nan
        if i % 4 == 1:
            pts[40, 2] += 3e-3
        lines.append(pts)
    lines[5] = lines[5][:0]
    return lines


@pytest.mark.parametrize("clean_lines", [True, False])
def test_add_lines_is_add_line_on_each_line(clean_lines: bool) -> None:
    lines = _messy_lines()
    one = ScanAssembler(clean_lines=clean_lines)
    for i, pts in enumerate(lines):
        one.add_line(pts, declared_points=len(pts) + (i == 2))
    one.end("s", "COMPLETED", len(lines), 0)
    ref = one.finish()
    many = ScanAssembler(clean_lines=clean_lines)
    starts = np.cumsum([0] + [len(p) for p in lines[:-1]])
    declared = np.array([len(p) + (i == 2) for i, p in enumerate(lines)])
    many.add_lines(np.concatenate(lines[:7]), starts[:7], declared[:7])
    many.add_lines(np.concatenate(lines[7:]), starts[7:] - starts[7], declared[7:])
    many.end("s", "COMPLETED", len(lines), 0)
    got = many.finish()
    np.testing.assert_array_equal(got.points, ref.points)
    assert got.points.dtype == np.float32
    assert (got.lines_received, got.points_received) == (ref.lines_received,
                                                        ref.points_received) == (12, 2871)
    assert got.removed_counts() == ref.removed_counts()
    assert got.line_stats.kept == ref.line_stats.kept == got.points.shape[0]
    assert got.line_stats.input_count == ref.line_stats.input_count == 2870
    assert got.warnings == ref.warnings
    if clean_lines:
        assert got.removed_counts()["line_spike"] >= 2
    assert got.removed_counts()["line_non_finite"] == 4


def test_point_store_joins_blocks_and_frees_them(monkeypatch: pytest.MonkeyPatch) -> None:
    from damage_inspection.clean.scan_assembly import PointStore

    monkeypatch.setattr(PointStore, "BLOCK", 100)
    store = PointStore()
    rng = np.random.default_rng(0)
    parts = [rng.normal(size=(k, 3)) for k in (0, 30, 250, 70, 100, 1)]
    for part in parts:
        store.append(part)
    assert store.count == 451 and len(store._blocks) == 5
    out = store.take()
    np.testing.assert_array_equal(out, np.concatenate(parts).astype(np.float32))
    assert out.dtype == np.float32 and out.flags.c_contiguous and out.flags.owndata
    assert store.count == 0 and store._blocks == [] and store.take().shape == (0, 3)


def test_stamp_order_puts_an_overtaken_marker_back_in_its_place() -> None:
    from damage_inspection.clean.scan_assembly import StampOrder

    order = StampOrder(window_s=0.2)
    t = 1_000_000_000_000
    # The STARTED of the next scan overtook the last line of this one by a few ms.
    order.push(t + 5_000_000, "STARTED s1", now_s=10.00)
    order.push(t + 4_000_000, "last line of s0", now_s=10.01)
    order.push(t + 6_000_000, "first line of s1", now_s=10.02)
    assert order.pop_ready(now_s=10.1) == []  # still inside the window
    assert order.pop_ready(now_s=10.25) == ["last line of s0", "STARTED s1", "first line of s1"]
    assert len(order) == 0


def test_an_end_marker_takes_what_came_before_it_without_waiting_the_window() -> None:
    from damage_inspection.clean.scan_assembly import StampOrder

    order = StampOrder(window_s=0.2)
    t = 1_000_000_000_000
    order.push(t + 2, "line 2", now_s=10.00)
    order.push(t + 1, "line 1", now_s=10.01)
    order.push(t + 9, "next scan's line", now_s=10.02)
    order.push(t + 3, "COMPLETED", now_s=10.03)
    assert order.pop_through(t + 3) == ["line 1", "line 2", "COMPLETED"]
    assert order.pop_ready(now_s=10.1) == []  # what came after it keeps its window
    assert order.pop_ready(now_s=10.3) == ["next scan's line"]
    assert order.pop_through(0) == []  # an unstamped marker orders nothing


def test_stamp_order_keeps_arrival_order_without_consistent_stamps() -> None:
    from damage_inspection.clean.scan_assembly import StampOrder

    order = StampOrder(window_s=0.0)
    bag = 1_704_067_200_000_000_000  # lines replayed in a bag's time
    wall = bag + 2 * 365 * 86_400 * 1_000_000_000  # a marker stamped on today's clock
    order.push(bag + 1, "line 1", now_s=0.0)
    order.push(wall, "marker", now_s=0.001)
    order.push(bag + 2, "line 2", now_s=0.002)
    order.push(0, "unstamped", now_s=0.003)
    assert order.pop_ready(now_s=1.0) == ["line 1", "marker", "line 2", "unstamped"]
    assert order.untrusted == 1
    # After a silence the next stream's clock is trusted afresh.
    order.push(wall + 10, "late", now_s=5.0)
    order.push(wall + 5, "earlier", now_s=5.001)
    assert order.pop_ready(now_s=6.0, everything=True) == ["earlier", "late"]
    with pytest.raises(ValueError, match="window_s"):
        StampOrder(window_s=-1.0)


def test_a_scan_over_its_point_cap_refuses_and_counts_the_lines_beyond() -> None:
    rng = np.random.default_rng(4)
    lines = [rng.normal(size=(100, 3)) * 1e-3 for _ in range(10)]
    one = ScanAssembler(clean_lines=False, max_points=450)
    one.start("s")
    for line in lines:
        one.add_line(line, stamp_ns=None)
    one.end("s", "COMPLETED", 10, 1000)
    scan = one.finish()
    assert scan.points.shape[0] == 400 and scan.lines_received == 10
    assert not scan.complete
    assert any("refused 6 lines (600 points) beyond the scan's cap of 450" in w
               for w in scan.warnings), scan.warnings
    assert scan.removed_counts()["over_cap_points"] == 600
    assert scan.removed_counts()["malformed_line_points"] == 0
    # The same lines handed over at once (a bag) are cut at the same line.
    batch = ScanAssembler(clean_lines=False, max_points=450)
    batch.start("s")
    batch.add_lines(np.concatenate(lines), np.arange(0, 1000, 100))
    batch.end("s", "COMPLETED", 10, 1000)
    got = batch.finish()
    np.testing.assert_array_equal(got.points, scan.points)
    assert got.warnings == scan.warnings and got.removed_counts() == scan.removed_counts()
    with pytest.raises(ValueError, match="max_points"):
        ScanAssembler(max_points=0)

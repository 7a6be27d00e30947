"""Pairing the two halves of each scan by scan id, in either order."""

from __future__ import annotations

import pytest

from damage_inspection.ros.scan_join import ScanJoiner


def test_halves_pair_in_either_order_and_only_with_their_own_scan() -> None:
    pairs, dropped = [], []
    joiner = ScanJoiner(lambda a, b: pairs.append((a, b)), limit=2, on_drop=dropped.append)
    joiner.add_first("a", "cloud-a")
    joiner.add_second("b", "part-b")
    assert pairs == []
    joiner.add_second("a", "part-a")
    joiner.add_first("b", "cloud-b")
    assert pairs == [("cloud-a", "part-a"), ("cloud-b", "part-b")]
    assert joiner.pending() == (0, 0) and dropped == []


def test_the_oldest_unpaired_half_is_dropped_beyond_the_limit() -> None:
    dropped = []
    joiner = ScanJoiner(lambda a, b: None, limit=2, on_drop=dropped.append)
    for scan in ("s1", "s2", "s3"):
        joiner.add_first(scan, scan)
    assert dropped == ["s1"] and joiner.pending() == (2, 0)


def test_limit_must_be_positive() -> None:
    with pytest.raises(ValueError, match="limit"):
        ScanJoiner(lambda a, b: None, limit=0)

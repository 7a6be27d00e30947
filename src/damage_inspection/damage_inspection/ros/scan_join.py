"""Joining two message streams of the same scans by ``scan_id`` (ROS-free).

The slicer needs each scan's cloud (from the cleaner) and its nominal (from the fitter); the
damage publisher needs each scan's deviation map and its labels. Either half may arrive first.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from typing import Any


class ScanJoiner:
    """Pairs ``first`` and ``second`` items with the same scan id.

    Parameters
    ----------
    on_pair : callable
        Called with ``(first, second)`` when both halves of a scan are in.
    limit : int >= 1
        Scans kept per side while waiting for their other half; the oldest is dropped beyond.
    on_drop : callable, optional
        Called with the scan id of a half dropped unpaired.
    """

    def __init__(self, on_pair: Callable[[Any, Any], None], limit: int = 4,
                 on_drop: Callable[[str], None] | None = None) -> None:
        if limit < 1:
            raise ValueError(f"limit must be >= 1, got {limit}")
        self._on_pair = on_pair
        self._on_drop = on_drop
        self._limit = limit
        self._waiting: tuple[OrderedDict[str, Any], OrderedDict[str, Any]] = (
            OrderedDict(), OrderedDict())

    def add_first(self, scan_id: str, item: Any) -> None:
        """One scan's first half (e.g. the cloud)."""
        self._add(0, scan_id, item)

    def add_second(self, scan_id: str, item: Any) -> None:
        """One scan's second half (e.g. the nominal)."""
        self._add(1, scan_id, item)

    def pending(self) -> tuple[int, int]:
        """Halves waiting on each side."""
        return len(self._waiting[0]), len(self._waiting[1])

    def _add(self, side: int, scan_id: str, item: Any) -> None:
        other = self._waiting[1 - side]
        if scan_id in other:
            mate = other.pop(scan_id)
            pair = (item, mate) if side == 0 else (mate, item)
            self._on_pair(*pair)
            return
        store = self._waiting[side]
        store[scan_id] = item
        store.move_to_end(scan_id)
        while len(store) > self._limit:
            dropped, _ = store.popitem(last=False)
            if self._on_drop is not None:
                self._on_drop(dropped)

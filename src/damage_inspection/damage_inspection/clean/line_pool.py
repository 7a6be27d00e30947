"""Laser lines cleaned in worker processes, in order, while the caller reads the next ones.

Cleaning a bag's lines (:func:`line_batches.clean_lines`) is two thirds of reading it and holds the
GIL most of the time (many numpy calls on a line's thousand points), so threads do not
share it out; processes do. :class:`LineCleaningPool` sends batches of whole lines to forked
workers and hands the results back in the order the batches went in, so that the caller
(``io.scan_bags.feed_bag_to_assembler``) gives the assembler exactly what cleaning in the
caller's own process would: each line is cleaned alone, so where it is cleaned does not
change its mask or its counts.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections import deque
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import numpy as np

from damage_inspection.clean.line_batches import LineBatchStats, clean_lines
from damage_inspection.clean.lines import LineOptions

#: Batches in flight at most (each about line_batches.LINE_BATCH_POINTS points) before the caller
#: waits for the oldest: enough to keep every worker busy, few enough to bound the memory.
MAX_IN_FLIGHT_PER_WORKER = 3


def available_cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _worker_start() -> None:
    # Ctrl-C reaches the whole process group: the parent alone answers it (and stops the
    # pool), so that an interrupted run prints no traceback from a worker.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class LineCleaningPool:
    """Clean batches of laser lines in ``workers`` processes; results come back in order.

    Use as a context manager. :meth:`submit` a batch (it may return finished earlier batches,
    oldest first, when too many are in flight); :meth:`drain` returns the rest. Each result is
    ``(tag, keep, stats)``, ``tag`` what was submitted with the batch. Should a worker die
    (killed for memory), its batches and all later ones are cleaned in this process: slower,
    the same result; :attr:`broken` says so.

    Parameters
    ----------
    workers : int >= 1
    options : LineOptions, optional
        As for :func:`line_batches.clean_lines`.
    """

    def __init__(self, workers: int, options: LineOptions | None = None) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.options = options or LineOptions()
        self.options.validate()
        self.workers = workers
        # fork: the workers start with the modules imported and nothing to pickle but the
        # batches (spawn would import the package again in each).
        self._executor = ProcessPoolExecutor(
            max_workers=workers, mp_context=multiprocessing.get_context("fork"),
            initializer=_worker_start)
        self._pending: deque[tuple[Any, np.ndarray, np.ndarray, Future | None]] = deque()
        self.broken = False

    def submit(self, points: np.ndarray, line_starts: np.ndarray, tag: Any = None
               ) -> list[tuple[Any, np.ndarray, LineBatchStats]]:
        """Send one batch (``points`` is not to be changed until its result is back)."""
        future = None
        if not self.broken:
            try:
                future = self._executor.submit(clean_lines, points, line_starts, self.options)
            except BrokenProcessPool:
                self.broken = True
        self._pending.append((tag, points, line_starts, future))
        done = []
        while len(self._pending) > MAX_IN_FLIGHT_PER_WORKER * self.workers:
            done.append(self._pop())
        return done

    def drain(self) -> list[tuple[Any, np.ndarray, LineBatchStats]]:
        """Every batch still in flight, in the order submitted."""
        return [self._pop() for _ in range(len(self._pending))]

    def _pop(self) -> tuple[Any, np.ndarray, LineBatchStats]:
        tag, points, starts, future = self._pending.popleft()
        if future is not None and not self.broken:
            try:
                keep, stats = future.result()
                return tag, keep, stats
            except BrokenProcessPool:
                self.broken = True
        keep, stats = clean_lines(points, starts, self.options)
        return tag, keep, stats

    def close(self) -> None:
        """Stop the workers (batches in flight are dropped)."""
        for *_, future in self._pending:
            if future is not None:
                future.cancel()
        self._pending.clear()
        self._executor.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> LineCleaningPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

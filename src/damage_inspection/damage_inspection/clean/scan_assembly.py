"""Assembling a scan from its line stream, with an account of every line (ROS-free).

A scan is the stream of laser lines between STARTED and COMPLETED markers with the same
``scan_id``; COMPLETED carries how many lines and points the scanner sent. The assembler cleans
each line as it arrives (:func:`lines.clean_line`), or many lines at once when they are all
there already (:meth:`ScanAssembler.add_lines`, :func:`line_batches.clean_lines`: the same points
and counts, in a fraction of the time), keeps the survivors, and at the end says exactly what
was received, what was malformed, what the per-line cleaning dropped and what never arrived, so
that a report on an incomplete scan can say so instead of pretending.

The cleaner node and the offline ``detect`` on a bag both use this class, so the counting rules
live in one place.
"""

from __future__ import annotations

import heapq
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from damage_inspection.clean.arrays import select_rows
from damage_inspection.clean.line_batches import LineBatchStats, clean_lines
from damage_inspection.clean.lines import LineCleanStats, LineOptions, clean_line

#: A scan holds at most this many points (600 MB as float32 x y z): lines beyond are refused
#: and counted, and the scan is reported incomplete, instead of the cleaner running out of
#: memory on a stream that never ends.
MAX_SCAN_POINTS = 50_000_000
#: A line message with more points than this is refused and counted, unread: a laser line holds
#: a few thousand points (7,520 at most for the RS4), and one the size of a whole scan would
#: take the cleaner's memory with it.
MAX_LINE_POINTS = 1_000_000


def oversized_line(declared_points: int, limit: int = MAX_LINE_POINTS) -> str | None:
    """The reason to refuse a line message of ``declared_points`` points, or None."""
    if declared_points > limit:
        return f"line of more than {limit:,} points"
    return None


class StampOrder:
    """Lines and markers, which travel on two topics, put back in the order of their stamps.

    A scanner stamps each line and each marker as it sends it, but the two topics do not keep
    their order between them: a STARTED can overtake the last lines of the scan before it, a
    COMPLETED can trail the first lines of the next, and a node busy cleaning a scan takes
    whatever queued on either topic in no particular order. Each event is held for
    ``window_s`` after it arrived and released in stamp order, so an event that was overtaken
    by less than the window takes its place again.

    Stamps are trusted only when they are consistent with the stream: an event without a stamp
    (0), or one more than :attr:`JUMP_NS` away from the last trusted stamp (markers stamped on
    another clock than the lines), keeps its arrival order instead. After :attr:`IDLE_S`
    without events the stream may start on a new clock.
    """

    #: A stamp this far (ns) from the last trusted one is on another clock.
    JUMP_NS = 3_600 * 1_000_000_000
    #: Seconds of silence after which the next stamp is trusted afresh.
    IDLE_S = 2.0

    def __init__(self, window_s: float = 0.2) -> None:
        if not window_s >= 0.0:
            raise ValueError(f"window_s must be >= 0, got {window_s}")
        self.window_s = float(window_s)
        self._heap: list[tuple[int, int, float, object]] = []
        self._seq = 0
        self._last_key: int | None = None
        self._last_arrival = -math.inf
        self.untrusted = 0  # events ordered by arrival for want of a consistent stamp

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, stamp_ns: int, event: object, now_s: float) -> None:
        """An event that arrived at ``now_s`` (a monotonic clock), stamped ``stamp_ns``."""
        if now_s - self._last_arrival > self.IDLE_S and not self._heap:
            self._last_key = None
        self._last_arrival = now_s
        key = int(stamp_ns)
        if key <= 0 or (self._last_key is not None and abs(key - self._last_key) > self.JUMP_NS):
            self.untrusted += key > 0
            key = self._last_key if self._last_key is not None else 0
        else:
            self._last_key = max(key, self._last_key or key)
        self._seq += 1
        heapq.heappush(self._heap, (key, self._seq, now_s, event))

    def pop_ready(self, now_s: float, everything: bool = False) -> list[object]:
        """The events whose turn has come (all with ``everything``), in stamp order."""
        out = []
        while self._heap and (everything or self._heap[0][2] <= now_s - self.window_s):
            out.append(heapq.heappop(self._heap)[3])
        return out

    def count_through(self, stamp_ns: int, predicate: Callable[[object], bool]) -> int:
        """How many held events stamped up to ``stamp_ns`` satisfy ``predicate``."""
        key = int(stamp_ns)
        return sum(1 for k, _, _, event in self._heap if k <= key and predicate(event))

    def pop_through(self, stamp_ns: int) -> list[object]:
        """The events stamped up to ``stamp_ns`` (as :meth:`push` keyed them), in stamp order,
        whether or not their window has passed: an end marker needs no wait for the lines
        stamped before it that are already here (one still on its way joins the ended scan
        as it drains)."""
        key = int(stamp_ns)
        if key <= 0 or (self._last_key is not None and abs(key - self._last_key) > self.JUMP_NS):
            return []  # an untrusted stamp orders nothing
        out = []
        while self._heap and self._heap[0][0] <= key:
            out.append(heapq.heappop(self._heap)[3])
        return out


#: A new pass starts where consecutive lines are further apart in time than this many line
#: periods (median spacing of the stamps) and at least :data:`MIN_PASS_GAP_S`.
PASS_GAP_PERIODS = 20.0
MIN_PASS_GAP_S = 0.2

_BEFORE_STARTED = "lines arrived before a STARTED marker"


class PointStore:
    """A scan's surviving points, appended a line or a batch at a time, float32 (N, 3).

    Kept in blocks of :attr:`BLOCK` points (36 MB: a block that size is always its own
    ``mmap``, so freeing it gives its memory back), joined once at the end while the blocks
    are freed one by one: the scan is held about once, never as a list of per-line arrays
    plus their concatenation, and the lines' small arrays do not stay scattered over the heap
    once freed (on a 10 M-point scan that was 120 MB of resident memory no later array could
    use).
    """

    BLOCK = 3 << 20

    def __init__(self) -> None:
        self._blocks: list[np.ndarray] = []
        self._fill = 0  # points in the last block
        self.count = 0

    def append(self, points: np.ndarray) -> None:
        """Copy (k, 3) points in (as float32)."""
        k = int(points.shape[0])
        done = 0
        while done < k:
            if not self._blocks or self._fill == self.BLOCK:
                # np.empty: the block's pages become resident only as they are written.
                self._blocks.append(np.empty((self.BLOCK, 3), dtype=np.float32))
                self._fill = 0
            take = min(k - done, self.BLOCK - self._fill)
            self._blocks[-1][self._fill:self._fill + take] = points[done:done + take]
            self._fill += take
            done += take
        self.count += k

    def take(self) -> np.ndarray:
        """All the points, (N, 3) float32 C-contiguous; the store is left empty."""
        out = np.empty((self.count, 3), dtype=np.float32)
        at = 0
        blocks, self._blocks = self._blocks, []
        while blocks:
            block = blocks.pop(0)
            k = min(self.BLOCK, self.count - at)
            out[at:at + k] = block[:k]
            at += k
            del block  # freed before the next one is copied
        self._fill = 0
        self.count = 0
        return out


@dataclass
class AssembledScan:
    """One scan's surviving points and its line accounting.

    Attributes
    ----------
    scan_id : str
    points : (N, 3) float32, metres, measurement frame
    lines_expected, points_expected : int or None
        From COMPLETED/ABORTED; None when no end marker arrived.
    lines_received, points_received : int
        Every line message that arrived (malformed ones included) and the points they held.
    malformed_lines : int
        Lines that could not be read (their points are not in ``points``).
    line_stats : LineCleanStats
        What the per-line cleaning dropped (non-finite, spikes, fragments).
    complete : bool
        True when an end marker said COMPLETED and every line it announced arrived readable.
    warnings : list of str
    point_pass : (N,) uint16 or None
        The pass of each point (:func:`passes_from_stamps` on the lines' stamps),
        or None when some readable line came without a stamp.
    """

    scan_id: str
    points: np.ndarray
    lines_expected: int | None
    points_expected: int | None
    lines_received: int
    points_received: int
    malformed_lines: int
    line_stats: LineCleanStats
    complete: bool
    warnings: list[str] = field(default_factory=list)
    point_pass: np.ndarray | None = None
    #: Points of the lines refused beyond the scan's point cap (``ScanAssembler.max_points``).
    over_cap_points: int = 0

    def removed_counts(self) -> dict[str, int]:
        """Points lost before whole-scan cleaning, by reason."""
        counts = {f"line_{k}": v for k, v in self.line_stats.as_counts().items()}
        counts["malformed_line_points"] = (self.points_received - self.line_stats.input_count
                                           - self.over_cap_points)
        if self.over_cap_points:
            counts["over_cap_points"] = self.over_cap_points
        return counts


class ScanAssembler:
    """Collects the lines of one scan at a time.

    Parameters
    ----------
    clean_lines : bool
        Run :func:`lines.clean_line` on each line (False keeps lines as they are, apart
        from non-finite points, which are always dropped and counted).
    line_options : LineOptions, optional
        The per-line cleaning's settings (:class:`lines.LineOptions`).
    max_points : int
        Most points a scan holds (as received): lines beyond are refused, counted, and the
        scan reported incomplete (:data:`MAX_SCAN_POINTS`).
    """

    def __init__(self, clean_lines: bool = True, line_options: LineOptions | None = None,
                 max_points: int = MAX_SCAN_POINTS) -> None:  # fmt: skip
        if max_points < 1:
            raise ValueError(f"max_points must be >= 1, got {max_points}")
        self.clean_lines = clean_lines
        self.line_options = line_options or LineOptions()
        self.max_points = int(max_points)
        self.scan_id: str | None = None
        self._reset()

    def _reset(self) -> None:
        self._store = PointStore()
        self._stats = LineCleanStats()
        self._lines = 0
        self._points = 0
        self._malformed = 0
        self._malformed_reasons: Counter[str] = Counter()
        self._over_cap_lines = 0
        self._over_cap_points = 0
        self._warnings: list[str] = []
        self._expected: tuple[int, int] | None = None
        self._ended_state: str | None = None
        self._implicit = False
        # Stamp and surviving points of every readable line, for the pass of each point.
        self._line_stamps: list[np.ndarray] = []
        self._line_kept: list[np.ndarray] = []
        self._stamps_missing = False

    # -- stream events --------------------------------------------------------------------
    @property
    def active(self) -> bool:
        """A scan has started (explicitly or by a first line) and is not yet finished."""
        return self.scan_id is not None

    @property
    def lines_received(self) -> int:
        """Line messages received so far in the current scan."""
        return self._lines

    @property
    def points_received(self) -> int:
        """Points the current scan's line messages declared so far."""
        return self._points

    @property
    def ended(self) -> bool:
        """An end marker (COMPLETED or ABORTED) arrived for the current scan."""
        return self._ended_state is not None

    def start(self, scan_id: str) -> AssembledScan | None:
        """A STARTED marker. Returns the previous scan, cut short, if one was still open."""
        if self._implicit and not self.ended:
            # Lines and markers travel on different topics, so the first lines can overtake
            # their STARTED: they belong to this scan.
            self.scan_id = scan_id
            self._implicit = False
            self._warnings.remove(_BEFORE_STARTED)
            return None
        previous = None
        if self.active and (self._lines or self.ended):
            previous = self.finish(f"scan {scan_id!r} started before this one ended")
        self.scan_id = scan_id
        self._reset()
        return previous

    def add_line(self, points: np.ndarray, declared_points: int | None = None,
                 stamp_ns: int | None = None) -> LineCleanStats:
        """One readable line: (N, 3) metres, in line order; ``stamp_ns`` its header stamp
        (passes are told apart by the pauses between them)."""
        if not self.active:
            self.scan_id = "unnamed-scan"
            self._implicit = True
            self._warnings.append(_BEFORE_STARTED)
        self._lines += 1
        n = int(points.shape[0])
        self._points += int(declared_points if declared_points is not None else n)
        if self._store.count + n > self.max_points or self._over_cap_lines:
            self._over_cap_lines += 1
            self._over_cap_points += int(declared_points if declared_points is not None else n)
            return LineCleanStats()
        if self.clean_lines:
            kept, stats = clean_line(points, self.line_options)
        else:
            finite = np.isfinite(points).all(axis=1)
            kept = points[finite]
            stats = LineCleanStats(input_count=n, non_finite=int(n - kept.shape[0]),
                                   kept=int(kept.shape[0]))
        self._stats = self._stats + stats
        self._store.append(kept)
        self._note_stamps(None if stamp_ns is None else np.array([stamp_ns]),
                          np.array([kept.shape[0]]))
        return stats

    def _note_stamps(self, stamps_ns: np.ndarray | None, kept: np.ndarray) -> None:
        if stamps_ns is None:
            self._stamps_missing = True
            return
        stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        if stamps.size != kept.size:
            raise ValueError(f"stamps_ns must have one stamp per line ({kept.size}), got "
                             f"{stamps.size}")
        self._line_stamps.append(stamps)
        self._line_kept.append(np.asarray(kept, dtype=np.int64))

    def _point_pass(self, n_points: int) -> np.ndarray | None:
        """The pass of every surviving point, or None when a line had no stamp."""
        if self._stamps_missing or not self._line_stamps:
            return None
        kept = np.concatenate(self._line_kept)
        if int(kept.sum()) != n_points:  # cannot happen; never a wrong pass for a point
            return None
        passes = passes_from_stamps(np.concatenate(self._line_stamps))
        return np.repeat(np.minimum(passes, np.iinfo(np.uint16).max).astype(np.uint16), kept)

    def add_lines(self, points: np.ndarray, line_starts: np.ndarray,
                  declared_points: np.ndarray | None = None,
                  stamps_ns: np.ndarray | None = None,
                  cleaned: tuple[np.ndarray, LineBatchStats] | None = None) -> LineBatchStats:
        """Readable lines that are all there at once (a bag): the account and the points are
        those of :meth:`add_line` on each line in turn.

        Parameters
        ----------
        points : (N, 3) metres, the lines one after another, each in line order
        line_starts : (L,) int, where each line starts in ``points`` (the first at 0)
        declared_points : (L,) int, optional, each line message's ``width * height``
        stamps_ns : (L,) int, optional, each line message's header stamp
        cleaned : (keep (N,) bool, stats), optional
            What :func:`line_batches.clean_lines` with this assembler's options gave for these
            lines (cleaned elsewhere: ``clean.line_pool``); used instead of cleaning them here.
        """
        starts = np.asarray(line_starts, dtype=np.int64).reshape(-1)
        if starts.size == 0:
            if points.shape[0]:
                raise ValueError("line_starts is empty but points are not")
            return LineBatchStats.empty(np.zeros(0, dtype=np.int64))
        if stamps_ns is not None and np.size(stamps_ns) != starts.size:
            raise ValueError(f"stamps_ns must have one stamp per line ({starts.size}), got "
                             f"{np.size(stamps_ns)}")
        if not self.active:
            self.scan_id = "unnamed-scan"
            self._implicit = True
            self._warnings.append(_BEFORE_STARTED)
        lengths = np.diff(np.append(starts, points.shape[0]))
        room = self.max_points - self._store.count
        fit = 0 if self._over_cap_lines else int(np.searchsorted(np.cumsum(lengths), room,
                                                                 side="right"))
        if fit < starts.size:  # the lines beyond the cap are refused, one by one
            refused = np.arange(fit, starts.size)
            declared = (np.asarray(declared_points)[refused] if declared_points is not None
                        else lengths[refused])
            self._lines += int(refused.size)
            self._points += int(np.sum(declared))
            self._over_cap_lines += int(refused.size)
            self._over_cap_points += int(np.sum(declared))
            points, starts, lengths = points[:int(starts[fit])], starts[:fit], lengths[:fit]
            if cleaned is not None:
                cleaned = (cleaned[0][:points.shape[0]], cleaned[1].take(slice(0, fit)))
            if declared_points is not None:
                declared_points = np.asarray(declared_points)[:fit]
            if stamps_ns is not None:
                stamps_ns = np.asarray(stamps_ns)[:fit]
            if fit == 0:
                return LineBatchStats.empty(np.zeros(0, dtype=np.int64))
        self._lines += int(starts.size)
        self._points += int(np.sum(declared_points) if declared_points is not None
                            else points.shape[0])
        if self.clean_lines and cleaned is not None:
            keep, stats = cleaned
        elif self.clean_lines:
            keep, stats = clean_lines(points, starts, self.line_options)
        else:
            keep = np.isfinite(points).all(axis=1)
            stats = LineBatchStats.empty(lengths)
            kept = np.concatenate([[0], np.cumsum(keep)])
            stats.kept[:] = kept[starts + lengths] - kept[starts]
            stats.non_finite[:] = lengths - stats.kept
        self._stats = self._stats + stats.total()
        self._store.append(select_rows(points, keep))
        self._note_stamps(stamps_ns, stats.kept)
        return stats

    def add_malformed(self, reason: str, declared_points: int = 0) -> None:
        """A line message that could not be read; counted, its points lost."""
        if not self.active:
            self.scan_id = "unnamed-scan"
            self._implicit = True
            self._warnings.append(_BEFORE_STARTED)
        self._lines += 1
        self._points += int(max(declared_points, 0))
        self._malformed += 1
        self._malformed_reasons[reason] += 1

    def note(self, warning: str) -> None:
        """A warning about the stream, for the open scan's account (no-op when none is open:
        :meth:`start` begins a fresh account)."""
        if not self.active:
            return
        if warning not in self._warnings:
            self._warnings.append(warning)

    def end(self, scan_id: str, state: str, lines_sent: int, points_sent: int) -> bool:
        """A COMPLETED or ABORTED marker; True when every announced line is in."""
        if not self.active:
            self.scan_id = scan_id
            self._reset()
        elif scan_id != self.scan_id:
            if self._implicit:
                self.scan_id = scan_id
            else:
                self._warnings.append(
                    f"end marker for {scan_id!r} closed scan {self.scan_id!r}")
        self._expected = (int(lines_sent), int(points_sent))
        self._ended_state = state
        return self.all_lines_in()

    def all_lines_in(self) -> bool:
        """Whether the lines announced by the end marker have all arrived."""
        return self._expected is not None and self._lines >= self._expected[0]

    def discard(self) -> None:
        """Forget the current scan without a result (history replayed to a late node)."""
        self.scan_id = None
        self._reset()

    # -- result ---------------------------------------------------------------------------
    def finish(self, why_now: str | None = None) -> AssembledScan:
        """Close the current scan and return it with its account; resets the assembler."""
        scan_id = self.scan_id or "unnamed-scan"
        warnings = list(self._warnings)
        expected_lines = self._expected[0] if self._expected else None
        expected_points = self._expected[1] if self._expected else None
        complete = self._ended_state == "COMPLETED"
        if self._ended_state is None:
            warnings.append(
                f"no end marker: scan closed after {self._lines} lines"
                + (f" ({why_now})" if why_now else ""))
        elif self._ended_state != "COMPLETED":
            warnings.append(f"scan {self._ended_state.lower()} by its source after "
                            f"{expected_lines} lines")
        if expected_lines is not None and self._lines != expected_lines:
            lost = expected_lines - self._lines
            if lost > 0:
                warnings.append(
                    f"lost {lost} of {expected_lines} lines "
                    f"({100.0 * lost / max(expected_lines, 1):.2f} %) and "
                    f"{max(expected_points - self._points, 0)} of {expected_points} points")
            else:
                warnings.append(f"received {-lost} more lines than the {expected_lines} "
                                "announced")
            complete = False
        if self._malformed:
            reasons = ", ".join(f"{n} {r}" for r, n in self._malformed_reasons.most_common())
            warnings.append(f"{self._malformed} malformed line messages skipped ({reasons})")
            complete = False
        if self._over_cap_lines:
            warnings.append(f"refused {self._over_cap_lines} lines ({self._over_cap_points} "
                            f"points) beyond the scan's cap of {self.max_points:,} points "
                            "(max_scan_points): what they held is not inspected")
            complete = False
        points = self._store.take()
        point_pass = self._point_pass(int(points.shape[0]))
        scan = AssembledScan(
            scan_id=scan_id,
            points=points,
            lines_expected=expected_lines,
            points_expected=expected_points,
            lines_received=self._lines,
            points_received=self._points,
            malformed_lines=self._malformed,
            line_stats=self._stats,
            complete=complete,
            warnings=warnings,
            point_pass=point_pass,
            over_cap_points=self._over_cap_points,
        )
        self.scan_id = None
        self._reset()
        return scan


def passes_from_stamps(stamps_ns: np.ndarray, gap_periods: float = PASS_GAP_PERIODS,
                       min_gap_s: float = MIN_PASS_GAP_S) -> np.ndarray:
    """Pass index of every line from the lines' time stamps.

    Parameters
    ----------
    stamps_ns : (L,) int64
        Stamp of each line in scan order, nanoseconds.
    gap_periods, min_gap_s : float
        A pass ends where the next line comes more than ``max(min_gap_s, gap_periods *
        median line period)`` later (or earlier: a clock that jumps back also breaks a pass).

    Returns
    -------
    (L,) int32, 0 for the first pass. All zeros when the stamps say nothing (fewer than three
    lines, or all equal).
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    out = np.zeros(stamps.size, dtype=np.int32)
    if stamps.size < 3:
        return out
    step = np.diff(stamps)
    forward = step[step > 0]
    if forward.size == 0:
        return out
    gap = max(min_gap_s * 1e9, gap_periods * float(np.median(forward)))
    breaks = (step > gap) | (step < 0)
    out[1:] = np.cumsum(breaks)
    return out

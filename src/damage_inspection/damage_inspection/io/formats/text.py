"""Text point files (``.xyz .txt .csv .asc``) and the ascii bodies of PCD and PLY files.

Text is parsed in blocks by a C tokenizer (pandas' for big blocks, ``np.loadtxt`` for small
ones) after a vectorised pre-pass that finds the few lines which are not plain numbers
(scanner-export headers, labels, ``nan`` rows); only those lines go through Python.
"""

from __future__ import annotations

import io
import warnings as _warnings
from pathlib import Path

import numpy as np

from damage_inspection.io.formats import PointFileError

#: Text is parsed in blocks of about this many bytes (bounds the memory of the pre-pass).
TEXT_BLOCK_BYTES = 32 * 1024 * 1024

#: Bytes that may appear in a line of plain numbers (after separators became spaces).
_NUMBER_CHARS = b"0123456789.+-eE \n"
_NUMERIC_BYTES = np.zeros(256, dtype=bool)
_NUMERIC_BYTES[list(_NUMBER_CHARS)] = True


def _parse_text_block(data: bytes) -> tuple[np.ndarray, int]:
    """Parse one newline-terminated block of separator-normalised text.

    Returns the (M, 3) float64 rows (non-finite ones included, file order) and the number of
    non-empty lines skipped as junk.
    """
    # Fast check in C: is there any byte that cannot be part of a plain number?
    if not data.translate(None, _NUMBER_CHARS):
        try:
            return _loadtxt3(data), 0
        except ValueError:
            pass
    block = bytearray(data)
    buf = np.frombuffer(block, dtype=np.uint8)
    newlines = np.flatnonzero(buf == 10)
    starts = np.concatenate(([0], newlines[:-1] + 1))
    skipped = 0
    # Lines holding a byte that cannot be part of a plain number: headers, labels, nan rows.
    bad_pos = np.flatnonzero(~_NUMERIC_BYTES[buf])
    for line in np.unique(np.searchsorted(newlines, bad_pos)):
        a, b = int(starts[line]), int(newlines[line])
        tokens = bytes(block[a:b]).split()
        try:
            [float(t) for t in tokens[:3]]
            ok = len(tokens) >= 3
        except ValueError:
            ok = False
        if ok:
            # Keep the first three numbers in place (shorter than the line), so file order
            # and loadtxt's single pass are kept; nan/inf rows are dropped later, counted.
            text = b" ".join(tokens[:3])
            block[a:b] = text + b" " * (b - a - len(text))
        else:
            skipped += 1
            block[a:b] = b" " * (b - a)
    try:
        rows = _loadtxt3(block)
    except ValueError:
        rows, extra = _parse_text_block_slow(block, newlines, starts)
        skipped += extra
    return rows, skipped


#: Text at least this big is parsed by pandas' C tokenizer (3.6x ``np.loadtxt`` on 1 M lines,
#: ``benchmarks/bench_io.py``); smaller text by ``loadtxt``, where pandas' import (0.6 s) would
#: cost more than it saves.
FAST_TEXT_MIN_BYTES = 16 * 1024 * 1024


def fast_table(
    body: bytes | bytearray | memoryview, ncols: int, skiprows: int = 0,
    max_rows: int | None = None,
) -> np.ndarray | None:  # fmt: skip
    """The first ``ncols`` columns of whitespace-separated numbers, by pandas' C tokenizer.

    Blank lines are passed over, columns beyond ``ncols`` ignored. Returns None where the text
    is not a regular table (a line with fewer columns, a token that is not a number), so the
    careful parser decides and counts what it skips.
    """
    import pandas

    try:
        frame = pandas.read_csv(
            io.BytesIO(body), sep=r"\s+", header=None, usecols=list(range(ncols)),
            dtype=np.float64, engine="c", skiprows=skiprows, nrows=max_rows,
        )  # fmt: skip
    except (ValueError, pandas.errors.ParserError):
        return None
    rows = frame.to_numpy(dtype=np.float64)
    return None if np.isnan(rows).any() else rows


def _loadtxt3(block: bytearray | bytes) -> np.ndarray:
    if len(block) >= FAST_TEXT_MIN_BYTES:
        # Only blocks of plain-number bytes come here, so a NaN can only be a short line.
        rows = fast_table(block, 3)
        if rows is not None:
            return rows
    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore", UserWarning)  # "input contained no data"
        try:
            # Without usecols first: 10 % faster, and right whenever every line has the same
            # number (>= 3) of columns.
            rows = np.loadtxt(io.BytesIO(block), dtype=np.float64, comments=None, ndmin=2)
            if rows.shape[1] >= 3 or rows.shape[0] == 0:
                return rows[:, :3].reshape(-1, 3)
        except ValueError:
            pass
        rows = np.loadtxt(
            io.BytesIO(block), dtype=np.float64, usecols=(0, 1, 2), comments=None, ndmin=2
        )
    return rows.reshape(-1, 3)


def _parse_text_block_slow(
    block: bytearray, newlines: np.ndarray, starts: np.ndarray
) -> tuple[np.ndarray, int]:
    """Fallback when loadtxt still refuses: blank lines with fewer than three tokens (point
    counts at the top of .pts-style exports), then parse line by line if that is not enough."""
    buf = np.frombuffer(block, dtype=np.uint8)
    is_tok = buf > 32
    tok_start = is_tok.copy()
    tok_start[1:] &= ~is_tok[:-1]
    csum = np.cumsum(tok_start, dtype=np.int64)
    before = np.where(starts > 0, csum[np.maximum(starts - 1, 0)], 0)
    ntok = csum[newlines] - before
    short = np.flatnonzero((ntok > 0) & (ntok < 3))
    for line in short:
        a, b = int(starts[line]), int(newlines[line])
        block[a:b] = b" " * (b - a)
    try:
        return _loadtxt3(block), int(short.size)
    except ValueError:
        pass
    rows: list[tuple[float, float, float]] = []
    skipped = int(short.size)
    for line in bytes(block).split(b"\n"):
        tokens = line.split()
        if not tokens:
            continue
        try:
            xyz = (float(tokens[0]), float(tokens[1]), float(tokens[2]))
        except (ValueError, IndexError):
            skipped += 1
            continue
        rows.append(xyz)
    return np.asarray(rows, dtype=np.float64).reshape(-1, 3), skipped


def _text_translation(sample: bytes) -> bytes:
    """Separators -> spaces. A file with ';' separators and ',' but no '.' uses decimal commas;
    one with '\r' but no '\n' has old Mac line ends."""
    cr = b"\n" if b"\r" in sample and b"\n" not in sample else b" "
    if b";" in sample and b"," in sample and b"." not in sample:
        return bytes.maketrans(b";\t\r,", b"  " + cr + b".")
    return bytes.maketrans(b",;\t\r", b"   " + cr)


def read_text(path: Path) -> tuple[np.ndarray, int]:
    with open(path, "rb") as f:
        sample = f.read(65536)
        table = _text_translation(sample)
        f.seek(0)
        parts: list[np.ndarray] = []
        skipped = 0
        tail = b""
        while True:
            chunk = f.read(TEXT_BLOCK_BYTES)
            if not chunk:
                break
            data = tail + chunk
            cut = data.rfind(b"\n") + 1
            if cut == 0:
                tail = data
                continue
            tail = data[cut:]
            rows, skip = _parse_text_block(data[:cut].translate(table))
            parts.append(rows)
            skipped += skip
        if tail.strip():
            rows, skip = _parse_text_block(tail.translate(table) + b"\n")
            parts.append(rows)
            skipped += skip
    if not parts:
        return np.empty((0, 3)), skipped
    return np.concatenate(parts) if len(parts) > 1 else parts[0], skipped


def ascii_table(body: memoryview, ncols: int, skiprows: int, max_rows: int,
                 what: str) -> np.ndarray:  # fmt: skip
    """The ascii body of a PCD or PLY file as a float table; the caller checks its size."""
    if len(body) >= FAST_TEXT_MIN_BYTES and max_rows > 0:
        table = fast_table(body, ncols, skiprows, max_rows)
        if table is not None:
            return table
    try:
        return np.loadtxt(io.BytesIO(body), dtype=np.float64, comments=None, ndmin=2,
                          skiprows=skiprows, max_rows=max_rows)  # fmt: skip
    except ValueError as exc:
        raise PointFileError(f"{what} ({exc})") from None


def format_text(values: np.ndarray, sep: str) -> bytes:
    """Fast text rows: one %-format over a block instead of np.savetxt's per-row Python loop."""
    ncol = values.shape[1]
    row = sep.join(["%.10g"] * ncol) + "\n"
    out = []
    for start in range(0, values.shape[0], 500_000):
        part = values[start : start + 500_000]
        out.append(((row * part.shape[0]) % tuple(part.ravel().tolist())).encode("ascii"))
    return b"".join(out)

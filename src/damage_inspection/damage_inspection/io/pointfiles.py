"""Point-file readers and writers: ``.xyz .txt .csv .asc .pcd .ply .e57`` (ROS-free).

Readers return metres whatever the file's unit (``units`` names the file's unit). Text files are
parsed in blocks by a C tokenizer (pandas' for big blocks, ``np.loadtxt`` for small ones) after a
vectorised pre-pass that finds the few lines which are not plain numbers (scanner-export headers,
labels, ``nan`` rows); only those lines go through Python. PCD and PLY headers are checked here
(every problem one line naming the file); their bodies are decoded by ``numpy`` views, liblzf
(``python-neo-lzf``, PCL's compression), ``plyfile`` (binary PLY) and the same text tokenizer.

:func:`cut_into_lines` cuts a point file's points into plausible laser lines, for
``damage-inspect convert`` and for ``detect`` on a point file (which cleans them line by line,
as the cleaner node cleans a bag's lines).
"""

from __future__ import annotations

import io
import os
import struct
import warnings as _warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "UNIT_SCALE",
    "PointFileData",
    "PointFileError",
    "LineCuts",
    "cut_into_lines",
    "group_into_lines",
    "read_point_file",
    "write_point_file",
]

#: Metres per file unit.
UNIT_SCALE: dict[str, float] = {"mm": 1e-3, "m": 1.0, "um": 1e-6, "in": 0.0254}

TEXT_SUFFIXES = (".xyz", ".txt", ".csv", ".asc")
SUFFIXES = TEXT_SUFFIXES + (".pcd", ".ply", ".e57")

#: Text is parsed in blocks of about this many bytes (bounds the memory of the pre-pass).
_TEXT_BLOCK_BYTES = 32 * 1024 * 1024
#: Laser-line length of the RS4 scanner (docs/CONTRACT.md, Scan stream): the longest line we make.
MAX_LINE_POINTS = 7520
#: Longest run of points off the surface (ghost returns, spikes) kept inside its line when a
#: point file is cut into lines: the per-line cleaning must see it among its neighbours.
RETURN_WINDOW = 8


class PointFileError(ValueError):
    """A point file that cannot be read: the message names the file and the problem."""


@dataclass
class PointFileData:
    """Points read from a file.

    Attributes
    ----------
    points : (N, 3) float64 ndarray
        Finite points in metres, in file order.
    skipped_lines : int
        Text formats: non-empty lines that were not three numbers (headers, junk). 0 otherwise.
    nonfinite : int
        Rows dropped because a coordinate was NaN or infinite.
    warnings : list of str
        One line each, for the log and the report.
    fields : dict of str to (N,) or (N, k) ndarray
        Extra per-point fields (intensity, rgb, normals...) of PCD and PLY files, rows matching
        ``points``, in the file's own units and types.
    source_format : str
        ``"xyz"``, ``"pcd-binary"``, ``"ply-ascii"``... for messages.
    """

    points: np.ndarray
    skipped_lines: int = 0
    nonfinite: int = 0
    warnings: list[str] = field(default_factory=list)
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    source_format: str = ""
    #: The unit the coordinates were read in (the one given, or the one ``"auto"`` chose).
    units: str = "mm"

    def __len__(self) -> int:
        return int(self.points.shape[0])


#: The size a scan can have (robust diagonal of its points, metres): a part of a few millimetres
#: to a robot cell's scene of a few metres. A unit that puts the points outside is not theirs.
PLAUSIBLE_EXTENT_M = (2e-3, 5.0)
#: What ``units="auto"`` takes when both millimetres and metres give a plausible size: PCD and
#: PLY files are metres by their convention (PCL, ROS), text exports of metrology software mm.
AUTO_DEFAULT_UNITS = {".pcd": "m", ".ply": "m", ".e57": "m"}
#: Fewer points than this (or all at one place) say nothing about a unit.
_PLAUSIBLE_MIN_POINTS = 10
_UNIT_WORDS = {"mm": "millimetres", "m": "metres", "um": "micrometres", "in": "inches"}


def robust_extent(points: np.ndarray) -> float:
    """Diagonal of the 1st-99th percentile box of ``points`` (their own unit); a few stray
    points do not make a part look like a room."""
    pts = np.asarray(points)
    if pts.shape[0] > 200_000:
        pts = pts[:: pts.shape[0] // 100_000]
    if pts.shape[0] == 0:
        return 0.0
    lo, hi = np.percentile(pts, [1.0, 99.0], axis=0)
    return float(np.linalg.norm(hi - lo))


def choose_units(extent: float, suffix: str) -> tuple[str, str | None]:
    """The unit of a file whose points span ``extent`` of its own numbers, and a warning.

    Millimetres or metres, whichever gives a plausible size (:data:`PLAUSIBLE_EXTENT_M`); when
    both do (a part a few mm across, or a scene a few m across), the format's convention
    (:data:`AUTO_DEFAULT_UNITS`, else mm). The warning says what was chosen and why.
    """
    lo, hi = PLAUSIBLE_EXTENT_M
    fits = [u for u in ("mm", "m") if lo <= extent * UNIT_SCALE[u] <= hi]
    default = AUTO_DEFAULT_UNITS.get(suffix, "mm")
    chosen = fits[0] if len(fits) == 1 else default
    size = extent * UNIT_SCALE[chosen]
    if len(fits) == 1:
        other = "m" if chosen == "mm" else "mm"
        why = (f"its points span {extent:.4g} in the file's numbers: {_size(size)}; in "
               f"{_UNIT_WORDS[other]} they would span {_size(extent * UNIT_SCALE[other])}")
    elif fits:
        why = (f"its points span {extent:.4g}, a plausible size in mm and in m: the "
               f"{suffix} convention")
    else:
        why = (f"its points span {extent:.4g}, not the size of a scanned part in mm or in m: "
               f"the {suffix} convention, but check the unit")
    return chosen, (f"units: read as {_UNIT_WORDS[chosen]} ({why}); --units sets them")


def _size(metres: float) -> str:
    if metres >= 1.0:
        return f"{metres:.3g} m"
    if metres >= 1e-3:
        return f"{metres * 1e3:.3g} mm"
    return f"{metres * 1e6:.3g} um"


def _unit_scale(units: str) -> float:
    try:
        return UNIT_SCALE[units]
    except KeyError:
        raise ValueError(f"units must be one of {sorted(UNIT_SCALE)}, got {units!r}") from None


# --------------------------------------------------------------------------------------------
# text
# --------------------------------------------------------------------------------------------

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


def _read_text(path: Path) -> tuple[np.ndarray, int]:
    with open(path, "rb") as f:
        sample = f.read(65536)
        table = _text_translation(sample)
        f.seek(0)
        parts: list[np.ndarray] = []
        skipped = 0
        tail = b""
        while True:
            chunk = f.read(_TEXT_BLOCK_BYTES)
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


# --------------------------------------------------------------------------------------------
# LZF (PCD binary_compressed)
# --------------------------------------------------------------------------------------------


def lzf_decompress(data: bytes | memoryview, expected_size: int) -> bytes:
    """Decompress an LZF stream (PCL's binary_compressed) with liblzf itself.

    ``python-neo-lzf`` binds the C library that PCL writes with (pypcd4 reads through it too).
    Raises ``ValueError`` on a corrupt stream or a size other than ``expected_size``.
    """
    import lzf

    if expected_size == 0:
        if len(data):
            raise ValueError(f"LZF data of {len(data)} bytes, expected nothing")
        return b""
    try:
        out = lzf.decompress(bytes(data), expected_size)
    except ValueError as exc:
        raise ValueError(f"corrupt LZF stream ({exc})") from None
    got = 0 if out is None else len(out)
    if got != expected_size:
        raise ValueError(f"LZF data decompressed to {'more than ' if out is None else ''}"
                         f"{got or expected_size} bytes, expected {expected_size}")  # fmt: skip
    return out


def lzf_compress(data: bytes) -> bytes:
    """An LZF stream of ``data`` by liblzf; literal runs where it does not compress."""
    import lzf

    packed = lzf.compress(data) if data else None
    return packed if packed is not None else lzf_compress_literal(data)


def lzf_compress_literal(data: bytes) -> bytes:
    """A valid LZF stream made of literal runs only (no compression, 3 % larger; fast)."""
    raw = np.frombuffer(data, dtype=np.uint8)
    nfull, rest = divmod(raw.size, 32)
    full = np.empty((nfull, 33), dtype=np.uint8)
    full[:, 0] = 31
    full[:, 1:] = raw[: nfull * 32].reshape(nfull, 32)
    out = full.tobytes()
    if rest:
        out += bytes([rest - 1]) + raw[nfull * 32 :].tobytes()
    return out


# --------------------------------------------------------------------------------------------
# PCD
# --------------------------------------------------------------------------------------------

_PCD_TYPES = {
    ("F", 4): "f4", ("F", 8): "f8",
    ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8",
    ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
}  # fmt: skip


def _unique_names(names: list[str]) -> list[str]:
    # PCL pads with fields called "_"; structured dtypes need unique names.
    seen: dict[str, int] = {}
    out = []
    for name in names:
        k = seen.get(name, 0)
        seen[name] = k + 1
        out.append(name if k == 0 else f"{name}_{k}")
    return out


def _ascii_table(body: memoryview, ncols: int, skiprows: int, max_rows: int,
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


def _read_pcd(path: Path, raw: bytes) -> tuple[np.ndarray, dict[str, np.ndarray], str]:
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise PointFileError(f"{path}: bad PCD header (no DATA line)")
        line = raw[pos:end].decode("latin-1").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
        if len(header) > 20:
            raise PointFileError(f"{path}: bad PCD header (no DATA line in the first lines)")
    try:
        names = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = [t.upper() for t in header["TYPE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
        width = int(header["WIDTH"][0])
        height = int(header.get("HEIGHT", ["1"])[0])
        npts = int(header.get("POINTS", [str(width * height)])[0])
        data_kind = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as exc:
        raise PointFileError(f"{path}: bad PCD header ({exc!s} missing or not a number)") from None
    if not (len(names) == len(sizes) == len(types) == len(counts)):
        raise PointFileError(f"{path}: bad PCD header (FIELDS/SIZE/TYPE/COUNT lengths differ)")
    if npts != width * height or npts < 0:
        raise PointFileError(f"{path}: bad PCD header (POINTS {npts} != WIDTH*HEIGHT)")
    for axis in "xyz":
        if axis not in names:
            raise PointFileError(f"{path}: PCD has no field {axis!r} (fields {names})")
    try:
        kinds = [_PCD_TYPES[(t, s)] for t, s in zip(types, sizes, strict=True)]
    except KeyError:
        raise PointFileError(f"{path}: bad PCD header (TYPE/SIZE {types}/{sizes})") from None
    unique = _unique_names(names)
    dtype = np.dtype(
        [(n, "<" + k, (c,)) if c > 1 else (n, "<" + k) for n, k, c in
         zip(unique, kinds, counts, strict=True)]
    )  # fmt: skip
    body = memoryview(raw)[pos:]
    if data_kind == "ascii":
        ncols = sum(counts)
        table = _ascii_table(body, ncols, 0, npts, f"{path}: bad PCD ascii data")
        if table.shape[0] < npts or (npts and table.shape[1] < ncols):
            raise PointFileError(
                f"{path}: truncated PCD ascii data ({table.shape[0]} of {npts} points)"
            )
        rec = np.empty(npts, dtype=dtype)
        col = 0
        for n, c in zip(unique, counts, strict=True):
            rec[n] = table[:, col] if c == 1 else table[:, col : col + c]
            col += c
    elif data_kind == "binary":
        need = npts * dtype.itemsize
        if len(body) < need:
            raise PointFileError(
                f"{path}: truncated PCD binary data ({len(body)} of {need} bytes)"
            )
        rec = np.frombuffer(body, dtype=dtype, count=npts)
    elif data_kind == "binary_compressed":
        if len(body) < 8:
            raise PointFileError(f"{path}: truncated PCD binary_compressed data (no sizes)")
        csize, usize = struct.unpack("<II", body[:8])
        if len(body) < 8 + csize:
            raise PointFileError(
                f"{path}: truncated PCD binary_compressed data ({len(body) - 8} of {csize} bytes)"
            )
        if usize != npts * dtype.itemsize:
            raise PointFileError(
                f"{path}: bad PCD binary_compressed data (uncompressed size {usize}, "
                f"expected {npts * dtype.itemsize})"
            )
        try:
            plain = lzf_decompress(body[8 : 8 + csize], usize)
        except ValueError as exc:
            raise PointFileError(f"{path}: corrupt PCD binary_compressed data ({exc})") from None
        # Column-major: every field's values for all points, field after field.
        rec = np.empty(npts, dtype=dtype)
        off = 0
        for n, k, c in zip(unique, kinds, counts, strict=True):
            nbytes = npts * np.dtype(k).itemsize * c
            col = np.frombuffer(plain, dtype="<" + k, count=npts * c, offset=off)
            rec[n] = col if c == 1 else col.reshape(npts, c)
            off += nbytes
    else:
        raise PointFileError(f"{path}: bad PCD header (DATA {data_kind!r})")
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    fields = {n: np.array(rec[n]) for n in unique if n not in ("x", "y", "z") and n[0] != "_"}
    return xyz, fields, f"pcd-{data_kind}"


# --------------------------------------------------------------------------------------------
# PLY
# --------------------------------------------------------------------------------------------

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def _read_ply_binary(path: Path, fmt: str) -> tuple[np.ndarray, dict[str, np.ndarray], str]:
    """A binary PLY's vertices through ``plyfile`` (memory-mapped; any elements and list
    properties around them), once our header checks passed."""
    import plyfile

    try:
        vertex = plyfile.PlyData.read(str(path))["vertex"].data
    except plyfile.PlyParseError as exc:
        problem = "truncated" if "end-of-file" in str(exc) else "bad"
        raise PointFileError(f"{path}: {problem} PLY binary data ({_first_line(exc)})") from None
    xyz = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
    fields = {n: np.array(vertex[n]).astype(vertex.dtype[n].newbyteorder("=")) for n in
              (vertex.dtype.names or ()) if n not in ("x", "y", "z")
              and vertex.dtype[n].kind != "O"}  # fmt: skip
    return xyz, fields, f"ply-{fmt.replace('_endian', '')}"


def _read_ply(path: Path, raw: bytes) -> tuple[np.ndarray, dict[str, np.ndarray], str]:
    if not raw.startswith(b"ply"):
        raise PointFileError(f"{path}: bad PLY header (does not start with 'ply')")
    end = raw.find(b"end_header")
    if end < 0:
        raise PointFileError(f"{path}: bad PLY header (no end_header)")
    body_start = raw.find(b"\n", end) + 1
    if body_start == 0:
        body_start = len(raw)
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str | None, str]]]] = []
    for line in raw[:end].decode("latin-1").splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property" and words[1] == "list":
                elements[-1][2].append((words[4], words[2], _PLY_TYPES[words[3]]))
            elif words[0] == "property":
                elements[-1][2].append((words[2], None, _PLY_TYPES[words[1]]))
        except (IndexError, KeyError, ValueError):
            raise PointFileError(f"{path}: bad PLY header line {line!r}") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise PointFileError(f"{path}: bad PLY header (format {fmt!r})")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise PointFileError(f"{path}: PLY has no vertex element")
    vi = names.index("vertex")
    _, nvert, props = elements[vi]
    pnames = [p[0] for p in props]
    for axis in "xyz":
        if axis not in pnames:
            raise PointFileError(f"{path}: PLY vertex has no property {axis!r}")
    if fmt != "ascii":
        return _read_ply_binary(path, fmt)
    if any(p[1] is not None for p in props):
        raise PointFileError(f"{path}: PLY ascii vertex with list properties is not supported")
    body = memoryview(raw)[body_start:]
    dtype = np.dtype([(n, "<" + k) for n, k in zip(_unique_names(pnames), (p[2] for p in props),
                                                    strict=True)])  # fmt: skip
    skip = sum(e[1] for e in elements[:vi])
    table = _ascii_table(body, len(props), skip, nvert, f"{path}: bad PLY ascii data")
    if table.shape[0] < nvert or (nvert and table.shape[1] < len(props)):
        raise PointFileError(
            f"{path}: truncated PLY ascii data ({table.shape[0]} of {nvert} vertices)"
        )
    rec = np.empty(nvert, dtype=dtype)
    for i, n in enumerate(dtype.names or ()):
        rec[n] = table[:, i]
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
    fields = {n: np.array(rec[n]) for n in (dtype.names or ()) if n not in ("x", "y", "z")}
    return xyz, fields, "ply-ascii"


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------


def _read_e57(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray], str]:
    """The points of every scan of an E57 file, in the file's frame, in the scans' order
    (each scan's points as the scanner stored them); the scan of each point in ``scan``."""
    import pye57

    try:
        e57 = pye57.E57(str(path))
    except Exception as exc:  # noqa: BLE001 - libE57Format raises its own types
        raise PointFileError(f"{path}: not a readable E57 file ({_first_line(exc)})") from None
    blocks: list[np.ndarray] = []
    scans: list[np.ndarray] = []
    try:
        for index in range(e57.scan_count):
            data = e57.read_scan(index, ignore_missing_fields=True, transform=True)
            xyz = np.column_stack([data["cartesianX"], data["cartesianY"], data["cartesianZ"]])
            blocks.append(xyz.astype(np.float64, copy=False))
            scans.append(np.full(xyz.shape[0], index, np.uint16))
    except Exception as exc:  # noqa: BLE001 - a damaged binary section, an unsupported layout
        raise PointFileError(f"{path}: cannot read scan {len(blocks)} of "
                             f"{e57.scan_count} ({_first_line(exc)})") from None
    finally:
        e57.close()
    if not blocks:
        raise PointFileError(f"{path}: no scan in the E57 file")
    return np.concatenate(blocks), {"scan": np.concatenate(scans)}, "e57"


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]


def read_point_file(path: str | os.PathLike[str], units: str = "mm") -> PointFileData:
    """Read a point file into metres.

    Parameters
    ----------
    path : path-like
        ``.xyz .txt .csv .asc`` (x y z: the first three numbers of each line; separators space,
        tab, comma or semicolon; extra columns ignored; lines that are not numbers skipped and
        counted), ``.pcd`` (ascii, binary, binary_compressed; any fields, organised or not) or
        ``.ply`` (ascii, binary little/big endian; the vertex element's x y z) or ``.e57``
        (ASTM E2807, through ``pye57``: every scan, cartesian or spherical, moved by its pose
        into the file's common frame, invalid points left out; metres by the standard).
    units : {"auto", "mm", "m", "um", "in"}
        The unit the file's coordinates are in. ``"auto"``: millimetres or metres, whichever
        makes the points the size of a scanned part (:func:`choose_units`), said in the
        warnings. A given unit that makes them implausibly small or large is warned about too.

    Returns
    -------
    PointFileData
        ``points`` (N, 3) float64 metres, finite only (NaN/Inf rows counted in ``nonfinite``
        and dropped with a warning).

    Raises
    ------
    PointFileError
        Unknown extension, missing/unreadable file, bad header, truncated binary data, or no
        finite point at all; the one-line message names the file and the problem.
    """
    scale = 1.0 if units == "auto" else _unit_scale(units)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise PointFileError(f"{path}: unknown point-file extension {path.suffix!r} "
                             f"(expected one of {' '.join(SUFFIXES)})")  # fmt: skip
    try:
        if suffix in TEXT_SUFFIXES:
            xyz, skipped = _read_text(path)
            fields: dict[str, np.ndarray] = {}
            kind = suffix[1:]
        elif suffix == ".e57":
            skipped = 0
            xyz, fields, kind = _read_e57(path)
        else:
            raw = path.read_bytes()
            skipped = 0
            reader = _read_pcd if suffix == ".pcd" else _read_ply
            xyz, fields, kind = reader(path, raw)
    except OSError as exc:
        raise PointFileError(f"{path}: cannot read ({exc.strerror or exc})") from None
    warnings: list[str] = []
    if skipped:
        warnings.append(f"{path.name}: skipped {skipped} line(s) that are not x y z numbers")
    finite = np.isfinite(xyz).all(axis=1)
    nonfinite = int(xyz.shape[0] - np.count_nonzero(finite))
    if nonfinite:
        warnings.append(f"{path.name}: dropped {nonfinite} point(s) with NaN/Inf coordinates")
        xyz = xyz[finite]
        fields = {k: v[finite] for k, v in fields.items()}
    if xyz.shape[0] == 0:
        raise PointFileError(f"{path}: no points (skipped {skipped} line(s), {nonfinite} "
                             f"non-finite)")  # fmt: skip
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    extent = robust_extent(xyz)
    if units == "auto":
        units, said = choose_units(extent, suffix)
        warnings.append(said)
        scale = UNIT_SCALE[units]
    elif xyz.shape[0] >= _PLAUSIBLE_MIN_POINTS and extent > 0:
        lo, hi = PLAUSIBLE_EXTENT_M
        if not lo <= extent * scale <= hi:
            warnings.append(
                f"units: in {_UNIT_WORDS[units]} the points of {path.name} span "
                f"{_size(extent * scale)}, not the size of a scanned part: check --units "
                f"(auto would read them as {_UNIT_WORDS[choose_units(extent, suffix)[0]]})")
    if scale != 1.0:
        xyz *= scale  # in place: xyz is ours (parsed or stacked), one pass less over 10 M rows
    return PointFileData(xyz, skipped, nonfinite, warnings, fields, kind, units)


def _format_text(values: np.ndarray, sep: str) -> bytes:
    """Fast text rows: one %-format over a block instead of np.savetxt's per-row Python loop."""
    ncol = values.shape[1]
    row = sep.join(["%.10g"] * ncol) + "\n"
    out = []
    for start in range(0, values.shape[0], 500_000):
        part = values[start : start + 500_000]
        out.append(((row * part.shape[0]) % tuple(part.ravel().tolist())).encode("ascii"))
    return b"".join(out)


def write_point_file(
    path: str | os.PathLike[str],
    points: np.ndarray,
    units: str = "mm",
    *,
    encoding: str = "binary",
    precision: str = "f4",
    fields: dict[str, np.ndarray] | None = None,
) -> Path:
    """Write points (metres) to a point file in ``units``.

    Parameters
    ----------
    path : path-like
        ``.xyz .txt .asc`` (space separated), ``.csv`` (comma separated), ``.pcd``, ``.ply``
        or ``.e57`` (one cartesian scan, or one a value of ``fields["scan"]``; E57 is metres
        by the standard, whatever ``units`` says).
    points : (N, 3) array_like
        Metres.
    units : {"mm", "m", "um", "in"}
        Unit of the written coordinates.
    encoding : str
        PCD: ``"ascii"``, ``"binary"`` or ``"binary_compressed"`` (LZF literal runs: valid for
        any LZF reader, not smaller). PLY: ``"ascii"``, ``"binary"`` (little endian) or
        ``"binary_big_endian"``. Ignored for text formats.
    precision : {"f4", "f8"}
        Coordinate type of PCD and PLY files.
    fields : dict of str to (N,) array, optional
        Extra scalar per-point columns (written after x y z; float, int or uint arrays).

    Returns
    -------
    Path
        The written path.
    """
    scale = 1.0 if units == "auto" else _unit_scale(units)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise ValueError(f"path extension must be one of {SUFFIXES}, got {path.suffix!r}")
    if precision not in ("f4", "f8"):
        raise ValueError(f"precision must be 'f4' or 'f8', got {precision!r}")
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    pts = pts / scale
    extra = {k: np.asarray(v).reshape(-1) for k, v in (fields or {}).items()}
    for k, v in extra.items():
        if v.shape[0] != pts.shape[0]:
            raise ValueError(f"fields[{k!r}] must have {pts.shape[0]} values, got {v.shape[0]}")
    n = pts.shape[0]
    if suffix == ".e57":
        _write_e57(path, pts * scale, extra)  # metres, as the standard has it
        return path
    if suffix in TEXT_SUFFIXES:
        table = np.column_stack([pts] + [v.astype(np.float64) for v in extra.values()])
        path.write_bytes(_format_text(table, "," if suffix == ".csv" else " "))
        return path
    cols = [("x", precision), ("y", precision), ("z", precision)]
    cols += [(k, v.dtype.str[1:]) for k, v in extra.items()]
    big = suffix == ".ply" and encoding == "binary_big_endian"
    rec = np.empty(n, dtype=[(k, (">" if big else "<") + t) for k, t in cols])
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    for k, v in extra.items():
        rec[k] = v
    if suffix == ".pcd":
        if encoding not in ("ascii", "binary", "binary_compressed"):
            raise ValueError(f"encoding for .pcd must be ascii/binary/binary_compressed, "
                             f"got {encoding!r}")  # fmt: skip
        kinds = [np.dtype(t) for _, t in cols]
        letter = {"f": "F", "u": "U", "i": "I"}
        header = (
            "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
            f"FIELDS {' '.join(k for k, _ in cols)}\n"
            f"SIZE {' '.join(str(d.itemsize) for d in kinds)}\n"
            f"TYPE {' '.join(letter[d.kind] for d in kinds)}\n"
            f"COUNT {' '.join('1' for _ in cols)}\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {encoding}\n"
        ).encode("ascii")
        if encoding == "ascii":
            body = _format_text(np.column_stack([rec[k].astype(np.float64) for k, _ in cols]),
                                " ")  # fmt: skip
        elif encoding == "binary":
            body = rec.tobytes()
        else:
            plain = b"".join(np.ascontiguousarray(rec[k]).tobytes() for k, _ in cols)
            packed = lzf_compress(plain)
            body = struct.pack("<II", len(packed), len(plain)) + packed
        path.write_bytes(header + body)
        return path
    if encoding not in ("ascii", "binary", "binary_big_endian"):
        raise ValueError(f"encoding for .ply must be ascii/binary/binary_big_endian, "
                         f"got {encoding!r}")  # fmt: skip
    plytype = {v: k for k, v in _PLY_TYPES.items() if not k[-1].isdigit()}
    fmt = {"ascii": "ascii", "binary": "binary_little_endian"}.get(encoding, encoding)
    header = f"ply\nformat {fmt} 1.0\ncomment damage_inspection units {units}\n"
    header += f"element vertex {n}\n"
    header += "".join(f"property {plytype[np.dtype(t).str[1:]]} {k}\n" for k, t in cols)
    header += "end_header\n"
    if encoding == "ascii":
        body = _format_text(np.column_stack([rec[k].astype(np.float64) for k, _ in cols]), " ")
    else:
        body = rec.tobytes()
    path.write_bytes(header.encode("ascii") + body)
    return path


# --------------------------------------------------------------------------------------------
# lines for `convert`
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LineCuts:
    """Where a point file's points were cut into laser lines (:func:`cut_into_lines`).

    Attributes
    ----------
    starts : (L,) int64
        Index of each line's first point (the first at 0); empty for no points.
    scan_order : bool
        The points run along laser lines in file order, so that each piece is a real line
        (per-line cleaning applies). False: the pieces are file-order chunks of a cloud with no
        line structure (shuffled, sorted or voxelised exports).
    """

    starts: np.ndarray
    scan_order: bool


def cut_into_lines(
    points: np.ndarray,
    max_points: int = MAX_LINE_POINTS,
    jump_factor: float = 8.0,
    order_ratio: float = 0.1,
    return_window: int = RETURN_WINDOW,
) -> LineCuts:
    """Cut a point file's points into plausible laser lines, keeping file order.

    A point file has no line structure. The rule:

    1. Consecutive spacing ``d[i] = |p[i+1] - p[i]|``. The points are taken to be in scan order
       when ``median(d) < order_ratio * median(|p[i] - p[i + N//2]|)`` (neighbours in the file
       are much closer than points half a file apart; a shuffled file has both about equal).
    2. In scan order a line ends where ``d[i] > jump_factor * median(d)`` (the jump from the end
       of one laser line to the start of the next, or across a gap) and the points do not come
       back: a jump off the surface and back within ``return_window`` points (a ghost return
       along the ray, a run of them, a spike) stays inside its line, so that the per-line
       cleaning sees it among its neighbours. "Back" is within ``jump_factor`` median steps,
       plus two steps a point skipped, of the last point before the jump, and ahead of it
       along the line (the next line of a sweep comes from behind).
    3. Otherwise (or in addition, for long pieces) the points are cut in file order into
       pieces of at most ``max_points`` points, of equal size within each piece.

    Parameters
    ----------
    points : (N, 3) array_like
        Points in any unit.
    max_points : int
        Longest line, >= 1 (7,520: the RS4 scanner's points per line).
    jump_factor : float
        > 1; spacing jump, in median spacings, that ends a line.
    order_ratio : float
        In (0, 1]; see rule 1.
    return_window : int
        >= 0; longest run off the surface, in points, kept inside its line (rule 2).

    Returns
    -------
    LineCuts
    """
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    if not jump_factor > 1.0:
        raise ValueError(f"jump_factor must be > 1, got {jump_factor}")
    if not 0.0 < order_ratio <= 1.0:
        raise ValueError(f"order_ratio must be in (0, 1], got {order_ratio}")
    if return_window < 0:
        raise ValueError(f"return_window must be >= 0, got {return_window}")
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    n = pts.shape[0]
    if n == 0:
        return LineCuts(np.zeros(0, dtype=np.int64), False)
    cuts = [0, n]
    scan_order = False
    if n >= 4:
        d = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        far = np.linalg.norm(pts[: n - n // 2] - pts[n // 2 :], axis=1)
        step = float(np.median(d))
        if step < order_ratio * float(np.median(far)):
            scan_order = True
            step = max(step, np.finfo(float).tiny)
            jumps = np.flatnonzero(d > jump_factor * step) + 1
            jumps = jumps[~_comes_back(pts, jumps, step * jump_factor, step, return_window)]
            cuts = [0, *jumps.tolist(), n]
    bounds: list[int] = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        pieces = -(-(b - a) // max_points)
        bounds.extend(np.linspace(a, b, pieces + 1).round().astype(int)[:-1].tolist())
    return LineCuts(np.asarray(bounds, dtype=np.int64), scan_order)


def _comes_back(pts: np.ndarray, jumps: np.ndarray, reach: float, step: float,
                window: int) -> np.ndarray:
    """For each jump into point ``j``, whether the line comes back: some point ``j + k``
    (``1 <= k <= window``) within ``reach + 2 * step * k`` of point ``j - 1`` and not behind
    it along the line's direction there. A new laser line of a sweep approaches the end of the
    last one from behind (the lines are parallel); a line that went off the surface and back
    goes on ahead. The jump back to the surface that ends such a run is no line end either."""
    back = np.zeros(jumps.size, dtype=bool)
    if jumps.size == 0 or window == 0:
        return back
    n = pts.shape[0]
    offsets = np.arange(1, window + 1)
    rows = np.minimum(jumps[:, None] + offsets[None, :], n - 1)
    last = pts[jumps - 1].astype(np.float64)
    direction = last - pts[np.maximum(jumps - 4, 0)].astype(np.float64)
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), np.finfo(float).tiny)
    delta = pts[rows].astype(np.float64) - last[:, None, :]
    gap = np.linalg.norm(delta, axis=2)
    ahead = np.einsum("ckd,cd->ck", delta, direction)
    near = (gap <= reach + 2.0 * step * offsets[None, :]) & (ahead >= 0.0)
    near &= (jumps[:, None] + offsets[None, :]) < n
    back = near.any(axis=1)
    returned_at = np.where(back, jumps + 1 + np.argmax(near, axis=1), -1)
    # A jump at or before the return of an earlier run off the surface is that run's way back.
    reach_so_far = np.maximum.accumulate(np.concatenate([[-1], returned_at[:-1]]))
    return back | (jumps <= reach_so_far)


def group_into_lines(
    points: np.ndarray,
    max_points: int = MAX_LINE_POINTS,
    jump_factor: float = 8.0,
    order_ratio: float = 0.1,
) -> list[np.ndarray]:
    """:func:`cut_into_lines` as views into ``points``, covering every point once, in order;
    empty list for no points."""
    pts = np.asarray(points)
    starts = cut_into_lines(pts, max_points, jump_factor, order_ratio).starts
    bounds = np.append(starts, pts.shape[0]).tolist()
    return [pts[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def _write_e57(path: Path, pts: np.ndarray, extra: dict[str, np.ndarray]) -> None:
    """One cartesian scan per value of ``extra["scan"]`` (one scan without it), no pose."""
    import pye57

    scan_of = extra.get("scan")
    groups = [np.arange(pts.shape[0])] if scan_of is None else \
        [np.flatnonzero(scan_of == v) for v in np.unique(scan_of)]
    path.unlink(missing_ok=True)
    e57 = pye57.E57(str(path), mode="w")
    try:
        for rows in groups:
            e57.write_scan_raw({"cartesianX": pts[rows, 0], "cartesianY": pts[rows, 1],
                                "cartesianZ": pts[rows, 2]})
    finally:
        e57.close()

"""Point files, read and written in any unit: ``.xyz .txt .csv .asc .pcd .ply .e57`` (ROS-free).

Readers return metres whatever the file's unit (``units`` names the file's unit; ``"auto"``
decides it from the points' size, :func:`choose_units`); NaN/Inf rows are dropped and counted,
a unit that makes the points implausibly small or large is warned about. Each format's reader
and writer is a module of :mod:`damage_inspection.io.formats`; :mod:`line_cuts` cuts a point
file's points into plausible laser lines (re-exported here).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from damage_inspection.io.formats import PointFileError
from damage_inspection.io.formats.e57 import read_e57, write_e57
from damage_inspection.io.formats.pcd import read_pcd, write_pcd
from damage_inspection.io.formats.ply import read_ply, write_ply
from damage_inspection.io.formats.text import format_text, read_text
from damage_inspection.io.line_cuts import (
    MAX_LINE_POINTS,
    RETURN_WINDOW,
    LineCuts,
    cut_into_lines,
    group_into_lines,
)

__all__ = [
    "MAX_LINE_POINTS",
    "RETURN_WINDOW",
    "SUFFIXES",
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
            xyz, skipped = read_text(path)
            fields: dict[str, np.ndarray] = {}
            kind = suffix[1:]
        elif suffix == ".e57":
            skipped = 0
            xyz, fields, kind = read_e57(path)
        else:
            raw = path.read_bytes()
            skipped = 0
            reader = read_pcd if suffix == ".pcd" else read_ply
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
        PCD: ``"ascii"``, ``"binary"`` or ``"binary_compressed"`` (LZF by liblzf). PLY:
        ``"ascii"``, ``"binary"`` (little endian) or ``"binary_big_endian"``. Ignored for text
        formats.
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
        write_e57(path, pts * scale, extra)  # metres, as the standard has it
        return path
    if suffix in TEXT_SUFFIXES:
        table = np.column_stack([pts] + [v.astype(np.float64) for v in extra.values()])
        path.write_bytes(format_text(table, "," if suffix == ".csv" else " "))
        return path
    cols = [("x", precision), ("y", precision), ("z", precision)]
    cols += [(k, v.dtype.str[1:]) for k, v in extra.items()]
    big = suffix == ".ply" and encoding == "binary_big_endian"
    rec = np.empty(n, dtype=[(k, (">" if big else "<") + t) for k, t in cols])
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    for k, v in extra.items():
        rec[k] = v
    if suffix == ".pcd":
        write_pcd(path, rec, encoding)
    else:
        write_ply(path, rec, encoding, units)
    return path



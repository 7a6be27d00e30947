"""PLY files: ascii (our header check and text tokenizer) and binary (``plyfile``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from damage_inspection.io.formats import PointFileError, first_line, unique_names
from damage_inspection.io.formats.text import ascii_table, format_text

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def read_ply_binary(path: Path, fmt: str) -> tuple[np.ndarray, dict[str, np.ndarray], str]:
    """A binary PLY's vertices through ``plyfile`` (memory-mapped; any elements and list
    properties around them), once our header checks passed."""
    import plyfile

    try:
        vertex = plyfile.PlyData.read(str(path))["vertex"].data
    except plyfile.PlyParseError as exc:
        problem = "truncated" if "end-of-file" in str(exc) else "bad"
        raise PointFileError(f"{path}: {problem} PLY binary data ({first_line(exc)})") from None
    xyz = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
    fields = {n: np.array(vertex[n]).astype(vertex.dtype[n].newbyteorder("=")) for n in
              (vertex.dtype.names or ()) if n not in ("x", "y", "z")
              and vertex.dtype[n].kind != "O"}  # fmt: skip
    return xyz, fields, f"ply-{fmt.replace('_endian', '')}"


def read_ply(path: Path, raw: bytes) -> tuple[np.ndarray, dict[str, np.ndarray], str]:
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
        return read_ply_binary(path, fmt)
    if any(p[1] is not None for p in props):
        raise PointFileError(f"{path}: PLY ascii vertex with list properties is not supported")
    body = memoryview(raw)[body_start:]
    dtype = np.dtype([(n, "<" + k) for n, k in zip(unique_names(pnames), (p[2] for p in props),
                                                    strict=True)])  # fmt: skip
    skip = sum(e[1] for e in elements[:vi])
    table = ascii_table(body, len(props), skip, nvert, f"{path}: bad PLY ascii data")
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


def write_ply(path: Path, rec: np.ndarray, encoding: str, units: str) -> None:
    """Write the structured points ``rec`` (x y z and extra scalar fields, in the byte order
    of ``encoding``: ascii, binary little endian, binary_big_endian) as a PLY file, with a
    ``comment damage_inspection units`` line."""
    cols = [(k, rec.dtype[k].str[1:]) for k in rec.dtype.names or ()]
    n = rec.shape[0]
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
        body = format_text(np.column_stack([rec[k].astype(np.float64) for k, _ in cols]), " ")
    else:
        body = rec.tobytes()
    path.write_bytes(header.encode("ascii") + body)

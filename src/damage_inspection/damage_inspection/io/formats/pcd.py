"""PCD files (PCL's format): ascii, binary and binary_compressed (LZF by liblzf)."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from damage_inspection.io.formats import PointFileError, unique_names
from damage_inspection.io.formats.text import ascii_table, format_text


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


_PCD_TYPES = {
    ("F", 4): "f4", ("F", 8): "f8",
    ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8",
    ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
}  # fmt: skip


def read_pcd(path: Path, raw: bytes) -> tuple[np.ndarray, dict[str, np.ndarray], str]:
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
    unique = unique_names(names)
    dtype = np.dtype(
        [(n, "<" + k, (c,)) if c > 1 else (n, "<" + k) for n, k, c in
         zip(unique, kinds, counts, strict=True)]
    )  # fmt: skip
    body = memoryview(raw)[pos:]
    if data_kind == "ascii":
        ncols = sum(counts)
        table = ascii_table(body, ncols, 0, npts, f"{path}: bad PCD ascii data")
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


def write_pcd(path: Path, rec: np.ndarray, encoding: str) -> None:
    """Write the structured points ``rec`` (x y z and extra scalar fields, little endian) as
    a PCD file of ``encoding`` (ascii, binary, binary_compressed)."""
    cols = [(k, rec.dtype[k].str[1:]) for k in rec.dtype.names or ()]
    n = rec.shape[0]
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
        body = format_text(np.column_stack([rec[k].astype(np.float64) for k, _ in cols]),
                            " ")  # fmt: skip
    elif encoding == "binary":
        body = rec.tobytes()
    else:
        plain = b"".join(np.ascontiguousarray(rec[k]).tobytes() for k, _ in cols)
        packed = lzf_compress(plain)
        body = struct.pack("<II", len(packed), len(plain)) + packed
    path.write_bytes(header + body)

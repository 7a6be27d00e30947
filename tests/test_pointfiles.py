"""Tests of damage_inspection.io.pointfiles: readers, writers, junk handling, errors, lines."""

from __future__ import annotations

import base64
from pathlib import Path

import numpy as np
import pytest

from damage_inspection.io.formats import text as text_format
from damage_inspection.io.formats.pcd import lzf_decompress
from damage_inspection.io.pointfiles import (
    RETURN_WINDOW,
    PointFileError,
    cut_into_lines,
    group_into_lines,
    read_point_file,
    write_point_file,
)

# A binary_compressed PCD written by Open3D 0.20 (real LZF with back-references): 80 points,
# coordinates on a 0.1 grid, the last 20 repeating the first 20.
OPEN3D_PCD = base64.b64decode(
    "".join(
        [
            "IyAuUENEIHYwLjcgLSBQb2ludCBDbG91ZCBEYXRhIGZpbGUgZm9ybWF0ClZFUlNJT04gMC43CkZJRUxEUyB4IHkg",
            "egpTSVpFIDQgNCA0ClRZUEUgRiBGIEYKQ09VTlQgMSAxIDEKV0lEVEggODAKSEVJR0hUIDEKVklFV1BPSU5UIDAg",
            "MCAwIDEgMCAwIDAKUE9JTlRTIDgwCkRBVEEgYmluYXJ5X2NvbXByZXNzZWQKwAIAAMADAAASMzOjQWZmtsCamaHB",
            "zcwEQjMzMyALAHkgAwQZQQAAeCAbEOa/zcwswGZmDsGamblAZmbiIAcAhSArGIzAAAAAvzMz8z/NzBTBZmYGwDMz",
            "x8EzM4MgAwjzQDMz40AAAKAgNwB+IEcAKCAvAGwgLwDwIBMAYCADBADBAADAIGMAuUALBIDNzAxAIG8gKwCmIEsA",
            "DCATBHBBMzPDIE8EO0HNzBwgOwDMIHcE9kDNzOwgVwDzIHMA0yAvAJlgAwIzM7NANyAHAFMgHwB0IJsA+SA3AFMg",
            "awXAvwAAiEEgJwDAIL8gRwCAIIcAACBX4EXvIJsgywCQIHMAE0ADIKcA1iDXAJkgwwAAIIMAsCCTAKwgpwAZIBMA",
            "OSCnBGY/MzMjIIMAMyAXACwgqwBhIJ8AMSADALkgIwD5IKcA3CAHBBk/ZmaiIBsAOSAnAFMgTwA+IAtAJwCJIGcA",
            "8CA3AMwgZwBbIM8ATCBfAEggGwBBYAsCMzMDIAcAjCDzAMwgNwCjIBcAqSETACtA8yA3AKQgGwDMIHsAWyBrAAEh",
            "qwBGIDsA4CBvAMQgKwA7IB8ACCAXAJkgHwCTIKcAmSAbQA8AASAbAKcgKwCmII8AJiALADMgFwCwIDPgRe8CZmaG",
            "INMADCC/AAsghwBgIH8AKSC7ABkgZwFMPiDHIBcAmyDDACAgvwAMIosA1kEfICcA4CAHAZk+QQ9Cd0E/IX8gRwCc",
            "IBcAGSA/ABEhlwCsIocAwyCzAGAgFwFMviBnID8ANiBLAAAgHwBpIB8ADCA7AIogIwDzIDMAOSAjAPwgcwCsIbcA",
            "cCELAFkhqwC2IGcAUCAnAMwgZwAAIBsAjCCDACwgEwBwIEMAkCAPABQgCwAgICcAVkAjAD0ihyK7AIwhQwADIFMA",
            "gyAfAMwgVwAJIHMABiA3QXsAsyNHAKwgD+BD7wGcQA==",
        ]
    )
)

FORMATS = [
    (".xyz", "binary"), (".txt", "binary"), (".csv", "binary"), (".asc", "binary"),
    (".pcd", "ascii"), (".pcd", "binary"), (".pcd", "binary_compressed"),
    (".ply", "ascii"), (".ply", "binary"), (".ply", "binary_big_endian"),
]  # fmt: skip


@pytest.fixture(params=["loadtxt", "pandas"])
def text_parser(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Run a test with text parsed by numpy's loadtxt (small text) and by pandas (big text)."""
    monkeypatch.setattr(text_format, "FAST_TEXT_MIN_BYTES",
                        0 if request.param == "pandas" else 1 << 62)
    return request.param


@pytest.mark.parametrize(("suffix", "encoding"), FORMATS)
@pytest.mark.parametrize("n", [1, 7, 5000])
def test_round_trip_every_format(
    tmp_path: Path, suffix: str, encoding: str, n: int, text_parser: str
) -> None:
    rng = np.random.default_rng(n)
    pts = rng.uniform(-0.05, 0.05, size=(n, 3))
    intensity = rng.uniform(0, 1000, size=n).astype(np.float32)
    path = write_point_file(tmp_path / f"a{suffix}", pts, encoding=encoding,
                            fields={"intensity": intensity})  # fmt: skip
    data = read_point_file(path)
    assert data.points.shape == (n, 3)
    assert data.points.dtype == np.float64
    # f4 in mm: 1e-7 relative of <= 50 mm; text: 10 significant digits.
    np.testing.assert_allclose(data.points, pts, atol=1e-8, rtol=0)
    assert data.skipped_lines == 0 and data.nonfinite == 0 and data.warnings == []
    if suffix in (".pcd", ".ply"):
        np.testing.assert_allclose(data.fields["intensity"], intensity, rtol=1e-6)


@pytest.mark.parametrize(("units", "scale"), [("mm", 1e-3), ("m", 1.0), ("um", 1e-6),
                                               ("in", 0.0254)])  # fmt: skip
def test_units_convert_to_metres(tmp_path: Path, units: str, scale: float) -> None:
    path = tmp_path / "u.xyz"
    path.write_text("1 2 3\n-4.5 0 10\n")
    data = read_point_file(path, units=units)
    np.testing.assert_allclose(data.points, np.array([[1, 2, 3], [-4.5, 0, 10]]) * scale)
    pts = np.array([[0.001, 0.002, 0.003]])
    write_point_file(tmp_path / "w.xyz", pts, units=units)
    np.testing.assert_allclose(read_point_file(tmp_path / "w.xyz", units=units).points, pts)


def test_bad_units_is_value_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="units"):
        read_point_file(tmp_path / "x.xyz", units="cm")


JUNK_TEXT = (
    "Exported by SCANNER 3.1, units: mm\r\n"
    "X;Y;Z\r\n"
    "3\r\n"  # point count line of .pts-style exports
    "1 2 3\r\n"
    "  4\t5\t6  \r\n"
    "# comment\r\n"
    "\r\n"
    "7,8,9,0.5,label\r\n"
    "nan 1 2\r\n"
    "1 inf 2\r\n"
    "10 11\r\n"
    "END OF DATA\r\n"
    "1e1 -2E-1 +3.5"  # no final newline
)


def test_text_junk_lines_skipped_and_counted(tmp_path: Path, text_parser: str) -> None:
    path = tmp_path / "junk.txt"
    path.write_bytes(JUNK_TEXT.encode("latin-1"))
    data = read_point_file(path, units="m")
    np.testing.assert_array_equal(
        data.points, [[1, 2, 3], [4, 5, 6], [7, 8, 9], [10, -0.2, 3.5]]
    )
    # header, X;Y;Z, "3", "# comment", "10 11", "END OF DATA"
    assert data.skipped_lines == 6
    assert data.nonfinite == 2
    assert len(data.warnings) == 2
    assert "6 line(s)" in data.warnings[0] and "2 point(s)" in data.warnings[1]


@pytest.mark.parametrize("block", [7, 64, 1000, 1 << 20])
def test_text_block_boundaries_do_not_change_result(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, block: int
) -> None:
    rng = np.random.default_rng(5)
    pts = np.round(rng.normal(size=(300, 3)), 4)
    lines = [" ".join(f"{v:.4f}" for v in p) for p in pts]
    lines.insert(0, "header x y z")
    lines.insert(150, "garbage line")
    lines.insert(200, "1.2.3 4 5")  # numeric characters, not a number: slow fallback
    path = tmp_path / "b.xyz"
    path.write_text("\n".join(lines))
    monkeypatch.setattr(text_format, "TEXT_BLOCK_BYTES", block)
    data = read_point_file(path, units="m")
    np.testing.assert_allclose(data.points, pts, atol=1e-12)
    assert data.skipped_lines == 3


def test_text_old_mac_line_ends(tmp_path: Path) -> None:
    path = tmp_path / "mac.asc"
    path.write_bytes(b"x y z\r1 2 3\r4 5 6\r")
    data = read_point_file(path, units="m")
    np.testing.assert_array_equal(data.points, [[1, 2, 3], [4, 5, 6]])
    assert data.skipped_lines == 1


def test_text_decimal_comma_with_semicolons(tmp_path: Path) -> None:
    path = tmp_path / "eu.csv"
    path.write_text("x;y;z\n1,5;2,25;-3\n4;5;6,75\n")
    data = read_point_file(path, units="m")
    np.testing.assert_array_equal(data.points, [[1.5, 2.25, -3], [4, 5, 6.75]])
    assert data.skipped_lines == 1


def test_text_fast_path_matches_loadtxt(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    pts = rng.normal(size=(200_000, 3)) * 30
    path = tmp_path / "big.xyz"
    np.savetxt(path, np.column_stack([pts, rng.uniform(size=200_000)]), fmt="%.6f")
    data = read_point_file(path, units="mm")
    expected = np.loadtxt(path, usecols=(0, 1, 2)) * 1e-3
    np.testing.assert_array_equal(data.points, expected)


@pytest.mark.parametrize(
    ("name", "content", "problem"),
    [
        ("empty.xyz", b"", "no points"),
        ("junk.xyz", b"hello\nworld\n", "no points"),
        ("nan.xyz", b"nan nan nan\n", "no points"),
        ("x.stl", b"solid", "unknown point-file extension"),
        ("trunc.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
         b"WIDTH 10\nHEIGHT 1\nPOINTS 10\nDATA binary\n" + b"\0" * 100, "truncated"),
        ("hdr.pcd", b"VERSION 0.7\nFIELDS x y z\nWIDTH 2\nDATA ascii\n1 2 3\n", "bad PCD header"),
        ("noz.pcd", b"FIELDS x y\nSIZE 4 4\nTYPE F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2\n",
         "no field 'z'"),
        ("nodata.pcd", b"FIELDS x y z\n", "no DATA line"),
        ("kind.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nDATA zip\n", "DATA 'zip'"),
        ("asc.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 3\nDATA ascii\n1 2 3\n",
         "truncated"),
        ("trunc.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 5\n"
         b"property float x\nproperty float y\nproperty float z\nend_header\n" + b"\0" * 59,
         "truncated PLY binary"),
        ("magic.ply", b"PLY\nformat ascii 1.0\nend_header\n", "does not start with 'ply'"),
        ("fmt.ply", b"ply\nformat binary 1.0\nelement vertex 1\nproperty float x\nend_header\n",
         "format 'binary'"),
        ("novert.ply", b"ply\nformat ascii 1.0\nelement face 1\nend_header\n", "no vertex"),
        ("noend.ply", b"ply\nformat ascii 1.0\n", "no end_header"),
    ],
)
def test_bad_files_raise_one_line_error_naming_file(
    tmp_path: Path, name: str, content: bytes, problem: str
) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(PointFileError) as info:
        read_point_file(path)
    message = str(info.value)
    assert isinstance(info.value, ValueError)
    assert name in message and problem in message and "\n" not in message


def test_missing_file_is_point_file_error(tmp_path: Path) -> None:
    with pytest.raises(PointFileError, match="cannot read"):
        read_point_file(tmp_path / "absent.xyz")


@pytest.mark.parametrize("cut", [0, 4, 9, 100, -1])
def test_truncated_or_corrupt_compressed_pcd(tmp_path: Path, cut: int) -> None:
    path = tmp_path / "c.pcd"
    raw = OPEN3D_PCD
    header_end = raw.index(b"binary_compressed\n") + len(b"binary_compressed\n")
    path.write_bytes(raw[: header_end + cut] if cut >= 0 else raw[:-1])
    with pytest.raises(PointFileError, match="truncated|corrupt"):
        read_point_file(path)


def test_open3d_compressed_pcd_decodes() -> None:
    header_end = OPEN3D_PCD.index(b"binary_compressed\n") + len(b"binary_compressed\n")
    body = OPEN3D_PCD[header_end:]
    csize, usize = np.frombuffer(body[:8], dtype="<u4")
    plain = lzf_decompress(body[8 : 8 + csize], int(usize))
    assert len(plain) == 80 * 12


def test_open3d_compressed_pcd_points(tmp_path: Path) -> None:
    path = tmp_path / "o3d.pcd"
    path.write_bytes(OPEN3D_PCD)
    data = read_point_file(path, units="m")
    assert data.points.shape == (80, 3)
    assert data.source_format == "pcd-binary_compressed"
    np.testing.assert_allclose(data.points[:3], [[20.4, -25.6, 4.2], [-5.7, -4.5, -2.2],
                                                  [-20.2, -2.3, -8.7]], atol=1e-5)  # fmt: skip
    np.testing.assert_array_equal(data.points[60:], data.points[:20])
    np.testing.assert_allclose(data.points * 10, np.round(data.points * 10), atol=1e-4)


def test_lzf_overlapping_and_long_back_references() -> None:
    # "ab", then 6 bytes from distance 2 (overlapping), then 20 bytes from distance 8 (long).
    stream = bytes([1]) + b"ab" + bytes([4 << 5, 1]) + bytes([7 << 5, 20 - 9, 7])
    assert lzf_decompress(stream, 28) == b"ab" * 14
    with pytest.raises(ValueError, match="expected"):
        lzf_decompress(stream, 27)
    with pytest.raises(ValueError, match="corrupt"):  # a back-reference before the start
        lzf_decompress(bytes([1 << 5, 5]), 3)
    with pytest.raises(ValueError, match="corrupt"):  # a literal run past the end
        lzf_decompress(bytes([5]) + b"ab", 6)
    with pytest.raises(ValueError, match="expected 40"):  # a stream that ends short
        lzf_decompress(stream, 40)


def test_pcd_organised_padding_multicount_and_nan(tmp_path: Path) -> None:
    # 2 x 2 organised cloud: x y z F8, a "_" pad, normal F4 x 3, one NaN point.
    dtype = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("_", "u1", (4,)),
                      ("normal", "<f4", (3,))])  # fmt: skip
    rec = np.zeros(4, dtype=dtype)
    rec["x"] = [1, 2, np.nan, 4]
    rec["y"] = [5, 6, 7, 8]
    rec["z"] = [9, 10, 11, 12]
    rec["normal"] = np.arange(12).reshape(4, 3)
    header = (b"VERSION 0.7\nFIELDS x y z _ normal\nSIZE 8 8 8 1 4\nTYPE F F F U F\n"
              b"COUNT 1 1 1 4 3\nWIDTH 2\nHEIGHT 2\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4\n"
              b"DATA binary\n")  # fmt: skip
    path = tmp_path / "org.pcd"
    path.write_bytes(header + rec.tobytes())
    data = read_point_file(path, units="m")
    np.testing.assert_array_equal(data.points, [[1, 5, 9], [2, 6, 10], [4, 8, 12]])
    assert data.nonfinite == 1
    np.testing.assert_array_equal(data.fields["normal"], np.arange(12).reshape(4, 3)[[0, 1, 3]])
    assert "_" not in data.fields


def test_ply_with_face_element_after_vertex_and_extra_properties(tmp_path: Path) -> None:
    text = (
        "ply\nformat ascii 1.0\ncomment made by hand\nelement vertex 3\nproperty double x\n"
        "property uchar red\nproperty double y\nproperty double z\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n"
        "1 255 2 3\n4 0 5 6\n7 10 8 9\n3 0 1 2\n"
    )
    path = tmp_path / "f.ply"
    path.write_text(text)
    data = read_point_file(path, units="m")
    np.testing.assert_array_equal(data.points, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    np.testing.assert_array_equal(data.fields["red"], [255, 0, 10])


def test_ply_binary_list_properties_and_list_element_before_vertex(tmp_path: Path) -> None:
    # A mesh PLY as some tools write it: faces (a list property) first, then the vertices with
    # a list property of their own; plyfile decodes the rows around the vertices.
    header = (b"ply\nformat binary_little_endian 1.0\nelement face 2\n"
              b"property list uchar int vertex_indices\nelement vertex 3\nproperty float x\n"
              b"property float y\nproperty float z\nproperty list uchar float tags\n"
              b"end_header\n")  # fmt: skip
    faces = b"".join(bytes([3]) + np.array(ix, "<i4").tobytes() for ix in ([0, 1, 2], [2, 1, 0]))
    verts = b"".join(np.array(v, "<f4").tobytes() + bytes([k])
                     + np.arange(k, dtype="<f4").tobytes()
                     for k, v in enumerate([[1, 2, 3], [4, 5, 6], [7, 8, 9]]))  # fmt: skip
    path = tmp_path / "mesh.ply"
    path.write_bytes(header + faces + verts)
    data = read_point_file(path, units="m")
    np.testing.assert_array_equal(data.points, [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    assert "tags" not in data.fields
    path.write_bytes(header + faces + verts[:-5])
    with pytest.raises(PointFileError, match="mesh.ply: truncated PLY binary data"):
        read_point_file(path, units="m")


def test_ply_ascii_list_element_before_vertex(tmp_path: Path, text_parser: str) -> None:
    text = ("ply\nformat ascii 1.0\nelement face 2\nproperty list uchar int vertex_indices\n"
            "element vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
            "end_header\n3 0 1 2\n4 0 1 2 3\n1 2 3\n4 5 6\n")  # fmt: skip
    path = tmp_path / "mesh.ply"
    path.write_text(text)
    np.testing.assert_array_equal(read_point_file(path, units="m").points, [[1, 2, 3], [4, 5, 6]])


def test_pcd_compressed_by_liblzf_round_trips_and_shrinks(tmp_path: Path) -> None:
    pts = np.repeat(np.arange(3000.0).reshape(-1, 3) * 1e-4, 4, axis=0)  # repetitive: compresses
    path = write_point_file(tmp_path / "c.pcd", pts, encoding="binary_compressed", units="m")
    np.testing.assert_allclose(read_point_file(path, units="m").points, pts, atol=1e-8)
    assert path.stat().st_size < pts.astype(np.float32).nbytes * 0.8


def test_ply_binary_element_before_vertex_is_skipped(tmp_path: Path) -> None:
    header = (b"ply\nformat binary_big_endian 1.0\nelement camera 1\nproperty float fov\n"
              b"element vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
              b"end_header\n")  # fmt: skip
    body = np.array([60.0], ">f4").tobytes() + np.arange(6, dtype=">f4").tobytes()
    path = tmp_path / "cam.ply"
    path.write_bytes(header + body)
    np.testing.assert_array_equal(read_point_file(path, units="m").points, [[0, 1, 2], [3, 4, 5]])


def test_writer_validates(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="points must have shape"):
        write_point_file(tmp_path / "a.xyz", np.zeros((3, 2)))
    with pytest.raises(ValueError, match="extension"):
        write_point_file(tmp_path / "a.las", np.zeros((3, 3)))
    with pytest.raises(ValueError, match="encoding"):
        write_point_file(tmp_path / "a.pcd", np.zeros((3, 3)), encoding="zip")
    with pytest.raises(ValueError, match="fields"):
        write_point_file(tmp_path / "a.ply", np.zeros((3, 3)), fields={"i": np.zeros(2)})


# ---------------------------------------------------------------------------- group_into_lines


def _scan_lines(n_lines: int, per_line: int, rng: np.random.Generator) -> np.ndarray:
    """Laser lines 0.02 mm point spacing, 0.5 mm apart, sweeping back to the start (metres)."""
    s = np.arange(per_line) * 2e-5
    lines = []
    for k in range(n_lines):
        lines.append(np.column_stack([s, np.full(per_line, k * 5e-4),
                                      rng.normal(0, 1e-6, per_line)]))  # fmt: skip
    return np.vstack(lines)


@pytest.mark.parametrize(("n_lines", "per_line"), [(1, 50), (20, 500), (3, 20_000)])
def test_group_into_lines_finds_scan_lines(n_lines: int, per_line: int) -> None:
    pts = _scan_lines(n_lines, per_line, np.random.default_rng(0))
    lines = group_into_lines(pts)
    pieces = -(-per_line // 7520)
    assert len(lines) == n_lines * pieces
    assert max(len(x) for x in lines) <= 7520
    np.testing.assert_array_equal(np.vstack(lines), pts)
    if pieces == 1 and n_lines > 1:
        assert {len(x) for x in lines} == {per_line}


def test_group_into_lines_unordered_chunks_in_order() -> None:
    rng = np.random.default_rng(1)
    pts = rng.permutation(_scan_lines(10, 2000, rng))
    lines = group_into_lines(pts, max_points=3000)
    # Not in scan order: 20,000 points cut in file order into 7 near-equal pieces.
    assert sorted({len(x) for x in lines}) == [2857, 2858] and len(lines) == 7
    np.testing.assert_array_equal(np.vstack(lines), pts)


@pytest.mark.parametrize("n", [0, 1, 2, 3])
def test_group_into_lines_tiny(n: int) -> None:
    pts = np.arange(3 * n, dtype=float).reshape(n, 3)
    lines = group_into_lines(pts)
    assert sum(len(x) for x in lines) == n
    assert len(lines) == (0 if n == 0 else 1)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [({"max_points": 0}, "max_points"), ({"jump_factor": 1.0}, "jump_factor"),
     ({"order_ratio": 0.0}, "order_ratio"), ({"return_window": -1}, "return_window")],
)  # fmt: skip
def test_cut_into_lines_validates(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        cut_into_lines(np.zeros((5, 3)), **kwargs)


@pytest.mark.parametrize("run", [1, 3, RETURN_WINDOW])
def test_a_run_off_the_surface_stays_inside_its_line(run: int) -> None:
    """Ghost returns along the ray (here 2 mm above the line) are cut out of nothing: the
    per-line cleaning must see them between their neighbours to remove them."""
    pts = _scan_lines(6, 400, np.random.default_rng(2))
    ghost_rows = 3 * 400 + 150 + np.arange(run)
    pts[ghost_rows, 2] += 2e-3
    cuts = cut_into_lines(pts)
    assert cuts.scan_order
    np.testing.assert_array_equal(cuts.starts, np.arange(6) * 400)


def test_a_ghost_run_longer_than_the_window_is_cut_out_and_extra_points_too() -> None:
    pts = _scan_lines(4, 400, np.random.default_rng(3))
    # A second layer that replaces no surface point: the line goes on from where it left.
    layer = pts[1 * 400 + 100: 1 * 400 + 100 + 2 * RETURN_WINDOW].copy()
    layer[:, 2] += 2e-3
    with_layer = np.insert(pts, 1 * 400 + 100, layer, axis=0)
    starts = cut_into_lines(with_layer).starts.tolist()
    # Longer than the window: cut out as its own piece, the lines themselves still found.
    assert starts[:2] == [0, 400] and 500 in starts and 500 + layer.shape[0] in starts
    inserted = np.insert(pts, 2 * 400 + 30, pts[2 * 400 + 30] + [0, 0, 2e-3], axis=0)
    assert cut_into_lines(inserted).starts.tolist() == [0, 400, 800, 1201]


def test_cut_into_lines_says_whether_the_file_runs_along_lines() -> None:
    rng = np.random.default_rng(4)
    pts = _scan_lines(10, 500, rng)
    assert cut_into_lines(pts).scan_order
    assert not cut_into_lines(rng.permutation(pts)).scan_order
    assert not cut_into_lines(np.zeros((0, 3))).scan_order


# ---------------------------------------------------------------------------------- units


@pytest.mark.parametrize("suffix", [".pcd", ".ply", ".xyz"])
@pytest.mark.parametrize("units", ["m", "mm"])
def test_auto_units_read_a_part_in_either_unit_as_the_same_points(tmp_path, suffix,
                                                                  units) -> None:
    """A part 40 mm across written in metres or in millimetres reads as the same points."""
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.02, 0.02, (2000, 3))  # metres
    path = write_point_file(tmp_path / f"part{suffix}", pts, units=units)
    data = read_point_file(path, units="auto")
    assert data.units == units
    np.testing.assert_allclose(data.points, pts, atol=2e-7)
    (said,) = [w for w in data.warnings if w.startswith("units:")]
    assert ("metres" if units == "m" else "millimetres") in said


def test_auto_units_take_the_formats_convention_when_both_sizes_are_plausible(
        tmp_path) -> None:
    # Points 3 apart: a 3 mm part or a 3 m scene. PCD is metres by convention, text mm.
    pts = np.random.default_rng(1).uniform(0, 3, (500, 3)) / np.sqrt(3)
    pcd = write_point_file(tmp_path / "a.pcd", pts, units="m")
    xyz = write_point_file(tmp_path / "a.xyz", pts * 1e-3, units="mm")
    assert read_point_file(pcd, units="auto").units == "m"
    assert read_point_file(xyz, units="auto").units == "mm"
    assert "convention" in read_point_file(pcd, units="auto").warnings[-1]


def test_a_given_unit_that_makes_the_part_implausible_is_warned_about(tmp_path) -> None:
    pts = np.random.default_rng(2).uniform(-0.02, 0.02, (500, 3))
    path = write_point_file(tmp_path / "metres.pcd", pts, units="m")
    data = read_point_file(path, units="mm")  # 40 um across: no part
    (said,) = [w for w in data.warnings if w.startswith("units:")]
    assert "not the size of a scanned part" in said and "auto would read them as metres" in said
    assert not [w for w in read_point_file(path, units="m").warnings if w.startswith("units:")]


def test_an_e57_file_gives_every_scan_in_the_file_frame(tmp_path: Path) -> None:
    """Two scans, the second with a pose (rotated a quarter turn about z, moved 1 m along x):
    both come back in the file's frame, in order, each point tagged with its scan."""
    import pye57

    rng = np.random.default_rng(4)
    a = rng.normal(size=(300, 3)) * 0.01
    b = rng.normal(size=(200, 3)) * 0.01
    path = tmp_path / "two_scans.e57"
    e57 = pye57.E57(str(path), mode="w")
    e57.write_scan_raw({"cartesianX": a[:, 0], "cartesianY": a[:, 1], "cartesianZ": a[:, 2]})
    quarter = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])  # w x y z
    e57.write_scan_raw({"cartesianX": b[:, 0], "cartesianY": b[:, 1], "cartesianZ": b[:, 2]},
                       rotation=quarter, translation=np.array([1.0, 0.0, 0.0]))
    e57.close()
    data = read_point_file(path, units="m")
    assert data.points.shape == (500, 3)
    np.testing.assert_allclose(data.points[:300], a, atol=1e-6)
    moved = np.column_stack([-b[:, 1] + 1.0, b[:, 0], b[:, 2]])
    np.testing.assert_allclose(data.points[300:], moved, atol=1e-6)
    assert data.fields["scan"].tolist() == [0] * 300 + [1] * 200
    # Round trip through our writer, and a file that is not E57.
    again = read_point_file(write_point_file(tmp_path / "again.e57", data.points), units="m")
    np.testing.assert_allclose(again.points, data.points, atol=1e-6)
    bad = tmp_path / "bad.e57"
    bad.write_bytes(b"ASTM-E57 but not really" * 10)
    with pytest.raises(PointFileError, match="not a readable E57 file"):
        read_point_file(bad, units="m")

"""Tests of damage_inspection.io.pointcloud: PointCloud2 <-> numpy, validation, zero copy."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import PointCloud2, PointField

from damage_inspection.io.pointcloud import (
    MalformedCloudError,
    cloud_to_xyz,
    xyz_to_cloud,
)


def _fake(fields, width, height=1, point_step=12, row_step=None, data=b"", big=False):
    """A duck-typed PointCloud2 (what mcap_ros2 decodes to, or a test double)."""
    return SimpleNamespace(
        fields=[SimpleNamespace(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
        width=width, height=height, point_step=point_step,
        row_step=width * point_step if row_step is None else row_step,
        is_bigendian=big, data=data,
    )  # fmt: skip


XYZ32 = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1)]


@pytest.mark.parametrize("n", [1, 7520, 200_000])
def test_round_trip_is_zero_copy(n: int) -> None:
    pts = np.random.default_rng(n).normal(size=(n, 3)).astype(np.float32)
    msg = xyz_to_cloud(pts, "aacmm_base", 1_700_000_000_123_456_789)
    assert msg.header.frame_id == "aacmm_base"
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    assert (msg.width, msg.height, msg.point_step, msg.row_step) == (n, 1, 12, 12 * n)
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == XYZ32
    assert msg.is_dense and not msg.is_bigendian
    out, info = cloud_to_xyz(msg)
    np.testing.assert_array_equal(out, pts)
    assert out.dtype == np.float32 and out.shape == (n, 3)
    assert info.zero_copy and info.n_points == n and info.n_nonfinite == 0
    assert np.shares_memory(out, np.frombuffer(msg.data, dtype=np.uint8))
    # survives CDR serialisation as rclpy does it on the wire and in bags
    back, _ = cloud_to_xyz(deserialize_message(serialize_message(msg), PointCloud2))
    np.testing.assert_array_equal(back, pts)


def test_extra_fields_layout_and_read_back() -> None:
    pts = np.arange(12, dtype=np.float64).reshape(4, 3)
    intensity = np.array([1, 2, 3, 4], dtype=np.uint16)
    t = np.linspace(0, 1, 4)
    msg = xyz_to_cloud(pts, "f", 5, extra_fields={"intensity": intensity, "t": t})
    assert [(f.name, f.offset, f.datatype) for f in msg.fields] == [
        ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 4), ("t", 14, 8)
    ]
    assert msg.point_step == 22
    out, info = cloud_to_xyz(msg)
    np.testing.assert_array_equal(out, pts)
    assert info.zero_copy  # x y z still consecutive FLOAT32
    raw = np.frombuffer(msg.data, dtype=np.uint8).reshape(4, 22)
    np.testing.assert_array_equal(raw[:, 12:14].copy().view("<u2").ravel(), intensity)
    np.testing.assert_array_equal(raw[:, 14:22].copy().view("<f8").ravel(), t)


def test_nonfinite_counted_and_dropped_on_request() -> None:
    pts = np.array([[0, 0, 0], [np.nan, 1, 1], [1, np.inf, 1], [2, 2, 2]], dtype=np.float32)
    msg = xyz_to_cloud(pts, "f", 0)
    assert not msg.is_dense
    out, info = cloud_to_xyz(msg)
    assert info.n_nonfinite == 2 and out.shape == (4, 3)
    kept, info = cloud_to_xyz(msg, drop_nonfinite=True)
    np.testing.assert_array_equal(kept, [[0, 0, 0], [2, 2, 2]])
    assert not info.zero_copy


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_one_nonfinite_among_many_and_huge_finite_values(bad: float) -> None:
    # One bad coordinate is found by the fast whole-cloud check; a finite cloud whose sum
    # overflows (values near float32's max) is counted exactly, row by row, and has none.
    pts = np.random.default_rng(1).random((10_000, 3), dtype=np.float32)
    pts[7777, 2] = bad
    _, info = cloud_to_xyz(xyz_to_cloud(pts, "f", 0))
    assert info.n_nonfinite == 1
    huge = np.full((100, 3), np.finfo(np.float32).max, dtype=np.float32)
    huge[::2] *= -1
    huge[:50] = np.finfo(np.float32).max
    _, info = cloud_to_xyz(xyz_to_cloud(huge, "f", 0))
    assert info.n_nonfinite == 0


def test_empty_cloud_is_not_an_error() -> None:
    out, info = cloud_to_xyz(PointCloud2())  # no fields at all
    assert out.shape == (0, 3) and info.n_points == 0 and info.warnings
    msg = xyz_to_cloud(np.zeros((0, 3)), "f", 0)
    assert (msg.width, msg.row_step, len(msg.data)) == (0, 0, 0)
    out, info = cloud_to_xyz(msg)
    assert out.shape == (0, 3) and out.dtype == np.float32


def test_float64_padded_organised_and_bigendian() -> None:
    # 2 x 3 organised, FLOAT64 x y z at offset 8 with 4 pad bytes, 16 pad bytes per row.
    h, w, step = 2, 3, 36
    row = w * step + 16
    pts = np.arange(h * w * 3, dtype=np.float64).reshape(h * w, 3) / 7
    for big in (False, True):
        buf = np.zeros(h * row, dtype=np.uint8)
        for i in range(h * w):
            r, c = divmod(i, w)
            start = r * row + c * step + 8
            buf[start : start + 24] = np.frombuffer(
                pts[i].astype(">f8" if big else "<f8").tobytes(), dtype=np.uint8
            )
        fields = [("x", 8, 8, 1), ("y", 16, 8, 1), ("z", 24, 8, 1), ("i", 0, 6, 1)]
        msg = _fake(fields, w, h, step, row, buf.tobytes(), big=big)
        out, info = cloud_to_xyz(msg)
        np.testing.assert_allclose(out, pts.astype(np.float32))
        assert not info.zero_copy and info.n_points == 6


def test_padded_float32_rows_are_copied_correctly() -> None:
    w, h, row = 2, 3, 2 * 12 + 4
    vals = np.arange(w * h * 3, dtype=np.float32)
    buf = bytearray(row * h)
    for r in range(h):
        buf[r * row : r * row + 24] = vals[r * 6 : r * 6 + 6].tobytes()
    out, info = cloud_to_xyz(_fake(XYZ32, w, h, 12, row, bytes(buf)))
    np.testing.assert_array_equal(out, vals.reshape(-1, 3))
    assert not info.zero_copy


def test_list_data_and_trailing_bytes_warn() -> None:
    data = list(np.arange(6, dtype=np.float32).tobytes()) + [0, 0, 0, 0, 0, 0, 0, 0]
    out, info = cloud_to_xyz(_fake(XYZ32, 2, 1, 12, 24, data))
    np.testing.assert_array_equal(out, [[0, 1, 2], [3, 4, 5]])
    assert any("8 bytes" in w for w in info.warnings)


@pytest.mark.parametrize(
    ("kwargs", "problem"),
    [
        ({"fields": XYZ32[:2]}, "no field 'z'"),
        ({"fields": [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 5, 1)]}, "must be FLOAT32"),
        ({"fields": [*XYZ32, ("i", 12, 7, 1)]}, "past point_step"),
        ({"fields": [*XYZ32, ("i", 0, 42, 1)]}, "unknown datatype"),
        ({"fields": [*XYZ32, ("x", 0, 7, 1)]}, "appears twice"),
        ({"point_step": 8}, "past point_step"),
        ({"row_step": 20}, "row_step 20 < width"),
        ({"data": b"\0" * 23}, "needs 24"),
    ],
)
def test_malformed_clouds_raise(kwargs: dict, problem: str) -> None:
    args = {"fields": XYZ32, "width": 2, "point_step": 12, "data": b"\0" * 24} | kwargs
    with pytest.raises(MalformedCloudError, match=problem):
        cloud_to_xyz(_fake(**args))


def test_xyz_to_cloud_validates() -> None:
    with pytest.raises(ValueError, match="shape"):
        xyz_to_cloud(np.zeros((3, 2)), "f", 0)
    with pytest.raises(ValueError, match="stamp_ns"):
        xyz_to_cloud(np.zeros((3, 3)), "f", -1)
    with pytest.raises(ValueError, match="3 values"):
        xyz_to_cloud(np.zeros((3, 3)), "f", 0, extra_fields={"i": np.zeros(2)})
    with pytest.raises(ValueError, match="taken"):
        xyz_to_cloud(np.zeros((3, 3)), "f", 0, extra_fields={"x": np.zeros(3)})


def test_real_pointfield_objects_accepted() -> None:
    msg = PointCloud2(width=1, height=1, point_step=12, row_step=12,
                      fields=[PointField(name=n, offset=o, datatype=d, count=c)
                              for n, o, d, c in XYZ32],
                      data=np.array([1, 2, 3], np.float32).tobytes())  # fmt: skip
    out, _ = cloud_to_xyz(msg)
    np.testing.assert_array_equal(out, [[1, 2, 3]])


def test_nonfinite_points_left_uncounted_when_asked() -> None:
    pts = np.array([[0.0, 0.0, 0.0], [np.nan, 1.0, 2.0]], np.float32)
    msg = xyz_to_cloud(pts, "aacmm_base", 0)
    counted, info = cloud_to_xyz(msg)
    assert info.n_nonfinite == 1
    same, info = cloud_to_xyz(msg, count_nonfinite=False)
    assert info.n_nonfinite == -1
    np.testing.assert_array_equal(same, counted)
    dropped, info = cloud_to_xyz(msg, count_nonfinite=False, drop_nonfinite=True)
    assert info.n_nonfinite == 1 and dropped.shape == (1, 3)

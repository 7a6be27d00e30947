"""``sensor_msgs/msg/PointCloud2`` <-> numpy, ROS-free by duck typing.

``cloud_to_xyz`` reads any object with PointCloud2's attributes (the rclpy message, the dynamic
objects of ``mcap_ros2``, a test double) through a zero-copy ``np.ndarray(buffer=msg.data)`` view,
as ``sensor_msgs_py.point_cloud2.read_points`` does, after checking that the layout the message
claims fits the bytes it carries. ``xyz_to_cloud`` builds the real message (imports
``sensor_msgs`` lazily).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "CloudInfo",
    "MalformedCloudError",
    "POINTFIELD_DTYPES",
    "cloud_field",
    "cloud_to_xyz",
    "xyz_to_cloud",
]

#: sensor_msgs/PointField datatype code -> numpy type (little-endian byte order is applied later).
POINTFIELD_DTYPES: dict[int, str] = {
    1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8",
}  # fmt: skip
_CODE_OF_DTYPE = {np.dtype(v): k for k, v in POINTFIELD_DTYPES.items()}
FLOAT32, FLOAT64 = 7, 8


class MalformedCloudError(ValueError):
    """The message's layout (fields, steps, sizes) does not describe its data."""


@dataclass
class CloudInfo:
    """What ``cloud_to_xyz`` found.

    Attributes
    ----------
    n_points : int
        ``width * height``.
    n_nonfinite : int
        Points with a NaN or infinite coordinate (still present in the returned array unless
        ``drop_nonfinite``); -1 when not counted (``count_nonfinite=False``).
    zero_copy : bool
        True when the returned array is a view of ``msg.data``.
    warnings : list of str
        Degenerate-but-readable findings (empty cloud, trailing bytes, count 0 fields...).
    """

    n_points: int = 0
    n_nonfinite: int = 0
    zero_copy: bool = False
    warnings: list[str] = field(default_factory=list)


def _data_buffer(data: Any) -> np.ndarray:
    """``msg.data`` as a uint8 array without copying when it exposes a buffer."""
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except TypeError:  # a list of ints
        return np.asarray(data, dtype=np.uint8)


def cloud_to_xyz(msg: Any, *, drop_nonfinite: bool = False, count_nonfinite: bool = True
                 ) -> tuple[np.ndarray, CloudInfo]:
    """Return the x y z of a PointCloud2 as an (N, 3) float32 array.

    Parameters
    ----------
    msg : sensor_msgs.msg.PointCloud2 or any object with its attributes
        ``fields`` (name, offset, datatype, count), ``width``, ``height``, ``point_step``,
        ``row_step``, ``is_bigendian`` and ``data`` (bytes, array.array, ndarray or list).
    drop_nonfinite : bool
        Drop points with NaN/Inf coordinates (always a copy).
    count_nonfinite : bool
        Count them into ``info.n_nonfinite`` (False, without ``drop_nonfinite``: not looked
        for, ``n_nonfinite`` is -1; for a caller that counts them itself, as the line cleaning
        does).

    Returns
    -------
    points : (N, 3) float32 ndarray
        Metres (whatever the message carries), row-major over the organised image. A read-only
        or writable *view* of ``msg.data`` when x, y, z are consecutive little-endian FLOAT32
        and rows are unpadded (``info.zero_copy``); otherwise a copy (FLOAT64 is converted,
        big-endian data is byte-swapped).
    info : CloudInfo
        Point and non-finite counts and warnings.

    Raises
    ------
    MalformedCloudError
        Missing x/y/z, x/y/z not FLOAT32/FLOAT64, unknown datatype, a field past
        ``point_step``, ``row_step < width * point_step``, or fewer data bytes than
        ``row_step * height``.
    """
    info = CloudInfo()
    width, height = int(msg.width), int(msg.height)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    n = width * height
    info.n_points = n
    if width < 0 or height < 0:
        raise MalformedCloudError(f"width and height must be >= 0, got {width} x {height}")
    if n == 0:
        info.warnings.append("empty cloud (width * height == 0)")
        info.zero_copy = False
        return np.empty((0, 3), dtype=np.float32), info
    fields = _field_layout(msg, info.warnings)
    for axis in "xyz":
        if axis not in fields:
            raise MalformedCloudError(f"no field {axis!r} (fields {sorted(fields)})")
        if fields[axis][1] not in (FLOAT32, FLOAT64):
            raise MalformedCloudError(
                f"field {axis!r} must be FLOAT32 (7) or FLOAT64 (8), got {fields[axis][1]}"
            )
    if row_step < width * point_step:
        raise MalformedCloudError(
            f"row_step {row_step} < width {width} * point_step {point_step}"
        )
    raw = _data_buffer(msg.data)
    need = row_step * height
    if raw.size < need:
        raise MalformedCloudError(
            f"data has {raw.size} bytes, row_step {row_step} * height {height} needs {need}"
        )
    if raw.size > need:
        info.warnings.append(f"data has {raw.size - need} bytes past row_step * height, ignored")
    order = ">" if bool(msg.is_bigendian) else "<"
    ox, cx, _ = fields["x"]
    oy, cy, _ = fields["y"]
    oz, cz, _ = fields["z"]
    packed = (
        cx == cy == cz == FLOAT32 and oy == ox + 4 and oz == ox + 8 and order == "<"
        and sys.byteorder == "little"
    )  # fmt: skip
    if packed:
        # (height, width, 3) view with the message's strides; reshape is free when unpadded.
        view = np.ndarray(
            shape=(height, width, 3), dtype=np.float32, buffer=raw, offset=ox,
            strides=(row_step, point_step, 4),
        )  # fmt: skip
        info.zero_copy = height == 1 or row_step == width * point_step
        points = view.reshape(n, 3)
    else:
        points = np.empty((n, 3), dtype=np.float32)
        for i, (off, code, _) in enumerate((fields["x"], fields["y"], fields["z"])):
            points[:, i] = _column(msg, raw, off, code).reshape(n)
    if not (count_nonfinite or drop_nonfinite):
        info.n_nonfinite = -1
        return points, info
    # A NaN or Inf anywhere makes the sum non-finite: one fast pass settles the usual case (an
    # overflowing sum only sends a finite cloud down the exact row-wise count).
    if np.isfinite(np.add.reduce(points.reshape(-1), dtype=np.float64)):
        info.n_nonfinite = 0
        return points, info
    finite = np.isfinite(points).all(axis=1)
    info.n_nonfinite = int(n - np.count_nonzero(finite))
    if info.n_nonfinite and drop_nonfinite:
        points = points[finite]
        info.zero_copy = False
    return points, info


def _field_layout(msg: Any, warnings: list[str] | None = None
                  ) -> dict[str, tuple[int, int, int]]:
    """``name -> (offset, datatype, count)`` of the message's fields, checked against its
    ``point_step`` (a count of 0, read as 1, is said in ``warnings``)."""
    point_step = int(msg.point_step)
    fields: dict[str, tuple[int, int, int]] = {}
    for f in msg.fields:
        name, offset, code, count = str(f.name), int(f.offset), int(f.datatype), int(f.count)
        if code not in POINTFIELD_DTYPES:
            raise MalformedCloudError(f"field {name!r} has unknown datatype {code}")
        if name in fields:
            raise MalformedCloudError(f"field {name!r} appears twice")
        if count == 0:
            if warnings is not None:
                warnings.append(f"field {name!r} has count 0, read as 1")
            count = 1
        end = offset + np.dtype(POINTFIELD_DTYPES[code]).itemsize * count
        if offset < 0 or end > point_step:
            raise MalformedCloudError(
                f"field {name!r} spans bytes {offset}..{end} past point_step {point_step}"
            )
        fields[name] = (offset, code, count)
    return fields


def _column(msg: Any, raw: np.ndarray, offset: int, code: int) -> np.ndarray:
    """(height, width) view of one scalar field in the message's byte order."""
    order = ">" if bool(msg.is_bigendian) else "<"
    return np.ndarray(
        shape=(int(msg.height), int(msg.width)), dtype=order + POINTFIELD_DTYPES[code],
        buffer=raw, offset=offset, strides=(int(msg.row_step), int(msg.point_step)),
    )  # fmt: skip


def cloud_field(msg: Any, name: str) -> np.ndarray | None:
    """One scalar field of a PointCloud2 as an (N,) array of its own type, None when absent.

    For a cloud that :func:`cloud_to_xyz` has read (its steps are then known to fit its
    data); a field of ``count`` > 1 gives its first element.

    Raises
    ------
    MalformedCloudError
        The field layout is malformed (:func:`cloud_to_xyz`'s checks).
    """
    layout = _field_layout(msg)
    if name not in layout:
        return None
    offset, code, _ = layout[name]
    dtype = np.dtype(POINTFIELD_DTYPES[code])
    if int(msg.width) * int(msg.height) == 0:
        return np.empty(0, dtype=dtype)
    return _column(msg, _data_buffer(msg.data), offset, code).reshape(-1).astype(dtype)


def xyz_to_cloud(
    points: np.ndarray,
    frame_id: str,
    stamp_ns: int,
    extra_fields: dict[str, np.ndarray] | None = None,
) -> Any:
    """Build a ``sensor_msgs/msg/PointCloud2`` (height 1) with x y z FLOAT32 first.

    Parameters
    ----------
    points : (N, 3) array_like
        Metres.
    frame_id : str
        ``header.frame_id`` (for example ``"aacmm_base"``).
    stamp_ns : int
        ``header.stamp`` in nanoseconds since the epoch, >= 0.
    extra_fields : dict of str to (N,) array, optional
        More per-point scalar fields (int8..uint32, float32, float64), packed after x y z in
        the order given.

    Returns
    -------
    sensor_msgs.msg.PointCloud2
        Little-endian, ``is_dense`` true when every point is finite.
    """
    from sensor_msgs.msg import PointCloud2, PointField

    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    if int(stamp_ns) < 0:
        raise ValueError(f"stamp_ns must be >= 0, got {stamp_ns}")
    n = pts.shape[0]
    names = [("x", np.dtype("<f4")), ("y", np.dtype("<f4")), ("z", np.dtype("<f4"))]
    extras = {}
    for name, values in (extra_fields or {}).items():
        arr = np.asarray(values).reshape(-1)
        if arr.shape[0] != n:
            raise ValueError(f"extra_fields[{name!r}] must have {n} values, got {arr.shape[0]}")
        dt = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
        if np.dtype(dt.str[1:]) not in _CODE_OF_DTYPE:
            raise ValueError(f"extra_fields[{name!r}] has unsupported dtype {arr.dtype}")
        if name in ("x", "y", "z") or name in extras:
            raise ValueError(f"extra_fields name {name!r} is taken")
        extras[name] = arr
        names.append((name, np.dtype("<" + dt.str[1:])))
    msg = PointCloud2()
    msg.header.frame_id = str(frame_id)
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
    msg.height, msg.width = 1, n
    offset = 0
    fields = []
    for name, dt in names:
        fields.append(PointField(name=name, offset=offset,
                                 datatype=_CODE_OF_DTYPE[np.dtype(dt.str[1:])], count=1))
        offset += dt.itemsize
    msg.fields = fields
    msg.point_step = offset
    msg.row_step = offset * n
    msg.is_bigendian = False
    if extras:
        rec = np.empty(n, dtype=np.dtype(names))
        rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
        for name, arr in extras.items():
            rec[name] = arr
        data = rec.tobytes()
    else:
        data = np.ascontiguousarray(pts, dtype="<f4").tobytes()
    msg.is_dense = bool(np.isfinite(pts).all())
    msg.data = data  # bytes: rclpy stores it as array('B') in one copy (a memoryview is slow)
    return msg

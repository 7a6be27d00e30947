"""Stage-message conversions: numpy arrays into message fields in one copy, and back."""

from __future__ import annotations

import array

import numpy as np
import pytest

from damage_inspection.detect.slicing import DeviationMap
from damage_inspection.ros.stage_msgs import dmap_from_msg, dmap_to_fields, msg_array


def _dmap(n_slices: int = 7, n_angles: int = 360, seed: int = 0) -> DeviationMap:
    rng = np.random.default_rng(seed)
    dev = rng.normal(0.0, 2e-5, (n_slices, n_angles)).astype(np.float32)
    dev[1, 10:20] = np.nan
    counts = rng.integers(0, 5, (n_slices, n_angles)).astype(np.int32)
    bg = rng.normal(0.0, 1e-6, dev.shape).astype(np.float32)
    return DeviationMap(
        deviation=dev, counts=counts, observed=counts > 0,
        z_edges=1e-3 + 5e-5 * np.arange(n_slices + 1), angle_bins=n_angles, slice_pitch=5e-5,
        radius=0.0125, noise_sigma=1.4e-5, coverage=float(np.isfinite(dev).mean()),
        background=bg, map_sigma=1.1e-5, observed_fraction=0.8, effective_pitch=5e-5,
        effective_angle_step=2 * np.pi / n_angles, n_points=1234, passes_registered=True)


@pytest.mark.parametrize(("dtype", "code"), [(np.float32, "f"), (np.uint32, "I"),
                                             (np.float64, "d"), (np.uint8, "B")])
def test_msg_array_has_the_field_typecode_and_the_values(dtype, code) -> None:
    values = np.arange(12, dtype=np.float64).reshape(3, 4)
    out = msg_array(values.T, dtype)  # a non-contiguous view: flattened in C order of .T
    assert isinstance(out, array.array)
    assert out.typecode == code
    np.testing.assert_array_equal(np.frombuffer(out, dtype=dtype), values.T.ravel())
    assert len(msg_array(np.zeros((0, 3)), dtype)) == 0


def test_slice_profiles_round_trip_through_serialisation() -> None:
    from damage_inspection_msgs.msg import SliceProfiles
    from rclpy.serialization import deserialize_message, serialize_message

    dmap = _dmap()
    features = np.random.default_rng(1).normal(size=(dmap.n_slices, 12)).astype(np.float32)
    fields = dmap_to_fields(dmap, features)
    # The array fields go in as array.array: rclpy's setters then keep them as they are
    # instead of converting element by element.
    for name in ("deviation", "background", "counts", "features"):
        assert isinstance(fields[name], array.array), name
    msg = SliceProfiles(**fields)
    back = deserialize_message(serialize_message(msg), SliceProfiles)
    got, got_features = dmap_from_msg(back, dmap.radius)
    np.testing.assert_array_equal(got.deviation, dmap.deviation)  # NaN where NaN
    np.testing.assert_array_equal(got.background, dmap.background)
    np.testing.assert_array_equal(got.counts, dmap.counts)
    np.testing.assert_array_equal(got.observed, dmap.observed)
    np.testing.assert_array_equal(got_features, features)
    np.testing.assert_allclose(got.z_edges, dmap.z_edges, atol=1e-15)
    assert got.n_points == 1234
    assert got.passes_registered is dmap.passes_registered is True
    assert got.map_sigma == pytest.approx(1.1e-5)


def test_a_report_s_verdict_travels_in_the_damage_report_message() -> None:
    from damage_inspection_msgs.msg import DamageReport
    from rclpy.serialization import deserialize_message, serialize_message

    from damage_inspection.core.report import DamageRange, DamageReportData, PartEstimate
    from damage_inspection.core.tolerance import Tolerance, verdict
    from damage_inspection.io.messages import report_from_msg, report_to_msg

    report = DamageReportData(scan_id="s", part=PartEstimate(radius=0.01), slice_count=100,
                              ranges=[DamageRange(id=0, max_depth=2e-4),
                                      DamageRange(id=1, max_depth=6e-4)])  # fmt: skip
    plain = deserialize_message(serialize_message(report_to_msg(report, "f", 1)), DamageReport)
    assert plain.verdict == "" and list(plain.out_of_tolerance) == []
    assert "verdict" not in report_from_msg(plain).extra
    report.extra["verdict"] = verdict(report, Tolerance(dent=5e-4, bump=1e-4))
    msg = deserialize_message(serialize_message(report_to_msg(report, "f", 1)), DamageReport)
    assert msg.verdict == "fail" and list(msg.out_of_tolerance) == [1]
    assert (msg.tolerance_dent, msg.tolerance_bump) == pytest.approx((5e-4, 1e-4))
    back = report_from_msg(msg).extra["verdict"]
    assert back["part"] == "fail" and back["out_of_tolerance"] == [1]
    assert back["tolerance_mm"] == {"dent": 0.5, "bump": 0.1}


def test_repair_meshes_round_trip_through_serialisation() -> None:
    from damage_inspection_msgs.msg import RepairMeshes
    from rclpy.serialization import deserialize_message, serialize_message

    from damage_inspection.io.messages import repairs_from_msg, repairs_to_msg
    from damage_inspection.io.repair_mesh import RangeRepair, RepairMesh

    # A closed tetrahedron, wound outward.
    vertices = np.array([[0, 0, 0], [1e-3, 0, 0], [0, 1e-3, 0], [0, 0, 1e-3]], np.float64)
    triangles = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    tet = RepairMesh(vertices, triangles)
    assert tet.boundary_edges() == 0 and tet.volume == pytest.approx(1e-9 / 6)
    msg = repairs_to_msg("s1", [RangeRepair(3, 1, tet)], "inspected_part", 5_000_000_001)
    back = deserialize_message(serialize_message(msg), RepairMeshes)
    assert back.scan_id == "s1" and back.header.frame_id == "inspected_part"
    assert (back.header.stamp.sec, back.header.stamp.nanosec) == (5, 1)
    assert back.meshes[0].volume == pytest.approx(tet.volume, rel=1e-12)
    (got,) = repairs_from_msg(back)
    assert (got.range_id, got.kind) == (3, 1)
    np.testing.assert_array_equal(got.mesh.vertices, vertices)
    np.testing.assert_array_equal(got.mesh.triangles, triangles)
    assert repairs_from_msg(repairs_to_msg("s2", [], "f", 0)) == []

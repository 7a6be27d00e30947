"""Bags we write are readable by an independent reader (``rosbags``), every message of them.

``rosbags`` checks each message's length against its fields; Fast CDR leaves 4 bytes of
alignment padding after a message whose last field is an empty ``float64[]`` (a ground truth
DamageReport), which it rejects, so the writer leaves that padding out
(:func:`bagio.trim_trailing_padding`).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from damage_inspection.io.bagio import BagWriter, read_bag, trim_trailing_padding

BAGS = Path(__file__).resolve().parent.parent / "bags"
MSGS = Path(__file__).resolve().parent.parent / "msgs" / "msg"


@pytest.fixture(scope="module")
def typestore():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for f in sorted(MSGS.glob("*.msg")):
        types.update(get_types_from_msg(f.read_text(), f"damage_inspection_msgs/msg/{f.stem}"))
    store.register(types)
    return store


def _read_with_rosbags(path: Path, store) -> dict[str, int]:
    """Messages per topic, every one deserialised by rosbags."""
    from rosbags.rosbag2 import Reader

    counts: dict[str, int] = {}
    with Reader(path) as reader:
        for conn, _stamp, raw in reader.messages():
            store.deserialize_cdr(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
    return counts


def _ours(path: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for topic, _msg, _stamp in read_bag(path):
        counts[topic] = counts.get(topic, 0) + 1
    return counts


@pytest.mark.parametrize("name", sorted(p.name for p in BAGS.glob("*.mcap")))
def test_every_bundled_bag_reads_in_rosbags(name, typestore) -> None:
    path = BAGS / name
    assert _read_with_rosbags(path, typestore) == _ours(path)


def test_a_written_bag_reads_in_rosbags(tmp_path, typestore) -> None:
    from damage_inspection.io.scan_bags import write_scan_bag
    from damage_inspection.sim import simulator as sim

    scan = sim.simulate_scan(sim.PartSpec(0.008, 0.01, []), sim.ScannerSpec(),
                             sim.ScanSpec(target_points=20_000, passes=2), rng=3)
    path = write_scan_bag(scan, tmp_path / "scan.mcap")
    counts = _read_with_rosbags(path, typestore)
    assert counts == _ours(path) and counts["/aacmm/scan_lines"] > 100


def test_trailing_padding_is_left_out_and_nothing_else() -> None:
    from damage_inspection_msgs.msg import DamageReport, ScanStatus
    from rclpy.serialization import deserialize_message, serialize_message

    report = DamageReport(scan_id="x", warnings=["a"])
    data = serialize_message(report)
    trimmed = trim_trailing_padding(report, data)
    assert len(trimmed) == len(data) - 4  # after the empty float64[] stage_seconds
    assert deserialize_message(trimmed, DamageReport) == report
    # A last field that ends the stream: nothing to leave out. (The padding inside a message
    # is uninitialised: two serialisations differ there, so lengths are compared.)
    report.stage_seconds = [1.0]
    data = serialize_message(report)
    assert len(trim_trailing_padding(report, data)) == len(data)
    status = ScanStatus(scan_id="abc")
    data = serialize_message(status)
    assert len(trim_trailing_padding(status, data)) == len(data)


def test_the_writer_leaves_the_padding_out(tmp_path, typestore) -> None:
    from damage_inspection_msgs.msg import DamageReport

    path = tmp_path / "report.mcap"
    with BagWriter(path) as writer:
        writer.write("/inspection/damage_report", DamageReport(scan_id="s"), 1_000)
    assert _read_with_rosbags(path, typestore) == {"/inspection/damage_report": 1}

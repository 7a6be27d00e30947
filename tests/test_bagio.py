"""Tests of damage_inspection.io.bagio: rosbag2-compatible MCAP writing and reading."""

from __future__ import annotations

import array
from pathlib import Path

import numpy as np
import pytest
import yaml
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Point
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_ros2.reader import read_ros2_messages
from rclpy.serialization import serialize_message
from std_msgs.msg import Header, String
from visualization_msgs.msg import Marker, MarkerArray

from damage_inspection.io.bagio import (
    BagError,
    BagWriter,
    TopicQos,
    bag_summary,
    message_definition,
    read_bag,
    type_hash,
)
from damage_inspection.io.pointcloud import xyz_to_cloud
from damage_inspection.ros.qos import DAMAGE_MARKERS

T0 = 1_700_000_000_000_000_000


def _messages(n_lines: int = 30, per_line: int = 600, seed: int = 0) -> list[tuple]:
    """PointCloud2 lines (one empty, one with an extra field) among other message types."""
    rng = np.random.default_rng(seed)
    out = [("/aacmm/scan_status", Header(frame_id="STARTED"), T0)]
    for k in range(n_lines):
        stamp = T0 + (k + 1) * 10_000_000
        pts = rng.normal(size=(0 if k == 3 else per_line, 3)) * 0.01
        extra = {"intensity": rng.uniform(size=len(pts)).astype(np.float32)} if k == 5 else None
        out.append(("/aacmm/scan_lines", xyz_to_cloud(pts, "aacmm_base", stamp, extra), stamp))
        if k % 10 == 0:
            out.append(("/log", String(data=f"line {k} \u00b5m"), stamp + 1))
    markers = MarkerArray(markers=[
        Marker(header=Header(frame_id="aacmm_base"), ns="damage", id=i, type=Marker.CUBE,
               points=[Point(x=float(i), y=-1.5, z=2.0)], text=f"range {i}",
               lifetime=Duration(sec=3, nanosec=7))
        for i in range(3)
    ])  # fmt: skip
    out.append(("/inspection/damage_markers", markers, T0 + 10**9))
    return out


def _write(path: Path, msgs: list[tuple], **kwargs) -> Path:
    with BagWriter(path, **kwargs) as writer:
        for topic, msg, stamp in msgs:
            writer.write(topic, msg, stamp)
    return path


def assert_same(a, b, where: str = "msg") -> None:
    """Field-by-field equality of an rclpy message with an rclpy or mcap_ros2 decoded one."""
    if hasattr(a, "get_fields_and_field_types"):
        for name in a.get_fields_and_field_types():
            assert_same(getattr(a, name), getattr(b, name), f"{where}.{name}")
    elif isinstance(a, (list, tuple)) and a and hasattr(a[0], "get_fields_and_field_types"):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, (list, tuple, array.array, bytes, np.ndarray)):
        bx = bytes(a) if isinstance(a, (bytes, array.array)) else None
        if bx is not None and isinstance(b, (bytes, array.array)):
            assert bx == bytes(b), where
        else:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=where)
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[tuple]]:
    msgs = _messages()
    return _write(tmp_path_factory.mktemp("bag") / "scan.mcap", msgs), msgs


def test_read_back_with_our_reader(bag: tuple[Path, list[tuple]]) -> None:
    path, msgs = bag
    got = list(read_bag(path))
    assert len(got) == len(msgs)
    for (topic, msg, stamp), (t2, m2, s2) in zip(msgs, got, strict=True):
        assert (topic, stamp) == (t2, s2)
        assert type(m2) is type(msg)
        assert_same(msg, m2)


def test_read_back_with_independent_mcap_ros2_decoder(bag: tuple[Path, list[tuple]]) -> None:
    # mcap_ros2 decodes from the schema text alone: this proves the definitions are complete.
    path, msgs = bag
    got = list(read_ros2_messages(str(path)))
    assert len(got) == len(msgs)
    for (topic, msg, stamp), dec in zip(msgs, got, strict=True):
        assert dec.channel.topic == topic and dec.log_time_ns == stamp
        assert_same(msg, dec.ros_msg)
    line = next(d for d in got if d.channel.topic == "/aacmm/scan_lines")
    assert bytes(line.ros_msg.data) == bytes(msgs[1][1].data)


def test_mcap_records_are_what_rosbag2_writes(bag: tuple[Path, list[tuple]]) -> None:
    path, _ = bag
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == {"std_msgs/msg/Header", "sensor_msgs/msg/PointCloud2",
                            "std_msgs/msg/String", "visualization_msgs/msg/MarkerArray"}
    for name, schema in schemas.items():
        assert schema.encoding == "ros2msg"
        assert schema.data.decode() == message_definition(name)
    for channel in summary.channels.values():
        assert channel.message_encoding == "cdr"
        name = schemas_by_id(summary)[channel.schema_id]
        assert channel.metadata["topic_type_hash"] == type_hash(name)
        assert channel.metadata["topic_type_hash"].startswith("RIHS01_")
        profiles = yaml.safe_load(channel.metadata["offered_qos_profiles"])
        assert len(profiles) == 1 and profiles[0]["reliability"] == "reliable"
        assert profiles[0]["deadline"] == {"sec": 9223372036, "nsec": 854775807}
    by_topic = {c.topic: yaml.safe_load(c.metadata["offered_qos_profiles"])[0]
                for c in summary.channels.values()}  # fmt: skip
    assert by_topic["/inspection/damage_markers"]["durability"] == "transient_local"
    assert by_topic["/inspection/damage_markers"]["depth"] == DAMAGE_MARKERS.depth == 1
    assert by_topic["/aacmm/scan_lines"]["history"] == "keep_all"
    assert by_topic["/log"] == {**by_topic["/log"], "history": "keep_last", "depth": 10}


def schemas_by_id(summary) -> dict[int, str]:
    return {s.id: s.name for s in summary.schemas.values()}


def test_full_definition_text_layout() -> None:
    text = message_definition("sensor_msgs/msg/PointCloud2")
    sep = "\n" + "=" * 80 + "\n"
    parts = text.split(sep)
    assert parts[0].startswith("# This message holds a collection of N-dimensional points")
    names = [p.split("\n", 1)[0] for p in parts[1:]]
    # depth first, sorted, each once: PointField, Header (then its Time)
    assert names == ["MSG: sensor_msgs/PointField", "MSG: std_msgs/Header",
                     "MSG: builtin_interfaces/Time"]  # fmt: skip
    marker = message_definition("visualization_msgs/msg/MarkerArray")
    deps = [p.split("\n", 1)[0] for p in marker.split(sep)[1:]]
    assert len(deps) == len(set(deps))
    assert {"MSG: visualization_msgs/Marker", "MSG: geometry_msgs/Pose",
            "MSG: builtin_interfaces/Duration", "MSG: std_msgs/ColorRGBA"} <= set(deps)
    assert type_hash("sensor_msgs/msg/PointCloud2") == (
        "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5"
    )


def test_summary(bag: tuple[Path, list[tuple]]) -> None:
    path, msgs = bag
    s = bag_summary(path)
    assert s.message_count == len(msgs) and not s.truncated and s.error is None
    assert s.topics["/aacmm/scan_lines"].count == 30
    assert s.topics["/aacmm/scan_lines"].type_name == "sensor_msgs/msg/PointCloud2"
    assert s.topics["/log"].count == 3
    assert (s.start_ns, s.end_ns) == (T0, T0 + 10**9)
    assert s.duration_s == pytest.approx(1.0)


def test_topics_filter_and_raw(bag: tuple[Path, list[tuple]]) -> None:
    path, msgs = bag
    reader = read_bag(path, topics=["/log"], raw=True)
    got = list(reader)
    expected = [(t, serialize_message(m), s) for t, m, s in msgs if t == "/log"]
    assert got == expected
    assert reader.topic_types == {"/log": "std_msgs/msg/String"}
    assert reader.messages_seen == len(msgs) and reader.messages_read == 3


@pytest.mark.parametrize("with_metadata", [True, False])
def test_bag_folder(tmp_path: Path, with_metadata: bool) -> None:
    msgs = _messages(5, 100)
    folder = _write(tmp_path / "scan_bag", msgs, compression="lz4")
    assert sorted(p.name for p in folder.iterdir()) == ["metadata.yaml", "scan_bag_0.mcap"]
    info = yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["message_count"] == len(msgs)
    assert info["relative_file_paths"] == ["scan_bag_0.mcap"]
    assert info["starting_time"]["nanoseconds_since_epoch"] == T0
    assert info["duration"]["nanoseconds"] == 10**9
    counts = {t["topic_metadata"]["name"]: t["message_count"]
              for t in info["topics_with_message_count"]}  # fmt: skip
    assert counts["/aacmm/scan_lines"] == 5
    qos = yaml.safe_load(info["topics_with_message_count"][0]["topic_metadata"]
                         ["offered_qos_profiles"])  # fmt: skip
    assert qos[0]["durability"] == "transient_local"  # /aacmm/scan_status
    if not with_metadata:
        (folder / "metadata.yaml").unlink()
    got = list(read_bag(folder))
    assert len(got) == len(msgs)
    for (_, m, _), (_, m2, _) in zip(msgs, got, strict=True):
        assert_same(m, m2)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_truncated_bag_yields_prefix_and_says_so(tmp_path: Path, compression: str) -> None:
    msgs = _messages(40, 300)
    path = _write(tmp_path / "t.mcap", msgs, compression=compression, chunk_size=20_000)
    raw = path.read_bytes()
    data_end = _summary_start(raw)
    recovered = []
    for frac in np.linspace(0.02, 0.98, 12):
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(raw[: int(frac * data_end)])
        got = []
        with pytest.raises(BagError, match=r"cut\.mcap: truncated .* message\(s\) read"):
            for item in read_bag(cut):
                got.append(item)
        for (t, m, s), (t2, m2, s2) in zip(msgs, got, strict=False):
            assert (t, s) == (t2, s2)
            assert_same(m, m2)
        lenient = read_bag(cut, strict=False)
        if got:
            assert [x[2] for x in lenient] == [x[2] for x in got]
            assert lenient.truncated and "truncated" in lenient.error
        else:  # nothing before the damage: an error in either mode
            with pytest.raises(BagError, match="truncated"):
                list(lenient)
        recovered.append(len(got))
    assert recovered == sorted(recovered) and recovered[-1] > 0.8 * len(msgs)


def _summary_start(raw: bytes) -> int:
    """Byte where the summary section starts (Footer: 8 magic bytes after 29 record bytes)."""
    return int(np.frombuffer(raw[-28:-20], dtype="<u8")[0])


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_truncated_inside_one_big_chunk_salvages_its_front(tmp_path: Path,
                                                           compression: str) -> None:  # fmt: skip
    # mcap drops the cut chunk; bagio decodes its front. zstd/lz4 decode block by block
    # (<= 128 KiB / 64 KiB), so the cut must be a few blocks in.
    msgs = _messages(120, 300)
    path = _write(tmp_path / "one.mcap", msgs, compression=compression, chunk_size=1 << 30)
    raw = path.read_bytes()
    (tmp_path / "half.mcap").write_bytes(raw[: _summary_start(raw) // 2])
    reader = read_bag(tmp_path / "half.mcap", strict=False)
    got = list(reader)
    assert reader.truncated and 0.3 * len(msgs) < len(got) < len(msgs)
    assert [s for _, _, s in got] == [s for _, _, s in msgs[: len(got)]]


@pytest.mark.parametrize("cut", [3, 8, 12])
def test_truncated_before_any_message_is_error(tmp_path: Path, cut: int) -> None:
    raw = _write(tmp_path / "x.mcap", _messages(2, 10)).read_bytes()
    (tmp_path / "c.mcap").write_bytes(raw[:cut])
    with pytest.raises(BagError, match="c.mcap"):
        list(read_bag(tmp_path / "c.mcap", strict=False))


def test_cut_in_summary_section_loses_nothing(bag: tuple[Path, list[tuple]],
                                              tmp_path: Path) -> None:  # fmt: skip
    path, msgs = bag
    (tmp_path / "s.mcap").write_bytes(path.read_bytes()[:-40])
    reader = read_bag(tmp_path / "s.mcap")
    assert len(list(reader)) == len(msgs) and not reader.truncated


def test_corrupt_chunk(tmp_path: Path) -> None:
    msgs = _messages(40, 300)
    path = _write(tmp_path / "k.mcap", msgs, chunk_size=20_000)
    raw = bytearray(path.read_bytes())
    mid = len(raw) // 2
    raw[mid : mid + 64] = bytes(64)
    (tmp_path / "bad.mcap").write_bytes(raw)
    with pytest.raises(BagError, match=r"bad\.mcap: corrupt"):
        list(read_bag(tmp_path / "bad.mcap"))
    lenient = read_bag(tmp_path / "bad.mcap", strict=False)
    got = list(lenient)
    assert 0 < len(got) < len(msgs) and not lenient.truncated and "corrupt" in lenient.error


def test_unknown_chunk_compression_is_corrupt(tmp_path: Path) -> None:
    raw = _write(tmp_path / "z.mcap", _messages(2, 10)).read_bytes()
    at = raw.index(b"\x04\x00\x00\x00zstd")  # the first chunk's compression string
    (tmp_path / "x.mcap").write_bytes(raw[:at] + b"\x04\x00\x00\x00zstx" + raw[at + 8 :])
    with pytest.raises(BagError, match=r"x\.mcap: corrupt: unknown chunk compression 'zstx'"):
        list(read_bag(tmp_path / "x.mcap", strict=False))


@pytest.mark.parametrize(
    ("content", "problem"),
    [(b"", "empty file"), (b"PK\x03\x04 not an mcap at all", "not an MCAP file"),
     (b"\x89MCAP0\r\nxx", "truncated")],
)  # fmt: skip
def test_empty_and_foreign_files(tmp_path: Path, content: bytes, problem: str) -> None:
    (tmp_path / "e.mcap").write_bytes(content)
    with pytest.raises(BagError, match=problem):
        list(read_bag(tmp_path / "e.mcap"))


def test_bag_without_messages(tmp_path: Path) -> None:
    with BagWriter(tmp_path / "none.mcap"):
        pass
    with pytest.raises(BagError, match="none.mcap: bag holds no messages"):
        list(read_bag(tmp_path / "none.mcap"))
    with pytest.raises(BagError, match="no messages"):
        bag_summary(tmp_path / "none.mcap")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(BagError, match="no .mcap file"):
        read_bag(tmp_path / "empty_dir")
    with pytest.raises(BagError, match="no such file"):
        read_bag(tmp_path / "absent.mcap")


def test_unknown_schema(tmp_path: Path) -> None:
    path = tmp_path / "u.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        sid = w.register_schema("nonexistent_msgs/msg/Foo", "ros2msg", b"int32 a\n")
        cid = w.register_channel("/foo", "cdr", sid)
        w.add_message(cid, log_time=5, data=b"\0\1\0\0\7\0\0\0", publish_time=5)
        sid2 = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data\n")
        cid2 = w.register_channel("/s", "cdr", sid2)
        w.add_message(cid2, log_time=6, data=serialize_message(String(data="ok")),
                      publish_time=6)  # fmt: skip
        w.finish()
    with pytest.raises(BagError, match="u.mcap: topic /foo: unknown schema"):
        list(read_bag(path))
    assert [m.data for _, m, _ in read_bag(path, topics=["/s"])] == ["ok"]
    assert [t for t, _, _ in read_bag(path, raw=True)] == ["/foo", "/s"]
    reader = read_bag(path, skip_unknown=True)
    assert [m.data for _, m, _ in reader] == ["ok"]
    assert len(reader.warnings) == 1 and "/foo: unknown schema" in reader.warnings[0]
    assert "skipped" in reader.warnings[0] and reader.error is None


def test_writer_validates_and_finishes_after_exception(tmp_path: Path) -> None:
    path = tmp_path / "w.mcap"
    with pytest.raises(RuntimeError, match="boom"):
        with BagWriter(path) as w:
            w.write("/a", String(data="kept"), 1)
            with pytest.raises(ValueError, match="stamp_ns"):
                w.write("/a", String(), -1)
            with pytest.raises(ValueError, match="absolute"):
                w.write("a", String(), 1)
            with pytest.raises(ValueError, match="already has type"):
                w.write("/a", Header(), 2)
            raise RuntimeError("boom")
    assert [m.data for _, m, _ in read_bag(path)] == ["kept"]
    with pytest.raises(ValueError, match="compression"):
        BagWriter(tmp_path / "z.mcap", compression="gzip")
    with pytest.raises(ValueError, match="durability"):
        TopicQos(durability="forever")


def _unchunked(path: Path, n: int) -> bytes:
    with open(path, "wb") as f:
        w = Writer(f, use_chunking=False, enable_data_crcs=True)
        w.start(profile="ros2")
        sid = w.register_schema("std_msgs/msg/String", "ros2msg",
                                message_definition("std_msgs/msg/String").encode())  # fmt: skip
        cid = w.register_channel("/s", "cdr", sid)
        for i in range(n):
            w.add_message(cid, log_time=i, data=serialize_message(String(data=f"m{i:03d}")),
                          publish_time=i)  # fmt: skip
        w.finish()
    return path.read_bytes()


def test_unchunked_file_truncation_and_data_crc(tmp_path: Path) -> None:
    raw = _unchunked(tmp_path / "u.mcap", 50)
    assert [m.data for _, m, _ in read_bag(tmp_path / "u.mcap")] == [f"m{i:03d}" for i in
                                                                      range(50)]  # fmt: skip
    (tmp_path / "t.mcap").write_bytes(raw[: _summary_start(raw) // 2])
    reader = read_bag(tmp_path / "t.mcap", strict=False)
    got = [m.data for _, m, _ in reader]
    assert reader.truncated and 15 < len(got) < 35
    assert got == [f"m{i:03d}" for i in range(len(got))]
    bad = bytearray(raw)
    at = bytes(bad).index(b"m025")
    bad[at : at + 4] = b"m999"
    (tmp_path / "c.mcap").write_bytes(bad)
    reader = read_bag(tmp_path / "c.mcap", strict=False)
    assert len(list(reader)) == 50 and "data section CRC" in reader.error

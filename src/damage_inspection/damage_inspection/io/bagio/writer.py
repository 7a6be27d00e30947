"""Writing ROS 2 messages to a rosbag2-compatible MCAP file or bag folder (what ``ros2 bag
record -s mcap`` writes; the package docstring)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from damage_inspection.io.bagio.definitions import (
    message_definition,
    split_type,
    type_hash,
    type_name_of,
)
from damage_inspection.io.bagio.errors import BagError
from damage_inspection.io.bagio.recorded_qos import DEFAULT_QOS, TopicQos

DEFAULT_CHUNK_SIZE = 768 * 1024  # rosbag2's MCAP default


#: Messages up to this size are written without trailing alignment padding (the line clouds,
#: larger, end on their last field).
_TRIM_MAX_BYTES = 1 << 16


def trim_trailing_padding(msg: Any, data: bytes) -> bytes:
    """``data`` (``msg`` serialised) without the alignment padding Fast CDR leaves after a
    message's last field (4 uninitialised bytes after an empty ``float64[]`` at the end).

    Readers that check a message's length against its fields (``rosbags``) reject those bytes;
    the shortest prefix that still deserialises to ``msg`` is what the message holds.
    """
    from rclpy.serialization import deserialize_message

    best = data
    # Whole 4-byte words only: a CDR stream is padded to 4 by every writer and reader.
    for size in range((len(data) - 1) // 4 * 4, max(3, len(data) - 8), -4):
        try:
            same = deserialize_message(data[:size], type(msg)) == msg
        except Exception:  # noqa: BLE001 - a cut into a field: that prefix is too short
            break
        if not same:
            break
        best = data[:size]
    return best


@dataclass
class _TopicState:
    channel_id: int
    type_name: str
    qos: TopicQos
    count: int = 0


class BagWriter:
    """Write ROS 2 messages to a rosbag2-compatible MCAP file or bag folder.

    Use as a context manager; the file is finished (summary, index) on exit, also after an
    exception, so what was written stays readable.

    Parameters
    ----------
    path : path-like
        ``*.mcap``: a single file. Otherwise a bag folder holding ``<name>_0.mcap`` and
        ``metadata.yaml`` (created; an existing folder's bag files are replaced).
    compression : {"zstd", "lz4", "none"}
        Chunk compression (rosbag2's MCAP default is zstd).
    chunk_size : int
        Bytes per chunk, > 0.
    qos : dict of topic to TopicQos, optional
        Offered QoS to record per topic; the default is ``DEFAULT_QOS`` then ``TopicQos()``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        compression: str = "zstd",
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        qos: dict[str, TopicQos] | None = None,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                 "none": CompressionType.NONE}  # fmt: skip
        if compression not in kinds:
            raise ValueError(f"compression must be one of {sorted(kinds)}, got {compression!r}")
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0, got {chunk_size}")
        self.path = Path(path)
        self._folder: Path | None = None
        if self.path.suffix == ".mcap":
            self.file = self.path
        else:
            self._folder = self.path
            self._folder.mkdir(parents=True, exist_ok=True)
            for old in [*self._folder.glob("*.mcap"), self._folder / "metadata.yaml"]:
                old.unlink(missing_ok=True)
            self.file = self._folder / f"{self._folder.name}_0.mcap"
        self._qos = {**DEFAULT_QOS, **(qos or {})}
        try:
            self._stream = open(self.file, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise BagError(f"{self.file}: cannot write ({exc.strerror or exc})") from None
        self._writer = Writer(self._stream, chunk_size=chunk_size, compression=kinds[compression])
        self._writer.start(profile="ros2", library="damage_inspection.io.bagio")
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, _TopicState] = {}
        self.message_count = 0
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self._closed = False

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def add_topic(self, topic: str, msg_type: type | str, qos: TopicQos | None = None) -> None:
        """Register ``topic`` with its type (done by ``write`` on first use otherwise)."""
        type_name = msg_type if isinstance(msg_type, str) else type_name_of(msg_type)
        split_type(type_name)
        if topic in self._topics:
            if self._topics[topic].type_name != type_name:
                raise ValueError(
                    f"topic {topic} already has type {self._topics[topic].type_name}, "
                    f"not {type_name}"
                )
            return
        if not topic.startswith("/"):
            raise ValueError(f"topic must be an absolute name starting with '/', got {topic!r}")
        if type_name not in self._schemas:
            try:
                text = message_definition(type_name)
            except LookupError as exc:
                raise BagError(f"{self.file}: cannot record {type_name}: {exc}") from None
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding="ros2msg", data=text.encode("utf-8")
            )
        chosen = qos or self._qos.get(topic, TopicQos())
        channel_id = self._writer.register_channel(
            topic=topic,
            message_encoding="cdr",
            schema_id=self._schemas[type_name],
            metadata={"offered_qos_profiles": chosen.to_yaml(),
                      "topic_type_hash": type_hash(type_name)},
        )  # fmt: skip
        self._topics[topic] = _TopicState(channel_id, type_name, chosen)

    def write(self, topic: str, msg: Any, stamp_ns: int, publish_ns: int | None = None) -> None:
        """Serialise ``msg`` (CDR) and append it with log time ``stamp_ns`` (ns since epoch)."""
        from rclpy.serialization import serialize_message

        data = serialize_message(msg)
        if len(data) <= _TRIM_MAX_BYTES:
            data = trim_trailing_padding(msg, data)
        self.write_serialized(topic, type_name_of(msg), data, stamp_ns, publish_ns)

    def write_serialized(
        self,
        topic: str,
        type_name: str,
        data: bytes,
        stamp_ns: int,
        publish_ns: int | None = None,
    ) -> None:
        """Append an already CDR-serialised message of ``type_name``."""
        if self._closed:
            raise ValueError(f"{self.file}: writer is closed")
        stamp_ns = int(stamp_ns)
        if stamp_ns < 0:
            raise ValueError(f"stamp_ns must be >= 0, got {stamp_ns}")
        self.add_topic(topic, type_name)
        state = self._topics[topic]
        self._writer.add_message(
            channel_id=state.channel_id,
            log_time=stamp_ns,
            data=bytes(data),
            publish_time=stamp_ns if publish_ns is None else int(publish_ns),
            sequence=state.count,
        )
        state.count += 1
        self.message_count += 1
        self.start_ns = stamp_ns if self.start_ns is None else min(self.start_ns, stamp_ns)
        self.end_ns = stamp_ns if self.end_ns is None else max(self.end_ns, stamp_ns)

    def close(self) -> None:
        """Finish the MCAP file (summary and index) and, for a folder, write metadata.yaml."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._stream.close()
        if self._folder is not None:
            self._write_metadata()

    def _write_metadata(self) -> None:
        import yaml

        start = self.start_ns or 0
        duration = (self.end_ns or 0) - start
        topics = [
            {"topic_metadata": {"name": t, "type": s.type_name, "serialization_format": "cdr",
                                "offered_qos_profiles": s.qos.to_yaml(),
                                "type_description_hash": type_hash(s.type_name)},
             "message_count": s.count}
            for t, s in self._topics.items()
        ]  # fmt: skip
        info = {
            "version": 9,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self.message_count,
            "topics_with_message_count": topics,
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.file.name],
            "files": [{"path": self.file.name,
                       "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration},
                       "message_count": self.message_count}],
            "custom_data": None,
            "ros_distro": "jazzy",
        }  # fmt: skip
        folder = self._folder if self._folder is not None else self.path
        text = yaml.safe_dump({"rosbag2_bagfile_information": info}, sort_keys=False)
        (folder / "metadata.yaml").write_text(text, encoding="utf-8")

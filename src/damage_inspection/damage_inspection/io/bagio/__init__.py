"""rosbag2-compatible MCAP bags: writing and reading ROS 2 messages without rosbag2_py.

What is written is what Jazzy's ``ros2 bag record -s mcap`` writes:

- MCAP profile ``ros2``; one schema per message type named ``pkg/msg/Type``, encoding
  ``ros2msg``, data = the *full* definition text as rosbag2's ``LocalMessageDefinitionSource``
  builds it (the type's ``.msg`` text, then for each dependency, depth first, sorted, each once:
  a newline, a line of 80 ``=``, ``MSG: pkg/Type`` and its text), so readers that decode from the
  schema alone (Foxglove, ``mcap_ros2``) work;
- message encoding ``cdr``, payload ``rclpy.serialization.serialize_message(msg)``;
- channel metadata ``offered_qos_profiles`` (YAML, metadata version 9 strings) and
  ``topic_type_hash`` (RIHS01 from ``share/<pkg>/msg/<Type>.json``).

A path ending in ``.mcap`` is a single file that stands on its own; any other path is a bag
folder (``<name>_0.mcap`` + ``metadata.yaml``).

Reading goes through the records in file order with ``mcap``'s ``StreamReader`` rather than the
summary index, so a bag cut short (a recorder killed, a copy interrupted) still yields every
message before the damage and says that it was truncated; the whole records at the front of the
chunk the cut went through, which ``mcap`` drops with it, are decompressed and read too.
rclpy (``rclpy.serialization``) and the message packages are imported lazily.

The package: ``definitions`` (message types, definition texts, type hashes), ``recorded_qos``
(the offered QoS a bag records), ``writer`` (:class:`BagWriter`), ``reader``
(:func:`read_bag`, :func:`bag_summary`), ``errors`` (:class:`BagError`); their API is
re-exported here.
"""

from damage_inspection.io.bagio.definitions import (
    message_definition,
    resolve_type,
    type_hash,
    type_name_of,
)
from damage_inspection.io.bagio.errors import BagError
from damage_inspection.io.bagio.reader import (
    BagReader,
    BagSummary,
    TopicSummary,
    bag_summary,
    read_bag,
)
from damage_inspection.io.bagio.recorded_qos import DEFAULT_QOS, TopicQos
from damage_inspection.io.bagio.writer import BagWriter, trim_trailing_padding

__all__ = [
    "DEFAULT_QOS",
    "BagError",
    "BagReader",
    "BagSummary",
    "BagWriter",
    "TopicQos",
    "TopicSummary",
    "bag_summary",
    "message_definition",
    "read_bag",
    "resolve_type",
    "trim_trailing_padding",
    "type_hash",
    "type_name_of",
]

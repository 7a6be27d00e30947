"""The offered QoS a bag records for each topic, as yaml-cpp writes rosbag2's
``offered_qos_profiles``, and the contract topics' own."""

from __future__ import annotations

from dataclasses import dataclass

#: rmw's "infinite" duration as Jazzy's rosbag2 writes it into offered_qos_profiles.
_INFINITE = (9223372036, 854775807)


@dataclass(frozen=True)
class TopicQos:
    """The offered QoS recorded for a topic (what ``ros2 bag play`` will offer again).

    ``reliability`` in {"reliable", "best_effort"}, ``durability`` in {"volatile",
    "transient_local"}, ``history`` in {"keep_last", "keep_all"}, ``depth`` >= 0.
    """

    reliability: str = "reliable"
    durability: str = "volatile"
    history: str = "keep_last"
    depth: int = 10

    def __post_init__(self) -> None:
        if self.reliability not in ("reliable", "best_effort"):
            raise ValueError(f"reliability must be reliable/best_effort, got {self.reliability}")
        if self.durability not in ("volatile", "transient_local"):
            raise ValueError(f"durability must be volatile/transient_local, got {self.durability}")
        if self.history not in ("keep_last", "keep_all"):
            raise ValueError(f"history must be keep_last/keep_all, got {self.history}")
        if self.depth < 0:
            raise ValueError(f"depth must be >= 0, got {self.depth}")

    def to_yaml(self) -> str:
        """One-profile ``offered_qos_profiles`` text as yaml-cpp's ``YAML::Dump`` writes it."""
        sec, nsec = _INFINITE

        def duration(key: str) -> str:
            return f"  {key}:\n    sec: {sec}\n    nsec: {nsec}\n"

        return (
            f"- history: {self.history}\n  depth: {self.depth}\n"
            f"  reliability: {self.reliability}\n  durability: {self.durability}\n"
            + duration("deadline") + duration("lifespan")
            + "  liveliness: automatic\n" + duration("liveliness_lease_duration")
            + "  avoid_ros_namespace_conventions: false"
        )  # fmt: skip


#: The QoS of the external contract's topics (docs/CONTRACT.md, Topics); others get TopicQos().
DEFAULT_QOS: dict[str, TopicQos] = {
    "/aacmm/scan_lines": TopicQos(history="keep_all", depth=0),
    "/aacmm/scan_status": TopicQos(durability="transient_local"),
    "/inspection/damage_report": TopicQos(durability="transient_local", depth=10),
    "/inspection/damage_markers": TopicQos(durability="transient_local", depth=1),
}

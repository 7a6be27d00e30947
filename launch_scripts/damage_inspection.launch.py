"""launch_ros launch file for stock ROS 2 installs: the seven nodes of nodes.yaml.

    ros2 launch launch_scripts/damage_inspection.launch.py bag_path:=/path/scan.mcap rate:=1.0
    ros2 launch launch_scripts/damage_inspection.launch.py namespace:=arm1   # /arm1/inspection/...

Reads the same node table (nodes.yaml) and parameter file (params.yaml) as the rclpy-only
launcher (``damage-inspect launch``), so both start the same suite.
"""

from __future__ import annotations

from pathlib import Path

import yaml
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

HERE = Path(__file__).resolve().parent


def _table_dir() -> Path:
    """This folder in a checkout, or the package's share/launch when installed."""
    if (HERE / "nodes.yaml").is_file():
        return HERE
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory("damage_inspection")) / "launch"


def generate_launch_description() -> LaunchDescription:
    folder = _table_dir()
    table = yaml.safe_load((folder / "nodes.yaml").read_text())
    params = str(folder / "params.yaml")
    bag_path = LaunchConfiguration("bag_path")
    rate = LaunchConfiguration("rate")
    namespace = LaunchConfiguration("namespace")
    actions = [
        DeclareLaunchArgument("bag_path", default_value="", description="bag to replay"),
        DeclareLaunchArgument("rate", default_value="1.0", description="replay speed"),
        DeclareLaunchArgument("namespace", default_value="",
                              description="namespace of every node and topic (e.g. arm1)"),
    ]
    for row in table["nodes"]:
        parameters: list = [params]
        if row["name"] == "scan_replayer":
            parameters.append({"bag_path": bag_path, "rate": rate})
        actions.append(Node(
            package=row.get("package", "damage_inspection"),
            executable=row["executable"],
            name=row["name"],
            namespace=namespace,
            parameters=parameters,
            arguments=[str(a) for a in row.get("args", [])],
            respawn=bool(row.get("respawn", True)),
            respawn_delay=0.5,
            output="screen",
        ))
    return LaunchDescription(actions)

"""The launch_ros launch file reads the same node table and parameters as the rclpy launcher.

``launch`` and ``launch_ros`` are not installable from PyPI (docs/ARCHITECTURE.md), so the file
is run here against a stand-in of the four classes it uses that records their arguments: this
checks the file's own logic (table, parameters, arguments, respawn), not launch_ros itself.
"""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

import pytest
import yaml

from damage_inspection.ros.launcher import default_node_table, default_params_file, load_node_table

LAUNCH_FILE = Path(__file__).resolve().parents[1] / "launch_scripts/damage_inspection.launch.py"


class _Recorded:
    def __init__(self, *args, **kwargs) -> None:
        self.args, self.kwargs = args, kwargs


@pytest.fixture
def launch_stand_in(monkeypatch: pytest.MonkeyPatch) -> None:
    names = {"launch": ["LaunchDescription"], "launch.actions": ["DeclareLaunchArgument"],
             "launch.substitutions": ["LaunchConfiguration"], "launch_ros": [],
             "launch_ros.actions": ["Node"]}
    for module, classes in names.items():
        mod = types.ModuleType(module)
        for cls in classes:
            setattr(mod, cls, type(cls, (_Recorded,), {}))
        monkeypatch.setitem(sys.modules, module, mod)


def _load(path: Path):
    spec = importlib.util.spec_from_file_location("damage_inspection_launch", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_launch_file_starts_the_launchers_node_table(launch_stand_in) -> None:
    description = _load(LAUNCH_FILE).generate_launch_description()
    actions = description.args[0]
    declared = [a for a in actions if type(a).__name__ == "DeclareLaunchArgument"]
    nodes = [a.kwargs for a in actions if type(a).__name__ == "Node"]
    assert sorted(a.args[0] for a in declared) == ["bag_path", "namespace", "rate"]
    table = load_node_table(default_node_table())
    assert [n["name"] for n in nodes] == [s.name for s in table]
    for node, spec in zip(nodes, table, strict=True):
        assert (node["package"], node["executable"], node["respawn"], node["arguments"]) == (
            spec.package, spec.executable, spec.respawn, spec.extra_args)
        assert node["namespace"].args == ("namespace",)
        params_file = Path(node["parameters"][0])
        assert params_file.resolve() == Path(default_params_file()).resolve()
        # Every node the launch file starts has its parameters in that file.
        assert f"/**/{spec.name}" in yaml.safe_load(params_file.read_text())
    replayer = nodes[[s.name for s in table].index("scan_replayer")]
    overrides = replayer["parameters"][1]
    assert sorted(overrides) == ["bag_path", "rate"]
    assert overrides["bag_path"].args == ("bag_path",)


def test_launch_file_passes_a_rows_extra_arguments(launch_stand_in, tmp_path: Path) -> None:
    folder = tmp_path / "launch"
    folder.mkdir()
    (folder / "damage_inspection.launch.py").write_text(LAUNCH_FILE.read_text())
    (folder / "params.yaml").write_text("cleaner: {ros__parameters: {}}\n")
    (folder / "nodes.yaml").write_text(yaml.safe_dump({"nodes": [
        {"name": "cleaner", "executable": "cleaner", "args": ["--log-level", "debug"],
         "respawn": False}]}))
    description = _load(folder / "damage_inspection.launch.py").generate_launch_description()
    (node,) = [a.kwargs for a in description.args[0] if type(a).__name__ == "Node"]
    assert node["arguments"] == ["--log-level", "debug"] and node["respawn"] is False
    assert node["parameters"] == [str(folder / "params.yaml")]


def test_the_rviz_file_shows_the_suites_own_topics_and_frames() -> None:
    """The shipped .rviz file is YAML whose topics and frames are the contract's (RViz itself
    is not installable here)."""
    from damage_inspection.ros.qos import TOPIC_DAMAGE_MARKERS, TOPIC_SCAN_LINES

    config = yaml.safe_load((LAUNCH_FILE.parent / "damage_inspection.rviz").read_text())
    manager = config["Visualization Manager"]
    topics = {d["Topic"]["Value"] for d in manager["Displays"] if "Topic" in d}
    assert topics == {TOPIC_DAMAGE_MARKERS, TOPIC_SCAN_LINES}
    assert any(d["Class"] == "rviz_default_plugins/TF" for d in manager["Displays"])
    assert manager["Global Options"]["Fixed Frame"] == "aacmm_base"
    assert manager["Views"]["Current"]["Target Frame"] == "inspected_part"

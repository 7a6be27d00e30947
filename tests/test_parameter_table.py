"""One parameter table: what each node declares, its YAML file and the contract agree.

Every node of the node table is built in this process and asked for its parameters (name,
type, description, range). The parameter file must set each of them (and nothing else), within
its range and of its type, and docs/CONTRACT.md must list each by name with its default: a
parameter cannot be added, renamed or re-ranged in one place and forgotten in the others.
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest
import yaml

pytestmark = pytest.mark.dds

ROOT = Path(__file__).resolve().parent.parent
LAUNCH = ROOT / "launch_scripts"
CONTRACT = ROOT / "docs" / "CONTRACT.md"
#: rclpy declares these on every node.
BUILT_IN = {"use_sim_time", "start_type_description_service"}
CLASSES = {
    "scan_replayer": "ScanReplayer", "cleaner": "Cleaner", "feature_fitter": "FeatureFitter",
    "slicer_cwt": "SlicerCwt", "lstm_classifier": "LstmClassifier",
    "damage_publisher": "DamagePublisher", "inspector": "Inspector",
}


@pytest.fixture(scope="module")
def declared() -> dict[str, dict[str, tuple]]:
    """``{node: {parameter: (type name, default, description, (lo, hi) or None)}}``."""
    import rclpy
    from rcl_interfaces.msg import ParameterType

    type_names = {ParameterType.PARAMETER_BOOL: "bool", ParameterType.PARAMETER_INTEGER: "int",
                  ParameterType.PARAMETER_DOUBLE: "double",
                  ParameterType.PARAMETER_STRING: "string"}
    table: dict[str, dict[str, tuple]] = {}
    rclpy.init()
    try:
        for row in yaml.safe_load((LAUNCH / "nodes.yaml").read_text())["nodes"]:
            name = row["executable"]
            module = importlib.import_module(f"damage_inspection.nodes.{name}")
            node = getattr(module, CLASSES[name])()
            try:
                params = {}
                for pname in node._parameters:  # noqa: SLF001 - the declared set, in order
                    if pname in BUILT_IN:
                        continue
                    desc = node.describe_parameter(pname)
                    ranges = list(desc.floating_point_range) + list(desc.integer_range)
                    bounds = (ranges[0].from_value, ranges[0].to_value) if ranges else None
                    params[pname] = (type_names.get(desc.type, str(desc.type)),
                                     node.get_parameter(pname).value, desc.description, bounds)
                table[name] = params
            finally:
                node.destroy_node()
    finally:
        rclpy.try_shutdown()
    return table


def test_every_parameter_has_a_description_and_numbers_a_range(declared) -> None:
    missing = [f"{n}.{p}" for n, ps in declared.items() for p, (_t, _d, desc, _b) in ps.items()
               if not desc.strip()]
    unranged = [f"{n}.{p}" for n, ps in declared.items() for p, (t, _d, _s, b) in ps.items()
                if t in ("int", "double") and b is None]
    assert not missing and not unranged, (missing, unranged)


def _pipeline_names() -> set[str]:
    """The pipeline's parameters (``DetectParams``), which every stage node declares."""
    import dataclasses

    from damage_inspection.pipeline import DetectParams

    return {f.name for f in dataclasses.fields(DetectParams)}


def test_the_nodes_declare_the_pipeline_table_as_it_is_written(declared) -> None:
    """Name, description, range and default of every pipeline and cleaning parameter come from
    its one declaration (``core/parameters.py`` specs on ``DetectParams``/``CleanParams``)."""
    from damage_inspection.clean.cleaning import CleanParams
    from damage_inspection.core.parameters import specs
    from damage_inspection.pipeline import DetectParams

    rows = [(DetectParams(), n, s) for n, s in specs(DetectParams).items()]
    rows += [(CleanParams(), n, s) for n, s in specs(CleanParams).items()]
    problems = []
    for defaults, name, spec in rows:
        if not spec.node:
            continue
        ros = spec.ros_name or name
        where = [node for node, table in declared.items() if ros in table]
        if not where:
            problems.append(f"{ros}: declared by no node")
        default = getattr(defaults, name)
        for node in where:
            _kind, value, desc, bounds = declared[node][ros]
            if desc != spec.description or bounds != spec.ros_range:
                problems.append(f"{node}.{ros}: {desc!r} {bounds} against the table's "
                                f"{spec.description!r} {spec.ros_range}")
            if value != (spec.none_as if default is None else default):
                problems.append(f"{node}.{ros}: default {value!r}, the table's {default!r}")
    assert not problems, "\n".join(problems)


def test_the_parameter_file_sets_every_declared_parameter_and_no_other(declared) -> None:
    """A node's own parameters are all in its section; a pipeline parameter (declared by every
    stage node, used by one or two) is set in at least one; nothing undeclared is set."""
    params = yaml.safe_load((LAUNCH / "params.yaml").read_text())
    shared = _pipeline_names()
    problems = []
    set_anywhere: set[str] = set()
    for node, table in declared.items():
        # Keys match the node in any namespace (launch_scripts/params.yaml).
        given = params.get(f"/**/{node}", {}).get("ros__parameters", {})
        set_anywhere |= set(given)
        problems += [f"{node}.{p}: in params.yaml, not declared" for p in given
                     if p not in table]
        problems += [f"{node}.{p}: declared, not in params.yaml" for p in table
                     if p not in given and p not in shared]
        for p, value in given.items():
            if p not in table:
                continue
            kind, _default, _desc, bounds = table[p]
            expected = {"bool": bool, "int": int, "double": float, "string": str}.get(kind)
            if expected is float and isinstance(value, int) and not isinstance(value, bool):
                problems.append(f"{node}.{p}: {value!r} is an integer, the parameter a double")
            elif expected is not None and not isinstance(value, expected):
                problems.append(f"{node}.{p}: {value!r} is not a {kind}")
            elif bounds and not bounds[0] <= value <= bounds[1]:
                problems.append(f"{node}.{p}: {value!r} outside {bounds}")
    declared_shared = {p for table in declared.values() for p in table} & shared
    problems += [f"{p}: declared by the stage nodes, set in no section of params.yaml"
                 for p in sorted(declared_shared - set_anywhere)]
    assert not problems, "\n".join(problems)


def _same(cell: str, default: object) -> bool:
    """Whether a contract table cell states ``default`` (numbers compared as numbers)."""
    cell = cell.strip("`").strip()
    if isinstance(default, bool):
        return cell.lower() == str(default).lower()
    if isinstance(default, int | float):
        try:
            return abs(float(cell.replace(",", "")) - float(default)) <= 1e-12 * max(
                1.0, abs(float(default)))
        except ValueError:
            return False
    return cell.strip('"') == str(default)


def test_the_contract_lists_every_parameter_with_its_default(declared) -> None:
    text = CONTRACT.read_text()
    section = text[text.index("## Node parameters"):text.index("## Error behaviour")]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        names = [c.strip("`") for c in cells if re.fullmatch(r"`[a-z_]+`", c)]
        if names and len(cells) >= 3:
            # "| `name` | type | default |" or "| `node` | `name` | type | default |"
            name = names[-1] if len(names) > 1 and names[0] in declared else names[0]
            at = cells.index(f"`{name}`")
            rows.setdefault(name, []).append(cells[at + 2] if at + 2 < len(cells) else "")
    problems = []
    for node, table in declared.items():
        for p, (_kind, default, _desc, _bounds) in table.items():
            if p not in rows:
                problems.append(f"{node}.{p}: not in docs/CONTRACT.md's parameter tables")
                continue
            if not any(_same(cell, default) for cell in rows[p]):
                problems.append(f"{node}.{p}: default {default!r}, the contract says {rows[p]}")
    assert not problems, "\n".join(problems)


def test_detect_without_options_runs_the_pipeline_as_the_nodes_do() -> None:
    """The CLI's defaults are the pipeline's (``DetectParams``), not copies that can drift."""
    from damage_inspection.cli.detect_file import params_from_args
    from damage_inspection.cli.main import build_parser
    from damage_inspection.pipeline import DetectParams

    args = build_parser().parse_args(["detect", "scan.mcap", "--report", "r.json"])
    assert params_from_args(args) == DetectParams()
    params = yaml.safe_load((LAUNCH / "params.yaml").read_text())
    shipped = {k: v for section in params.values() for k, v in section["ros__parameters"].items()}
    for name in _pipeline_names() & set(shipped):
        assert shipped[name] == getattr(DetectParams(), name), name


@pytest.mark.parametrize("end", [0, 1], ids=["lower bounds", "upper bounds"])
def test_every_node_starts_with_its_numbers_at_their_bounds(declared, end) -> None:
    """Each node is built with every ranged parameter at one end of its range (integers for
    doubles where the bound is whole, as a YAML file or ``-p rate:=2`` gives them)."""
    import rclpy

    for name, table in declared.items():
        args = ["--ros-args"]
        for p, (_kind, _default, _desc, bounds) in table.items():
            if bounds is not None:
                value = bounds[end]
                args += ["-p", f"{p}:={int(value) if float(value).is_integer() else value}"]
        rclpy.init(args=args)
        try:
            module = importlib.import_module(f"damage_inspection.nodes.{name}")
            node = getattr(module, CLASSES[name])()
            for p, (_kind, _default, _desc, bounds) in table.items():
                if bounds is not None:
                    assert node.get_parameter(p).value == pytest.approx(bounds[end]), (name, p)
            node.destroy_node()
        finally:
            rclpy.try_shutdown()

"""The library's layers: a module imports only from its own layer or from the layers below it.

The order is the one the package docstring states (``damage_inspection/__init__.py``). Every
import counts, at module level or inside a function, absolute or relative.
"""

from __future__ import annotations

import ast
from pathlib import Path

import damage_inspection

PACKAGE = Path(damage_inspection.__file__).resolve().parent

#: Layer of each subpackage (or top-level module), lowest first. ``detect`` and ``sim`` share a
#: rank but must not import each other: the simulator knows nothing of the detector.
LAYERS = {
    "core": 0,
    "clean": 1,
    "geometry": 2,
    "detect": 3,
    "sim": 3,
    "pipeline": 4,
    "io": 5,
    "learn": 6,
    "ros": 7,
    "nodes": 8,
    "cli": 9,
}


def _layer_of(module: str) -> str | None:
    """Layer of a dotted module name inside the package, None for the package itself."""
    parts = module.split(".")
    if parts[0] != "damage_inspection" or len(parts) < 2:
        return None
    # The package's own attributes (``__version__``) belong to no layer; modules outside the
    # layers are caught by test_every_module_belongs_to_a_layer.
    return parts[1] if parts[1] in LAYERS else None


def _imports(path: Path, root: Path = PACKAGE) -> list[tuple[int, str]]:
    """(line, absolute module) of every import of the package in one source file."""
    module = "damage_inspection." + ".".join(path.relative_to(root).with_suffix("").parts)
    package = module.rsplit(".", 1)[0] if path.name != "__init__.py" else module
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            if name == "damage_inspection":  # ``from damage_inspection import io``
                found += [(node.lineno, f"{name}.{alias.name}") for alias in node.names]
            else:
                found.append((node.lineno, name))
    return [(line, name) for line, name in found if name.startswith("damage_inspection.")]


def _sources() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py"))


def test_every_module_belongs_to_a_layer() -> None:
    strays = []
    for path in _sources():
        rel = path.relative_to(PACKAGE)
        if rel == Path("__init__.py"):
            continue
        top = rel.parts[0].removesuffix(".py")
        if top not in LAYERS:
            strays.append(str(rel))
    assert not strays, f"modules outside the layers {sorted(LAYERS)}: {strays}"


def test_no_module_imports_a_higher_layer() -> None:
    upward = []
    for path in _sources():
        rel = path.relative_to(PACKAGE)
        own = rel.parts[0].removesuffix(".py")
        if own not in LAYERS:
            continue
        for line, name in _imports(path):
            other = _layer_of(name)
            if other is None or other == own:
                continue
            if LAYERS[other] >= LAYERS[own]:
                upward.append(f"{rel}:{line} ({own}) imports {name} ({other})")
    assert not upward, "imports against the layers:\n" + "\n".join(upward)


def test_the_layers_below_io_do_not_import_ros() -> None:
    ros_roots = ("rclpy", "sensor_msgs", "std_msgs", "geometry_msgs", "builtin_interfaces",
                 "damage_inspection_msgs", "rcl_interfaces", "visualization_msgs")
    offenders = []
    for path in _sources():
        rel = path.relative_to(PACKAGE)
        own = rel.parts[0].removesuffix(".py")
        if LAYERS.get(own, 99) >= LAYERS["io"]:
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{rel}:{node.lineno} imports {n}" for n in names
                          if n.split(".")[0] in ros_roots]
    assert not offenders, "ROS imports below io:\n" + "\n".join(offenders)


def test_the_checker_sees_an_upward_import(tmp_path: Path) -> None:
    """The test above would pass on a checker that never finds anything: show it finds one."""
    fake = tmp_path / "damage_inspection"
    (fake / "core").mkdir(parents=True)
    (fake / "__init__.py").write_text("")
    (fake / "core" / "__init__.py").write_text("")
    (fake / "core" / "bad.py").write_text(
        "def f():\n    from ..detect import slicing\n    import damage_inspection.cli.main\n")
    found = _imports(fake / "core" / "bad.py", root=fake)
    assert [name for _, name in found] == [
        "damage_inspection.detect", "damage_inspection.cli.main"]

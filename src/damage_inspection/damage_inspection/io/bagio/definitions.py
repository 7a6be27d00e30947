"""Message types and their definitions as rosbag2 records them: the type of a message, its
class (imported lazily), the full definition text a schema holds and its RIHS01 type hash."""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import re
import sys
from functools import cache
from pathlib import Path
from typing import Any

_DELIMITER = "=" * 80 + "\n"


def type_name_of(msg_or_type: Any) -> str:
    """``"pkg/msg/Type"`` of an rclpy message instance or class."""
    cls = msg_or_type if isinstance(msg_or_type, type) else type(msg_or_type)
    parts = cls.__module__.split(".")
    if len(parts) < 2 or parts[1] not in ("msg", "srv", "action"):
        raise ValueError(f"{cls.__module__}.{cls.__name__} is not a ROS 2 message class")
    return f"{parts[0]}/{parts[1]}/{cls.__name__}"


def split_type(type_name: str) -> tuple[str, str, str]:
    parts = type_name.split("/")
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    if len(parts) == 3 and all(parts):
        return parts[0], parts[1], parts[2]
    raise ValueError(f"type name must be 'pkg/msg/Type' or 'pkg/Type', got {type_name!r}")


def resolve_type(type_name: str) -> type:
    """Import the message class for ``pkg/msg/Type`` (``rosidl_runtime_py`` is not on pip).

    Raises ``LookupError`` when it cannot be imported.
    """
    pkg, ns, name = split_type(type_name)
    try:
        cls = getattr(importlib.import_module(f"{pkg}.{ns}"), name)
    except (ImportError, AttributeError) as exc:
        raise LookupError(f"message type {type_name} is not importable ({exc})") from None
    return cls


@cache
def _share_dir(pkg: str) -> Path:
    """``<prefix>/share/<pkg>``: through ament_index, else next to the Python package."""
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory(pkg))
    except Exception:  # noqa: BLE001 - no AMENT_PREFIX_PATH, or not registered: try on
        pass
    candidates = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    try:
        spec = importlib.util.find_spec(pkg)
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin:
        # <prefix>/lib/pythonX.Y/site-packages/<pkg>/__init__.py (wheels, colcon installs)
        candidates.append(Path(spec.origin).resolve().parents[4])
    candidates.append(Path(sys.prefix))
    for prefix in candidates:
        if (prefix / "share" / pkg).is_dir():
            return prefix / "share" / pkg
    raise LookupError(f"no share/{pkg} directory found (AMENT_PREFIX_PATH, {sys.prefix})")


# rosbag2's MSG_FIELD_TYPE_REGEX: the first word of each line is a field type.
_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")


_PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
               "int32", "uint32", "int64", "uint64", "string"}  # fmt: skip


def _msg_text(type_name: str) -> str:
    pkg, ns, name = split_type(type_name)
    path = _share_dir(pkg) / ns / f"{name}.msg"
    try:
        return path.read_text(encoding="utf-8")
    except OSError:
        raise LookupError(f"no definition {path} for {type_name}") from None


def _msg_dependencies(text: str, pkg: str) -> list[str]:
    deps = set()
    for match in _FIELD_TYPE.finditer(text):
        word = match.group(1)
        if word in _PRIMITIVES:
            continue
        deps.add(word if "/" in word else f"{pkg}/{word}")
    return sorted(deps)


@cache
def message_definition(type_name: str) -> str:
    """The full ``ros2msg`` definition of ``pkg/msg/Type`` exactly as rosbag2 (Jazzy) stores it.

    Raises ``LookupError`` when a ``.msg`` file is missing.
    """
    seen: set[str] = set()

    def expand(name: str, depth: int) -> str:
        if depth <= 0:
            raise LookupError(f"definition of {type_name} nests too deep")
        text = _msg_text(name)
        out = text
        for dep in _msg_dependencies(text, split_type(name)[0]):
            if dep not in seen:
                seen.add(dep)
                out += "\n" + _DELIMITER + f"MSG: {dep}\n" + expand(dep, depth - 1)
        return out

    return expand(type_name, 50)


@cache
def type_hash(type_name: str) -> str:
    """The RIHS01 hash of ``pkg/msg/Type`` from its ``.json`` type description ("" if none)."""
    pkg, ns, name = split_type(type_name)
    try:
        doc = json.loads((_share_dir(pkg) / ns / f"{name}.json").read_text(encoding="utf-8"))
    except (OSError, ValueError, LookupError):
        return ""
    full = f"{pkg}/{ns}/{name}"
    for entry in doc.get("type_hashes", []):
        if entry.get("type_name") == full:
            return str(entry.get("hash_string", ""))
    return ""

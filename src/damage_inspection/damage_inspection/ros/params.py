"""Declaring node parameters with descriptions and ranges (refused at start-up when out of range).

rclpy checks ``FloatingPointRange``/``IntegerRange`` on every set, including the values loaded
from the YAML file, so a bad value stops the node with a message naming the parameter.
"""

from __future__ import annotations

from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node


def declare(
    node: Node,
    name: str,
    default: Any,
    description: str,
    lo: float | None = None,
    hi: float | None = None,
    read_only: bool = False,
) -> Any:
    """Declare one parameter and return its value.

    Parameters
    ----------
    node : rclpy Node
    name : str
    default : bool, int, float, str or list
        The type of the default fixes the parameter's type.
    description : str
        What it is, with its unit.
    lo, hi : number, optional
        Inclusive range for int and float parameters (both or neither).
    """
    descriptor = ParameterDescriptor(description=description, read_only=read_only)
    if lo is not None and hi is not None:
        if isinstance(default, bool):
            raise ValueError(f"parameter {name}: a bool has no range")
        if isinstance(default, int):
            descriptor.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        elif isinstance(default, float):
            descriptor.floating_point_range = [
                FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)
            ]
    return node.declare_parameter(name, default, descriptor).value

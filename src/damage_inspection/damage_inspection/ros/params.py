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
    if isinstance(default, float):
        _float_override(node, name)
    return node.declare_parameter(name, default, descriptor).value


def _float_override(node: Node, name: str) -> None:
    """An integer given for a double parameter (``rate:=2``, ``quiet_timeout_s: 10`` in a YAML
    file) is that number, not a type error that stops the node: the override is made a double
    before the parameter is declared."""
    from rclpy.parameter import Parameter

    overrides = getattr(node, "_parameter_overrides", None)
    given = overrides.get(name) if isinstance(overrides, dict) else None
    if given is not None and given.type_ == Parameter.Type.INTEGER:
        overrides[name] = Parameter(name, Parameter.Type.DOUBLE, float(given.value))


def declare_table(node: Node, params_type: type, **fixed: Any) -> Any:
    """Declare the node parameters of a parameter dataclass from its table
    (:mod:`core.parameters`: description, range, name) and return an instance of it with
    their values; ``fixed`` sets fields that are not node parameters."""
    from damage_inspection.core.parameters import specs

    defaults = params_type(**fixed)
    values = dict(fixed)
    for name, spec in specs(params_type).items():
        if not spec.node:
            continue
        default = getattr(defaults, name)
        if default is None:
            default = spec.none_as
        bounds = spec.ros_range
        value = declare(node, spec.ros_name or name, default, spec.description,
                        *(bounds if bounds is not None else ()))
        values[name] = None if spec.none_as is not None and value == spec.none_as else value
    return params_type(**values)


def declare_clean_params(node: Node) -> Any:
    """Declare the whole-scan cleaning parameters; returns a ``CleanParams``."""
    from damage_inspection.clean.cleaning import CleanParams

    return declare_table(node, CleanParams)


def declare_detect_params(node: Node, clean: bool = False) -> Any:
    """Declare the pipeline parameters a stage node uses; returns a ``DetectParams``
    (checked: ``angle_bins`` 1-359, which one ROS range cannot refuse, stops the node)."""
    from damage_inspection.clean.cleaning import CleanParams
    from damage_inspection.pipeline import DetectParams

    params = declare_table(node, DetectParams,
                           clean=declare_clean_params(node) if clean else CleanParams())
    params.validate()
    return params

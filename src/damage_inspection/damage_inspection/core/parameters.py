"""The pipeline's parameter table: each tunable value declared once, beside its dataclass field.

A field made with :func:`param` carries its :class:`ParamSpec` (description with the unit,
inclusive range or choices, the name it has as a node parameter) in the field's metadata.
:func:`check` validates a parameter object against it, the nodes declare their ROS parameters
from it (``ros/params.py``), and ``tests/test_parameter_table.py`` holds the YAML files, the
contract and the CLI to it, so a range or a description lives in one place.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

#: The metadata key of a field's :class:`ParamSpec`.
SPEC_KEY = "parameter"


@dataclass(frozen=True)
class ParamSpec:
    """What one parameter is and which values it takes.

    Attributes
    ----------
    description : str
        What it is, with its unit (the node parameter's description).
    lo, hi : float or None
        Inclusive range of a number (both or neither).
    choices : tuple of str
        The values a string takes (empty: any).
    also : tuple of float
        Values allowed outside ``[lo, hi]`` (``angle_bins`` 0: chosen automatically).
    ros_name : str or None
        Its name as a node parameter, when that differs from the field's.
    node : bool
        Declared as a node parameter (False: library and CLI only).
    none_as : float or None
        For a field whose None means "off" or "automatic": the number a node parameter gives
        for it (a ROS parameter cannot be None).
    """

    description: str
    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] = ()
    also: tuple[float, ...] = ()
    ros_name: str | None = None
    node: bool = True
    none_as: float | None = None

    def __post_init__(self) -> None:
        if (self.lo is None) != (self.hi is None):
            raise ValueError("a parameter range needs both bounds or neither")

    @property
    def ros_range(self) -> tuple[float, float] | None:
        """The range a node parameter is declared with: ``[lo, hi]`` widened to the ``also``
        values and ``none_as`` (a ROS range is one interval)."""
        if self.lo is None or self.hi is None:
            return None
        extra = [*self.also, *(() if self.none_as is None else (self.none_as,))]
        return min([self.lo, *extra]), max([self.hi, *extra])

    def check(self, name: str, value: Any) -> None:
        """Raise ValueError naming ``name`` when ``value`` is not one this parameter takes."""
        if value is None and self.none_as is not None:
            return
        if self.choices and value not in self.choices:
            raise ValueError(f"{name} must be one of {self.choices}, got {value!r}")
        if self.lo is None or self.hi is None or isinstance(value, bool):
            return
        number = float(value)
        if number in self.also:
            return
        if not (math.isfinite(number) and self.lo <= number <= self.hi):
            also = "".join(f" or {a:g}" for a in self.also)
            raise ValueError(f"{name} must be in [{self.lo:g}, {self.hi:g}]{also}, got {value}")


def param(default: Any, description: str, lo: float | None = None, hi: float | None = None,
          **spec: Any) -> Any:
    """A dataclass field with ``default`` and its :class:`ParamSpec` (other keywords go to
    the spec)."""
    return dataclasses.field(default=default,
                             metadata={SPEC_KEY: ParamSpec(description, lo, hi, **spec)})


def specs(params_type: Any) -> dict[str, ParamSpec]:
    """``{field name: ParamSpec}`` of a parameter dataclass (or instance), in field order."""
    return {f.name: f.metadata[SPEC_KEY] for f in dataclasses.fields(params_type)
            if SPEC_KEY in f.metadata}


def check(params: Any) -> None:
    """Raise ValueError naming the first field of ``params`` outside its spec."""
    for name, spec in specs(params).items():
        spec.check(name, getattr(params, name))

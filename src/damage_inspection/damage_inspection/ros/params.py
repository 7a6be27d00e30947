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


def declare_clean_params(node: Node) -> Any:
    """Declare the whole-scan cleaning parameters; returns a ``CleanParams``."""
    from damage_inspection.clean.cleaning import CleanParams

    d = CleanParams()
    decimate = declare(node, "decimate_voxel", 0.0, "voxel size of the optional decimation that "
                       "keeps the surface, m (0: off)", 0.0, 0.01)
    return CleanParams(
        find_table=declare(node, "find_table", d.find_table, "find the table plane the part "
                           "stands on and clip it"),
        table_threshold=declare(node, "table_threshold", d.table_threshold, "RANSAC inlier "
                                "distance of the table plane, m", 1e-6, 0.01),
        table_band=declare(node, "table_band", d.table_band, "least half-width of the band "
                           "removed about the table, m", 1e-6, 0.01),
        outliers=declare(node, "remove_outliers", d.outliers, "remove sparse and disconnected "
                         "points (thesis 3.3.3)"),
        duplicates=declare(node, "remove_duplicates", d.duplicates, "merge duplicated and "
                           "overlaid points of overlapping passes (thesis 7.2)"),
        duplicate_tolerance=declare(node, "duplicate_tolerance", d.duplicate_tolerance,
                                    "points closer than this are one, m", 1e-9, 1e-4),
        decimate_voxel=decimate if decimate > 0 else None,
    )


def declare_detect_params(node: Node, clean: bool = False) -> Any:
    """Declare the pipeline parameters a stage node uses; returns a ``DetectParams``."""
    from damage_inspection.pipeline import DetectParams

    d = DetectParams()
    params = DetectParams(
        clean=declare_clean_params(node) if clean else d.clean,
        slice_pitch=declare(node, "slice_pitch", d.slice_pitch, "slice thickness along the "
                            "axis, m (thesis 6.2.6: 0.05 mm)", 1e-6, 1e-2),
        angle_bins=declare(node, "angle_bins", d.angle_bins, "samples around a slice: 0 picks "
                           "them from the arc length, else 360-100000 (1-359 are refused at "
                           "start-up)", 0, 100_000),
        register_passes=declare(node, "register_passes", d.register_passes, "move each pass "
                                "(told apart by the pauses between lines, else by the point "
                                "order) onto the fitted cylinder before slicing: the arm "
                                "places every pass with its own error"),
        detector=declare(node, "detector", d.detector, "slice classifier: auto (LSTM if a "
                         "model loads), lstm, or threshold (classical tolerance map)"),
        model_path=declare(node, "model_path", d.model_path, "LSTM weights file; empty: the "
                           "model shipped in the package"),
        probability_threshold=declare(node, "probability_threshold", d.probability_threshold,
                                      "a slice is damaged at this probability or more",
                                      0.01, 0.99),
        k_sigma=declare(node, "k_sigma", d.k_sigma, "tolerance in units of the map noise "
                        "(threshold detector; range regions in damaged slices)", 0.5, 50.0),
        evidence_gate=declare(node, "evidence_gate", d.evidence_gate, "report a range only "
                              "where the points show it above the scan's own noise"),
        evidence_alpha=declare(node, "evidence_alpha", d.evidence_alpha, "false-discovery "
                               "rate of that test over a scan's ranges", 1e-6, 0.5),
        seed=declare(node, "seed", d.seed, "seed of the sample-consensus stages", 0, 2**31 - 1),
    )
    params.validate()
    return params

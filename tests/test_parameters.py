"""The parameter table (core/parameters.py): each range is enforced where it is declared, at
both ends, for the pipeline's and the cleaning's parameters alike."""

from __future__ import annotations

import dataclasses

import pytest

from damage_inspection.clean.cleaning import CleanParams
from damage_inspection.core.parameters import ParamSpec, check, param, specs
from damage_inspection.pipeline import DetectParams

TABLES = {"DetectParams": DetectParams, "CleanParams": CleanParams}


def _ranged() -> list[tuple[str, str, ParamSpec]]:
    return [(t, name, spec) for t, cls in TABLES.items() for name, spec in specs(cls).items()
            if spec.lo is not None]


def _with(table: str, **change) -> object:
    if table == "CleanParams":
        return DetectParams(clean=CleanParams(**change))
    return DetectParams(**change)


def test_every_field_but_the_nested_one_is_in_the_table() -> None:
    for table, cls in TABLES.items():
        missing = {f.name for f in dataclasses.fields(cls)} - set(specs(cls)) - {"clean"}
        assert not missing, (table, missing)
        for name, spec in specs(cls).items():
            assert spec.description and not spec.description.endswith("."), (table, name)


@pytest.mark.parametrize(("table", "name", "spec"), _ranged(), ids=lambda v: getattr(v, "lo", v))
def test_each_range_holds_at_both_ends(table, name, spec) -> None:
    whole = isinstance(spec.lo, int) and isinstance(spec.hi, int)
    for value in (spec.lo, spec.hi):
        _with(table, **{name: int(value) if whole else value}).validate()
    step = 1 if whole else 1e-3 * (spec.hi - spec.lo)
    for value in (spec.lo - step, spec.hi + step):
        if value in spec.also:
            continue
        with pytest.raises(ValueError, match=name):
            _with(table, **{name: int(value) if whole else value}).validate()


def test_values_beside_the_range_and_choices() -> None:
    DetectParams(angle_bins=0).validate()  # "automatic", outside [360, 100000]
    with pytest.raises(ValueError, match=r"angle_bins must be in \[360, 100000\] or 0"):
        DetectParams(angle_bins=100).validate()
    with pytest.raises(ValueError, match="detector must be one of"):
        DetectParams(detector="svm").validate()
    DetectParams(clean=CleanParams(decimate_voxel=None, outlier_voxel=None)).validate()
    with pytest.raises(ValueError, match="probability_threshold"):
        DetectParams(probability_threshold=float("nan")).validate()


def test_a_node_range_covers_the_values_beside_it() -> None:
    assert specs(DetectParams)["angle_bins"].ros_range == (0, 100_000)
    assert specs(CleanParams)["decimate_voxel"].ros_range == (0.0, 0.01)
    assert specs(DetectParams)["detector"].ros_range is None


def test_a_spec_needs_both_bounds_and_checks_its_own_objects() -> None:
    with pytest.raises(ValueError, match="both bounds"):
        ParamSpec("x", lo=1.0)

    @dataclasses.dataclass(frozen=True)
    class Toy:
        gain: float = param(1.0, "a gain", 0.5, 2.0)
        mode: str = param("a", "a mode", choices=("a", "b"))

    check(Toy())
    with pytest.raises(ValueError, match="gain"):
        check(Toy(gain=3.0))
    with pytest.raises(ValueError, match="mode"):
        check(Toy(mode="c"))

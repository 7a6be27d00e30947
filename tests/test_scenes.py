"""A part among clutter (table, boxes, a ball), in metres at stereo-camera noise.

The table is found at the scan's own surface noise (1 mm here, five times the scanner-sized
threshold), the cylinder among what is left, and no damage is claimed on an undamaged part; a
scene without a part says plainly that it holds no cylinder.
"""

from __future__ import annotations

import numpy as np
import pytest

from damage_inspection.clean.cleaning import surface_thickness
from damage_inspection.io.pointfiles import write_point_file
from damage_inspection.sim.scenes import cluttered_scene


def test_surface_thickness_reads_the_noise_of_a_flat_surface() -> None:
    rng = np.random.default_rng(0)
    flat = np.column_stack([rng.uniform(0, 0.5, (40_000, 2)), rng.normal(0, 1e-3, 40_000)])
    # A k-neighbour plane fit takes up some of the noise: about 0.8-0.9 of sigma.
    assert 0.7e-3 < surface_thickness(flat, 0) < 1.0e-3


@pytest.mark.parametrize("seed", [0, 2])
def test_the_part_is_found_among_clutter_at_stereo_noise(seed, tmp_path) -> None:
    from damage_inspection.cli.detect_file import detect_input

    scene = cluttered_scene(seed, noise=1e-3 if seed == 0 else 5e-4)
    path = write_point_file(tmp_path / "scene.xyz", scene.points, units="m")
    report = detect_input(path, units="m").report
    assert report.part.radius == pytest.approx(scene.part_radius, abs=5e-4)
    assert report.part.length == pytest.approx(scene.part_height, rel=0.05)
    axis = np.asarray(report.part.axis_direction)
    assert abs(axis[2]) > 0.999  # standing on the table
    assert report.ranges == []
    assert any("table plane found at the scan's own surface noise" in w
               for w in report.warnings)


def test_a_scene_without_a_part_says_it_holds_no_cylinder(tmp_path) -> None:
    from damage_inspection.cli.detect_file import detect_input

    scene = cluttered_scene(3, part=False)
    path = write_point_file(tmp_path / "scene.xyz", scene.points, units="m")
    report = detect_input(path, units="m").report
    assert report.ranges == [] and report.part.radius == 0.0
    assert any(w.startswith("no cylinder found") for w in report.warnings), report.warnings

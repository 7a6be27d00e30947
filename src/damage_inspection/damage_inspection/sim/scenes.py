"""Cluttered scenes: a part among other objects on a table, as a stereo camera sees them.

A robot cell's sensor sees more than the part: the table it stands on, boxes, a ball, seen
from one side, in metres, with millimetre noise and no laser lines (the points come shuffled).
:func:`cluttered_scene` makes such a scene, with or without the part (a cylinder, e.g. a mug),
for the tests of the cleaning and the fit: the part must be found among the clutter, and "no
cylinder" said plainly when there is none.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Scene", "cluttered_scene"]


@dataclass
class Scene:
    """Points of a scene (metres, shuffled) and its part, if any.

    Attributes
    ----------
    points : (N, 3) float64
    part_radius, part_height : float
        The cylinder's radius and height (metres); 0 without a part.
    part_axis_origin : (3,) float64
        Centre of the part's bottom, on the table.
    """

    points: np.ndarray
    part_radius: float = 0.0
    part_height: float = 0.0
    part_axis_origin: np.ndarray | None = None


def _box(rng: np.random.Generator, centre: tuple[float, float], size: tuple[float, float, float],
         n: int) -> np.ndarray:
    """Points on the top and two sides of a box standing on the table (z = 0)."""
    s = np.asarray(size)
    face = rng.integers(0, 3, n)
    u = rng.uniform(-0.5, 0.5, (n, 3)) * s
    u[face == 0, 2] = s[2] / 2
    u[face == 1, 0] = -s[0] / 2
    u[face == 2, 1] = -s[1] / 2
    u[:, 2] += s[2] / 2
    return u + [centre[0], centre[1], 0.0]


def cluttered_scene(rng: np.random.Generator | int | None = None, *, noise: float = 1e-3,
                    part: bool = True, part_radius: float = 0.04, part_height: float = 0.1,
                    table_points: int = 30_000, part_points: int = 8000) -> Scene:
    """A table (0.8 x 0.6 m), two boxes, a ball and, with ``part``, a standing cylinder seen
    from one side (half of its lateral surface), Gaussian ``noise`` (metres) on every point.

    Parameters
    ----------
    rng : numpy Generator, seed or None
    noise : float >= 0, metres
    part : bool
        Put the cylinder in the scene.
    part_radius, part_height : float > 0, metres
    table_points, part_points : int >= 0
    """
    if noise < 0 or part_radius <= 0 or part_height <= 0:
        raise ValueError("noise must be >= 0 and the part's radius and height > 0")
    gen = np.random.default_rng(rng)
    table = gen.uniform([-0.4, -0.3], [0.4, 0.3], (table_points, 2))
    pieces = [np.column_stack([table, np.zeros(table_points)]),
              _box(gen, (0.2, 0.1), (0.1, 0.08, 0.06), 6000),
              _box(gen, (-0.25, -0.1), (0.06, 0.12, 0.1), 6000)]
    ball = gen.normal(size=(4000, 3))
    ball /= np.linalg.norm(ball, axis=1)[:, None]
    pieces.append(ball[ball[:, 0] < 0.3] * 0.05 + [0.1, -0.2, 0.05])
    origin = np.array([-0.05, 0.1, 0.0])
    if part:
        a = gen.uniform(np.pi / 2, 3 * np.pi / 2, part_points)  # the side facing the sensor
        z = gen.uniform(0.0, part_height, part_points)
        pieces.append(np.column_stack([origin[0] + part_radius * np.cos(a),
                                       origin[1] + part_radius * np.sin(a), z]))
    pts = np.vstack(pieces)
    pts += gen.normal(0.0, noise, pts.shape)
    pts = pts[gen.permutation(pts.shape[0])]
    if not part:
        return Scene(pts)
    return Scene(pts, part_radius, part_height, origin)

"""Point-file formats, one module each: text exports, PCD, PLY, E57.

Each reader checks its format's header itself (every problem is one :class:`PointFileError`
naming the file) and hands the body to a kept library where one is faster than numpy alone
(pandas' C tokenizer for big text, liblzf, plyfile, pye57). ``io.pointfiles`` is the API over
them: units, plausibility, the one ``read_point_file`` and ``write_point_file``.
"""

from __future__ import annotations


class PointFileError(ValueError):
    """A point file that cannot be read: the message names the file and the problem."""


def first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]


def unique_names(names: list[str]) -> list[str]:
    # PCL pads with fields called "_"; structured dtypes need unique names.
    seen: dict[str, int] = {}
    out = []
    for name in names:
        k = seen.get(name, 0)
        seen[name] = k + 1
        out.append(name if k == 0 else f"{name}_{k}")
    return out

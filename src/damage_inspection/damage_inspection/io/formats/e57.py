"""E57 files (ASTM E2807) through ``pye57`` (libE57Format)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from damage_inspection.io.formats import PointFileError, first_line


def read_e57(path: Path) -> tuple[np.ndarray, dict[str, np.ndarray], str]:
    """The points of every scan of an E57 file, in the file's frame, in the scans' order
    (each scan's points as the scanner stored them); the scan of each point in ``scan``."""
    import pye57

    try:
        e57 = pye57.E57(str(path))
    except Exception as exc:  # noqa: BLE001 - libE57Format raises its own types
        raise PointFileError(f"{path}: not a readable E57 file ({first_line(exc)})") from None
    blocks: list[np.ndarray] = []
    scans: list[np.ndarray] = []
    try:
        for index in range(e57.scan_count):
            data = e57.read_scan(index, ignore_missing_fields=True, transform=True)
            xyz = np.column_stack([data["cartesianX"], data["cartesianY"], data["cartesianZ"]])
            blocks.append(xyz.astype(np.float64, copy=False))
            scans.append(np.full(xyz.shape[0], index, np.uint16))
    except Exception as exc:  # noqa: BLE001 - a damaged binary section, an unsupported layout
        raise PointFileError(f"{path}: cannot read scan {len(blocks)} of "
                             f"{e57.scan_count} ({first_line(exc)})") from None
    finally:
        e57.close()
    if not blocks:
        raise PointFileError(f"{path}: no scan in the E57 file")
    return np.concatenate(blocks), {"scan": np.concatenate(scans)}, "e57"


def write_e57(path: Path, pts: np.ndarray, extra: dict[str, np.ndarray]) -> None:
    """One cartesian scan per value of ``extra["scan"]`` (one scan without it), no pose."""
    import pye57

    scan_of = extra.get("scan")
    groups = [np.arange(pts.shape[0])] if scan_of is None else \
        [np.flatnonzero(scan_of == v) for v in np.unique(scan_of)]
    path.unlink(missing_ok=True)
    e57 = pye57.E57(str(path), mode="w")
    try:
        for rows in groups:
            e57.write_scan_raw({"cartesianX": pts[rows, 0], "cartesianY": pts[rows, 1],
                                "cartesianZ": pts[rows, 2]})
    finally:
        e57.close()

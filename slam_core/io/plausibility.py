"""Plausibility of a dataset's values: what parses but cannot be a real drive.

Each check refuses with the file, line and field (a value no sensor can give: a range of
1e30 m, a gyro increment of 1e300 rad, a timestamp hours away from its
neighbours, an image that is not a PNG of the calibrated size), so a job never starts on
input its stages would fail on far from the cause.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from slam_core.calibration import CameraModel
from slam_core.errors import DatasetError

MAX_STAMP_GAP_S = 3600.0  # one sensor silent for an hour: a stamp from another clock
MAX_RANGE_M = 10_000.0  # no lidar measures 10 km
MAX_GYRO_STEP = float(np.pi)  # rad per sample about any axis
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def check_stamp_gaps(t_ns: np.ndarray, path: Path) -> None:
    steps = np.diff(t_ns)
    bad = np.flatnonzero(steps > MAX_STAMP_GAP_S * 1e9)
    if bad.size:
        i = int(bad[0])
        raise DatasetError(
            f"timestamp jumps by {steps[i] / 1e9:.3g} s from the line before (more than "
            f"{MAX_STAMP_GAP_S:g} s: a stamp from another clock?)",
            file=path,
            line=i + 2,
            field="column 0",
        )


def check_ranges(ranges: np.ndarray, path: Path) -> None:
    if ranges.shape[1] < 2:
        raise DatasetError(
            f"a scan needs at least 2 beams, found {ranges.shape[1]}", file=path, line=1
        )
    if ranges.max(initial=0.0) > MAX_RANGE_M:
        row, col = np.argwhere(ranges > MAX_RANGE_M)[0]
        raise DatasetError(
            f"range {float(ranges[row, col]):.3g} m is beyond any lidar ({MAX_RANGE_M:g} m)",
            file=path,
            line=int(row) + 1,
            field=f"column {int(col) + 1}",
        )
    if not ranges.any():
        raise DatasetError("no scan has a single return (all ranges are 0)", file=path)


def range_warnings(ranges: np.ndarray) -> list[str]:
    """Odd but usable: many scans without a single return (a covered or failing lidar)."""
    empty = int((~ranges.any(axis=1)).sum())
    if empty >= 0.1 * len(ranges):
        return [f"{empty} of {len(ranges)} lidar scans have no return at all"]
    return []


def check_gyro(delta: np.ndarray, path: Path) -> None:
    """An increment beyond half a turn per sample cannot be measured (it aliases)."""
    bad = np.argwhere(np.abs(delta) > MAX_GYRO_STEP)
    if bad.size:
        row, col = (int(v) for v in bad[0])
        raise DatasetError(
            f"increment {delta[row, col]:.3g} rad in one sample is beyond half a turn",
            file=path,
            line=row + 1,
            field=f"column {col + 1}",
        )


def _png_size(path: Path) -> tuple[int, int]:
    with path.open("rb") as fh:
        head = fh.read(24)
    if len(head) < 24 or not head.startswith(PNG_SIGNATURE) or head[12:16] != b"IHDR":
        raise DatasetError("not a PNG image", file=path)
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def check_images(paths: Sequence[Path], camera: CameraModel | None) -> None:
    """Every image a PNG of the calibrated size (from its header); the first one decodes."""
    for path in paths:
        width, height = _png_size(path)
        if camera is not None and (width, height) != (camera.width, camera.height):
            raise DatasetError(
                f"image is {width} x {height}, the camera calibration says "
                f"{camera.width} x {camera.height}",
                file=path,
            )
    if paths:
        decoded = cv2.imdecode(np.fromfile(paths[0], dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if decoded is None:
            raise DatasetError("PNG image does not decode", file=paths[0])

"""Values that parse but no real drive has are refused with file, line and field."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from slam_core.errors import DatasetError
from slam_core.io.dataset import open_dataset


def _set_cell(path: Path, line: int, column: int, value: str) -> None:
    lines = path.read_text().splitlines()
    cells = lines[line - 1].split(",")
    cells[column] = value
    lines[line - 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


def _one_beam(path: Path) -> None:
    rows = [",".join(r.split(",")[:2]) for r in path.read_text().splitlines()]
    path.write_text("\n".join(rows) + "\n")


def _all_zero(path: Path) -> None:
    rows = [r.split(",") for r in path.read_text().splitlines()]
    path.write_text("\n".join(",".join([r[0]] + ["0"] * (len(r) - 1)) for r in rows) + "\n")


def _bad_png(folder: Path) -> None:
    for side in ("stereo_left", "stereo_right"):
        (folder / "stereo_images" / side).mkdir(parents=True)
        (folder / "stereo_images" / side / "1544582648100000000.png").write_bytes(b"not a png")


@pytest.mark.parametrize(
    ("edit", "pattern", "where"),
    [
        (
            lambda d: _set_cell(d / "sensor_data/lidar.csv", 3, 5, "1e30"),
            "beyond any lidar",
            ("lidar.csv", "line 3"),
        ),
        (
            lambda d: _set_cell(d / "sensor_data/fog.csv", 7, 3, "1e300"),
            "half a turn",
            ("fog.csv", "line 7", "column 3"),
        ),
        (
            lambda d: _set_cell(d / "sensor_data/encoder.csv", 1, 0, "1"),
            "jumps by",
            ("encoder.csv", "line 2"),
        ),
        (lambda d: _one_beam(d / "sensor_data/lidar.csv"), "at least 2 beams", ("lidar.csv",)),
        (lambda d: _all_zero(d / "sensor_data/lidar.csv"), "single return", ("lidar.csv",)),
        (
            lambda d: _set_cell(d / "sensor_data/lidar.csv", 4, 0, "9" * 25),
            "int64",
            ("lidar.csv", "line 4"),
        ),
        (_bad_png, "not a PNG", ("1544582648100000000.png",)),
    ],
    ids=[
        "range-1e30",
        "gyro-1e300",
        "encoder-stamp-1",
        "one-beam",
        "all-zero",
        "int64",
        "corrupt-png",
    ],
)
def test_implausible_values_are_refused(
    small_dataset: Path, edit: Callable[[Path], None], pattern: str, where: tuple[str, ...]
) -> None:
    edit(small_dataset)
    with pytest.raises(DatasetError, match=pattern) as caught:
        open_dataset(small_dataset)
    for word in where:
        assert word in str(caught.value)


def test_png_of_the_wrong_size_is_refused(small_dataset: Path, tmp_path: Path) -> None:
    import cv2

    for side in ("stereo_left", "stereo_right"):
        folder = small_dataset / "stereo_images" / side
        folder.mkdir(parents=True)
        cv2.imwrite(str(folder / "1544582648100000000.png"), np.zeros((10, 20), np.uint8))
    with pytest.raises(DatasetError, match="20 x 10"):
        open_dataset(small_dataset)
    shutil.rmtree(small_dataset / "stereo_images")
    assert open_dataset(small_dataset).n_beams > 1


def test_many_empty_scans_are_a_warning_not_a_refusal(small_dataset: Path) -> None:
    lidar = small_dataset / "sensor_data" / "lidar.csv"
    rows = [r.split(",") for r in lidar.read_text().splitlines()]
    for row in rows[: len(rows) // 2]:
        row[1:] = ["0"] * (len(row) - 1)
    lidar.write_text("\n".join(",".join(r) for r in rows) + "\n")
    warnings = open_dataset(small_dataset).warnings
    assert any("have no return at all" in w for w in warnings), warnings

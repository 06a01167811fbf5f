"""Shared fixtures: the real parameter files and small hand-made datasets."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from shared_paths import REAL_PARAM


@pytest.fixture(scope="session")
def real_param_dir() -> Path:
    if not REAL_PARAM.is_dir():
        pytest.fail(f"the real parameter files are missing: {REAL_PARAM}")
    return REAL_PARAM


def write_csv(path: Path, t_ns: np.ndarray, values: np.ndarray, fmt: str) -> None:
    """Write ``ts,v1,...`` rows (the dataset's CSV format) with an exact int64 stamp."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [
        f"{int(t)}," + ",".join(fmt % v for v in row) + "\n"
        for t, row in zip(t_ns, values, strict=True)
    ]
    path.write_text("".join(rows))


T0 = 1_544_582_648_000_000_000


def make_small_dataset(
    root: Path, param_dir: Path, seconds: float = 4.0, speed: float = 5.0, yaw_rate: float = 0.1
) -> Path:
    """A tiny valid dataset: a constant-speed arc, 100 Hz encoders and lidar, 1 kHz gyro.

    Encoder ticks are the exact (rounded) wheel rotations of the real car's calibration,
    so dead reckoning should reproduce the arc to within tick quantisation.
    """
    shutil.copytree(param_dir, root / "param")
    n_enc = int(seconds * 100) + 1
    t_enc = T0 + np.arange(n_enc, dtype=np.int64) * 10_000_000
    elapsed = (t_enc - T0) / 1e9
    res, d_left, d_right, base = 4096.0, 0.623479, 0.622806, 1.52439
    # Left and right wheels on an arc of yaw rate w: v -+ w * base / 2.
    dist_left = (speed - yaw_rate * base / 2) * elapsed
    dist_right = (speed + yaw_rate * base / 2) * elapsed
    counts = np.column_stack(
        [
            np.round(dist_left / (np.pi * d_left) * res),
            np.round(dist_right / (np.pi * d_right) * res),
        ]
    )
    write_csv(root / "sensor_data" / "encoder.csv", t_enc, counts, "%d")
    n_fog = int(seconds * 1000)
    t_fog = T0 + 500_000 + np.arange(n_fog, dtype=np.int64) * 1_000_000
    fog = np.zeros((n_fog, 3))
    fog[:, 2] = yaw_rate * 1e-3
    write_csv(root / "sensor_data" / "fog.csv", t_fog, fog, "%.12g")
    n_scan = int(seconds * 100) - 1
    t_lidar = T0 + 3_000_000 + np.arange(n_scan, dtype=np.int64) * 10_000_000
    rng = np.random.default_rng(0)
    ranges = rng.uniform(2.0, 40.0, size=(n_scan, 286)).round(3)
    ranges[:, ::17] = 0.0
    write_csv(root / "sensor_data" / "lidar.csv", t_lidar, ranges, "%.3f")
    return root


@pytest.fixture
def small_dataset(tmp_path: Path, real_param_dir: Path) -> Path:
    return make_small_dataset(tmp_path / "drive", real_param_dir)


@pytest.fixture
def dataset_factory(tmp_path: Path, real_param_dir: Path) -> Callable[..., Path]:
    counter = iter(range(1000))

    def make(**kwargs: float) -> Path:
        return make_small_dataset(tmp_path / f"drive{next(counter)}", real_param_dir, **kwargs)

    return make

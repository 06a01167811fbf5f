"""``slam convert carmen``: a CARMEN log written in the driving dataset layout.

The scans become ``lidar.csv`` of a level lidar with the log's own beam geometry; wheel
ticks and gyro increments come from the log's poses (or drifting odometry derived from
them, see :mod:`slam_core.odometry`); the log's poses become ``ground_truth.tum``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from slam_core.calibration import EncoderParams
from slam_core.io.carmen import DEFAULT_ROBOT, CarmenLog, carmen_calibration, read_carmen
from slam_core.io.csvwrite import write_csv_rows
from slam_core.io.paramwrite import write_param_dir
from slam_core.io.tum import write_tum
from slam_core.odometry import (
    DriftModel,
    WheelPath,
    drifted,
    drivable_path,
    gyro_increments,
    wheel_ticks,
)

ENCODER_RATE_HZ = 50.0
GYRO_SAMPLES_PER_ENCODER_STEP = 4


def odometry_path(log: CarmenLog, drift: DriftModel | None, seed: int) -> WheelPath:
    """The drivable path through the log's poses, drifted by ``drift`` when given."""
    path = drivable_path(log.reference, ENCODER_RATE_HZ)
    return path if drift is None else drifted(path, drift, np.random.default_rng(seed))


def convert_carmen(
    log_path: Path,
    out: Path,
    *,
    drift: DriftModel | None = None,
    seed: int = 0,
    encoder: EncoderParams = DEFAULT_ROBOT,
) -> dict[str, object]:
    """Write ``log_path`` as a dataset folder ``out``; returns a small report."""
    log = read_carmen(log_path)
    path = odometry_path(log, drift, seed)
    ticks = wheel_ticks(path, encoder)
    gyro_t, gyro_delta = gyro_increments(path, GYRO_SAMPLES_PER_ENCODER_STEP)
    sensors = out / "sensor_data"
    sensors.mkdir(parents=True, exist_ok=True)
    write_param_dir(out / "param", carmen_calibration(log, encoder), lidar_name="CARMEN FLASER")
    with (sensors / "lidar.csv").open("wb") as handle:
        write_csv_rows(handle, log.scan_t, log.ranges.astype(np.float64), 3)
    with (sensors / "encoder.csv").open("wb") as handle:
        write_csv_rows(handle, path.t_ns, ticks, 0)
    with (sensors / "fog.csv").open("wb") as handle:
        write_csv_rows(handle, gyro_t, gyro_delta, 12)
    write_tum(out / "ground_truth.tum", log.reference)
    report: dict[str, object] = {
        "source": str(log_path),
        "scans": int(log.scan_t.shape[0]),
        "beams": int(log.beam_angles.shape[0]),
        "encoder_rows": int(path.t_ns.shape[0]),
        "gyro_rows": int(gyro_t.shape[0]),
        "drift": None if drift is None else drift.__dict__,
        "seed": seed,
        "warnings": list(log.warnings),
    }
    (out / "converted.json").write_text(json.dumps(report, indent=2))
    return report

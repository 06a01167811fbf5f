"""Open a driving dataset (folder, zip or tar.gz) and validate every sensor file."""

from __future__ import annotations

import atexit
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slam_core.calibration import Calibration
from slam_core.errors import ArchiveError, DatasetError
from slam_core.io.archive import ARCHIVE_KINDS, is_archive, sniff_format, unpack_archive
from slam_core.io.carmen import CarmenLog, carmen_calibration, is_carmen_log, read_carmen
from slam_core.io.paramfiles import read_calibration
from slam_core.io.plausibility import (
    check_gyro,
    check_images,
    check_ranges,
    check_stamp_gaps,
    range_warnings,
)
from slam_core.io.sensors import check_finite, check_timestamps, read_csv_columns
from slam_core.io.tum import read_tum
from slam_core.motion import odometry_of
from slam_core.trajectory import Trajectory

LIDAR_FILE = "sensor_data/lidar.csv"
ENCODER_FILE = "sensor_data/encoder.csv"
FOG_FILE = "sensor_data/fog.csv"
GROUND_TRUTH_FILE = "ground_truth.tum"

# A car's wheel cannot move faster than this between two encoder rows; faster means a
# corrupt count (a bit flip or a counter reset), which would fling dead reckoning away.
DEFAULT_MAX_WHEEL_SPEED = 100.0  # m/s


@dataclass(frozen=True)
class StereoPair:
    """A left and right image with the same timestamp (ns)."""

    t_ns: int
    left: Path
    right: Path


@dataclass(frozen=True)
class Dataset:
    """A loaded driving log. Arrays are documented in docs/CONTRACTS.md and DATASET.md."""

    root: Path
    calibration: Calibration
    lidar_t: np.ndarray  # (S,) int64 ns
    lidar_ranges: np.ndarray  # (S, B) float32 m, 0 = no return
    encoder_t: np.ndarray  # (E,) int64 ns
    encoder_counts: np.ndarray  # (E, 2) int64 cumulative ticks [left, right]
    fog_t: np.ndarray  # (F,) int64 ns
    fog_delta: np.ndarray  # (F, 3) float64 rad per sample [d_roll, d_pitch, d_yaw]
    images: list[StereoPair] = field(default_factory=list)
    ground_truth: Trajectory | None = None
    warnings: list[str] = field(default_factory=list)
    # Logs that carry odometry poses instead of wheel and gyro data (CARMEN) give it here;
    # ``motion.odometry_of`` then uses it instead of dead reckoning.
    odometry: Trajectory | None = None
    source_format: str = "kaist"

    @property
    def n_beams(self) -> int:
        return int(self.lidar_ranges.shape[1])

    @property
    def duration_s(self) -> float:
        stamps = [t for t in (self.lidar_t, self.encoder_t, self.fog_t) if t.size]
        start = min(int(t[0]) for t in stamps)
        end = max(int(t[-1]) for t in stamps)
        return float(end - start) / 1e9

    def beam_angles(self) -> np.ndarray:
        """(B,) lidar beam angles in radians, from the lidar parameter file."""
        return self.calibration.lidar.beam_angles(self.n_beams)


def _rate(t_ns: np.ndarray) -> float:
    return float((len(t_ns) - 1) / ((t_ns[-1] - t_ns[0]) / 1e9)) if len(t_ns) > 1 else 0.0


def read_lidar(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``lidar.csv``: (S,) int64 stamps and (S, B) float32 ranges (0 = no return)."""
    columns, n_columns = read_csv_columns(path, n_columns=None, float_dtype=np.float32)
    if n_columns < 2:
        raise DatasetError("needs a timestamp and at least one range per line", file=path, line=1)
    t_ns = columns[0]
    # Filling rows of the transpose is contiguous; one blocked transpose copy follows.
    by_beam = np.empty((n_columns - 1, t_ns.shape[0]), dtype=np.float32)
    for i, column in enumerate(columns[1:]):
        by_beam[i] = column
    del columns
    ranges = np.ascontiguousarray(by_beam.T)
    del by_beam
    check_finite(ranges, path)
    check_timestamps(t_ns, path)
    if ranges.min(initial=0.0) < 0:
        row, col = np.argwhere(ranges < 0)[0]
        raise DatasetError(
            f"range {ranges[row, col]} is negative",
            file=path,
            line=int(row) + 1,
            field=f"column {int(col) + 1}",
        )
    return t_ns, ranges


def read_encoder(
    path: Path, metres_per_tick: tuple[float, float], max_wheel_speed: float
) -> tuple[np.ndarray, np.ndarray]:
    """``encoder.csv``: (E,) int64 stamps and (E, 2) int64 cumulative [left, right] ticks."""
    columns, _ = read_csv_columns(path, n_columns=3, integer_columns=(0, 1, 2))
    t_ns = columns[0]
    counts = np.column_stack([columns[1], columns[2]])
    check_timestamps(t_ns, path)
    if len(t_ns) < 2:
        raise DatasetError("needs at least two rows to give a motion", file=path)
    dt = np.diff(t_ns) / 1e9
    for wheel, (name, mpt) in enumerate(zip(("left", "right"), metres_per_tick, strict=True)):
        speed = np.abs(np.diff(counts[:, wheel])) * mpt / dt
        bad = np.flatnonzero(speed > max_wheel_speed)
        if bad.size:
            i = int(bad[0]) + 1
            raise DatasetError(
                f"{name} count jumps by {counts[i, wheel] - counts[i - 1, wheel]} ticks in "
                f"{dt[i - 1] * 1e3:.1f} ms, an impossible {speed[i - 1]:.0f} m/s "
                f"(limit {max_wheel_speed:g} m/s)",
                file=path,
                line=i + 1,
                field=f"column {wheel + 1}",
            )
    return t_ns, counts


def read_fog(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``fog.csv``: (F,) int64 stamps and (F, 3) float64 angle increments (rad per sample)."""
    columns, _ = read_csv_columns(path, n_columns=4)
    t_ns = columns[0]
    delta = np.column_stack(columns[1:])
    check_finite(delta, path)
    check_timestamps(t_ns, path)
    return t_ns, delta


def list_stereo_pairs(folder: Path) -> tuple[list[StereoPair], list[str]]:
    """Pairs of ``stereo_left/<ts>.png`` and ``stereo_right/<ts>.png``; unmatched files warn."""
    left_dir, right_dir = folder / "stereo_left", folder / "stereo_right"
    if not folder.is_dir():
        return [], []
    if not left_dir.is_dir() or not right_dir.is_dir():
        raise DatasetError("needs both stereo_left/ and stereo_right/", file=folder)

    def stamps(d: Path) -> dict[int, Path]:
        found: dict[int, Path] = {}
        for p in d.iterdir():
            if p.suffix.lower() != ".png":
                continue
            if not p.stem.isdigit():
                raise DatasetError("image name is not an integer timestamp", file=p)
            found[int(p.stem)] = p
        return found

    left, right = stamps(left_dir), stamps(right_dir)
    common = sorted(left.keys() & right.keys())
    warnings = []
    unmatched = len(left.keys() ^ right.keys())
    if unmatched:
        warnings.append(f"{unmatched} stereo image(s) without a partner were skipped")
    return [StereoPair(t, left[t], right[t]) for t in common], warnings


def _extracted_copy(archive: Path) -> Path:
    """Unpack an archive into a temporary folder removed at interpreter exit."""
    tmp = Path(tempfile.mkdtemp(prefix="slam-dataset-"))
    atexit.register(shutil.rmtree, tmp, True)
    return unpack_archive(archive, tmp / "data")


def stage_upload(upload: Path, dest: Path, *, max_bytes: int, max_files: int) -> tuple[str, Path]:
    """Turn an uploaded file into a dataset folder under the new folder ``dest``.

    Returns the format (``zip``, ``tar.gz``, ``tar`` or ``carmen``) and the dataset root,
    which :func:`open_dataset` reads. An archive is unpacked; a CARMEN log (plain or gzip)
    is moved into ``dest`` as its only file (a folder holding one log is a CARMEN dataset).
    """
    kind = sniff_format(upload)
    if kind in ARCHIVE_KINDS:
        return kind, unpack_archive(upload, dest, max_bytes=max_bytes, max_files=max_files)
    if is_carmen_log(upload):
        dest.mkdir(parents=True)
        suffix = ".log.gz" if kind == "gzip" else ".log"
        shutil.move(upload, dest / f"carmen{suffix}")
        return "carmen", dest
    raise ArchiveError("not a zip or tar.gz archive, nor a CARMEN log (unknown file signature)")


def dataset_from_carmen(log: CarmenLog) -> Dataset:
    """A CARMEN log as a dataset: its scans, a level lidar, and its own odometry poses.

    No wheel or gyro rows: the motion is the log's ODOM lines (or, without them, the
    odometry stored with each scan). The poses stored with the scans are not taken as
    ground truth, since only "corrected" logs hold a reference there.
    """
    odometry = log.odometry if len(log.odometry) >= 2 else log.scan_odometry_trajectory
    empty_t = np.zeros(0, dtype=np.int64)
    return Dataset(
        root=log.path,
        calibration=carmen_calibration(log),
        lidar_t=log.scan_t,
        lidar_ranges=log.ranges,
        encoder_t=empty_t,
        encoder_counts=np.zeros((0, 2), dtype=np.int64),
        fog_t=empty_t,
        fog_delta=np.zeros((0, 3)),
        warnings=list(log.warnings),
        odometry=odometry,
        source_format="carmen",
    )


def _single_carmen_log(folder: Path) -> Path | None:
    logs = [p for p in folder.iterdir() if p.is_file() and is_carmen_log(p)]
    return logs[0] if len(logs) == 1 else None


def open_dataset(path: str | Path, *, max_wheel_speed: float = DEFAULT_MAX_WHEEL_SPEED) -> Dataset:
    """Load and validate a dataset from a folder, a zip or a tar(.gz) archive, or a CARMEN
    log (plain or gzip, or the one log in a folder or archive).

    Raises :class:`DatasetError` naming the file, line and field of the first problem.
    """
    path = Path(path)
    if not path.exists():
        raise DatasetError("no such file or folder", file=path)
    if path.is_file() and not is_archive(path):
        if is_carmen_log(path):
            return dataset_from_carmen(read_carmen(path))
        raise DatasetError("not a dataset folder, zip or tar archive, nor a CARMEN log", file=path)
    root = _extracted_copy(path) if path.is_file() else path
    if not (root / "sensor_data").is_dir():
        log = _single_carmen_log(root)
        if log is not None:
            return dataset_from_carmen(read_carmen(log))
        raise DatasetError("missing folder sensor_data/", file=root)
    calibration = read_calibration(root / "param")
    lidar_t, ranges = read_lidar(root / LIDAR_FILE)
    encoder_t, counts = read_encoder(
        root / ENCODER_FILE, calibration.encoder.metres_per_tick, max_wheel_speed
    )
    fog_t, fog_delta = read_fog(root / FOG_FILE)
    for t_ns, name in ((lidar_t, LIDAR_FILE), (encoder_t, ENCODER_FILE), (fog_t, FOG_FILE)):
        check_stamp_gaps(t_ns, root / name)
    check_ranges(ranges, root / LIDAR_FILE)
    check_gyro(fog_delta, root / FOG_FILE)
    images, warnings = list_stereo_pairs(root / "stereo_images")
    warnings += range_warnings(ranges)
    check_images([p.left for p in images], calibration.left_camera)
    check_images([p.right for p in images], calibration.right_camera)
    gt_path = root / GROUND_TRUTH_FILE
    ground_truth = read_tum(gt_path) if gt_path.is_file() else None
    if images and calibration.left_camera is None:
        warnings.append("stereo images present but no camera calibration: texture disabled")
    if lidar_t[-1] < encoder_t[0] or lidar_t[0] > encoder_t[-1]:
        warnings.append("lidar and encoder stamps do not overlap in time")
    return Dataset(
        root=root,
        calibration=calibration,
        lidar_t=lidar_t,
        lidar_ranges=ranges,
        encoder_t=encoder_t,
        encoder_counts=counts,
        fog_t=fog_t,
        fog_delta=fog_delta,
        images=images,
        ground_truth=ground_truth,
        warnings=warnings,
    )


def dataset_facts(ds: Dataset) -> dict[str, object]:
    """Counts, rates, duration and odometry extent: what ``slam info`` and the API show."""
    odometry = odometry_of(ds)
    xy = odometry.xy
    valid = ds.lidar_ranges > 0
    return {
        "root": str(ds.root),
        "duration_s": round(ds.duration_s, 3),
        "lidar": {
            "scans": int(ds.lidar_t.shape[0]),
            "beams": ds.n_beams,
            "rate_hz": round(_rate(ds.lidar_t), 3),
            "valid_return_fraction": round(float(valid.mean()), 4),
            "empty_scans": int((~valid.any(axis=1)).sum()),
        },
        "format": ds.source_format,
        "encoder": {"rows": int(ds.encoder_t.shape[0]), "rate_hz": round(_rate(ds.encoder_t), 3)},
        "fog": {"rows": int(ds.fog_t.shape[0]), "rate_hz": round(_rate(ds.fog_t), 3)},
        "odometry_source": "log odometry" if ds.odometry is not None else "encoders + gyro",
        "stereo_pairs": len(ds.images),
        "has_ground_truth": ds.ground_truth is not None,
        "odometry_path_length_m": round(
            float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()), 3
        ),
        "odometry_extent_m": {
            "x": [round(float(xy[:, 0].min()), 3), round(float(xy[:, 0].max()), 3)],
            "y": [round(float(xy[:, 1].min()), 3), round(float(xy[:, 1].max()), 3)],
        },
        "net_yaw_change_rad": round(float(odometry.yaw[-1] - odometry.yaw[0]), 4),
        "warnings": list(ds.warnings),
    }

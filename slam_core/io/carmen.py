"""Reader for CARMEN laser logs (``FLASER``, ``ROBOTLASER1`` and ``ODOM`` lines, plain or gzip).

Formats (CARMEN 0.7 logger):

    FLASER n r_1 .. r_n x y theta odom_x odom_y odom_theta timestamp host logger_timestamp
    ROBOTLASER1 type start_angle fov resolution max_range accuracy remission_mode
        n r_1 .. r_n m v_1 .. v_m laser_x laser_y laser_theta robot_x robot_y robot_theta
        tv rv forward_safety side_safety turn_axis timestamp host logger_timestamp
    ODOM x y theta tv rv accel timestamp host logger_timestamp

FLASER carries no beam geometry: it is the 180-degree default, one beam per degree from
the robot's right (-90 deg, first beam) towards its left (+89 deg for 180 beams).
Readings at or beyond the maximum range mean no return.
"""

from __future__ import annotations

import gzip
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slam_core.calibration import Calibration, EncoderParams, Extrinsic, LidarParams
from slam_core.errors import DatasetError
from slam_core.trajectory import Trajectory

# SICK LMS in these logs reports 81.83 m for "nothing seen"; 80 m keeps that out.
FLASER_DEFAULT_MAX_RANGE = 80.0


@dataclass(frozen=True)
class CarmenLog:
    """A CARMEN log's scans and odometry.

    ``scan_t`` (S,) int64 ns; ``ranges`` (S, B) float32 metres, 0 = no return;
    ``beam_angles`` (B,) rad in the laser frame (0 = forward, positive to the left);
    ``scan_poses`` (S, 3) [x, y, theta] the pose the log stores with each scan (in the
    "corrected" logs a reference trajectory); ``scan_odometry`` (S, 3) the odometry pose
    stored with each scan; ``odometry`` the ODOM lines as a trajectory (may be empty).
    """

    path: Path
    scan_t: np.ndarray
    ranges: np.ndarray
    beam_angles: np.ndarray
    max_range: float
    scan_poses: np.ndarray
    scan_odometry: np.ndarray
    odometry: Trajectory
    laser_offset_x: float = 0.0
    warnings: tuple[str, ...] = ()

    @property
    def reference(self) -> Trajectory:
        """The poses stored with the scans, as a trajectory (GMapping's, in corrected logs)."""
        return Trajectory(self.scan_t, _unwrap(self.scan_poses))

    @property
    def scan_odometry_trajectory(self) -> Trajectory:
        return Trajectory(self.scan_t, _unwrap(self.scan_odometry))


def _unwrap(poses: np.ndarray) -> np.ndarray:
    out = poses.astype(np.float64, copy=True)
    if len(out):
        out[:, 2] = np.unwrap(out[:, 2])
    return out


def _seconds_to_ns(value: float) -> int:
    return round(value * 1e9)


def _open_text(path: Path) -> list[str]:
    if not path.is_file():
        raise DatasetError("no such CARMEN log", file=path)
    raw = path.read_bytes()
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as exc:
            raise DatasetError(f"corrupt or truncated gzip ({exc})", file=path) from exc
    try:
        return raw.decode("utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise DatasetError(f"not a text log (byte {exc.start})", file=path) from exc


SNIFF_BYTES = 64 << 10


def _head_text(path: Path) -> str:
    """The first ``SNIFF_BYTES`` of the (decompressed) file, cut at its last full line."""
    with path.open("rb") as handle:
        gzipped = handle.read(2) == b"\x1f\x8b"
    with gzip.open(path, "rb") if gzipped else path.open("rb") as raw:
        head = raw.read(SNIFF_BYTES)
    if len(head) == SNIFF_BYTES:
        head = head[: head.rfind(b"\n") + 1]
    return head.decode("utf-8", errors="replace")


def is_carmen_log(path: Path) -> bool:
    """Whether a file looks like a CARMEN log (first message line is a known type).

    Reads a bounded head only, so a huge file with no newline costs no memory.
    """
    if not path.is_file():
        return False
    try:
        lines = _head_text(path).splitlines()[:50]
    except (OSError, EOFError, zlib.error):
        return False
    kinds = {"FLASER", "ROBOTLASER1", "ODOM", "PARAM", "RAWLASER1", "SYNC", "NEFF", "TRUEPOS"}
    words = [line.split()[0] for line in lines if line.strip() and not line.startswith("#")]
    return (
        bool(words)
        and all(w in kinds or w.isupper() for w in words[:5])
        and any(w in kinds for w in words)
    )


class _Line:
    """Cursor over one message's fields with errors that name the line and field."""

    def __init__(self, path: Path, number: int, fields: list[str]) -> None:
        self.path, self.number, self.fields, self.pos = path, number, fields, 1

    def error(self, message: str, field: str | None = None) -> DatasetError:
        return DatasetError(
            f"{self.fields[0]}: {message}", file=self.path, line=self.number, field=field
        )

    def floats(self, count: int, field: str) -> np.ndarray:
        chunk = self.fields[self.pos : self.pos + count]
        if len(chunk) < count:
            raise self.error(f"line ends before {field} (needs {count} more values)", field)
        try:
            values = np.array([float(v) for v in chunk])
        except ValueError:
            bad = next(v for v in chunk if not _is_float(v))
            raise self.error(f"'{bad[:30]}' is not a number", field) from None
        if not np.all(np.isfinite(values)):
            raise self.error("value is NaN or inf", field)
        self.pos += count
        return values

    def count(self, field: str, limit: int = 100_000) -> int:
        value = self.floats(1, field)[0]
        if value != int(value) or not 0 <= value <= limit:
            raise self.error(f"count {value:g} is not a whole number in 0..{limit}", field)
        return int(value)


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _odom_line(cur: _Line, odom_t: list[int], odom_poses: list[np.ndarray]) -> bool:
    """Add an ODOM line's pose to ``odom_t`` / ``odom_poses``; False if it was dropped."""
    pose = cur.floats(3, "x y theta")
    cur.floats(3, "tv rv accel")
    t_ns = _seconds_to_ns(cur.floats(1, "timestamp")[0])
    # Loggers repeat stamps (keep the newest pose) and some write 0 or a stamp from
    # the past (intel-corrected: 841 lines stamped 0): those cannot be placed.
    if odom_t and t_ns == odom_t[-1]:
        odom_poses[-1] = pose
    elif odom_t and t_ns < odom_t[-1]:
        return False
    else:
        odom_t.append(t_ns)
        odom_poses.append(pose)
    return True


def _laser_fields(
    cur: _Line, kind: str
) -> tuple[float, float, float, np.ndarray, np.ndarray, np.ndarray]:
    """The fields of a FLASER or ROBOTLASER1 line up to its timestamp: first beam angle,
    beam step (rad), range limit (m), the ranges, the laser pose and the odometry pose."""
    if kind == "FLASER":
        n = cur.count("num_readings")
        ranges = cur.floats(n, "range readings")
        start, step, limit = -np.pi / 2, np.pi / n, FLASER_DEFAULT_MAX_RANGE
        pose = cur.floats(3, "x y theta")
        odo = cur.floats(3, "odom_x odom_y odom_theta")
        return start, step, limit, ranges, pose, odo
    cur.floats(1, "laser_type")
    start, _fov, step, limit = cur.floats(4, "start_angle fov resolution max_range")
    cur.floats(2, "accuracy remission_mode")
    n = cur.count("num_readings")
    ranges = cur.floats(n, "range readings")
    cur.floats(cur.count("num_remissions"), "remission values")
    pose = cur.floats(3, "laser_pose x y theta")
    odo = cur.floats(3, "robot_pose x y theta")
    cur.floats(5, "tv rv forward_safety side_safety turn_axis")
    return float(start), float(step), float(limit), ranges, pose, odo


def read_carmen(path: str | Path, max_range: float | None = None) -> CarmenLog:
    """Read a CARMEN log. ``max_range`` overrides the message's (or FLASER's default) limit."""
    path = Path(path)
    stamps: list[int] = []
    scans: list[np.ndarray] = []
    poses: list[np.ndarray] = []
    odo_at_scan: list[np.ndarray] = []
    geometry: tuple[float, float, int, float] | None = None  # start, step, n, max range
    odom_t: list[int] = []
    odom_poses: list[np.ndarray] = []
    laser_offset = 0.0
    warnings: list[str] = []
    dropped_odom = 0
    for number, raw in enumerate(_open_text(path), start=1):
        fields = raw.split()
        if not fields or fields[0].startswith("#"):
            continue
        kind = fields[0]
        cur = _Line(path, number, fields)
        if kind == "PARAM" and len(fields) >= 3 and fields[1] == "robot_frontlaser_offset":
            laser_offset = float(fields[2]) if _is_float(fields[2]) else 0.0
        elif kind == "ODOM":
            dropped_odom += 0 if _odom_line(cur, odom_t, odom_poses) else 1
        elif kind in ("FLASER", "ROBOTLASER1"):
            start, step, limit, ranges, pose, odo = _laser_fields(cur, kind)
            n = ranges.shape[0]
            t = cur.floats(1, "timestamp")[0]
            if n < 2:
                raise cur.error(f"a scan needs at least 2 readings, found {n}", "num_readings")
            if np.any(ranges < 0):
                raise cur.error(f"negative range {ranges[ranges < 0][0]:g}", "range readings")
            this = (float(start), float(step), n, float(limit))
            if geometry is None:
                geometry = this
            elif this[:3] != geometry[:3]:
                raise cur.error(
                    f"beam layout changed from {geometry[2]} beams of "
                    f"{np.rad2deg(geometry[1]):g} deg to {n} of {np.rad2deg(step):g} deg"
                )
            t_ns = _seconds_to_ns(t)
            if stamps and t_ns <= stamps[-1]:
                # Real logs (intel-corrected: 4 of 910 scans) hold scans stamped out of
                # order; a scan cannot be placed in time then, so it is dropped and counted.
                warnings.append(f"line {number}: scan at {t:.6f} s is out of order, dropped")
                continue
            stamps.append(t_ns)
            scans.append(ranges)
            poses.append(pose)
            odo_at_scan.append(odo)
    if geometry is None:
        raise DatasetError("no FLASER or ROBOTLASER1 scans", file=path)
    if dropped_odom:
        warnings.append(f"{dropped_odom} ODOM line(s) stamped out of order were dropped")
    start, step, n, limit = geometry
    limit = max_range if max_range is not None else limit
    ranges = np.array(scans, dtype=np.float32)
    ranges[ranges >= limit] = 0.0
    angles = start + np.arange(n) * step
    o_t = np.array(odom_t, dtype=np.int64)
    o_p = np.array(odom_poses, dtype=np.float64).reshape(-1, 3)
    return CarmenLog(
        path=path,
        scan_t=np.array(stamps, dtype=np.int64),
        ranges=ranges,
        beam_angles=np.asarray(angles, dtype=np.float64),
        max_range=float(limit),
        scan_poses=np.array(poses),
        scan_odometry=np.array(odo_at_scan),
        odometry=Trajectory(o_t, _unwrap(o_p)),
        laser_offset_x=laser_offset,
        warnings=tuple(warnings),
    )


# A Pioneer-class indoor robot: the logs carry no wheel data, so any consistent choice works.
DEFAULT_ROBOT = EncoderParams(
    resolution=2048, left_diameter=0.195, right_diameter=0.195, wheel_base=0.33
)
LIDAR_HEIGHT_M = 0.3


def carmen_calibration(log: CarmenLog, encoder: EncoderParams = DEFAULT_ROBOT) -> Calibration:
    """Parameter files for a converted log: level lidar at the laser offset, no cameras."""
    # Rounded so the text files say "1", not "1.0000000000000013".
    step = round(float(np.rad2deg(log.beam_angles[1] - log.beam_angles[0])), 9)
    start = round(float(np.rad2deg(log.beam_angles[0])), 9)
    end = round(float(np.rad2deg(log.beam_angles[-1])), 9)
    lidar = LidarParams(
        fov_deg=round(step * log.beam_angles.shape[0], 6),
        start_angle_deg=start,
        end_angle_deg=end,
        angular_resolution_deg=step,
        max_range=log.max_range,
    )
    return Calibration(
        encoder=encoder,
        lidar=lidar,
        vehicle_to_lidar=Extrinsic(np.eye(3), np.array([log.laser_offset_x, 0.0, LIDAR_HEIGHT_M])),
        vehicle_to_fog=Extrinsic.identity(),
    )

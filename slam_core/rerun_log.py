"""A Rerun recording of a run (``run.rrd``, opened with ``rerun run.rrd``): the map, the
SLAM and dead-reckoned paths, the vehicle pose, lidar scans and camera images over time.

Opt-in (``RunParams.rerun``) and an optional dependency (``pip install
'slam-service[rerun]'``, the ``rerun-sdk`` wheel is about 185 MB). The recording's id comes
from the seed, but Rerun stamps each message with the wall-clock time it was logged, so
``run.rrd`` is the one artefact that differs byte for byte between two runs.
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from slam_core.errors import ParameterError
from slam_core.grid import TiledGrid
from slam_core.io.dataset import Dataset
from slam_core.lidar import points_in_vehicle, valid_mask, vehicle_to_world
from slam_core.texture import decode_bayer
from slam_core.trajectory import Trajectory

MAX_SCANS = 600  # scans logged, evenly spread over the run (a drive has up to 10^5)
MAX_IMAGES = 60  # left camera images logged, evenly spread
IMAGE_WIDTH = 640  # pixels; images are logged shrunk to this width, as JPEG


def _rerun() -> Any:
    try:
        import rerun
    except ImportError:  # an optional extra: say how to get it, not a traceback
        raise ParameterError(
            "rerun=true needs the optional package rerun-sdk: pip install 'slam-service[rerun]'"
        ) from None
    return rerun


def _evenly(n: int, most: int) -> np.ndarray:
    return (
        np.unique(np.linspace(0, n - 1, min(n, most)).round().astype(np.int64))
        if n
        else np.zeros(0, np.int64)
    )


def write_recording(
    path: Path,
    dataset: Dataset,
    trajectory: Trajectory,
    dead_reckoning: Trajectory,
    grid: TiledGrid,
    params: Any,
) -> Path:
    """Write ``path`` (.rrd). ``trajectory`` and ``dead_reckoning``: the poses at the
    processed scans; scans are matched to poses by stamp."""
    rr = _rerun()
    rec = rr.RecordingStream(
        "slam-service", recording_id=uuid.UUID(int=int(params.seed) % (1 << 128))
    )
    rec.save(path)
    t0 = int(trajectory.t_ns[0]) if len(trajectory) else 0
    dense = grid.to_dense()
    rows, cols = np.nonzero(dense.log_odds > 0)
    walls = np.stack(
        [dense.origin[0] + (cols + 0.5) * dense.resolution,
         dense.origin[1] + (rows + 0.5) * dense.resolution, np.zeros(len(rows))], axis=1
    )  # fmt: skip
    rec.log(
        "world/map",
        rr.Points3D(walls, colors=[200, 200, 200], radii=dense.resolution / 2),
        static=True,
    )
    for name, traj, colour in (
        ("world/slam_path", trajectory, [255, 40, 40]),
        ("world/dead_reckoning", dead_reckoning, [60, 160, 255]),
    ):
        line = np.column_stack([traj.xy, np.zeros(len(traj))])
        rec.log(name, rr.LineStrips3D([line], colors=[colour]), static=True)
    angles = dataset.beam_angles()
    extrinsic = dataset.calibration.vehicle_to_lidar
    index = np.searchsorted(dataset.lidar_t, trajectory.t_ns).clip(0, len(dataset.lidar_t) - 1)
    for k in _evenly(len(trajectory), MAX_SCANS):
        rec.set_time("scan", sequence=int(k))
        rec.set_time("time", duration=(int(trajectory.t_ns[k]) - t0) / 1e9)
        x, y, yaw = (float(v) for v in trajectory.poses[k])
        rec.log(
            "world/vehicle",
            rr.Transform3D(
                translation=[x, y, 0.0], rotation=rr.RotationAxisAngle(axis=[0, 0, 1], radians=yaw)
            ),
        )
        ranges = dataset.lidar_ranges[index[k]]
        keep = valid_mask(ranges, params.min_range, params.max_range)
        pts = points_in_vehicle(ranges[keep], angles[keep], extrinsic)
        world = vehicle_to_world(pts[:, :2], trajectory.poses[k])
        rec.log(
            "world/scan",
            rr.Points3D(np.column_stack([world, pts[:, 2]]), colors=[60, 220, 60], radii=0.05),
        )
    for i in _evenly(len(dataset.images), MAX_IMAGES):
        pair = dataset.images[int(i)]
        raw = cv2.imread(str(pair.left), cv2.IMREAD_UNCHANGED)
        if raw is None:
            continue
        bgr = decode_bayer(raw) if raw.ndim == 2 else raw
        if bgr.shape[1] > IMAGE_WIDTH:  # a preview of the camera, not the raw images
            height = round(bgr.shape[0] * IMAGE_WIDTH / bgr.shape[1])
            bgr = cv2.resize(bgr, (IMAGE_WIDTH, height), interpolation=cv2.INTER_AREA)
        rec.set_time("time", duration=(int(pair.t_ns) - t0) / 1e9)
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        rec.log("camera/left", rr.Image(rgb).compress(jpeg_quality=80))
    rec.flush()
    rec.disconnect()
    return path

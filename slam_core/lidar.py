"""Lidar geometry: ranges to points, lidar -> vehicle (full 3D extrinsic) -> world (2D pose).

Vectorised over beams and scans: every function takes arrays with any leading shape.
"""

from __future__ import annotations

import numpy as np

from slam_core.calibration import Extrinsic
from slam_core.errors import GeometryError


def valid_mask(ranges: np.ndarray, min_range: float, max_range: float) -> np.ndarray:
    """Boolean mask of usable returns: 0 means no return; outside [min, max] is dropped."""
    if min_range < 0 or max_range <= min_range:
        raise GeometryError(f"need 0 <= min_range < max_range, got {min_range}, {max_range}")
    return (ranges > 0) & (ranges >= min_range) & (ranges <= max_range)


def points_in_lidar(ranges: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """(..., B, 3) points in the lidar frame (scan plane z = 0) from (..., B) ranges in m
    and (B,) beam angles in rad measured from the lidar x axis towards y."""
    if ranges.shape[-1] != angles.shape[0]:
        raise GeometryError(f"{ranges.shape[-1]} ranges per scan but {angles.shape[0]} angles")
    r = np.asarray(ranges, dtype=np.float64)
    out = np.zeros((*r.shape, 3))
    out[..., 0] = r * np.cos(angles)
    out[..., 1] = r * np.sin(angles)
    return out


def points_in_vehicle(ranges: np.ndarray, angles: np.ndarray, extrinsic: Extrinsic) -> np.ndarray:
    """(..., B, 3) points in the vehicle frame: p_v = R p_l + T (Vehicle2Lidar.txt)."""
    return extrinsic.apply(points_in_lidar(ranges, angles))


def height_band_mask(points_vehicle: np.ndarray, z_min: float, z_max: float) -> np.ndarray:
    """(..., B) mask of vehicle-frame points whose height z lies in [z_min, z_max] metres."""
    z = points_vehicle[..., 2]
    return (z >= z_min) & (z <= z_max)


def vehicle_to_world(points_xy: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """(..., B, 2) world points from vehicle-frame (..., B, 2) xy and (..., 3) poses [x, y, yaw].

    The world map is 2D, so the vehicle-frame height is dropped (PAPER.md eq. 22-25).
    """
    poses = np.asarray(poses, dtype=np.float64)
    c = np.cos(poses[..., 2])[..., None]
    s = np.sin(poses[..., 2])[..., None]
    x, y = points_xy[..., 0], points_xy[..., 1]
    return np.stack(
        [poses[..., 0, None] + c * x - s * y, poses[..., 1, None] + s * x + c * y], axis=-1
    )


def sensor_origin_world(extrinsic: Extrinsic, poses: np.ndarray) -> np.ndarray:
    """(..., 2) world xy of the lidar's origin for (..., 3) vehicle poses [x, y, yaw]."""
    tx, ty = extrinsic.translation[0], extrinsic.translation[1]
    c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    return np.stack([poses[..., 0] + c * tx - s * ty, poses[..., 1] + s * tx + c * ty], axis=-1)

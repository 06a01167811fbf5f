"""The odometry's calibration for the pose-graph back end: distance scale and gyro bias.

A car's odometry with a good (fibre-optic) gyro is nearly exact from keyframe to keyframe
except for two slow errors: the wheels' diameter error scales every distance (0.5-1 %), and
the gyro's bias turns the heading at a constant rate (5-20 deg/h). Loops cannot see the
first (a uniformly scaled trajectory closes every loop), and an odometry chain that keeps
it bends a loop-closed map by the scale error times its extent; so the back end fits both
(``odometry_calibration``: to the filter's keyframes, whose map holds the heading and,
where the street has features along it, the distance) and re-integrates the odometry with
them (``calibrated_odometry``). The scale is then the filter's: on streets without features
along them (the grid world) it stays near the odometry's.

Poses (K, 3) [x, y, yaw] world, m and rad; stamps (K,) s.
"""

from __future__ import annotations

import numpy as np

from slam_core import se2
from slam_core.errors import GeometryError


def travelled(poses: np.ndarray) -> np.ndarray:
    """(N,) path length from the first pose (m)."""
    step = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    return np.concatenate([[0.0], np.cumsum(step)])


def odometry_calibration(
    odometry: np.ndarray, estimate: np.ndarray, t_s: np.ndarray, chord: float
) -> tuple[float, float]:
    """(distance scale, heading-rate bias rad/s) of ``odometry`` (K, 3) against
    ``estimate`` (K, 3), keyframes at ``t_s`` (K,) s. The scale is the least-squares ratio
    of the estimate's chords to the odometry's over ``chord`` m of the odometry's path
    (long chords: the filter's pose jitter averages out, the scale error does not); the
    bias is the slope over time of the odometry's heading minus the estimate's (the
    filter's map holds its heading, so their difference is the gyro's drift)."""
    _check(odometry, t_s, estimate)
    dist = travelled(odometry)
    if odometry.shape[0] < 2 or dist[-1] <= 0.0:
        return 1.0, 0.0
    end = np.searchsorted(dist, dist + chord)
    ok = end < odometry.shape[0]
    k, m = np.nonzero(ok)[0], end[ok]
    if k.size == 0:  # a drive shorter than one chord: its whole length
        k, m = np.array([0]), np.array([odometry.shape[0] - 1])
    la = np.hypot(*(estimate[m, :2] - estimate[k, :2]).T)
    lb = np.hypot(*(odometry[m, :2] - odometry[k, :2]).T)
    scale = float(la @ lb / (lb @ lb)) if lb @ lb > 0 else 1.0
    tt = np.asarray(t_s, dtype=np.float64) - t_s[0]
    if tt[-1] <= 0.0:
        return scale, 0.0
    dyaw = np.unwrap(odometry[:, 2]) - np.unwrap(estimate[:, 2])
    a = np.column_stack([tt, np.ones_like(tt)])
    bias = float(np.linalg.lstsq(a, dyaw, rcond=None)[0][0])
    return scale, bias


def calibrated_odometry(
    odometry: np.ndarray, t_s: np.ndarray, scale: float, bias: float
) -> np.ndarray:
    """(K, 3) ``odometry`` re-integrated from its own first pose with each step's
    translation times ``scale`` and its turn less ``bias`` (rad/s) times its duration."""
    _check(odometry, t_s)
    z = se2.between(odometry[:-1], odometry[1:])
    yaw_step = z[:, 2] - bias * np.diff(np.asarray(t_s, dtype=np.float64))
    yaw = odometry[0, 2] + np.concatenate([[0.0], np.cumsum(yaw_step)])
    c, s = np.cos(yaw[:-1]), np.sin(yaw[:-1])
    dx = scale * (c * z[:, 0] - s * z[:, 1])
    dy = scale * (s * z[:, 0] + c * z[:, 1])
    out = np.empty((odometry.shape[0], 3))
    out[:, 0] = odometry[0, 0] + np.concatenate([[0.0], np.cumsum(dx)])
    out[:, 1] = odometry[0, 1] + np.concatenate([[0.0], np.cumsum(dy)])
    out[:, 2] = yaw
    return out


def _check(odometry: np.ndarray, t_s: np.ndarray, estimate: np.ndarray | None = None) -> None:
    k = np.shape(odometry)[0]
    if np.ndim(odometry) != 2 or np.shape(odometry)[1] != 3 or k < 1:
        raise GeometryError(f"odometry must be (K, 3) with K >= 1, got {np.shape(odometry)}")
    if np.shape(t_s) != (k,):
        raise GeometryError(f"stamps must be ({k},), got {np.shape(t_s)}")
    if estimate is not None and np.shape(estimate) != np.shape(odometry):
        raise GeometryError(f"estimate must be {np.shape(odometry)}, got {np.shape(estimate)}")

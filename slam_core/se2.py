"""Planar rigid motions: poses and increments [x, y, yaw] (metres, radians) as numpy arrays.

The one place for SE(2) arithmetic (the motion model, the filter, the pose graph, the
metrics). Every function broadcasts over leading axes: (..., 3) in, (..., 3) out.
"""

from __future__ import annotations

import numpy as np


def wrap(angle: np.ndarray | float) -> np.ndarray:
    """Angles (rad) wrapped to [-pi, pi)."""
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def relative_motion(prev: np.ndarray, curr: np.ndarray) -> np.ndarray:
    """Pose ``curr`` in the frame of pose ``prev``: (..., 3) [dx_forward, dy_left, dyaw].

    prev, curr: (..., 3) world poses. The yaw difference is not wrapped (odometry yaw is
    continuous); :func:`between` wraps it.
    """
    d = np.asarray(curr, dtype=np.float64) - np.asarray(prev, dtype=np.float64)
    c, s = np.cos(prev[..., 2]), np.sin(prev[..., 2])
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], -1)


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose ``b`` in the frame of pose ``a`` (..., 3), yaw wrapped to [-pi, pi)."""
    z = relative_motion(np.asarray(a, dtype=np.float64), b)
    z[..., 2] = wrap(z[..., 2])
    return z


def compose(poses: np.ndarray, increments: np.ndarray) -> np.ndarray:
    """Apply body-frame increments (..., 3) to world poses (..., 3), broadcasting (e.g. one
    (3,) increment to (N, 3) particles): the inverse of :func:`relative_motion`."""
    poses = np.asarray(poses, dtype=np.float64)
    inc = np.asarray(increments, dtype=np.float64)
    c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    out = np.empty(np.broadcast_shapes(poses.shape, inc.shape))
    out[..., 0] = poses[..., 0] + c * inc[..., 0] - s * inc[..., 1]
    out[..., 1] = poses[..., 1] + s * inc[..., 0] + c * inc[..., 1]
    out[..., 2] = poses[..., 2] + inc[..., 2]
    return out


def inverse(z: np.ndarray) -> np.ndarray:
    """The inverse relative pose (..., 3): ``compose(compose(a, z), inverse(z)) == a``."""
    return between(z, np.zeros_like(np.asarray(z, dtype=np.float64)))

"""KITTI odometry pose files: one line per pose, the 3x4 matrix [R | t] row by row.

The format has no stamps: line i is the pose at the i-th stamp of the matching
``trajectory.tum``. Planar poses become a rotation about z and a translation with z = 0.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slam_core.trajectory import Trajectory


def kitti_matrices(poses: np.ndarray) -> np.ndarray:
    """(N, 3, 4) [R | t] of (N, 3) planar poses [x, y, yaw] (m, rad)."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    out = np.zeros((len(poses), 3, 4))
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 3] = c, -s, poses[:, 0]
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 3] = s, c, poses[:, 1]
    out[:, 2, 2] = 1.0
    return out


def write_kitti(path: Path, trajectory: Trajectory) -> Path:
    """Write ``trajectory`` as KITTI poses (12 numbers per line, 9 significant digits)."""
    rows = kitti_matrices(trajectory.poses).reshape(len(trajectory), 12)
    # Python floats format about twice as fast as numpy scalars, to the same text.
    line = " ".join(["%.9g"] * 12) + "\n"
    path.write_text("".join(line % tuple(row) for row in rows.tolist()))
    return path

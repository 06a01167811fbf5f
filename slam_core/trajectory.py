"""Planar trajectories: stamped SE(2) poses, interpolation and error metrics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slam_core.errors import GeometryError

SECOND_NS = 1_000_000_000


@dataclass(frozen=True)
class Trajectory:
    """Stamped planar poses.

    ``t_ns``: (N,) int64 UNIX nanoseconds, strictly increasing.
    ``poses``: (N, 3) float64 [x, y, yaw] in the world frame, metres and radians
    (yaw unwrapped, i.e. continuous, so interpolation never jumps across +-pi).
    """

    t_ns: np.ndarray
    poses: np.ndarray

    def __post_init__(self) -> None:
        if self.t_ns.ndim != 1 or self.poses.shape != (self.t_ns.shape[0], 3):
            raise GeometryError(
                f"trajectory needs t_ns (N,) and poses (N, 3), got {self.t_ns.shape} "
                f"and {self.poses.shape}"
            )

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def xy(self) -> np.ndarray:
        return self.poses[:, :2]

    @property
    def yaw(self) -> np.ndarray:
        return self.poses[:, 2]

    def interpolate(self, t_ns: np.ndarray) -> np.ndarray:
        """(M, 3) poses at the (M,) int64 stamps ``t_ns``, linear in x, y and unwrapped yaw.

        Stamps outside the trajectory are clamped to its ends (held pose).
        """
        if len(self) == 0:
            raise GeometryError("cannot interpolate an empty trajectory")
        # Relative float seconds keep ns precision where float64 of raw ns would not.
        t0 = self.t_ns[0]
        src = (self.t_ns - t0).astype(np.float64)
        dst = (np.asarray(t_ns, dtype=np.int64) - t0).astype(np.float64)
        return np.stack([np.interp(dst, src, self.poses[:, i]) for i in range(3)], axis=1)


def per_second_motion(t_ns: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (m) and heading change (rad) over each whole second from the first stamp,
    (S,) each, of ``poses`` (N, 3) at ``t_ns`` (N,), linear between samples in x, y and
    unwrapped yaw; empty under two samples or two seconds. Whole seconds because odometry
    stamps can be jittered or repeated (CARMEN): the seconds the vehicle stood still, where
    the profile reads the gyro's drift and the bias check its noise, come from here."""
    t = np.asarray(t_ns, dtype=np.int64)
    if t.shape[0] < 2 or t[-1] - t[0] < 2 * SECOND_NS:
        return np.zeros(0), np.zeros(0)
    unwrapped = np.column_stack([poses[:, :2], np.unwrap(poses[:, 2])])
    at = Trajectory(t, unwrapped).interpolate(np.arange(t[0], t[-1], SECOND_NS, dtype=np.int64))
    return np.hypot(*np.diff(at[:, :2], axis=0).T), np.diff(at[:, 2])

"""Trajectory error: absolute trajectory error with and without an SE(2) alignment."""

from __future__ import annotations

import numpy as np

from slam_core.errors import GeometryError
from slam_core.trajectory import Trajectory


def align_se2(src_xy: np.ndarray, dst_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (2, 2) and translation (2,) minimising sum |R src + t - dst|^2 (Umeyama, no scale).

    ``src_xy`` and ``dst_xy`` are (N, 2) matched points in metres.
    """
    if src_xy.shape != dst_xy.shape or src_xy.ndim != 2 or src_xy.shape[1] != 2:
        raise GeometryError(f"need two (N, 2) arrays, got {src_xy.shape} and {dst_xy.shape}")
    mu_s, mu_d = src_xy.mean(axis=0), dst_xy.mean(axis=0)
    cov = (dst_xy - mu_d).T @ (src_xy - mu_s)
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    rotation = u @ np.diag([1.0, d]) @ vt
    return rotation, mu_d - rotation @ mu_s


def _stats(err: np.ndarray) -> dict[str, float]:
    return {
        "rmse": float(np.sqrt(np.mean(err**2))),
        "mean": float(err.mean()),
        "median": float(np.median(err)),
        "max": float(err.max()),
    }


def trajectory_error(est: Trajectory, ref: Trajectory, align: bool = True) -> dict[str, object]:
    """Absolute position error of ``est`` against ``ref``, matched by time.

    The reference is interpolated at the estimate's stamps inside their common time span.
    Returns RMSE, mean, median and max in metres, unaligned ("raw") and, with ``align``,
    after the best SE(2) alignment ("aligned"), plus the final yaw error.
    """
    inside = (est.t_ns >= ref.t_ns[0]) & (est.t_ns <= ref.t_ns[-1])
    if inside.sum() < 2:
        raise GeometryError("estimate and reference share fewer than two stamps in time")
    est_xy = est.xy[inside]
    ref_pose = ref.interpolate(est.t_ns[inside])
    result: dict[str, object] = {
        "n": int(inside.sum()),
        "raw": _stats(np.linalg.norm(est_xy - ref_pose[:, :2], axis=1)),
    }
    if align:
        rotation, translation = align_se2(est_xy, ref_pose[:, :2])
        aligned = est_xy @ rotation.T + translation
        result["aligned"] = _stats(np.linalg.norm(aligned - ref_pose[:, :2], axis=1))
    return result

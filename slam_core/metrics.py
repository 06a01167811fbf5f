"""Trajectory error: absolute trajectory error with and without an SE(2) alignment, and
the relative pose error per distance travelled (KITTI, evo)."""

from __future__ import annotations

import numpy as np

from slam_core.errors import GeometryError
from slam_core.se2 import relative_motion, wrap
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


def distance_pairs(xy: np.ndarray, delta_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) along a path of (N, 2) positions (m): from the first pose, the
    next pose once the distance travelled since the last chosen one reaches ``delta_m``,
    and so on (evo's pairs for ``delta_unit`` metres, ``all_pairs`` off)."""
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    ids = [0]
    travelled = 0.0
    for k, d in enumerate(step, start=1):
        travelled += float(d)
        if travelled >= delta_m:
            ids.append(k)
            travelled = 0.0
    chosen = np.array(ids, dtype=np.int64)
    return chosen[:-1], chosen[1:]


def relative_pose_error(
    estimate: Trajectory, reference: Trajectory, delta_m: float = 100.0
) -> dict[str, float | int]:
    """Relative pose error per ``delta_m`` metres travelled, as KITTI and evo define it.

    The reference is interpolated at the estimate's stamps inside their common time span;
    poses are paired ``delta_m`` metres of reference path apart (``distance_pairs``); the
    error of a pair is the relative motion of the reference composed with the inverse of
    the estimate's, E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) in SE(2). Returns the translation
    error in % of the path between the pair and the rotation error in degrees per 100 m
    (means over pairs, KITTI's figures), their RMSE in metres and degrees (evo's
    ``evo_rpe --delta D --delta_unit m --pairs_from_reference`` with ``trans_part`` /
    ``angle_deg``), the number of pairs and ``delta_m``. Alignment does not change it.
    """
    if not (np.isfinite(delta_m) and delta_m > 0):
        raise GeometryError(f"delta_m must be a positive distance, got {delta_m}")
    inside = (estimate.t_ns >= reference.t_ns[0]) & (estimate.t_ns <= reference.t_ns[-1])
    if inside.sum() < 2:
        raise GeometryError("estimate and reference share fewer than two stamps in time")
    est = estimate.poses[inside]
    ref = reference.interpolate(estimate.t_ns[inside])
    step = np.linalg.norm(np.diff(ref[:, :2], axis=0), axis=1)
    travelled = np.concatenate([[0.0], np.cumsum(step)])
    i, j = distance_pairs(ref[:, :2], delta_m)
    if len(i) == 0:
        raise GeometryError(
            f"the reference travels {travelled[-1]:.1f} m over the estimate's time span, "
            f"less than one delta of {delta_m:g} m"
        )
    r_est, r_ref = relative_motion(est[i], est[j]), relative_motion(ref[i], ref[j])
    # E = r_ref^-1 r_est; its translation R_ref^T (t_est - t_ref) has the norm of the
    # difference, its rotation the difference of the yaw changes.
    trans = np.linalg.norm(r_est[:, :2] - r_ref[:, :2], axis=1)
    rot_deg = np.degrees(np.abs(wrap(r_est[:, 2] - r_ref[:, 2])))
    length = travelled[j] - travelled[i]
    return {
        "delta_m": float(delta_m),
        "pairs": int(len(i)),
        "translation_pct": float(np.mean(100.0 * trans / length)),
        "rotation_deg_per_100m": float(np.mean(100.0 * rot_deg / length)),
        "translation_rmse_m": float(np.sqrt(np.mean(trans**2))),
        "rotation_rmse_deg": float(np.sqrt(np.mean(rot_deg**2))),
    }


def relative_pose_error_if_long(
    estimate: Trajectory, reference: Trajectory, delta_m: float = 100.0
) -> dict[str, float | int] | None:
    """:func:`relative_pose_error`, or None when the reference travels less than one
    ``delta_m`` over the estimate's span (a short or standing log has no such figure)."""
    try:
        return relative_pose_error(estimate, reference, delta_m)
    except GeometryError:
        return None

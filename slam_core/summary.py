"""summary.json of a run: parameters, dataset facts, timings, filter statistics, errors."""

from __future__ import annotations

import resource
import sys
from typing import Any

from slam_core.config import RunParams
from slam_core.io.dataset import Dataset, dataset_facts
from slam_core.metrics import relative_pose_error_if_long, trajectory_error
from slam_core.result import RunResult
from slam_core.trajectory import Trajectory

RPE_DELTA_M = 100.0  # m, KITTI's shortest segment


def peak_memory_mb() -> float:
    """Peak resident memory of this process so far (MB)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return float(rss) / (1024.0 * 1024.0 if sys.platform == "darwin" else 1024.0)


def summarise(
    result: RunResult,
    dataset: Dataset,
    params: RunParams,
    timings: dict[str, float],
    odometry: Trajectory,
) -> dict[str, Any]:
    """summary.json: parameters, dataset facts, timings, filter statistics, errors."""
    traj, grid, stats = result
    dr = Trajectory(traj.t_ns.copy(), odometry.interpolate(traj.t_ns))
    engine_s = timings.get("engine", 0.0)  # the filter alone
    # Wall-clock spans of fanned-out stages (``*_wall``) overlap the others: not summed.
    total_s = sum(v for k, v in timings.items() if not k.endswith("_wall"))
    summary: dict[str, Any] = {
        "params": params.model_dump(),
        "dataset": dataset_facts(dataset),
        "scans_processed": len(traj),
        "timings_s": {**timings, "total": total_s, "engine_stages": stats["timings_s"]},
        "scans_per_second": {
            "engine": len(traj) / engine_s if engine_s > 0 else None,
            "end_to_end": len(traj) / total_s if total_s > 0 else None,
        },
        "peak_memory_mb": peak_memory_mb(),
        "profile": stats.get("profile"),
        "filter": {k: v for k, v in stats.items() if k not in ("timings_s", "profile")},
        "bad_input": {
            "empty_scans": stats["empty_scans"],
            "stationary_scans": stats["stationary_scans"],
            "odometry_jumps": stats["odometry_jumps"],
        },
        "map": {
            "tiles": grid.n_tiles,
            "tile_size": grid.tile_size,
            "resolution": grid.resolution,
            "bytes": grid.memory_bytes,
        },
    }
    gt = dataset.ground_truth
    if gt is not None and len(traj) >= 2:
        slam_err = trajectory_error(traj, gt, align=True)
        dr_err = trajectory_error(dr, gt, align=True)
        # relative pose error per 100 m (KITTI / evo), beside the absolute errors
        slam_err["rpe_100m"] = relative_pose_error_if_long(traj, gt, RPE_DELTA_M)
        dr_err["rpe_100m"] = relative_pose_error_if_long(dr, gt, RPE_DELTA_M)
        summary["trajectory_error"] = {"slam": slam_err, "dead_reckoning": dr_err}
        s_rmse = slam_err["aligned"]["rmse"]  # type: ignore[index]
        d_rmse = dr_err["aligned"]["rmse"]  # type: ignore[index]
        summary["trajectory_error"]["slam_over_dead_reckoning"] = (
            s_rmse / d_rmse if d_rmse > 0 else None
        )
    return summary
